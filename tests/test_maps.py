"""Feasibility maps: cells equal the analyser, parallel equals serial, runs resume.

- a map's cell verdicts equal :func:`pcbfopt.analysis.feasibility.analyse` at sampled cells (one
step,
  every second-axis kind, both budgets, the solver-based input box), and a trajectory map's cell
  is the fraction of its steps that analyse calls feasible;
- joblib (2 workers) and a local Dask cluster give the serial result;
- with an output folder, blocks are written as they finish; deleting some blocks (or an
  interrupted run) recomputes only those;
- the .npz round-trips, the PNG is an image, matplotlib is imported only by ``plot``.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from test_step import beta_for_radius, make_step

import pcbfopt.analysis.maps as maps
from pcbfopt.analysis import ClaimOptions, MapGrid, MapRun
from pcbfopt.analysis.feasibility import analyse
from pcbfopt.analysis.maps import FeasibilityMap, envelope_values, feasibility_map, trajectory_map
from pcbfopt.cli import run_map_command
from pcbfopt.errors import ParameterError
from pcbfopt.experiments.builtin import simulated_states
from pcbfopt.params import Envelope
from pcbfopt.pcbf.step import certificates


def _step(seed=1, n=2, mode="sound"):
    sc, z, pred, x, t = make_step(seed, n=n)
    c = certificates(z, pred, sc, x=x, t=t, mode=mode)
    Dq = c.D_q
    lo, hi = beta_for_radius(c, -0.5 * c.e), beta_for_radius(c, 1.5 * Dq)
    return sc, z, pred, x, t, c, np.linspace(lo, hi, 23), np.linspace(0.0, 2.0 * Dq, 17)


def _assert_same(a: FeasibilityMap, b: FeasibilityMap) -> None:
    np.testing.assert_array_equal(a.verdict, b.verdict)
    np.testing.assert_array_equal(a.program, b.program)
    assert a.failed.keys() == b.failed.keys()
    for k in a.failed:
        np.testing.assert_array_equal(a.failed[k], b.failed[k])
    for k in a.margins:
        np.testing.assert_array_equal(a.margins[k], b.margins[k])


# --------------------------------------------------------------------------- cells = analyse
@pytest.mark.parametrize("opts", [
    dict(privacy="certified"),
    dict(privacy="certified", mode="paper"),
    dict(privacy="certified", family="interpolation"),
    dict(privacy="linearised"),
    dict(privacy="certified", budget="alpha", alpha=0.0),
])
@pytest.mark.parametrize("n", [2, 3])
def test_cells_equal_analyse(opts, n):
    sc, z, pred, x, t, c, betas, rhos = _step(3, n, opts.get("mode", "sound"))
    opts = dict(opts)
    budget = opts.pop("budget", "beta")
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos, budget=budget),
                        certs=c, **opts)
    assert m.shape == (betas.size, rhos.size)
    if budget == "beta":
        assert 0 < m.program.mean() < 1  # the grid crosses the boundary
    rng = np.random.default_rng(n)
    cells = [(int(i), int(j)) for i, j in zip(rng.integers(0, betas.size, 25),
                                              rng.integers(0, rhos.size, 25), strict=True)]
    # and the cells next to the boundary
    edge = np.argwhere(np.diff(m.program, axis=0) != 0)[:10]
    cells += [(int(i), int(j)) for i, j in edge] + [(int(i) + 1, int(j)) for i, j in edge]
    for i, j in cells:
        rep = analyse(z, pred, sc, x, t, beta=float(betas[i]), rho_next=float(rhos[j]),
                      budget=budget, **opts)
        assert m.verdict[i, j] == float(rep.feasible), (i, j, rep.reasons)
        assert m.program[i, j] == float(rep.program_feasible), (i, j)
        for cid in rep.reasons:
            assert m.failed[cid][i, j] == 1.0
        for ch in rep.checks:
            if ch.margin is not None and ch.id in m.margins:
                assert m.margins[ch.id][i, j] == pytest.approx(ch.margin, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("axis", ["rho0", "exponent"])
def test_envelope_family_axes(axis):
    sc, z, pred, x, t, c, betas, _ = _step(4)
    vals = np.linspace(0.0, 0.9, 7) if axis == "rho0" else np.linspace(0.2, 3.0, 7)
    kw = {"rho0s": vals} if axis == "rho0" else {"exponents": vals}
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, **kw), certs=c,
                        privacy="certified")
    assert m.axis == axis
    env = sc.envelope
    for j, v in enumerate(vals):
        e = (Envelope(env.r_star, env.t_star, env.kind, v, env.exponent) if axis == "rho0"
             else Envelope(env.r_star, env.t_star, "power", env.rho0, v))
        rho = float(e(t + sc.dt))
        assert envelope_values(sc, axis, vals, t + sc.dt)[j] == pytest.approx(rho)
        for i in (0, betas.size // 2, betas.size - 1):
            rep = analyse(z, pred, sc, x, t, beta=float(betas[i]), rho_next=rho,
                          privacy="certified")
            assert m.verdict[i, j] == float(rep.feasible)


def test_input_box_cells_use_the_solver_and_equal_analyse():
    sc, z, pred, x, t, c, betas, rhos = _step(5)
    u_max = 0.8 * float(np.abs(np.array(c.u_t)).max())
    b, r = betas[::4], rhos[::3]
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=b, rhos=r), certs=c,
                        privacy="certified", u_max=u_max)
    assert "input_box" in m.failed
    for i in range(b.size):
        for j in range(r.size):
            rep = analyse(z, pred, sc, x, t, beta=float(b[i]), rho_next=float(r[j]),
                          privacy="certified", u_max=u_max)
            assert m.verdict[i, j] == float(rep.feasible), (i, j)


def test_trajectory_cell_is_the_fraction_of_feasible_steps():
    states = []
    for s in range(5):
        sc, z, pred, x, t = make_step(40 + s)
        states.append((z, pred, x, t))
    betas = np.geomspace(0.5, 5e3, 9)
    rhos = np.linspace(0.0, 1.0, 6)
    m = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos), privacy="certified")
    assert m.n_states == 5
    for i in range(betas.size):
        for j in range(rhos.size):
            v = np.mean([analyse(z, pred, sc, x, t, beta=float(betas[i]),
                                 rho_next=float(rhos[j]), privacy="certified").feasible
                         for z, pred, x, t in states])
            assert m.verdict[i, j] == pytest.approx(v)
    m2 = feasibility_map(None, None, sc, grid=MapGrid(betas=betas, rhos=rhos), states=states,
                         privacy="certified")
    _assert_same(m, m2)


# --------------------------------------------------------------------------- parallel
def _states(k=6):
    out = []
    for s in range(k):
        sc, z, pred, x, t = make_step(60 + s)
        out.append((z, pred, x, t))
    return sc, out


def test_joblib_equals_serial():
    sc, states = _states()
    betas, rhos = np.geomspace(0.5, 5e3, 11), np.linspace(0.0, 1.0, 7)
    a = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos), run=MapRun(block_states=2),
                       privacy="certified")
    b = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos),
                       run=MapRun(block_states=2, n_jobs=2), privacy="certified")
    _assert_same(a, b)
    sc, z, pred, x, t, c, betas, rhos = _step(7)
    a = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                        run=MapRun(block_rows=5), certs=c, privacy="certified")
    b = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                        run=MapRun(block_rows=5, n_jobs=2), certs=c, privacy="certified")
    _assert_same(a, b)


def test_dask_equals_serial():
    distributed = pytest.importorskip("distributed")
    sc, states = _states(4)
    betas, rhos = np.geomspace(0.5, 5e3, 9), np.linspace(0.0, 1.0, 5)
    a = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos), run=MapRun(block_states=1),
                       privacy="certified")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                                  dashboard_address=None) as cluster:
        b = trajectory_map(states, sc, grid=MapGrid(betas=betas, rhos=rhos),
                           run=MapRun(block_states=1, scheduler=cluster.scheduler_address),
                           privacy="certified")
        # the work ran on the cluster's workers
        assert sum(w.state.transition_counter for w in cluster.workers.values()) > 0
        sc1, z, pred, x, t, c, bb, rr = _step(8)
        s1 = feasibility_map(z, pred, sc1, x, t, grid=MapGrid(betas=bb, rhos=rr),
                             run=MapRun(block_rows=4), certs=c, privacy="certified")
        s2 = feasibility_map(z, pred, sc1, x, t, grid=MapGrid(betas=bb, rhos=rr),
                             run=MapRun(block_rows=4, scheduler=cluster.scheduler_address), certs=c,
                             privacy="certified")
    _assert_same(a, b)
    _assert_same(s1, s2)


# --------------------------------------------------------------------------- resume
def test_resume_recomputes_only_missing_blocks(tmp_path, monkeypatch):
    sc, z, pred, x, t, c, betas, rhos = _step(9)
    kw = dict(grid=MapGrid(betas=betas, rhos=rhos), run=MapRun(block_rows=4, out=tmp_path),
              certs=c, privacy="certified")
    full = feasibility_map(z, pred, sc, x, t, **kw)
    blocks = sorted(tmp_path.glob("block_*.npz"))
    assert len(blocks) == 6 and (tmp_path / "map.npz").exists()
    calls = []
    orig = maps._single_block

    def counting(i, *a):
        calls.append(i)
        return orig(i, *a)

    monkeypatch.setattr(maps, "_single_block", counting)
    again = feasibility_map(z, pred, sc, x, t, **kw)
    assert calls == []  # everything loaded
    _assert_same(full, again)
    blocks[1].unlink()
    blocks[4].unlink()
    again = feasibility_map(z, pred, sc, x, t, **kw)
    assert sorted(calls) == [1, 4]
    _assert_same(full, again)
    # another configuration does not reuse the blocks (fingerprint)
    calls.clear()
    feasibility_map(z, pred, sc, x, t, **{**kw, "grid": MapGrid(betas=betas * 1.01, rhos=rhos)})
    assert sorted(calls) == list(range(6))


def test_interrupted_run_keeps_finished_blocks(tmp_path, monkeypatch):
    sc, states = _states(6)
    kw = dict(grid=MapGrid(betas=np.geomspace(0.5, 5e3, 7), rhos=np.linspace(0, 1, 5)),
              run=MapRun(block_states=1, out=tmp_path), privacy="certified")
    orig = maps._traj_block

    def dying(i, *a):
        if i == 3:
            raise KeyboardInterrupt
        return orig(i, *a)

    monkeypatch.setattr(maps, "_traj_block", dying)
    with pytest.raises(KeyboardInterrupt):
        trajectory_map(states, sc, **kw)
    done = sorted(p.name for p in tmp_path.glob("block_*.npz"))
    assert done == [f"block_{i:05d}.npz" for i in range(3)]
    calls = []

    def counting(i, *a):
        calls.append(i)
        return orig(i, *a)

    monkeypatch.setattr(maps, "_traj_block", counting)
    m = trajectory_map(states, sc, **kw)
    assert sorted(calls) == [3, 4, 5]
    monkeypatch.setattr(maps, "_traj_block", orig)
    ref = trajectory_map(states, sc, **{**kw, "run": MapRun(block_states=1)})
    _assert_same(m, ref)


# --------------------------------------------------------------------------- files, plot
def test_npz_round_trip_and_png(tmp_path):
    sc, z, pred, x, t, c, betas, rhos = _step(10)
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos), certs=c,
                        privacy="certified")
    p = m.save_npz(tmp_path / "m.npz")
    m2 = FeasibilityMap.load_npz(p)
    _assert_same(m, m2)
    np.testing.assert_array_equal(m2.betas, betas)
    np.testing.assert_array_equal(m2.values, rhos)
    assert m2.axis == "rho" and m2.meta["privacy"] == "certified"
    for which in ("verdict", "program"):
        png = m.plot(tmp_path / f"{which}.png", which=which)
        import matplotlib.image as mpimg

        img = mpimg.imread(png)
        assert img.shape[0] > 200 and img.shape[1] > 200
        assert img[..., :3].std() > 0.05  # not blank
    with pytest.raises(ParameterError):
        m.plot(tmp_path / "x.png", which="both")
    with pytest.raises(ParameterError):
        FeasibilityMap.load_npz(tmp_path / "missing.npz")


def test_matplotlib_is_imported_lazily():
    code = ("import sys, pcbfopt.analysis.maps, pcbfopt.analysis.feasibility; "
            "print('matplotlib' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "False"


# --------------------------------------------------------------------------- bad input
def test_bad_input():
    sc, z, pred, x, t, c, betas, rhos = _step(11)
    with pytest.raises(ParameterError, match="exactly one"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos, rho0s=[0.1]))
    with pytest.raises(ParameterError, match="exactly one"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas))
    with pytest.raises(ParameterError, match="rho0s"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rho0s=[sc.task.r]))
    with pytest.raises(ParameterError, match="exponents"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, exponents=[0.0]))
    with pytest.raises(ParameterError, match="betas"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=[-1.0], rhos=rhos))
    with pytest.raises(ParameterError, match="betas"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=[], rhos=rhos))
    with pytest.raises(ParameterError, match="rhos"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=[np.nan]))
    with pytest.raises(ParameterError, match="n_jobs"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                        run=MapRun(n_jobs=0))
    with pytest.raises(ParameterError, match="scheduler"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                        run=MapRun(scheduler=5))
    with pytest.raises(ParameterError, match="budget"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos, budget="gamma"))
    with pytest.raises(ParameterError, match="block_rows"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                        run=MapRun(block_rows=0))
    with pytest.raises(ParameterError, match="privacy"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos), privacy="exact")
    with pytest.raises(ParameterError, match="states"):
        trajectory_map([], sc, grid=MapGrid(betas=betas, rhos=rhos))
    with pytest.raises(ParameterError, match="states"):
        trajectory_map([(z, pred)], sc, grid=MapGrid(betas=betas, rhos=rhos))
    with pytest.raises(ParameterError, match="z"):
        feasibility_map(z, pred, sc, grid=MapGrid(betas=betas, rhos=rhos), states=[(z, pred, x, t)])


# --------------------------------------------------------------------------- CLI adapter
def test_run_map_command_single_step(tmp_path):
    import argparse

    from pcbfopt.observer.filter import predict

    sc, z, pred, x, t = make_step(12)
    sc = type(sc).default()  # the CLI's default scenario (n = 2)
    bpath = tmp_path / "z.npz"
    z.save(bpath)
    args = argparse.Namespace(scenario=None, belief=str(bpath), state=list(x), time=t,
                              trajectory=False, betas=(1.0, 500.0, 6), rhos=(0.0, 1.0, 5),
                              axis="rho", mode="paper", scheduler=None, jobs=1,
                              out=str(tmp_path / "out"), quiet=True)
    m = run_map_command(args)
    for f in ("map.npz", "map.png", "program.png"):
        assert (tmp_path / "out" / f).stat().st_size > 0
    zz = type(z).load(bpath)
    pz = predict(zz, sc, np.random.default_rng(sc.simulate.seed))
    ref = feasibility_map(zz, pz, sc, x, t, grid=MapGrid(betas=np.linspace(1.0, 500.0, 6),
                                                         rhos=np.linspace(0.0, 1.0, 5)),
                          mode="paper")
    _assert_same(m, ref)
    bad = argparse.Namespace(**{**vars(args), "belief": None})
    with pytest.raises(ParameterError):
        run_map_command(bad)
    bad = argparse.Namespace(**{**vars(args), "betas": (5.0, 1.0, 3)})
    with pytest.raises(ParameterError, match="betas"):
        run_map_command(bad)


def test_simulated_states_feed_a_trajectory_map():
    sc = type(make_step(0)[0]).default().with_(observer={"N": 100, "N0": 50})
    states = simulated_states(sc, seed=3, horizon=0.6, every=2)
    assert len(states) == 3
    assert [s[3] for s in states] == pytest.approx([0.0, 0.2, 0.4])
    m = trajectory_map(states, sc, grid=MapGrid(betas=[1.0, 10.0], rhos=[0.1, 1.0]))
    assert m.n_states == 3 and m.verdict.shape == (2, 2)


def test_budget_alpha_map_ignores_the_scenarios_beta_budget():
    sc, z, pred, x, t, c, betas, rhos = _step(13)
    # the scenario's own budget β = betas[-1] would make the ball program feasible; the
    # map's budget="alpha" must use (1 − α) b(z) instead (here too small: empty everywhere)
    sc2 = sc.with_(privacy={"budget": "beta", "beta": float(betas[-1]), "alpha": 0.0})
    assert analyse(z, pred, sc2, x, t, privacy="certified",
                   rho_next=float(rhos[-1])).program_feasible
    m = feasibility_map(z, pred, sc2, x, t,
                        grid=MapGrid(betas=betas[::5], rhos=rhos[::4], budget="alpha"),
                        privacy="certified")
    assert m.program.max() == 0.0 and c.b < beta_for_radius(c, 0.0)
    for i, bb in enumerate(betas[::5]):
        for j, r in enumerate(rhos[::4]):
            rep = analyse(z, pred, sc2, x, t, beta=float(bb), rho_next=float(r), budget="alpha",
                          privacy="certified")
            assert rep.budget == pytest.approx(c.b)  # (1 − α) b(z) with α = 0
            assert m.verdict[i, j] == float(rep.feasible)
            assert m.program[i, j] == float(rep.program_feasible)


# -------------------------------------------------------------------------- the four claims
@pytest.fixture(scope="module")
def observed_step():
    """A belief of the default scenario (N = 200) after 6 observer steps along the reference:
    a cloud that has not collapsed, where b♯ varies over the noise ball."""
    import pcbfopt as po

    sc = po.Scenario.default().with_(observer={"N": 200, "N0": 100})
    rng = np.random.default_rng(4)
    z = po.Belief.initial(sc, sc.agent.x0, rng)
    for k in range(1, 7):
        z = po.step(z, sc.reference(k * sc.dt) + 0.05 * rng.standard_normal(2), sc, rng)
    t = 0.6
    x = sc.reference(t)
    return sc, z, po.predict(z, sc, rng), x, t


def _tight_setup(sc, z, pred, x, t):
    from pcbfopt.program.builder import step_data

    d = step_data(z, pred, sc, x, t, privacy="certified")
    dist = float(np.linalg.norm(d.ybar - d.xq))
    return d, dist


def test_tight_cells_agree_with_tight_ball(observed_step):
    """Each tight cell (direct condition L(B(ȳ, ρ_need + e)) − D ≥ b − β, D the worst Δ_r over
    that ball) against the bisection of tight_ball at that cell's level, and whether its ball
    meets the envelope ball."""
    from pcbfopt.analysis.claim_maps import claim_map
    from pcbfopt.pcbf.tight import tight_ball

    sc, z, pred, x, t = observed_step
    d, dist = _tight_setup(sc, z, pred, x, t)
    assert d.Delta_r is not None
    assert d.Delta_r is not None and d.Delta_r > 0.1  # Δ_r matters in the comparison
    # envelope radii: the ball must reach ȳ from x_q (0.6 dist), or holds it (1.1 dist)
    rhos = d.dbar * d.dt + np.array([0.0, 0.6, 1.1]) * dist
    # level b − β, some < 0 (the last far below: tight_ball's cheaper Δ_r bound qualifies)
    betas = np.array([0.5, 1.0, 1.5, 2.2, 5.0]) * (d.b + d.Delta_r) / 2
    m = claim_map(z, pred, sc, x, t, claim="tight", grid=MapGrid(betas=betas, rhos=rhos))
    assert m.meta["claim"] == "tight" and "certified drop" in m.meta["certifies"]
    checked = {True: 0, False: 0}
    for i, b_ in enumerate(betas):
        for j, r in enumerate(rhos):
            env_r = r - d.dbar * d.dt
            tb = tight_ball(z, pred, sc, centre=d.ybar, level=d.b - b_, rho_max=dist + env_r,
                            certs=d.certs)
            meets = tb.radius is not None and tb.radius + env_r >= dist - 1e-9
            margin = m.margins["tight"][i, j]
            # tight_ball certifies ⇒ the cell is feasible (the map's certificate is at the very
            # radius the envelope needs, tight_ball's at its bisection radius ≥ it); the cell
            # refuted by more than the gaps ⇒ tight_ball does not certify. The one case left,
            # a feasible cell that tight_ball misses, comes from tight_ball's cheaper worst-case
            # Δ_r bound (600 cells a bisection step) and is allowed.
            if meets:
                assert m.verdict[i, j] == 1.0, (i, j, margin, tb)
                checked[True] += 1
            elif margin < -5e-3:
                assert m.verdict[i, j] == 0.0
                checked[False] += 1
    assert checked[True] > 0 and checked[False] > 0
    # never certified where it does not hold: on a feasible cell, b♯(y) − Δ_r(y) ≥ level at
    # points y of the column's ball (Lemma 2 at each point: an independent computation)
    from pcbfopt.pcbf.lemma2 import Delta_r
    from pcbfopt.pcbf.sharp import barrier_sharp

    rng = np.random.default_rng(0)
    for j, r in enumerate(rhos):
        if not m.verdict[:, j].any():
            continue
        R = max(0.0, dist - (r - d.dbar * d.dt)) + d.e
        g = rng.standard_normal((40, 2))
        P = d.ybar + g / np.linalg.norm(g, axis=1, keepdims=True) * (
            R * np.sqrt(rng.random(40)))[:, None]
        worst = min(float(barrier_sharp(z, pred, p, sc)) - Delta_r(z, pred, sc, p).value
                    for p in P)
        lv = d.b - betas[m.verdict[:, j] == 1.0]
        assert np.all(worst >= lv - 1e-9), (j, worst, lv)


def test_tight_radii_are_conservative(observed_step):
    """Fewer certificates per step (each column takes a larger ball): never more cells."""
    from pcbfopt.analysis.claim_maps import claim_map

    sc, z, pred, x, t = observed_step
    d, dist = _tight_setup(sc, z, pred, x, t)
    rhos = np.linspace(0.05, dist + 0.3, 9)
    betas = np.geomspace(0.05, d.b, 7)
    full = claim_map(z, pred, sc, x, t, claim="tight", grid=MapGrid(betas=betas, rhos=rhos))
    few = claim_map(z, pred, sc, x, t, claim="tight", grid=MapGrid(betas=betas, rhos=rhos),
                    options=ClaimOptions(tight_radii=2))
    assert np.all(few.verdict <= full.verdict)
    assert np.all(few.margins["tight"][np.isfinite(few.margins["tight"])]
                  <= full.margins["tight"][np.isfinite(few.margins["tight"])] + 1e-12)


def test_paper_and_sound_panels_are_the_certified_maps(observed_step):
    from pcbfopt.analysis.claim_maps import claims_map

    sc, z, pred, x, t = observed_step
    betas, rhos = np.geomspace(0.5, 500.0, 5), np.linspace(0.05, 2.0, 4)
    ms = claims_map(z, pred, sc, x, t, claims=("paper", "sound"),
                    grid=MapGrid(betas=betas, rhos=rhos))
    for claim in ("paper", "sound"):
        ref = feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                              mode=claim, privacy="certified")
        np.testing.assert_array_equal(ms[claim].program, ref.program)
        assert ms[claim].meta["claim"] == claim


def test_sampled_cells_agree_with_solve_sampled_and_verify_step(observed_step):
    """A sampled cell is solve_sampled at that cell's level and ϱ with the cell's own seed; its u
    verified again by verify_step with fresh draws gives the same verdict where p_lo is clear of
    the threshold."""
    from pcbfopt.analysis.claim_maps import claim_map, sampled_cell
    from pcbfopt.pcbf.sampled import verify_step

    sc, z, pred, x, t = observed_step
    d, dist = _tight_setup(sc, z, pred, x, t)
    sc = sc.with_(privacy={"samples": 60, "verify_draws": 300, "rounds": 1})
    betas = np.array([0.02, d.b])  # level b − 0.02 (hard) and 0 (trivial)
    rhos = np.array([0.02, 1.0])  # envelope radius ϱ − d̄Δt = 0.01 and 0.99
    m = claim_map(z, pred, sc, x, t, claim="sampled", grid=MapGrid(betas=betas, rhos=rhos),
                  options=ClaimOptions(seed=5))
    assert m.verdict[1].tolist() == [1.0, 1.0]  # level 0: any u keeps b(z') ≥ 0
    for i in range(2):
        for j in range(2):
            rng = np.random.default_rng(np.random.SeedSequence([5, 0, i, j]))
            sol, ver = sampled_cell(z, pred, sc, x, t, rng, level=float(d.b - betas[i]),
                                    rho_next=float(rhos[j]))
            assert float(ver.verified) == m.verdict[i, j]
            if sol.u is None:
                continue
            assert np.linalg.norm(x + sc.dt * sol.u - d.xq) <= rhos[j] - d.dbar * d.dt + 1e-6
            v2 = verify_step(z, pred, sc, x=x, t=t, u=sol.u, rng=np.random.default_rng(99),
                             M=400, level=float(d.b - betas[i]))
            if abs(ver.p_hat - (1 - ver.delta_f)) > 0.03:
                assert v2.verified == ver.verified


def test_claims_figure_has_four_panels_saying_what_they_certify(observed_step, tmp_path):
    from pcbfopt.analysis.claim_maps import (
        CERTIFIES,
        CLAIMS,
        claims_figure,
        claims_map,
        plot_claims,
    )

    sc, z, pred, x, t = observed_step
    betas, rhos = np.geomspace(0.05, 30.0, 4), np.linspace(0.05, 2.0, 3)
    sc = sc.with_(privacy={"samples": 40, "verify_draws": 250, "rounds": 1})
    ms = claims_map(z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rhos),
                    options=ClaimOptions(sampled_grid=(2, 2), tight_radii=3))
    assert list(ms) == list(CLAIMS)
    assert ms["sampled"].verdict.shape == (2, 2) and ms["sampled"].meta["reduced"]["grid"] == [2, 2]
    fig = claims_figure(ms)
    panels = [a for a in fig.axes if a.get_title()]
    assert [a.get_title().split("\n")[0] for a in panels] == list(CLAIMS)
    for a, claim in zip(panels, CLAIMS, strict=True):
        assert CERTIFIES[claim] in " ".join(a.get_title().split())  # wrapped over lines
    assert "coarser: 2×2 grid" in panels[3].get_title()
    p = plot_claims(ms, tmp_path / "claims.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_map_claims_parses_and_writes(tmp_path, observed_step, capsys):
    from pcbfopt.cli import build_parser, main

    sc, z, pred, x, t = observed_step
    (tmp_path / "s.toml").write_text(sc.to_toml())
    z.save(tmp_path / "z.npz")
    base = ["map", "--scenario", str(tmp_path / "s.toml"), "--belief", str(tmp_path / "z.npz"),
            "--state", *map(str, x), "--time", str(t), "--betas", "0.05", "30", "4",
            "--rhos", "0.05", "2", "3", "--jobs", "1", "--quiet"]
    a = build_parser().parse_args([*base, "--claims", "tight", "paper", "--tight-radii", "2"])
    assert a.claims == ["tight", "paper"] and a.tight_radii == 2 and a.sampled_grid == (5, 5)
    out = tmp_path / "out"
    assert main([*base, "--claims", "tight", "paper", "--out", str(out)]) == 0
    assert (out / "claims.png").stat().st_size > 1000
    for claim in ("tight", "paper"):
        f = FeasibilityMap.load_npz(out / claim / "map.npz")
        assert f.meta["claim"] == claim and f.verdict.shape == (4, 3)
    assert not (out / "sampled").exists()
    # without --claims a belief file gives only the scenario's map
    out2 = tmp_path / "out2"
    assert main([*base, "--out", str(out2)]) == 0
    assert (out2 / "map.npz").exists() and not (out2 / "claims.png").exists()
    capsys.readouterr()
    assert main([*base, "--claims", "none", "tight", "--out", str(out2)]) == 2
    assert "--claims" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args([*base, "--claims", "bogus"])
