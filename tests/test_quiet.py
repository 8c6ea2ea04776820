"""Backends print nothing; `--json` stdout is one JSON document.

The silence tests run every installed backend in a *subprocess* whose stdout and stderr are
files (so C stdio buffers them fully, as in a pipe): text a native library leaves in a buffer
reaches them at the latest when the process exits, and is seen. The child runs with ``-W
default`` so that a Python warning would be printed too. The programs are step programs of the
default scenario (built with ``po.build_step``: constraints active, inactive, infeasible) and
hand-built QPs and cone programs with and without active constraints, feasible and infeasible;
each program's intended character is checked against an independent computation.
"""

from __future__ import annotations

import ctypes
import json
import os
import subprocess
import sys
import textwrap
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pcbfopt as po
from pcbfopt.program.cone import Program
from pcbfopt.solvers import _quiet

BACKENDS = po.solvers.available()
# the children run as a user's script does: C stdio fully buffered into a file or a pipe
# (PYTHONUNBUFFERED, set on some machines and CI, would make C's stdout unbuffered too)
ENV = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
QPSOLVERS = [b for b in BACKENDS if b.startswith("qpsolvers:")]


# --------------------------------------------------------------------------- the programs
def _belief(sc):
    rng = np.random.default_rng(0)
    z = po.Belief.initial(sc, sc.agent.x0, rng)
    for k in range(1, 6):
        z = po.step(z, sc.reference(k * sc.dt) + 0.05 * rng.standard_normal(2), sc, rng)
    return z


def _hand_built() -> dict[str, tuple[Program, str]]:
    """(program, what it is) with the character checked in test_programs_are_what_they_say."""
    P = np.eye(2)
    q_in = np.array([-0.1, 0.2])  # unconstrained minimiser (0.1, -0.2): inside everything
    q_out = np.array([-3.0, 0.0])  # unconstrained minimiser (3, 0): outside
    ball = Program.ball_constraint([0, 1], [0.0, 0.0], 1.0, nv=2)
    far = Program.ball_constraint([0, 1], [5.0, 0.0], 1.0, nv=2)
    box = dict(lb=-np.ones(2), ub=np.ones(2))
    return {
        "qp_box_inactive": (Program.from_qp(P, q_in, **box), "inactive"),
        "qp_rows_inactive": (Program.from_qp(P, q_in, G=np.array([[1.0, 1.0]]),
                                             h=np.array([5.0])), "inactive"),
        "qp_active": (Program.from_qp(P, q_out, G=np.array([[1.0, 1.0]]), h=np.array([1.0]),
                                      **box), "active"),
        "qp_equality": (Program.from_qp(P, q_out, A=np.array([[1.0, 1.0]]),
                                        b=np.array([0.5])), "active"),
        "qp_infeasible_rows": (Program.from_qp(P, np.zeros(2), G=np.array([[1.0, 0.0],
                                                                          [-1.0, 0.0]]),
                                               h=np.array([-1.0, -1.0])), "infeasible"),
        "qp_infeasible_box": (Program.from_qp(P, np.zeros(2), G=np.array([[1.0, 1.0]]),
                                              h=np.array([-5.0]), **box), "infeasible"),
        "cone_inactive": (Program(P, q_in, cones=(ball,)), "inactive"),
        "cone_active": (Program(P, q_out, cones=(ball,)), "active"),
        "cone_infeasible": (Program(P, np.zeros(2), cones=(ball, far)), "infeasible"),
    }


STEP_OVERRIDES = {
    "step_default": {},  # the privacy row active
    "step_privacy_objective": {"objective": "privacy"},  # the envelope ball active
    "step_paper_mode": {"mode": "paper"},  # nothing active
    "step_tiny_envelope": {"rho_next": 1e-3},  # infeasible
    "step_interpolation": {"family": "interpolation"},  # equalities, bounds: infeasible here
}


@pytest.fixture(scope="module")
def programs(tmp_path_factory):
    """Every program saved as .npz (the child loads them), with the polytope forms the
    QP-only backends get, also given to every backend directly."""
    d = tmp_path_factory.mktemp("quiet")
    sc = po.Scenario.default().with_(observer={"N": 300, "N0": 150})
    z = _belief(sc)
    pred = po.predict(z, sc, np.random.default_rng(1))
    x = sc.reference(0.5)
    progs = {k: p for k, (p, _) in _hand_built().items()}
    for name, ov in STEP_OVERRIDES.items():
        progs[name] = po.build_step(z, pred, sc, x, 0.5, **ov)
    for name, p in list(progs.items()):
        if p.cones:
            progs[name + "_polytope"] = p.to_polytope(32)
    paths = {}
    for name, p in progs.items():
        paths[name] = str(d / f"{name}.npz")
        p.save(paths[name])
    return d, progs, paths


