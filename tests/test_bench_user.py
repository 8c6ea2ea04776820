"""The solver benchmark on a user's own folder: routes (sparse stays sparse), the skip path,
results under --out and never in the input folder, reruns that say what they do, the report in
the user's terms, and qpbenchmark's metrics against a direct computation."""

from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _qp_files import equality_mat, hs21_mat

from pcbfopt.bench import problems, report, runner
from pcbfopt.program.cone import SOC, Program


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def _listing(folder: Path) -> dict[str, float]:
    return {str(p.relative_to(folder)): p.stat().st_mtime for p in folder.rglob("*")}


@pytest.fixture()
def mine(tmp_path) -> Path:
    """A user's folder: two sparse .mat files, a plain .npz, and a text file."""
    folder = tmp_path / "my_qps"
    folder.mkdir()
    hs21_mat(folder / "HS21.mat")
    equality_mat(folder / "EQ.mat")
    np.savez(folder / "plain.npz", P=np.diag([1.0, 2.0]), q=np.array([1.0, -1.0]),
             G=np.array([[1.0, 1.0]]), h=np.array([0.5]))
    (folder / "README.txt").write_text("my problems")
    return folder


def _run(sets, out, logs, dense_limit=None, **kw):
    limits = runner.SolveLimits(repeats=1) if dense_limit is None else runner.SolveLimits(
        repeats=1, dense_limit=dense_limit)
    kw = {"backends": ["clarabel", "daqp"], "levels": ("mid",), "limits": limits,
          "progress": False, "worker": runner.InProcessWorker(), "log": logs.append, **kw}
    return runner.run_benchmark(sets, out, **kw)


def test_sparse_stays_sparse_and_dense_only_backends_get_dense(mine, tmp_path):
    sets = problems.load_sets(mine, warn=None)
    logs: list[str] = []
    seen: list[tuple] = []

    def spy(job):
        seen.append((Path(job["path"]).name, job["backend"], job["route"]))
        return runner.execute(job)

    _run(sets, tmp_path / "out", logs, worker=runner.InProcessWorker(spy))
    routes = {(f, b): r for f, b, r in seen}
    assert routes[("HS21.mat", "clarabel")] == "sparse:clarabel"
    assert routes[("HS21.mat", "daqp")] == "dense"  # daqp takes dense matrices only
    assert routes[("plain.npz", "clarabel")] == "dense"  # dense input: pcbfopt's own path
    rows = {(r["problem"], r["backend"]): r for r in _rows(tmp_path / "out" / "results.csv")}
    hs = rows[("HS21", "clarabel")]
    assert hs["success"] == "True" and float(hs["objective"]) == pytest.approx(0.04, abs=1e-6)
    assert float(hs["build_time_s"]) > 0 and float(hs["solve_time_s"]) > 0
    assert rows[("EQ", "daqp")]["success"] == "True"


def test_too_large_to_densify_is_a_skipped_row_with_its_reason(mine, tmp_path):
    sets = problems.load_sets(mine, warn=None)
    logs: list[str] = []
    calls: list[str] = []

    def spy(job):
        calls.append(job["backend"])
        return runner.execute(job)

    out = tmp_path / "out"
    _run(sets, out, logs, dense_limit=1, worker=runner.InProcessWorker(spy))
    rows = _rows(out / "results.csv")
    skipped = [r for r in rows if r["status"] == "skipped"]
    # the two sparse .mat files with daqp; the dense .npz is dense already (never skipped)
    assert sorted((r["problem"], r["backend"]) for r in skipped) == [("EQ", "daqp"),
                                                                      ("HS21", "daqp")]
    assert all("dense matrices only" in r["error"] and r["success"] == "False" for r in skipped)
    assert calls.count("daqp") == 1  # only plain.npz was solved by daqp
    assert "2 of them recorded as skipped" in logs[0]
    text = report.write_report(out).read_text()
    assert "dense matrices only" in text


