"""The solver benchmark suite: problem sets, runner, resume, failed rows,
time-outs, report and CLI, on a tiny set (two programs, one backend)."""

from __future__ import annotations

import csv
import json
import math
import time

import numpy as np
import pytest

from pcbfopt.bench import problems, report, runner
from pcbfopt.errors import ParameterError
from pcbfopt.program.cone import SOC, Program
from pcbfopt.solvers import accuracy

A = np.array([3.0, 4.0])  # ‖A‖ = 5: the projection onto the unit ball is A / 5


def _projection() -> Program:
    """min ½‖u − A‖² s.t. ‖u‖ ≤ 1: u* = A/‖A‖ = (0.6, 0.8), f* = ½ (5 − 1)² − ½‖A‖² = −4.5."""
    return Program(np.eye(2), -A, cones=(SOC.ball(np.eye(2), np.zeros(2), 1.0),),
                   names=("u0", "u1"))


def _infeasible() -> Program:
    """‖u‖ ≤ 1 and u0 ≥ 2 (as −u0 ≤ −2): empty."""
    return Program(np.eye(2), -A, G=np.array([[-1.0, 0.0]]), h=np.array([-2.0]),
                   cones=(SOC.ball(np.eye(2), np.zeros(2), 1.0),), names=("u0", "u1"))


@pytest.fixture()
def tiny(tmp_path):
    folder = tmp_path / "sets" / "tiny"
    folder.mkdir(parents=True)
    problems.save_program(_projection(), folder / "000.npz")
    problems.save_program(_infeasible(), folder / "001.npz")
    (folder / "manifest.json").write_text(json.dumps({
        "set": "tiny", "kind": "cone", "description": "two hand-made programs",
        "programs": [{"file": "000.npz", "expected": "feasible", "prev": None},
                     {"file": "001.npz", "expected": "infeasible", "prev": "000.npz"}]}))
    return tmp_path