def _active(p: Program, sol) -> bool:
    """Whether any constraint is active at clarabel's optimum, by pcbfopt-independent
    arithmetic on the program's arrays (slack below 1e-7)."""
    x = sol.x
    tol = 1e-7
    if p.n_eq:
        return True
    if p.n_in and np.any(p.h - p.G @ x < tol):
        return True
    if np.any(x - p.lb < tol) or np.any(p.ub - x < tol):
        return True
    return any(c.c @ x + c.d - np.linalg.norm(c.F @ x + c.g) < tol for c in p.cones)


def test_programs_are_what_they_say(programs):
    """The fixture's programs cover active, inactive and infeasible (checked with clarabel and
    independent arithmetic; for the hand-built ones, the intended character)."""
    _, progs, _ = programs
    kinds = {}
    for name, p in progs.items():
        sol = po.solvers.solve(p, "clarabel")
        if sol.status is po.Status.infeasible:
            kinds[name] = "infeasible"
        else:
            assert sol.status is po.Status.optimal, (name, sol.status)
            kinds[name] = "active" if _active(p, sol) else "inactive"
    for name, (_, kind) in _hand_built().items():
        assert kinds[name] == kind, name
    assert kinds["step_paper_mode"] == "inactive" and kinds["step_default"] == "active"
    assert kinds["step_tiny_envelope"] == "infeasible"
    assert {"active", "inactive", "infeasible"} <= set(kinds.values())
    # the unconstrained minimiser -P^-1 q of the inactive QP lies strictly inside its box
    p = _hand_built()["qp_box_inactive"][0]
    assert np.all(np.abs(np.linalg.solve(p.P, -p.q)) < 1.0)


# --------------------------------------------------------------------------- the child
CHILD = textwrap.dedent("""
    import ctypes, json, os, sys
    import pcbfopt as po
    from pcbfopt.program.cone import Program
    backends, paths, report, extra = json.loads(sys.argv[1])
    progs = {k: Program.load(v) for k, v in paths.items()}
    log = []
    for b in backends:
        statuses = {}
        for name, p in progs.items():
            sol = po.solvers.solve(p, backend=b, **extra.get(b, {}))
            statuses[name] = sol.status.value
        # bytes the files hold after this backend, Python's and C's buffers flushed first (text
        # a capture failed to keep is then counted against the backend that printed it)
        sys.stdout.flush(); sys.stderr.flush(); ctypes.CDLL(None).fflush(None)
        log.append([b, os.fstat(1).st_size, os.fstat(2).st_size, statuses])
    with open(report, "w") as f:
        json.dump(log, f)
""")


def _run_child(d, backends, paths, extra=None, tag="run"):
    """Run CHILD on ``backends`` (``extra``: settings per backend); returns its exit code,
    stdout and stderr bytes, and per backend the bytes each file held after it."""
    report = str(d / f"{tag}.json")
    out_path, err_path = d / f"{tag}.out", d / f"{tag}.err"
    with open(out_path, "wb") as out, open(err_path, "wb") as err:
        proc = subprocess.run(
            [sys.executable, "-W", "default", "-c", CHILD,
             json.dumps([backends, paths, report, extra or {}])],
            stdout=out, stderr=err, timeout=600, check=False, env=ENV,
        )
    stdout, stderr = out_path.read_bytes(), err_path.read_bytes()
    log = json.loads(open(report).read()) if os.path.exists(report) else []
    return proc.returncode, stdout, stderr, log


@pytest.fixture(scope="module")
def silent_run(programs):
    d, _, paths = programs
    return _run_child(d, BACKENDS, paths)


def test_child_ran_every_backend(silent_run):
    rc, _, stderr, log = silent_run
    assert rc == 0, stderr.decode(errors="replace")
    assert [row[0] for row in log] == BACKENDS


@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_prints_nothing(silent_run, backend):
    """Nothing reaches fd 1 or fd 2 while this backend solves every program."""
    rc, stdout, stderr, log = silent_run
    assert rc == 0, stderr.decode(errors="replace")
    i = [row[0] for row in log].index(backend)
    o0, e0 = (log[i - 1][1], log[i - 1][2]) if i else (0, 0)
    o1, e1 = log[i][1], log[i][2]
    assert (o1 - o0, e1 - e0) == (0, 0), (stdout[o0:o1] + stderr[e0:e1]).decode(
        errors="replace")
    statuses = set(log[i][3].values())
    assert statuses & {"optimal", "inaccurate"} and statuses & {"infeasible", "error"}


