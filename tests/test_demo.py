"""The demo engine: a reduced run writes its table, rows and non-empty PNG figures."""

from __future__ import annotations

import argparse
import json
import math

import pytest

from pcbfopt.errors import ParameterError
from pcbfopt.experiments import SimulationSettings, plots
from pcbfopt.experiments.demo import (
    DEFAULT_AGENTS,
    agent_scenario,
    aggregate,
    run_demo,
    run_simulate_command,
)
from pcbfopt.scenario import Scenario


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    s = run_demo(out, seeds=2, progress=False, sc=Scenario.default().with_(
        observer={"N": 100, "N0": 50}), settings=SimulationSettings(
        horizon=3.0, exact_kl_samples=500), n_jobs=2, logs=True)
    return out, s


def test_demo_writes_table_rows_and_figures(demo):
    out, s = demo
    assert s["wall_s"] < 60
    names = {p.name for p in out.iterdir()}
    assert {"summary.md", "runs.csv", "summary.json", "leakage.png", "goal_error.png",
            "neff.png", "trajectories_paper.png", "trajectories_robust.png", "logs"} <= names
    for f in s["figures"]:
        info = plots.figure_is_image(f)
        assert info["shape"][0] > 200 and info["shape"][1] > 400 and info["distinct"] > 50
    assert len(list((out / "logs").glob("*.csv"))) == 2 * len(DEFAULT_AGENTS) * 2
    js = json.loads((out / "summary.json").read_text())
    assert js["seeds"] == [0, 1] and js["N"] == 100


def test_demo_table_covers_every_agent_and_observer(demo):
    out, s = demo
    rows = s["rows"]
    assert [(r["observer"], r["agent"]) for r in rows] == [
        (o, a) for o in ("paper", "robust") for a in DEFAULT_AGENTS
    ]
    assert all(r["runs"] == 2 for r in rows)
    table = (out / "summary.md").read_text()
    assert table.count("\n| paper |") == 4 and table.count("\n| robust |") == 4
    # the privacy agents run the step program (a feasible fraction); baselines do not; only
    # the verified agent (privacy "sampled") has verified steps; every agent has the event
    for r in rows:
        assert math.isfinite(r["feasible_fraction"]) == (r["agent"] in ("privacy", "verified"))
        assert math.isfinite(r["verified_fraction"]) == (r["agent"] == "verified")
        assert 0.0 <= r["event_fraction"] <= 1.0
    # the runs CSV has one row per run
    assert len((out / "runs.csv").read_text().strip().splitlines()) == 1 + 16


def test_aggregate_medians_by_hand(demo):
    _, s = demo

    class R:  # the two attributes aggregate reads
        def __init__(self, summ):
            self.observer, self.summary = summ["observer"], summ

    runs = [R(x) for x in s["runs"] if x["agent"] == "track" and x["observer"] == "robust"]
    (row,) = aggregate(runs)
    ends = sorted(x["exact_kl_end"] for x in s["runs"]
                  if x["agent"] == "track" and x["observer"] == "robust")
    assert row["kl_end"] == pytest.approx(0.5 * (ends[0] + ends[1]))


def test_the_tight_agent_runs_in_real_time(tmp_path):
    """The opt-in tight agent: privacy "tight" with a deadline of Δt a step; its row has a
    feasible fraction (it runs the step program) and no verified steps."""
    from pcbfopt.scenario import Scenario

    sc = Scenario.default()
    sca, ctl = agent_scenario(sc, "tight")
    assert ctl == "program" and sca.privacy.privacy == "tight"
    assert sca.solver.time_budget == sc.dt
    s = run_demo(tmp_path, seeds=1, progress=False, sc=sc.with_(observer={"N": 100, "N0": 50}),
                 settings=SimulationSettings(horizon=0.5, exact_kl_samples=200),
                 n_jobs=1, agents=("track", "tight"), observers=("robust",), plots=False,
                 print_table=False)
    (row,) = [r for r in s["rows"] if r["agent"] == "tight"]
    assert math.isfinite(row["feasible_fraction"]) and not math.isfinite(row["verified_fraction"])


def test_demo_validation(tmp_path):
    with pytest.raises(ParameterError, match="agent"):
        run_demo(tmp_path, agents=("teleport",), progress=False)
    with pytest.raises(ParameterError, match="observers"):
        run_demo(tmp_path, observers=("psychic",), progress=False)
    with pytest.raises(ParameterError, match="seeds"):
        run_demo(tmp_path, seeds=[], progress=False)
    for field, v in (("controller", "track"), ("privacy", "tight"), ("observer", "paper"),
                     ("seed", 3)):  # the demo's own: not silently replaced
        with pytest.raises(ParameterError) as e:
            run_demo(tmp_path, settings=SimulationSettings(**{field: v}), progress=False)
        assert e.value.field == f"settings.{field}"


def test_simulate_command(tmp_path, capsys):
    args = argparse.Namespace(scenario=None, controller="track", observer="robust", seed=1,
                              out=str(tmp_path), quiet=False, horizon=1.0)
    s = run_simulate_command(args)
    assert s["steps"] == 10 and s["observer"] == "robust"
    assert (tmp_path / "log.csv").exists() and (tmp_path / "trajectory.png").exists()
    assert "time_to_inference" in capsys.readouterr().out


def test_simulate_command_with_the_sampled_mode(tmp_path, capsys):
    from pcbfopt.experiments.simulate import read_log

    args = argparse.Namespace(scenario=None, controller="program", observer="robust", seed=1,
                              out=str(tmp_path), quiet=False, horizon=0.2, privacy="sampled",
                              objective="privacy")
    s = run_simulate_command(args)
    log = read_log(tmp_path / "log.csv")
    assert list(log["privacy"]) == ["sampled", "sampled", ""]
    assert s["verified_fraction"] == pytest.approx(float((log["verified"][:-1] > 0.5).mean()))
    assert "verified_fraction" in capsys.readouterr().out