def test_a_rerun_runs_only_what_is_missing_and_says_so(mine, tmp_path):
    sets = problems.load_sets(mine, warn=None)
    out = tmp_path / "out"
    logs: list[str] = []
    _run(sets, out, logs)
    n = len(_rows(out / "results.csv"))
    assert n == 6 and logs[0].startswith("6 rows to run (0 already")
    logs.clear()
    _run(sets, out, logs, worker=runner.InProcessWorker(lambda job: 1 / 0))
    assert logs[0].startswith("0 rows to run (6 already") and len(_rows(out / "results.csv")) == 6
    # a new backend: only its rows, and the count printed is the count recorded
    logs.clear()
    _run(sets, out, logs, backends=["clarabel", "daqp", "osqp"])
    added = len(_rows(out / "results.csv")) - n
    assert added == 3 and logs[0].startswith("3 rows to run (6 already")


def test_warm_rows_without_a_previous_solution_are_not_counted(tmp_path):
    """The previous step is infeasible (no solution to start from): its warm successor is
    announced as not run, and the count of rows to run is what gets recorded."""
    folder = tmp_path / "sets" / "chain"
    folder.mkdir(parents=True)
    ball = (SOC.ball(np.eye(2), np.zeros(2), 1.0),)
    empty = Program(np.eye(2), -np.ones(2), G=np.array([[-1.0, 0.0]]), h=np.array([-2.0]),
                    cones=ball)
    problems.save_program(empty, folder / "000.npz")
    problems.save_program(Program(np.eye(2), -np.ones(2), cones=ball), folder / "001.npz")
    (folder / "manifest.json").write_text(json.dumps({
        "set": "chain", "kind": "cone", "description": "", "programs": [
            {"file": "000.npz", "expected": "infeasible", "prev": None},
            {"file": "001.npz", "expected": "feasible", "prev": "000.npz"}]}))
    sets = problems.load_sets(tmp_path / "sets")
    logs: list[str] = []
    out = tmp_path / "out"
    _run(sets, out, logs, backends=["daqp"])  # daqp takes a warm start
    rows = _rows(out / "results.csv")
    assert logs[0].startswith(f"{len(rows)} rows to run")
    assert "1 warm rows not run" in logs[0] and {r["start"] for r in rows} == {"cold"}
    logs.clear()
    _run(sets, out, logs, backends=["daqp"])
    assert logs[0].startswith("0 rows to run") and len(_rows(out / "results.csv")) == len(rows)


def test_the_report_describes_the_users_set_in_their_terms(mine, tmp_path):
    sets = problems.load_sets(mine, warn=None)
    out = tmp_path / "out"
    _run(sets, out, [])
    text = report.write_report(out, programs=mine).read_text()
    assert "# Solver benchmark: the problems of `my_qps`" in text
    assert "## Your problems" in text and str(mine) in text
    assert "Maros-Meszaros .mat" in text and "npz arrays" in text
    assert "SPEC" not in text and "§" not in text
    assert "## qpbenchmark's metrics (cold start)" in text and "shift 10" in text
    assert "build µs" in text and "solve µs" in text and "cost error" in text
    assert "| clarabel |" in text and "| daqp |" in text
    assert "accuracy mid (tolerance 1e-06," in text  # the levels run, not all three


# ---------------------------------------------------------------------------- metrics
def _shgeom(values, shift):
    """The shifted geometric mean, by a loop (as qpbenchmark's shgeom.py writes it)."""
    s = 0.0
    for v in values:
        s += math.log(v + shift)
    return math.exp(s / len(values)) - shift