def test_nothing_at_all_reaches_stdout_or_stderr(silent_run):
    """Also nothing at exit (C stdio's buffered text, Python warnings at shutdown)."""
    _, stdout, stderr, _ = silent_run
    assert stdout == b"" and stderr == b"", (stdout + stderr).decode(errors="replace")


# --------------------------------------------------------------------------- verbose
VERBOSE = {"osqp": ({"verbose": True}, b"OSQP"), "clarabel": ({"verbose": True}, b"Clarabel"),
           "qpsolvers:osqp": ({"verbose": True}, b"OSQP"),
           "casadi": ({"printLevel": "low"}, b"qpOASES")}


def test_verbose_setting_still_shows_the_log(programs):
    """Each backend's own verbose setting: its log is printed (no capture), in one child."""
    d, _, paths = programs
    names = [b for b in VERBOSE if b in BACKENDS]
    some = {k: paths[k] for k in ("qp_box_inactive", "qp_active")}
    rc, stdout, stderr, log = _run_child(d, names, some, {b: VERBOSE[b][0] for b in names},
                                         tag="verbose")
    assert rc == 0, stderr.decode(errors="replace")
    o0 = 0
    for (b, o1, _e, _), name in zip(log, names, strict=True):
        assert b == name
        assert VERBOSE[b][1] in stdout[o0:o1], (b, stdout[o0:o1][:300])
        o0 = o1


# --------------------------------------------------------------------------- solver_output
def test_osqp_output_is_kept_in_info():
    pytest.importorskip("osqp")
    p = _hand_built()["qp_box_inactive"][0]
    sol = po.solvers.solve(p, "osqp")
    assert sol.status is po.Status.optimal
    assert "Polishing not needed" in sol.solver_output
    active = po.solvers.solve(_hand_built()["qp_active"][0], "osqp")
    assert active.solver_output is None  # only when non-empty


def test_casadi_banner_is_kept_in_info():
    pytest.importorskip("casadi")
    p = _hand_built()["qp_active"][0]
    p2 = Program(p.P, p.q, G=p.G, h=p.h, lb=p.lb, ub=p.ub)  # fresh: no cached setup
    sol = po.solvers.solve(p2, "casadi")
    assert sol.status is po.Status.optimal
    assert "qpOASES" in sol.solver_output
    again = po.solvers.solve(p2, "casadi")  # the setup is cached: no new banner
    assert again.solver_output is None


@pytest.mark.skipif("qpsolvers:clarabel" not in BACKENDS, reason="qpsolvers or clarabel")
def test_qpsolvers_status_warning_is_kept_in_info():
    p = _hand_built()["qp_infeasible_rows"][0]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning escaping the capture would raise here
        sol = po.solvers.solve(p, "qpsolvers:clarabel")
    assert sol.x is None
    assert "Clarabel.rs terminated with status" in sol.solver_output


@pytest.mark.parametrize("backend", QPSOLVERS)
def test_qpsolvers_gets_the_matrix_format_it_wants(backend):
    """qpsolvers itself, called on pcbfopt's Problem in the format ``wants_sparse`` picks,
    raises no SparseConversionWarning; dense matrices do for the sparse-only solvers (so the
    check can fail)."""
    import qpsolvers
    from qpsolvers.warnings import SparseConversionWarning

    from pcbfopt.solvers import qpsolvers_

    sub = backend.split(":", 1)[1]
    p = _hand_built()["qp_equality"][0]
    p = Program.from_qp(p.P + np.diag([0.0, 1.0]), p.q, G=np.array([[1.0, 2.0]]),
                        h=np.array([3.0]), A=p.A, b=p.b, lb=-np.ones(2) * 9, ub=np.ones(2) * 9)
    opts = {**qpsolvers_.SUB_DEFAULTS.get(sub, {})}
    sparse = qpsolvers_.wants_sparse(sub)
    # a sparse-only solver given dense matrices warns; dense solvers may refuse CSC (quadprog)
    for fmt, expect in ((sparse, False),) + (((False, True),) if sparse else ()):
        problem = qpsolvers_.problem_of(p, fmt)[0]
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            qpsolvers.solve_problem(problem, solver=sub, **opts)
        conv = [x for x in w if issubclass(x.category, SparseConversionWarning)]
        assert bool(conv) == expect, (sub, fmt, [str(x.message) for x in w])
    sol = po.solvers.solve(p, backend)
    assert "SparseConversionWarning" not in (sol.solver_output or "")
    assert "PendingDeprecationWarning" not in (sol.solver_output or "")


