"""What a script or a command meets first: the Program constructor's order, files that are not
``.npz``, arguments rejected before any work, and ``pcbfopt backends`` telling the truth."""

from __future__ import annotations

import re
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from pcbfopt import solvers
from pcbfopt.cli import main
from pcbfopt.errors import ParameterError, ProgramError
from pcbfopt.observer.belief import Belief
from pcbfopt.program.cone import Program

ROOT = Path(__file__).resolve().parents[1]


# --------------------------------------------------------------------------- Program
def test_program_takes_everything_after_q_by_keyword():
    P, q, G, h = np.eye(2), np.zeros(2), np.ones((1, 2)), np.array([-1.0])
    with pytest.raises(TypeError):
        Program(P, q, G, h)  # type: ignore[misc]  # qpsolvers' order: must not become A, b
    p = Program(P, q, G=G, h=h)
    assert p.n_in == 1 and p.n_eq == 0


def test_from_qp_reads_qpsolvers_order():
    P, q, G, h = np.eye(2), np.zeros(2), np.ones((1, 2)), np.array([-1.0])
    A, b = np.array([[1.0, -1.0]]), np.array([0.0])
    p = Program.from_qp(P, q, G, h, A, b)
    assert p.n_in == 1 and p.n_eq == 1
    np.testing.assert_array_equal(p.G, G)
    np.testing.assert_array_equal(p.A, A)


# --------------------------------------------------------------------------- .npz files
@pytest.mark.parametrize("content", [b"x,r,t\n1,2,3\n", b"", b"\x93NUMPY not a zip"])
def test_a_file_that_is_not_an_npz_says_so(tmp_path, content):
    f = tmp_path / "z.npz"
    f.write_bytes(content)
    with pytest.raises(ParameterError, match="not an .npz file"):
        Belief.load(f)
    with pytest.raises(ProgramError, match="not an .npz file"):
        Program.load(f)


def test_a_missing_npz_says_so(tmp_path):
    with pytest.raises(ParameterError, match="no such file"):
        Belief.load(tmp_path / "absent.npz")


# --------------------------------------------------------------------------- CLI validation
@pytest.mark.parametrize(("argv", "words"), [
    (["feasibility", "--beta", "-1"], ["--beta", "-1", "> 0"]),
    (["feasibility", "--beta", "nan"], ["--beta", "nan", "> 0"]),
    (["step", "--backend", "gurobi"], ["--backend", "gurobi", "clarabel", "qpsolvers:gurobi"]),
    (["feasibility", "--backend", "gurobi", "--json"], ["--backend", "gurobi"]),
    (["demo", "--seeds", "0"], ["--seeds", "0", ">= 1"]),
    (["simulate", "--horizon", "-2"], ["--horizon", "-2", "> 0"]),
])
def test_bad_arguments_are_rejected_before_any_work(argv, words, capsys):
    """The one-line error names the argument, its value and what is accepted, at once (the
    built-in run that a step command would first simulate takes seconds)."""
    t0 = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - t0 < 1.0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    for w in words:
        assert w in err[0], err[0]


def test_an_uninstalled_backend_gets_its_install_line(capsys):
    missing = [b for b in solvers.known() if not solvers.info(b).installed]
    if not missing:
        pytest.skip("every backend is installed")
    assert main(["step", "--backend", missing[0]]) == 2
    err = capsys.readouterr().err
    assert "pip install" in err and missing[0] in err


# --------------------------------------------------------------------------- pcbfopt backends
def test_backends_report_warm_start_as_each_backend_does_it(capsys):
    how = {b: solvers.info(b).warm_start_how for b in solvers.known()}
    assert how["clarabel"].startswith("no") and "ClarabelSession" in how["clarabel"]
    assert how["casadi"].startswith("hot start")
    for b in ("daqp", "osqp", "casadi:ipopt"):  # the backends that take an x0
        assert how[b] == "x0" and solvers.info(b).warm_start
    for b in ("proxsuite", "piqp"):
        assert how[b].startswith("no") and not solvers.info(b).warm_start
    assert main(["backends"]) == 0
    out = capsys.readouterr().out
    assert "hot start" in out and "ClarabelSession" in out


def test_install_hints_name_extras_that_exist_and_the_solver_package():
    extras = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
                 ["optional-dependencies"])
    for b in solvers.known():
        hint = solvers.install_hint(b)
        if hint == "(core)":
            continue
        for extra in re.findall(r'pcbfopt\[(\w+)\]', hint):
            assert extra in extras, (b, hint)
    assert solvers.install_hint("qpsolvers:cvxopt").endswith("cvxopt")
    assert solvers.install_hint("qpsolvers:ecos").endswith("ecos")
    assert solvers.install_hint("qpsolvers:gurobi").endswith("gurobipy")
    assert solvers.install_hint("clarabel") == "(core)"