def test_qpbenchmark_metrics_against_a_direct_computation():
    def row(backend, problem, found, runtime, p, d, g, ref="optimal", **kw):
        return {"set": "s", "problem": problem, "backend": backend, "accuracy": "mid",
                "tol": "1e-06", "start": "cold", "time_limit": "2.0", "found": str(found),
                "runtime_s": repr(runtime), "primal_residual": repr(p), "dual_residual": repr(d),
                "duality_gap": repr(g), "reference": ref, "status": "optimal" if found else
                "error", **kw}

    rows = [row("a", "1", True, 0.5, 1e-9, 1e-8, 1e-7, objective_err="1e-9",
                build_time_s="1e-4", solve_time_s="2e-4"),
            row("a", "2", True, 30.0, 1e-3, 1e-8, 1e-7, objective_err="-5e-3",
                wrong_optimal="True", build_time_s="3e-4", solve_time_s="4e-4"),
            row("a", "3", False, 1.0, math.nan, math.nan, math.nan, ref="infeasible"),
            row("b", "1", True, 0.1, 1e-12, math.nan, 1e-9, objective_err="0"),
            row("b", "2", False, 0.2, math.nan, math.nan, math.nan),
            row("b", "3", False, 0.0, math.nan, math.nan, math.nan, status="skipped")]
    rows[-1]["status"] = "skipped"
    st = report.qpbenchmark_stats(rows)["mid"]
    a, b = st["a"], st["b"]
    # success: found and all three absolute figures < tol, over the feasible problems
    assert (a.success, a.feasible_rows, b.success, b.feasible_rows) == (1, 2, 0, 2)
    assert (a.skipped, b.skipped, a.rows, b.rows) == (0, 1, 3, 2)
    # runtime: a row without a solution at the time limit; residuals: at tol
    ga = _shgeom([0.5, 30.0, 2.0], 10.0)
    gb = _shgeom([0.1, 2.0], 10.0)
    assert a.sgm_runtime_s == pytest.approx(ga, rel=1e-12)
    assert b.sgm_runtime_s == pytest.approx(gb, rel=1e-12)
    assert b.sgm_runtime_norm == pytest.approx(1.0) and a.sgm_runtime_norm == pytest.approx(ga / gb)
    pa = _shgeom([1e-9, 1e-3, 1e-6], 10.0)
    pb = _shgeom([1e-12, 1e-6], 10.0)
    # (the loop loses digits to cancellation below the shift: the report's own form does not)
    assert a.sgm_primal == pytest.approx(pa, rel=1e-6)
    assert b.sgm_primal == pytest.approx(pb, rel=1e-3)
    assert b.sgm_dual == pytest.approx(_shgeom([1e-6, 1e-6], 10.0), rel=1e-3)  # no duals: tol
    assert (a.cost_errors, a.max_cost_error, a.wrong_optimal) == (1, 5e-3, 1)
    assert a.median_build_us == pytest.approx(200.0) and a.median_solve_us == pytest.approx(300.0)