# --------------------------------------------------------------------------- _quiet itself
def test_capture_collects_fds_streams_and_warnings():
    libc = ctypes.CDLL(None)
    before = (os.fstat(1).st_ino, os.fstat(2).st_ino, sys.stdout, sys.stderr)
    with _quiet.capture(warns=True) as c:
        libc.printf(b"from C\n")  # C stdio: buffered, flushed by the capture
        os.write(2, b"raw fd 2\n")
        print("from Python")
        sys.stderr.write("py err\n")
        warnings.warn("careful", UserWarning, stacklevel=1)
        with _quiet.capture() as inner:
            os.write(1, b"inner\n")
    assert inner.text == "inner\n"
    assert c.text == "from C\nraw fd 2\nfrom Python\npy err\nUserWarning: careful\n"
    assert (os.fstat(1).st_ino, os.fstat(2).st_ino, sys.stdout, sys.stderr) == before


def test_capture_restores_and_keeps_text_on_exception():
    stdout = sys.stdout
    with pytest.raises(RuntimeError) as info:
        with _quiet.capture():
            os.write(1, b"said before failing\n")
            raise RuntimeError("boom")
    assert sys.stdout is stdout
    assert any("said before failing" in n for n in getattr(info.value, "__notes__", []))
    with _quiet.capture() as c:  # the next capture starts empty
        pass
    assert c.text == ""


@settings(max_examples=40, deadline=None)
@given(st.text(max_size=200), st.text(max_size=200), st.binary(max_size=200))
def test_capture_round_trips_any_text(py_text, err_text, raw):
    """Law: the captured text is exactly what was written (fd bytes decoded as UTF-8 with
    replacement, then the Python streams), whatever the text; nothing is left for the next."""
    with _quiet.capture() as c:
        if raw:
            os.write(1, raw)
        sys.stdout.write(py_text)
        sys.stderr.write(err_text)
    assert c.text == raw.decode("utf-8", errors="replace") + py_text + err_text
    with _quiet.capture() as empty:
        pass
    assert empty.text == ""


def test_concurrent_captures_keep_their_own_text():
    """Captures in threads are serialised: each gets exactly what it wrote, and the streams
    and fds are the user's again afterwards."""
    import threading
    import time

    before = (os.fstat(1).st_ino, sys.stdout, sys.stderr)
    got: dict[int, list[str]] = {i: [] for i in range(4)}

    def work(i: int) -> None:
        for k in range(40):
            with _quiet.capture(fds=k % 2 == 0) as c:
                print(f"thread {i} call {k}")
                time.sleep(0.0005)  # let the other threads run inside this window
                if k % 2 == 0:
                    os.write(1, f"fd {i} {k}\n".encode())
            got[i].append(c.text)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(4):
        assert got[i] == [(f"fd {i} {k}\n" if k % 2 == 0 else "") + f"thread {i} call {k}\n"
                          for k in range(40)]
    assert (os.fstat(1).st_ino, sys.stdout, sys.stderr) == before


def test_capture_flushes_c_stdio_before_restoring(tmp_path):
    """In a child whose stdout is a file (fully buffered C stdio), a printf inside the capture
    is captured and nothing reaches the file, also at exit."""
    code = textwrap.dedent("""
        import ctypes, sys
        from pcbfopt.solvers._quiet import capture
        libc = ctypes.CDLL(None)
        with capture() as c:
            libc.printf(b"hidden\\n")
        with open(sys.argv[1], "w") as f:
            f.write(c.text)
    """)
    got = tmp_path / "got.txt"
    with open(tmp_path / "out", "wb") as out:
        subprocess.run([sys.executable, "-W", "default", "-c", code, str(got)], stdout=out,
                       stderr=subprocess.STDOUT, check=True, timeout=120, env=ENV)
    assert (tmp_path / "out").read_bytes() == b""
    assert got.read_text() == "hidden\n"


# --------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def saved_step(tmp_path_factory):
    """A belief after a few observer steps, saved as method.md §10.3's .npz (as in test_cli.py)."""
    d = tmp_path_factory.mktemp("cli_quiet")
    sc = po.Scenario.default().with_(observer={"N": 300, "N0": 150})
    (d / "s.toml").write_text(sc.to_toml())
    verbose = sc.with_(solver={"backend": "osqp", "settings": {"verbose": True}})
    (d / "verbose.toml").write_text(verbose.to_toml())
    # the interpolation family's step program is infeasible at this belief (checked below)
    (d / "infeasible.toml").write_text(sc.with_(privacy={"family": "interpolation"}).to_toml())
    _belief(sc).save(d / "z.npz")
    return d, sc