def _rows(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# ---------------------------------------------------------------------------- problem sets
def test_saved_program_round_trips_and_sets_load(tiny):
    sets = problems.load_sets(tiny / "sets")
    assert [s.name for s in sets] == ["tiny"]
    (e0, e1) = sets[0].programs
    assert (e0.expected, e0.prev, e1.expected, e1.prev) == ("feasible", None, "infeasible", "000")
    back = Program.load(e0.path)
    p = _projection()
    assert np.array_equal(back.P, p.P) and np.array_equal(back.q, p.q)
    assert back.cones[0].d == 1.0 and problems.program_kind(back) == "cone"
    with pytest.raises(ParameterError):
        problems.load_sets(tiny / "sets", ["nope"])


def test_a_user_folder_without_manifest_is_one_independent_set(tmp_path):
    for i in range(3):
        _projection().to_polytope(8).save(tmp_path / f"p{i}.npz")
    (s,) = problems.load_sets(tmp_path)
    assert s.name == tmp_path.name and s.kind == "qp" and len(s.programs) == 3
    assert all(e.prev is None and e.expected is None for e in s.programs)


def test_program_kinds_split_at_64_linear_rows():
    p = _projection()
    assert problems.program_kind(p) == "cone"
    assert problems.program_kind(p.to_polytope(32)) == "qp"
    assert problems.program_kind(p.to_polytope(128)) == "qp-large"
    rows = Program(np.eye(2), -A, G=np.ones((65, 2)), h=np.full(65, 9.0), cones=p.cones)
    assert problems.program_kind(rows) == "cone-large"


@pytest.mark.slow
def test_generated_set_is_a_chain_of_step_programs_with_the_analysers_verdict(tmp_path):
    from pcbfopt.analysis.feasibility import analyse_data
    from pcbfopt.experiments.builtin import simulated_states
    from pcbfopt.program.builder import program_from_data, step_data

    (name,) = problems.generate_sets(tmp_path, ["n2-lin-seq"], limit=3, progress=None)
    (s,) = problems.load_sets(tmp_path)
    assert s.name == name and [e.prev for e in s.programs] == [None, "000", "001"]
    # the second program is the builder's program at step 1 of the seed-0 tracking run
    sc = problems.scenario_for(2)
    z, pred, x, t = simulated_states(sc, seed=0, every=1)[1]
    d = step_data(z, pred, sc, x, t, privacy="linearised")
    direct = program_from_data(d)
    back = Program.load(s.programs[1].path)
    assert np.allclose(back.q, direct.q) and np.allclose(back.h, direct.h)
    assert s.programs[1].expected == (
        "feasible" if analyse_data(d, thresholds=False).program_feasible else "infeasible")


def test_set_specs_cover_the_issue():
    names = set(problems.SET_SPECS)
    for n in (2, 3):
        for part in ("lin-seq", "linpriv-seq", "infeasible-ind", "poly8-ind", "poly32-ind",
                     "poly128-ind", "sampled100-seq", "sampled1000-ind", "tight-seq"):
            assert f"n{n}-{part}" in names


# ---------------------------------------------------------------------------- accuracy
@pytest.mark.parametrize("backend", ["clarabel", "osqp", "daqp", "piqp", "proxsuite", "casadi",
                                     "casadi:ipopt", "qpsolvers:highs", "qpsolvers:scs"])
def test_accuracy_settings_are_the_backends_own_names(backend):
    from pcbfopt import solvers

    if backend not in solvers.available():
        pytest.skip(f"{backend} not installed")
    for level, tol in (("low", 1e-3), ("mid", 1e-6), ("high", 1e-9)):
        st = accuracy.accuracy_settings(backend, level)
        assert st and all(v == tol for v in st.values() if not isinstance(v, bool))
        solvers.validate(backend, {**st, **accuracy.time_limit_settings(backend, 1.0)})


def test_accuracy_without_a_tolerance_parameter_and_bad_levels():
    assert accuracy.accuracy_settings("qpsolvers:quadprog", "high") == {}
    assert not accuracy.has_tolerance("qpsolvers:quadprog")
    assert accuracy.time_limit_settings("piqp", 1.0) == {}
    with pytest.raises(ParameterError):
        accuracy.accuracy_settings("clarabel", "extreme")
    with pytest.raises(ParameterError):
        accuracy.time_limit_settings("clarabel", -1.0)


# ---------------------------------------------------------------------------- runner
def test_reference_is_the_closed_form_projection():
    ref = runner.reference(_projection())
    assert ref["status"] == "optimal"
    assert np.allclose(ref["u"], A / 5, atol=1e-8)
    assert ref["objective"] == pytest.approx(0.5 * (5 - 1) ** 2 - 0.5 * 25, abs=1e-8)
    assert runner.reference(_infeasible())["status"] == "infeasible"


def test_runner_rows_and_verdicts_then_resume(tiny):
    sets = problems.load_sets(tiny / "sets")
    out = tiny / "res"
    runner.run_benchmark(sets, out, backends=["clarabel"], levels=("low", "high"),
                         limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(), log=None)
    rows = _rows(out / "results.csv")
    # two programs × two levels, cold only (clarabel takes no warm start)
    assert len(rows) == 4 and {r["start"] for r in rows} == {"cold"}
    for r in rows:
        if r["problem"] == "000":
            # pcbfopt's verdict is at 1e-6: a 1e-3 answer may be "inaccurate", yet a success
            assert r["success"] == "True" and r["wrong_optimal"] == "False"
            assert r["status"] == "optimal" or r["accuracy"] == "low"
            assert float(r["u_err"]) < (1e-6 if r["accuracy"] == "high" else 1e-2)
            assert float(r["runtime_s"]) > 0
        else:
            assert r["status"] == "infeasible" and r["infeasible_right"] == "True"
            assert r["success"] == "True" and r["found"] == "False"
    # resume: nothing new; then drop one row and only it is run again
    runner.run_benchmark(sets, out, backends=["clarabel"], levels=("low", "high"),
                         limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(), log=None)
    assert len(_rows(out / "results.csv")) == 4
    with open(out / "results.csv", newline="") as f:
        lines = f.readlines()
    with open(out / "results.csv", "w", newline="") as f:
        f.writelines(lines[:-1])
    calls = []

    def counting(job):
        calls.append(job["path"])
        return runner.execute(job)

    runner.run_benchmark(sets, out, backends=["clarabel"], levels=("low", "high"),
                         limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(counting), log=None)
    assert len(calls) == 1 and len(_rows(out / "results.csv")) == 4


def test_a_deflated_csv_is_read_and_resumed(tiny):
    import gzip
    import shutil

    sets = problems.load_sets(tiny / "sets")
    out = tiny / "res"
    kw = dict(backends=["clarabel"], levels=("mid",), limits=runner.SolveLimits(repeats=1),
              progress=False, log=None)
    runner.run_benchmark(sets, out, worker=runner.InProcessWorker(), **kw)
    with open(out / "results.csv", "rb") as src, gzip.open(out / "results.csv.gz", "wb") as d:
        shutil.copyfileobj(src, d)
    (out / "results.csv").unlink()
    assert len(runner.read_rows(out / "results.csv")) == 2
    runner.run_benchmark(sets, out, worker=runner.InProcessWorker(lambda job: 1 / 0), **kw)
    assert len(_rows(out / "results.csv")) == 2  # nothing re-run


def test_warm_start_rows_start_from_the_previous_reference(tiny):
    sets = problems.load_sets(tiny / "sets")
    seen = []

    def spy(job):
        seen.append((job["path"].endswith("001.npz"), job["x0"]))
        return runner.execute(job)

    runner.run_benchmark(sets, tiny / "res", backends=["daqp"], levels=("mid",),
                         limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(spy), log=None)
    warm = [x0 for second, x0 in seen if x0 is not None]
    assert len(warm) == 1 and seen[-1][0]  # program 001 warm-started
    assert np.allclose(warm[0], runner.reference(_projection().to_polytope(32))["x"])


def test_a_backend_that_raises_is_a_failed_row_not_a_crash(tiny):
    def boom(job):
        if job["path"].endswith("000.npz"):
            raise RuntimeError("solver exploded")
        return runner.execute(job)

    out = tiny / "res"
    runner.run_benchmark(problems.load_sets(tiny / "sets"), out, backends=["clarabel"],
                         levels=("mid",), limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(boom), log=None)
    rows = {r["problem"]: r for r in _rows(out / "results.csv")}
    assert rows["000"]["status"] == "exception" and "solver exploded" in rows["000"]["error"]
    assert rows["000"]["success"] == "False" and rows["000"]["found"] == "False"
    assert rows["001"]["status"] == "infeasible"  # the run went on


def _sleepy(job):
    time.sleep(60)
    return {}


def test_a_runaway_solve_is_killed_and_the_row_fails(tiny):
    w = runner.Worker(_sleepy, context="fork")
    try:
        t0 = time.perf_counter()
        res = w.run({"time_limit": 0.2}, timeout=0.5)
        assert res["status"] == "timeout" and time.perf_counter() - t0 < 10
        assert w._proc is None  # killed; the next row gets a fresh worker
    finally:
        w.close()
    out = tiny / "res"
    runner.run_benchmark(problems.load_sets(tiny / "sets"), out, backends=["clarabel"],
                         levels=("mid",),
                         limits=runner.SolveLimits(repeats=1, time_limit=0.1, grace=0.3),
                         progress=False, worker=runner.Worker(_sleepy, context="fork"), log=None)
    rows = _rows(out / "results.csv")
    assert [r["status"] for r in rows] == ["timeout", "timeout"]
    assert all(r["success"] == "False" and float(r["runtime_s"]) == 0.1 for r in rows)


# ---------------------------------------------------------------------------- report
def _row(backend, runtime, success=True, **kw):
    base = {"set": "s", "problem": f"p{len(kw)}", "kind": "qp", "backend": backend,
            "accuracy": "mid", "start": "cold", "runtime_s": repr(runtime), "time_limit": "2.0",
            "success": str(success), "found": "True", "reference": "optimal",
            "wrong_optimal": "False", "primal_rel": "1e-9", "dual_rel": "1e-8",
            "gap_rel": "1e-7", "u_err": "1e-9", "status": "optimal"}
    base.update(kw)
    return base


def test_shifted_geomean_against_the_direct_formula():
    t = [3.0, 40.0, 1000.0]
    direct = math.exp(sum(math.log(v + 10.0) for v in t) / 3) - 10.0
    assert report.shifted_geomean(t, 10.0) == pytest.approx(direct, rel=1e-12)
    assert math.isnan(report.shifted_geomean([], 10.0))


def test_summary_counts_failures_at_the_time_limit_and_normalises():
    rows = [_row("a", 20e-6, problem="1"), _row("a", 40e-6, problem="2"),
            _row("b", 10e-6, problem="1"),
            _row("b", 5.0, success=False, problem="2", wrong_optimal="True")]
    t = report.summarise(rows)["tables"]["all|mid"]
    ga = math.exp((math.log(30) + math.log(50)) / 2) - 10
    gb = math.exp((math.log(20) + math.log(2e6 + 10)) / 2) - 10  # failed: at the 2 s limit
    assert t["a"]["sgm_runtime_us"] == pytest.approx(ga)
    assert t["b"]["sgm_runtime_us"] == pytest.approx(gb)
    assert t["a"]["sgm_runtime_us_norm"] == pytest.approx(1.0)
    assert t["b"]["sgm_runtime_us_norm"] == pytest.approx(gb / ga)
    assert t["a"]["success_rate"] == 1.0 and t["b"]["success_rate"] == 0.5
    assert (t["a"]["wrong_optimal"], t["b"]["wrong_optimal"]) == (0, 1)
    rec = report.recommend({"tables": {"kind:qp|mid": t}})
    assert rec["qp"]["backend"] == "a"  # b: a wrong optimal answer and a lower success rate


def test_report_and_plots_of_a_run(tiny):
    out = tiny / "res"
    runner.run_benchmark(problems.load_sets(tiny / "sets"), out, backends=["clarabel", "daqp"],
                         levels=("mid",), limits=runner.SolveLimits(repeats=1), progress=False,
                         worker=runner.InProcessWorker(), log=None)
    text = report.write_report(out).read_text()
    assert "## All programs, accuracy mid, cold start" in text and "| clarabel |" in text
    assert "python" in text and "numpy" in text and "clarabel 0." in text
    pngs = report.plot_results(out)
    assert len(pngs) == 2 and all(p.stat().st_size > 1000 for p in pngs)


def test_cli_bench_runs_a_user_folder(tiny, capsys):
    from pcbfopt.cli import main

    rc = main(["bench", "run", "--suite", "programs", "--programs", str(tiny / "sets"),
               "--results", str(tiny / "r"), "--backend", "clarabel", "--accuracy", "mid",
               "--start", "cold", "--repeats", "1", "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    rows = _rows(tiny / "r" / "results.csv")
    assert len(rows) == 2 and (tiny / "r" / "report.md").is_file()
    rc = main(["bench", "report", "--suite", "programs", "--programs", str(tiny / "sets"),
               "--results", str(tiny / "r")])
    assert rc == 0 and "Solver benchmark" in capsys.readouterr().out


@pytest.mark.parametrize(("sub", "extras", "setup"), [
    ("osqp", {"info": type("Info", (), {"setup_time": 0.03})()}, 0.03),
    ("scs", {"setup_time": 30.0}, 0.03),  # scs reports milliseconds
    ("clarabel", {"solve_time": 0.07}, 0.03),  # clarabel times its iterations only
    ("daqp", {}, 0.0),  # reports nothing: its setup stays in the solve time
    ("osqp", {"info": type("Info", (), {"setup_time": 5.0})()}, 0.1),  # clamped to the call
])
def test_qpsolvers_sub_solver_setup_counts_as_build(sub, extras, setup):
    from pcbfopt.solvers.qpsolvers_ import own_setup_seconds

    assert own_setup_seconds(sub, extras, 0.1) == pytest.approx(setup)


def test_qpsolvers_rows_split_build_and_solve_by_the_sub_solvers_own_setup(monkeypatch):
    """A qpsolvers row's build holds osqp's own setup and its solve the rest of the call."""
    pytest.importorskip("qpsolvers")
    pytest.importorskip("osqp")
    import qpsolvers

    from pcbfopt import solvers

    real = qpsolvers.solve_problem

    def slow(problem, solver, **kw):
        t = time.perf_counter()
        while time.perf_counter() - t < 0.05:  # 50 ms of which osqp "says" 40 were setup
            pass
        sol = real(problem, solver=solver, **kw)
        sol.extras = {"info": type("Info", (), {"setup_time": 0.04})()}
        return sol

    monkeypatch.setattr(qpsolvers, "solve_problem", slow)
    prog = Program(np.eye(2), -A, G=np.array([[1.0, 1.0]]), h=np.array([1.0]))
    sol = solvers.solve(prog, backend="qpsolvers:osqp")
    assert sol.status.value == "optimal"
    assert sol.build_time_s >= 0.04
    assert 0.01 <= sol.solve_time_s < 0.04


def test_a_new_run_does_not_inherit_the_old_runs_metadata(tiny):
    """run.json of an earlier run (its start, its reruns) is continued by a resumed run, and
    replaced by a run that starts with no rows recorded."""
    sets = problems.load_sets(tiny / "sets")
    out = tiny / "res"
    out.mkdir()
    old = {"started": "2000-01-01 00:00", "reruns": [{"backend": "casadi", "note": "old"}]}
    (out / "run.json").write_text(json.dumps(old))
    kw = dict(backends=["clarabel"], levels=("low",), limits=runner.SolveLimits(repeats=1),
              progress=False, worker=runner.InProcessWorker(), log=None)
    runner.run_benchmark(sets, out, **kw)
    meta = json.loads((out / "run.json").read_text())
    assert meta["started"] != old["started"] and "reruns" not in meta
    meta["reruns"] = old["reruns"]  # a note added to this run is kept when it resumes
    (out / "run.json").write_text(json.dumps(meta))
    runner.run_benchmark(sets, out, **kw)
    again = json.loads((out / "run.json").read_text())
    assert again["started"] == meta["started"] and again["reruns"] == old["reruns"]
