"""The parameter objects: each refuses bad input naming its field, and each field reaches the
work it configures.

- :class:`~pcbfopt.analysis.MapGrid`, :class:`~pcbfopt.analysis.MapRun`,
  :class:`~pcbfopt.analysis.ModeOptions` (the maps): a bad field raises ParameterError with the
  field's name, at construction; a map built through the grid has the grid's rows, columns and
  budget in every cell (against the analyser and the envelope family computed here), the run's
  folder and blocks are the ones asked for, the modes' options reach the tight and sampled maps.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_step import make_step

from pcbfopt.analysis import MapGrid, MapRun, ModeOptions
from pcbfopt.analysis.feasibility import analyse
from pcbfopt.analysis.maps import envelope_values, feasibility_map, trajectory_map
from pcbfopt.analysis.mode_maps import mode_map, modes_map
from pcbfopt.errors import ParameterError
from pcbfopt.params import Envelope

B, R = [1.0, 5.0, 50.0], [0.05, 0.5, 1.5]


# =========================================================================== the maps
@pytest.mark.parametrize(("kw", "field"), [
    ({"rhos": R}, "betas/alphas"),
    ({"betas": B, "alphas": [0.5], "rhos": R}, "betas/alphas"),
    ({"betas": [0.0, 1.0], "rhos": R}, "betas"),
    ({"betas": [[1.0]], "rhos": R}, "betas"),
    ({"betas": "many", "rhos": R}, "betas"),
    ({"alphas": [1.0], "rhos": R}, "alphas"),
    ({"alphas": [-0.1], "rhos": R}, "alphas"),
    ({"betas": B}, "rhos/rho0s/exponents"),
    ({"betas": B, "rhos": R, "exponents": [1.0]}, "rhos/rho0s/exponents"),
    ({"betas": B, "rhos": [-0.1]}, "rhos"),
    ({"betas": B, "rhos": [math.inf]}, "rhos"),
    ({"betas": B, "rhos": []}, "rhos"),
    ({"betas": B, "rho0s": [-0.1]}, "rho0s"),
    ({"betas": B, "exponents": [0.0]}, "exponents"),
    ({"betas": B, "rhos": R, "budget": "gamma"}, "budget"),
    ({"alphas": [0.5], "rhos": R, "budget": "beta"}, "budget"),
])
def test_map_grid_refuses_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        MapGrid(**kw)
    assert e.value.field == field


@pytest.mark.parametrize(("kw", "field"), [
    ({"out": 3}, "out"),
    ({"n_jobs": 0}, "n_jobs"),
    ({"n_jobs": -2}, "n_jobs"),
    ({"n_jobs": True}, "n_jobs"),
    ({"n_jobs": 2.0}, "n_jobs"),
    ({"scheduler": 5}, "scheduler"),
    ({"block_rows": 0}, "block_rows"),
    ({"block_rows": None}, "block_rows"),
    ({"block_states": 0}, "block_states"),
    ({"block_states": 1.5}, "block_states"),
    ({"progress": "yes"}, "progress"),
])
def test_map_run_refuses_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        MapRun(**kw)
    assert e.value.field == field


@pytest.mark.parametrize(("kw", "field"), [
    ({"centre": "middle"}, "centre"),
    ({"cert_tol": 0.0}, "cert_tol"),
    ({"cert_tol": math.nan}, "cert_tol"),
    ({"cert_tol": True}, "cert_tol"),
    ({"tight_radii": 0}, "tight_radii"),
    ({"delta_r": "y1"}, "delta_r"),
    ({"seed": -1}, "seed"),
    ({"seed": 1.5}, "seed"),
    ({"sampled": {"K": 10, "draws": 5}}, "sampled"),
    ({"sampled": [("K", 10)]}, "sampled"),
    ({"sampled_grid": (2,)}, "sampled_grid"),
    ({"sampled_grid": (2, 0)}, "sampled_grid"),
    ({"sampled_every": 0}, "sampled_every"),
    ({"tight_every": 1.5}, "tight_every"),
])
def test_mode_options_refuse_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        ModeOptions(**kw)
    assert e.value.field == field


def test_the_map_functions_take_only_the_objects():
    sc, z, pred, x, t = make_step(2)
    with pytest.raises(ParameterError, match="grid"):
        feasibility_map(z, pred, sc, x, t, grid={"betas": B, "rhos": R})
    with pytest.raises(ParameterError, match="run"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=B, rhos=R), run={"n_jobs": 2})
    with pytest.raises(ParameterError, match="options"):
        mode_map(z, pred, sc, x, t, mode="tight", grid=MapGrid(betas=B, rhos=R),
                 options={"seed": 1})
    with pytest.raises(ParameterError, match="rho0s"):  # the check that needs the scenario
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=B, rho0s=[0.1, sc.task.r]))


def test_grid_arrays_are_copies_and_read_only():
    b = np.array(B)
    g = MapGrid(betas=b, rhos=R)
    b[0] = 99.0
    assert g.rows.tolist() == B and g.values.tolist() == R
    with pytest.raises(ValueError):
        g.rows[0] = 2.0
    assert (g.row_axis, g.axis, g.budget_kind) == ("beta", "rho", "beta")
    assert MapGrid(betas=B, rhos=R, budget="alpha").budget_kind == "alpha"
    a = MapGrid(alphas=[0.0, 0.5], exponents=[1.0, 2.0, 3.0])
    assert (a.row_axis, a.axis, a.budget_kind) == ("alpha", "exponent", "alpha")
    s = a.subgrid(1, 2)
    assert s.rows.tolist() == [0.0] and s.values.tolist() == [1.0, 3.0] and s.axis == "exponent"


def test_every_grid_field_reaches_the_cells():
    """Each row kind, column kind and the budget, against analyse and the envelope family."""
    sc, z, pred, x, t = make_step(3)
    c = analyse(z, pred, sc, x, t, privacy="certified")
    betas = np.geomspace(0.5, 4.0 * c.b + 10.0, 5)
    rhos = np.linspace(0.0, 2.0, 4)
    for budget in (None, "alpha"):
        m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos,
                                                             budget=budget),
                            privacy="certified")
        assert m.row_axis == "beta" and m.meta["budget"] == (budget or "beta")
        np.testing.assert_array_equal(m.rows, betas)
        np.testing.assert_array_equal(m.values, rhos)
        for i, j in ((0, 3), (2, 1), (4, 3), (3, 2)):
            rep = analyse(z, pred, sc, x, t, beta=float(betas[i]), rho_next=float(rhos[j]),
                          budget=budget or "beta", privacy="certified")
            assert m.verdict[i, j] == float(rep.feasible), (budget, i, j)
    alphas = np.array([0.0, 0.4, 0.9])
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=alphas, rhos=rhos))
    assert m.row_axis == "alpha"
    for i in range(3):
        for j in (0, 3):
            rep = analyse(z, pred, sc, x, t, alpha=float(alphas[i]), rho_next=float(rhos[j]),
                          budget="alpha")
            assert m.verdict[i, j] == float(rep.feasible)
    # the envelope family's columns: the map over the ϱ(t_{k+1}) they give
    env = sc.envelope
    for axis, vals in (("rho0", [0.0, 0.3, 0.8]), ("exponent", [0.5, 1.0, 3.0])):
        field = {"rho0": "rho0s", "exponent": "exponents"}[axis]
        m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, **{field: vals}),
                            privacy="certified")
        assert m.axis == axis
        rho = [float((Envelope(env.r_star, env.t_star, env.kind, v, env.exponent)
                      if axis == "rho0" else
                      Envelope(env.r_star, env.t_star, "power", env.rho0, v))(t + sc.dt))
               for v in vals]
        np.testing.assert_allclose(envelope_values(sc, axis, np.array(vals), t + sc.dt), rho)
        ref = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rho),
                              privacy="certified")
        np.testing.assert_array_equal(m.verdict, ref.verdict)


def test_the_run_is_the_one_asked_for(tmp_path, capsys):
    sc, z, pred, x, t = make_step(4)
    grid = MapGrid(betas=np.geomspace(0.5, 500.0, 7), rhos=[0.1, 1.0])
    ref = feasibility_map(z, pred, sc, x, t, grid=grid, privacy="certified")
    m = feasibility_map(z, pred, sc, x, t, grid=grid, privacy="certified",
                        run=MapRun(out=tmp_path / "one", block_rows=3, progress=True))
    np.testing.assert_array_equal(m.verdict, ref.verdict)
    assert sorted(p.name for p in (tmp_path / "one").glob("block_*.npz")) == [
        "block_00000.npz", "block_00001.npz", "block_00002.npz"]  # 7 rows, 3 a block
    assert (tmp_path / "one" / "map.npz").exists()
    assert "map blocks" in capsys.readouterr().err  # the bar
    states = [(z, pred, x, t)] * 5
    tm = trajectory_map(states, sc, grid=grid, privacy="certified",
                        run=MapRun(out=str(tmp_path / "traj"), block_states=2))
    assert len(list((tmp_path / "traj").glob("block_*.npz"))) == 3  # 5 states, 2 a block
    np.testing.assert_array_equal(tm.verdict, ref.verdict)
    assert capsys.readouterr().err == ""  # progress False: no bar


def test_mode_options_reach_the_tight_and_sampled_maps(tmp_path):
    sc, z, pred, x, t = make_step(5)
    grid = MapGrid(betas=[0.5, 2.0], rhos=[0.2, 1.0])
    o = ModeOptions(centre="nominal", cert_tol=2e-3, tight_radii=1, delta_r="ball")
    m = mode_map(z, pred, sc, x, t, mode="tight", grid=grid, options=o)
    assert {k: m.meta[k] for k in ("centre", "cert_tol", "tight_radii", "delta_r")} == {
        "centre": "nominal", "cert_tol": 2e-3, "tight_radii": 1, "delta_r": "ball"}
    assert mode_map(z, pred, sc, x, t, mode="tight", grid=grid,
                    options=ModeOptions(tight_radii=1)).meta["centre"] == sc.privacy.centre
    s = ModeOptions(seed=7, sampled={"K": 20, "M": 250, "rounds": 1}, sampled_grid=(1, 2))
    m = mode_map(z, pred, sc, x, t, mode="sampled", grid=grid, options=s)
    assert m.verdict.shape == (1, 2) and m.meta["reduced"] == {"grid": [1, 2]}
    assert (m.meta["seed"], m.meta["K"], m.meta["M"], m.meta["rounds"]) == (7, 20, 250, 1)
    # every k-th step of a trajectory, per mode, in modes_map; one sub-folder a mode
    states = [(z, pred, x, t)] * 4
    ms = modes_map(None, None, sc, grid=grid, modes=("sound", "sampled"), states=states,
                   options=ModeOptions(sampled={"K": 20, "M": 250, "rounds": 1},
                                       sampled_every=3), run=MapRun(out=tmp_path))
    assert ms["sound"].n_states == 4 and ms["sound"].meta["reduced"] == {}
    assert ms["sampled"].n_states == 2 and ms["sampled"].meta["reduced"] == {"every": 3}
    assert (tmp_path / "sound" / "map.npz").exists()
    assert len(list((tmp_path / "sampled").glob("block_*.npz"))) == 2  # one state a block