def _step_args(d, sc, *extra, scenario="s.toml", t="0.5"):
    x = sc.reference(float(t))
    return ["step", "--scenario", str(d / scenario), "--belief", str(d / "z.npz"), "--state",
            *map(str, x), "--time", t, *extra, "--json"]


@pytest.mark.parametrize("backend", BACKENDS)
def test_step_json_is_one_document_for_every_backend(saved_step, capfd, backend):
    """In process, with fds 1 and 2 captured by pytest: stdout parses as JSON."""
    from pcbfopt.cli import main

    d, sc = saved_step
    rc = main(_step_args(d, sc, "--backend", backend))
    out, err = capfd.readouterr()
    assert rc == 0, err
    obj = json.loads(out)
    assert obj["backend"] == backend and obj["status"] in {s.value for s in po.Status}
    assert err == ""


def test_step_json_subprocess_noisy_backends_and_verbose_log(saved_step):
    """As a user runs it (a pipe, the process exits): the backends that print anyway, and a
    scenario asking for OSQP's log (the log goes to stderr, the JSON alone to stdout)."""
    d, sc = saved_step
    runs = [_step_args(d, sc, "--backend", b) for b in ("osqp", "casadi") if b in BACKENDS]
    if "osqp" in BACKENDS:
        runs.append(_step_args(d, sc, scenario="verbose.toml"))
    for args in runs:
        proc = subprocess.run([sys.executable, "-W", "default", "-m", "pcbfopt.cli", *args],
                              capture_output=True, timeout=300, check=False, env=ENV)
        assert proc.returncode == 0, proc.stderr.decode(errors="replace")
        json.loads(proc.stdout)
        if "verbose.toml" in args[2]:
            assert b"OSQP" in proc.stderr
        else:
            assert proc.stderr == b""


@pytest.mark.parametrize("backend", [b for b in ("clarabel", "osqp", "casadi",
                                                  "qpsolvers:clarabel") if b in BACKENDS])
def test_step_json_infeasible_program(saved_step, capfd, backend):
    from pcbfopt.cli import main

    d, sc = saved_step
    rc = main(_step_args(d, sc, "--backend", backend, scenario="infeasible.toml"))
    out, err = capfd.readouterr()
    assert rc == 0, err
    obj = json.loads(out)
    assert obj["status"] in ("infeasible", "error") and obj["u"] is None and err == ""


@pytest.mark.parametrize("backend", [b for b in ("osqp", "casadi", "qpsolvers:osqp")
                                     if b in BACKENDS])
def test_feasibility_json_with_a_noisy_backend(saved_step, capfd, backend):
    from pcbfopt.cli import main

    d, sc = saved_step
    args = _step_args(d, sc, "--backend", backend)
    args[0] = "feasibility"
    rc = main(args)
    out, err = capfd.readouterr()
    assert rc == 0, err
    assert isinstance(json.loads(out), dict) and err == ""


def test_backends_json(capfd):
    from pcbfopt.cli import main

    assert main(["backends", "--json"]) == 0
    out, err = capfd.readouterr()
    assert {r["name"] for r in json.loads(out)} >= set(BACKENDS) and err == ""


@pytest.mark.parametrize("bad, needle", [
    (["--state", "1", "2", "3"], "--state"),  # wrong length: pcbfopt's ParameterError
    (["--state", "a"], "--state"),  # not a number: argparse's usage error
    (["--belief", "/nonexistent/z.npz"], "belief"),
    (["--backend", "no-such-solver"], "no-such-solver"),
])
def test_step_json_bad_input_is_a_json_error(saved_step, capfd, bad, needle):
    from pcbfopt.cli import main

    d, sc = saved_step
    args = _step_args(d, sc)
    if bad[0] in args:  # replace that option and its values
        j = args.index(bad[0])
        k = j + 1
        while k < len(args) and not args[k].startswith("--"):
            k += 1
        args[j:k] = bad
    else:
        args[1:1] = bad
    rc = main(args)
    out, err = capfd.readouterr()
    assert rc == 2
    obj = json.loads(out)
    assert needle in obj["error"] and obj["command"] == "step"
    assert needle in err and err.strip().splitlines()[-1].startswith("pcbfopt step: error:")
