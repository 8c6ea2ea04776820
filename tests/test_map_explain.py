"""Maps that explain themselves: one budget with ``pcbfopt feasibility``, captions from the data.

- ``pcbfopt map`` and ``pcbfopt feasibility`` default to the same budget (the scenario's:
  (1 − α) b(z), α = 0.5 built in), and a map over α agrees with ``pcbfopt feasibility --alpha``
  run on the same step and cell, and with a solver run on that cell's program (independently);
- a map's caption says what the data say: infeasible everywhere (and why, with the numbers),
  mixed, feasible everywhere;
- the figures' axes end at the grid, no text in them cites the specification, labels do not
  overlap.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_step import make_step

from pcbfopt.analysis import MapGrid
from pcbfopt.analysis.claim_maps import claims_figure
from pcbfopt.analysis.feasibility import analyse
from pcbfopt.analysis.map_figures import caption
from pcbfopt.analysis.maps import FeasibilityMap, feasibility_map
from pcbfopt.cli import MAP_ALPHAS, build_parser, main, map_rows
from pcbfopt.errors import ParameterError
from pcbfopt.observer.filter import predict
from pcbfopt.program.solve import solve_step
from pcbfopt.scenario import Scenario


def _step(seed: int = 1):
    sc, z, _, x, t = make_step(seed)
    pred = predict(z, sc, np.random.default_rng(sc.simulate.seed))  # as the CLI predicts
    return sc, z, pred, x, t


ALPHAS = np.linspace(0.0, 0.95, 20)


# --------------------------------------------------------------------------- one budget
def test_default_budgets_of_map_and_feasibility_are_the_same():
    sc = Scenario.default()
    args = build_parser().parse_args(["map"])
    assert args.alphas is None and args.betas is None
    kind, grid = map_rows(sc, args.alphas, args.betas)
    # the map's rows are the scenario's budget kind, its own α on the grid
    assert kind == sc.privacy.budget == "alpha"
    assert grid == MAP_ALPHAS
    rows = np.linspace(*grid[:2], int(grid[2]))
    assert np.any(np.isclose(rows, sc.privacy.alpha))
    fa = build_parser().parse_args(["feasibility"])
    assert fa.alpha is None and fa.beta is None  # → the scenario's budget, as the map
    sc2, z, pred, x, t = _step()
    rep = analyse(z, pred, sc2, x, t)
    m = feasibility_map(z, pred, sc2, x, t, grid=MapGrid(alphas=ALPHAS, rhos=[rep.rho_next]))
    assert rep.budget_kind == m.meta["budget"] == m.row_axis == "alpha"
    assert rep.alpha == m.meta["scenario_row"] == sc2.privacy.alpha


@pytest.mark.parametrize("privacy", ["linearised", "certified"])
def test_map_cells_equal_the_feasibility_command(tmp_path, capsys, privacy):
    sc, z, pred, x, t = _step(3)
    scp = tmp_path / "sc.toml"
    scp.write_text(sc.to_toml())
    bp = tmp_path / "b.npz"
    z.save(bp)
    d0 = analyse(z, pred, sc, x, t, privacy=privacy)
    rhos = np.array([0.0, 0.5 * d0.rho_next, d0.rho_next, 3.0 * d0.rho_next])
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=ALPHAS, rhos=rhos), privacy=privacy)
    for i in (0, 7, 10, 19):
        a = float(ALPHAS[i])
        # the column of the scenario's own envelope: `pcbfopt feasibility --alpha a`
        rc = main(["feasibility", "--scenario", str(scp), "--belief", str(bp), "--state",
                   *map(str, x), "--time", str(t), "--alpha", str(a), "--privacy", privacy,
                   "--json"])
        assert rc == 0
        doc = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert doc["budget_kind"] == "alpha" and doc["alpha"] == pytest.approx(a)
        assert bool(m.verdict[i, 2]) is doc["feasible"], (a, privacy)
        # every column: a solver on that cell's program (an independent computation)
        for j, r in enumerate(rhos):
            sol = solve_step(z, pred, sc, x, t, solver="clarabel",
                             options={"privacy": privacy, "alpha": a, "budget": "alpha",
                                      "rho_next": float(r)})
            assert (sol.status.value == "optimal") is bool(m.program[i, j]), (a, r, sol.status)


def test_alpha_rows_are_checked_before_work():
    sc, z, pred, x, t = _step()
    with pytest.raises(ParameterError, match="alphas"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=[0.5, 1.0], rhos=[0.1]))
    with pytest.raises(ParameterError, match="betas/alphas"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=[0.5], betas=[1.0], rhos=[0.1]))
    with pytest.raises(ParameterError, match="budget"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=[0.5], rhos=[0.1], budget="beta"))
    assert main(["map", "--alphas", "0", "1.2", "5", "--out", "unused"]) == 2
    assert main(["feasibility", "--alpha", "1.5"]) == 2


# --------------------------------------------------------------------------- captions
def _fake(verdict: np.ndarray, failed: dict, **meta) -> FeasibilityMap:
    B, R = verdict.shape
    return FeasibilityMap(rows=np.linspace(0.0, 0.9, B), row_axis="alpha", axis="rho",
                          values=np.linspace(0.0, 2.0, R), verdict=verdict, program=verdict,
                          failed=failed, margins={}, n_states=1,
                          meta={"scenario_row": 0.5, **meta})


def test_caption_all_infeasible_says_why_with_the_numbers():
    V = np.zeros((10, 6))
    m = _fake(V, {"privacy_radius": np.ones_like(V), "envelope": np.zeros_like(V)},
              b_max=2.5, least_budget_min=370.0, budget="alpha")
    c = caption(m)
    assert "Infeasible everywhere because the budget (1 − α)·b(z) ≤ b(z) = 2.5" in c
    assert "370" in c and "privacy ball is empty" in c
    assert "Green: feasible; red: infeasible." in c
    assert "α = 0.5" in c and "0% of that column" in c


def test_caption_mixed_says_how_much_and_which_way():
    V = np.zeros((10, 6))
    V[:, 3:] = 1.0  # feasible from the 4th envelope value on
    env = 1.0 - V
    m = _fake(V, {"envelope": env}, dbar_dt=0.01)
    c = caption(m)
    assert "Feasible in 50% of the cells" in c
    assert "Infeasible where the tracking envelope is no wider" in c and "d̄Δt = 0.01" in c
    assert "100% of the red cells" in c
    assert "wider envelope" in c
    m2 = _fake(np.ones((4, 4)), {})
    assert "Feasible everywhere" in caption(m2)


def test_caption_of_a_real_certified_map_is_all_infeasible():
    sc, z, pred, x, t = _step()
    m = feasibility_map(z, pred, sc, x, t,
                        grid=MapGrid(alphas=ALPHAS, rhos=np.linspace(0.0, 1.0, 9)),
                        privacy="certified")
    assert m.verdict.max() == 0.0
    c = caption(m)
    assert c.startswith("Green: feasible; red: infeasible. Infeasible everywhere because")
    assert f"{m.meta['b_max']:.3g}" in c and f"{m.meta['least_budget_min']:.3g}" in c


# --------------------------------------------------------------------------- figures
def _texts(fig) -> list[str]:
    from matplotlib.text import Text

    return [t.get_text() for t in fig.findobj(Text) if t.get_text()]


def _boxes_overlap(a, b) -> bool:
    return a.x0 < b.x1 and b.x0 < a.x1 and a.y0 < b.y1 and b.y0 < a.y1


def test_map_figure_axes_end_at_the_grid_and_say_no_spec(tmp_path):
    sc, z, pred, x, t = _step()
    rhos = np.linspace(0.0, 1.0, 9)
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=ALPHAS, rhos=rhos))
    for which in ("verdict", "program"):
        fig = m.figure(which)
        ax = fig.axes[0]
        assert ax.get_xlim() == pytest.approx((ALPHAS[0], ALPHAS[-1]))
        assert ax.get_ylim() == pytest.approx((rhos[0], rhos[-1]))
        texts = _texts(fig)
        assert not any("SPEC" in s or "§" in s for s in texts)
        assert any(s.startswith("Green: feasible") for s in texts)  # the caption is drawn
    p = m.plot(tmp_path / "map.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_claims_figure_axes_labels_and_no_spec():
    from pcbfopt.analysis.claim_maps import claims_map

    sc, z, pred, x, t = _step()
    rhos = np.linspace(0.05, 1.0, 4)
    maps = claims_map(z, pred, sc, x, t, claims=["paper", "sound", "tight"],
                      grid=MapGrid(alphas=np.linspace(0.0, 0.9, 4), rhos=rhos))
    fig = claims_figure(maps)
    texts = _texts(fig)
    assert not any("SPEC" in s or "§" in s for s in texts)
    fig.canvas.draw()
    r = fig.canvas.get_renderer()
    panels = [ax for ax in fig.axes if ax.get_xlabel()]
    assert len(panels) == 3
    for ax in panels:
        assert ax.get_xlim() == pytest.approx((0.0, 0.9))
        assert ax.get_ylim() == pytest.approx((rhos[0], rhos[-1]))
    # no label, tick label or title of one panel overlaps another panel's
    def boxes(ax):
        items = [ax.title, ax.xaxis.label, ax.yaxis.label, *ax.get_yticklabels(),
                 *ax.get_xticklabels()]
        return [i.get_window_extent(r) for i in items if i.get_text()]

    for k, a in enumerate(panels):
        for b in panels[k + 1:]:
            for ba in boxes(a):
                assert not any(_boxes_overlap(ba, bb) for bb in boxes(b))
            assert not _boxes_overlap(a.get_window_extent(r), b.get_window_extent(r))


@pytest.mark.parametrize("privacy", ["tight", "certified"])
def test_alpha_rows_equal_analyse_in_every_cell(privacy):
    sc, z, pred, x, t = _step(2)
    d0 = analyse(z, pred, sc, x, t, privacy=privacy)
    alphas = np.array([0.0, 0.3, 0.6, 0.9])
    rhos = np.array([0.0, 0.5, 1.0, 2.0]) * max(d0.rho_next, 0.05)
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=alphas, rhos=rhos), privacy=privacy)
    for i, a in enumerate(alphas):
        for j, r in enumerate(rhos):
            rep = analyse(z, pred, sc, x, t, alpha=float(a), rho_next=float(r), budget="alpha",
                          privacy=privacy)
            assert bool(m.verdict[i, j]) is rep.feasible, (a, r, rep.reasons)