# ---------------------------------------------------------------------------- the command
def _cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    return subprocess.run([sys.executable, "-m", "pcbfopt.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, check=False, timeout=600)


def test_bench_run_from_a_folder_outside_the_tree(mine, tmp_path):
    before = _listing(mine)
    work = tmp_path / "elsewhere"
    work.mkdir()
    r = _cli(["bench", "run", "--programs", str(mine), "--backend", "clarabel",
              "--accuracy", "mid", "--repeats", "1", "--no-progress"], work)
    assert r.returncode == 0, r.stderr
    res = work / "pcbfopt-out" / "bench" / "results-my_qps"
    assert (res / "results.csv").is_file() and (res / "report.md").is_file()
    assert len(_rows(res / "results.csv")) == 3
    assert _listing(mine) == before  # the input folder is only read
    err_lines = [ln for ln in r.stderr.splitlines() if "README.txt" in ln]
    assert len(err_lines) == 1 and "accepted:" in err_lines[0]
    assert "results in" in r.stdout and "3 rows to run (0 already" in r.stdout
    r2 = _cli(["bench", "run", "--programs", str(mine), "--backend", "clarabel",
               "--accuracy", "mid", "--repeats", "1", "--no-progress"], work)
    assert r2.returncode == 0 and "0 rows to run (3 already" in r2.stdout
    assert len(_rows(res / "results.csv")) == 3


def test_results_inside_the_input_folder_are_refused_before_work(mine):
    r = _cli(["bench", "run", "--programs", "."], mine)  # default --out under the cwd
    assert r.returncode == 2 and "never go into the input folder" in r.stderr
    assert "\n" not in r.stderr.strip()
    assert not (mine / "pcbfopt-out").exists()


def test_run_without_generated_sets_says_what_to_do(tmp_path):
    r = _cli(["bench", "run", "--out", "o"], tmp_path)
    assert r.returncode == 2 and "pcbfopt bench generate --out o" in r.stderr


def test_bench_help_says_what_a_run_does_and_where_it_writes(tmp_path):
    r = _cli(["bench", "--help"], tmp_path)
    assert r.returncode == 0
    for words in ("OUT/results-<folder>", "OUT/problems", "rerun runs only the missing rows",
                  "qpsolvers.Problem.save", "Maros-Meszaros", "skipped row"):
        assert words in r.stdout


@pytest.mark.slow
def test_bench_run_from_a_built_wheel_outside_the_tree(mine, tmp_path):
    """A non-editable copy: the wheel built from this tree, unpacked into a folder of its own
    (its dependencies are this interpreter's), run from a folder outside the tree."""
    root = Path(__file__).resolve().parents[1]
    wheels, target, work = tmp_path / "wheels", tmp_path / "site", tmp_path / "work"
    work.mkdir()
    pip = [sys.executable, "-m", "pip", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "-w", str(wheels),
                    str(root)], check=True, capture_output=True, timeout=600)
    (whl,) = wheels.glob("pcbfopt-*.whl")
    subprocess.run([*pip, "install", "--no-deps", "--target", str(target), str(whl)],
                   check=True, capture_output=True, timeout=600)
    env = dict(os.environ, PYTHONPATH=str(target), PYTHONWARNINGS="ignore")
    where = subprocess.run([sys.executable, "-c", "import pcbfopt.bench.problems as m; "
                            "print(m.__file__, hasattr(m, 'generate_sets'))"], cwd=work,
                           env=env, capture_output=True, text=True, check=True)
    assert where.stdout.startswith(str(target)) and "True" in where.stdout
    r = subprocess.run([sys.executable, "-m", "pcbfopt.cli", "bench", "run", "--programs",
                        str(mine), "--out", "o", "--backend", "clarabel", "daqp", "--accuracy",
                        "mid", "--repeats", "1", "--no-progress"], cwd=work, env=env,
                       capture_output=True, text=True, check=False, timeout=900)
    assert r.returncode == 0, r.stderr
    rows = _rows(work / "o" / "results-my_qps" / "results.csv")
    assert len(rows) == 6 and {r["route"] for r in rows} == {"sparse:clarabel", "dense"}
    assert "installed copy" in (work / "o" / "results-my_qps" / "report.md").read_text()


def test_a_results_csv_of_the_older_columns_is_upgraded_and_resumed(mine, tmp_path):
    sets = problems.load_sets(mine, warn=None)
    out = tmp_path / "out"
    _run(sets, out, [], backends=["clarabel"])
    old = [f for f in runner.FIELDS if f not in ("build_time_s", "route")]
    rows = _rows(out / "results.csv")
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.DictWriter(f, old, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    logs: list[str] = []
    _run(sets, out, logs, backends=["clarabel", "daqp"])
    with open(out / "results.csv", newline="") as f:
        assert next(csv.reader(f)) == runner.FIELDS
    new = _rows(out / "results.csv")
    assert len(new) == 6 and logs[0].startswith("3 rows to run (3 already")
    assert all(r["route"] for r in new if r["backend"] == "daqp")


def test_an_unknown_backend_is_refused_before_the_folder_is_read(tmp_path):
    (tmp_path / "in").mkdir()
    r = _cli(["bench", "run", "--programs", "in", "--backend", "gurobi"], tmp_path)
    assert r.returncode == 2 and "backend = ['gurobi']" in r.stderr and "installed" in r.stderr
