"""The code's default backend follows the solver benchmark's recommendation.

``pcbfopt.solvers.DEFAULT_BACKENDS`` must be what the committed report
(benchmarks/results/summary.json, written by ``pcbfopt bench report --suite programs``)
recommends per program kind; rerunning the benchmark with a different winner makes this test
fail until the code's default is moved too.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import pcbfopt as po
from pcbfopt import solvers

SUMMARY = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / "summary.json"


def test_default_table_is_the_reports_recommendation():
    rec = json.loads(SUMMARY.read_text())["recommended"]
    # exact answers for cone programs (a QP backend answers the inscribed polytope instead)
    assert solvers.DEFAULT_BACKENDS["cone"] == rec["cone (exact)"]["backend"]
    assert solvers.DEFAULT_BACKENDS["cone"] == rec["cone-large (exact)"]["backend"]
    assert solvers.DEFAULT_BACKENDS["qp"] == rec["qp"]["backend"]
    assert solvers.DEFAULT_BACKENDS["qp"] == rec["qp-large"]["backend"]


def _qp() -> po.Program:
    # min ½‖x‖² − [1, 1]ᵀx  s.t.  x1 + x2 ≤ 1: x* = (½, ½)
    return po.Program.from_qp(np.eye(2), -np.ones(2), G=np.ones((1, 2)), h=np.ones(1))


def test_solve_without_a_backend_uses_the_kinds_default():
    qp = _qp()
    want = "daqp" if "daqp" in solvers.available() else "clarabel"
    assert solvers.default_backend(qp) == want
    sol = solvers.solve(qp)
    assert sol.backend == want
    assert sol.status == "optimal"
    np.testing.assert_allclose(sol.x, [0.5, 0.5], atol=1e-8)


def test_cone_programs_default_to_the_exact_cone_backend():
    sc = po.Scenario.default()
    from pcbfopt.experiments.builtin import builtin_step

    z, pred, x, t = builtin_step(sc)[:4]
    prog = po.build_step(z, pred, sc, x=x, t=t)
    assert prog.cones
    assert solvers.default_backend(prog) == "clarabel"
    assert solvers.solve(prog).backend == "clarabel"


def test_default_backend_rejects_a_non_program():
    with pytest.raises(po.ParameterError, match="program"):
        solvers.default_backend("not a program")
