"""Figures: each is a non-empty PNG of the expected size with real content."""

from __future__ import annotations

import pytest

from pcbfopt.experiments import SimulationSettings, plots
from pcbfopt.experiments.montecarlo import Estimate, MCResult
from pcbfopt.experiments.simulate import simulate
from pcbfopt.scenario import Scenario


@pytest.fixture(scope="module")
def runs():
    sc = Scenario.default().with_(observer={"N": 80, "N0": 40})
    out = {}
    for obs in ("paper", "robust"):
        out[obs] = {
            ctl: [
                simulate(sc, SimulationSettings(controller=ctl, seed=s, observer=obs, horizon=2.0,
                                                exact_kl_every=5, exact_kl_samples=200),
                         snapshot_times=[0, 1, 2])
                for s in (0, 1)
            ]
            for ctl in ("compliant", "track")
        }
    return out


def _check_png(path, min_w=400, min_h=250):
    assert path.exists() and path.stat().st_size > 5000
    info = plots.figure_is_image(path)
    h, w = info["shape"][:2]
    assert w >= min_w and h >= min_h
    assert info["distinct"] > 50  # not a blank canvas


def test_trajectories(runs, tmp_path):
    p = plots.plot_trajectories(
        {c: rs[0] for c, rs in runs["robust"].items()}, tmp_path / "t.png", title="robust"
    )
    _check_png(p, min_w=800)


@pytest.mark.parametrize("fn", [plots.plot_leakage, plots.plot_goal_error, plots.plot_neff])
def test_time_series(runs, tmp_path, fn):
    p = fn(runs, tmp_path / "sub" / f"{fn.__name__}.png")
    _check_png(p, min_w=800)


def test_mc_plot(tmp_path):
    est = [
        Estimate("lemma1", "sound", "track", "Lemma 1", 2000, 2000, 0.99),
        Estimate("lemma1", "paper", "track", "Lemma 1", 3, 2000, 0.99),
        Estimate("horizon", "sound", "track", "horizon", 1990, 2000, 0.8),
    ]
    p = plots.plot_mc(MCResult(est), tmp_path / "mc.png", title="MC")
    _check_png(p, min_w=500, min_h=150)


def test_plots_module_does_not_import_pyplot():
    import subprocess
    import sys

    code = (
        "import sys, pcbfopt.experiments.plots, pcbfopt.experiments.simulate; "
        "print('matplotlib.pyplot' in sys.modules, 'matplotlib' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["False", "False"]
