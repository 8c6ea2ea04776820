"""The parameter objects: each refuses bad input naming its field, and each field reaches the
work it configures.

- :class:`~pcbfopt.analysis.MapGrid`, :class:`~pcbfopt.analysis.MapRun`,
  :class:`~pcbfopt.analysis.ClaimOptions` (the maps): a bad field raises ParameterError with the
  field's name, at construction; a map built through the grid has the grid's rows, columns and
  budget in every cell (against the analyser and the envelope family computed here), the run's
  folder and blocks are the ones asked for, the claims' options reach the tight and sampled maps.
- :class:`~pcbfopt.experiments.SimulationSettings`: a bad field raises at construction; a run
  with one setting is the run of the scenario with that value in its table (and not the run
  without it), and the settings without a table (μ, exact-KL draws, tolerances, time budget,
  proxy seed) show in the log or the summary.
- :class:`~pcbfopt.program.StepDeadline`: a bad field raises at construction; its seconds and
  fallback act as the scenario's [solver] time_budget and budget_fallback, its previous Solution
  is the fallback "previous".
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_step import make_step

from pcbfopt.analysis import ClaimOptions, MapGrid, MapRun
from pcbfopt.analysis.claim_maps import claim_map, claims_map
from pcbfopt.analysis.feasibility import analyse
from pcbfopt.analysis.maps import envelope_values, feasibility_map, trajectory_map
from pcbfopt.errors import ParameterError
from pcbfopt.experiments import SimulationSettings
from pcbfopt.experiments.simulate import robust_observer, simulate
from pcbfopt.params import Envelope
from pcbfopt.program import StepDeadline
from pcbfopt.program.solution import Outcome
from pcbfopt.program.solve import solve_step
from pcbfopt.scenario import Scenario

B, R = [1.0, 5.0, 50.0], [0.05, 0.5, 1.5]


# =========================================================================== the maps
@pytest.mark.parametrize(
    ("kw", "field"),
    [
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
    ],
)
def test_map_grid_refuses_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        MapGrid(**kw)
    assert e.value.field == field


@pytest.mark.parametrize(
    ("kw", "field"),
    [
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
    ],
)
def test_map_run_refuses_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        MapRun(**kw)
    assert e.value.field == field


@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"centre": "middle"}, "centre"),
        ({"cert_tol": 0.0}, "cert_tol"),
        ({"cert_tol": math.nan}, "cert_tol"),
        ({"cert_tol": True}, "cert_tol"),
        ({"tight_radii": 0}, "tight_radii"),
        ({"delta_r": "y1"}, "delta_r"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"sampled_grid": (2,)}, "sampled_grid"),
        ({"sampled_grid": (2, 0)}, "sampled_grid"),
        ({"sampled_every": 0}, "sampled_every"),
        ({"tight_every": 1.5}, "tight_every"),
    ],
)
def test_claim_options_refuse_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        ClaimOptions(**kw)
    assert e.value.field == field


def test_the_map_functions_take_only_the_objects():
    sc, z, pred, x, t = make_step(2)
    with pytest.raises(ParameterError, match="grid"):
        feasibility_map(z, pred, sc, x, t, grid={"betas": B, "rhos": R})
    with pytest.raises(ParameterError, match="run"):
        feasibility_map(z, pred, sc, x, t, grid=MapGrid(betas=B, rhos=R), run={"n_jobs": 2})
    with pytest.raises(ParameterError, match="options"):
        claim_map(
            z, pred, sc, x, t, claim="tight", grid=MapGrid(betas=B, rhos=R), options={"seed": 1}
        )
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
        m = feasibility_map(
            z,
            pred,
            sc,
            x,
            t,
            grid=MapGrid(betas=betas, rhos=rhos, budget=budget),
            privacy="certified",
        )
        assert m.row_axis == "beta" and m.meta["budget"] == (budget or "beta")
        np.testing.assert_array_equal(m.rows, betas)
        np.testing.assert_array_equal(m.values, rhos)
        for i, j in ((0, 3), (2, 1), (4, 3), (3, 2)):
            rep = analyse(
                z,
                pred,
                sc,
                x,
                t,
                beta=float(betas[i]),
                rho_next=float(rhos[j]),
                budget=budget or "beta",
                privacy="certified",
            )
            assert m.verdict[i, j] == float(rep.feasible), (budget, i, j)
    alphas = np.array([0.0, 0.4, 0.9])
    m = feasibility_map(z, pred, sc, x, t, grid=MapGrid(alphas=alphas, rhos=rhos))
    assert m.row_axis == "alpha"
    for i in range(3):
        for j in (0, 3):
            rep = analyse(
                z, pred, sc, x, t, alpha=float(alphas[i]), rho_next=float(rhos[j]), budget="alpha"
            )
            assert m.verdict[i, j] == float(rep.feasible)
    # the envelope family's columns: the map over the ϱ(t_{k+1}) they give
    env = sc.envelope
    for axis, vals in (("rho0", [0.0, 0.3, 0.8]), ("exponent", [0.5, 1.0, 3.0])):
        field = {"rho0": "rho0s", "exponent": "exponents"}[axis]
        m = feasibility_map(
            z, pred, sc, x, t, grid=MapGrid(betas=betas, **{field: vals}), privacy="certified"
        )
        assert m.axis == axis
        rho = [
            float(
                (
                    Envelope(env.r_star, env.t_star, env.kind, v, env.exponent)
                    if axis == "rho0"
                    else Envelope(env.r_star, env.t_star, "power", env.rho0, v)
                )(t + sc.dt)
            )
            for v in vals
        ]
        np.testing.assert_allclose(envelope_values(sc, axis, np.array(vals), t + sc.dt), rho)
        ref = feasibility_map(
            z, pred, sc, x, t, grid=MapGrid(betas=betas, rhos=rho), privacy="certified"
        )
        np.testing.assert_array_equal(m.verdict, ref.verdict)


def test_the_run_is_the_one_asked_for(tmp_path, capsys):
    sc, z, pred, x, t = make_step(4)
    grid = MapGrid(betas=np.geomspace(0.5, 500.0, 7), rhos=[0.1, 1.0])
    ref = feasibility_map(z, pred, sc, x, t, grid=grid, privacy="certified")
    m = feasibility_map(
        z,
        pred,
        sc,
        x,
        t,
        grid=grid,
        privacy="certified",
        run=MapRun(out=tmp_path / "one", block_rows=3, progress=True),
    )
    np.testing.assert_array_equal(m.verdict, ref.verdict)
    assert sorted(p.name for p in (tmp_path / "one").glob("block_*.npz")) == [
        "block_00000.npz",
        "block_00001.npz",
        "block_00002.npz",
    ]  # 7 rows, 3 a block
    assert (tmp_path / "one" / "map.npz").exists()
    assert "map blocks" in capsys.readouterr().err  # the bar
    states = [(z, pred, x, t)] * 5
    tm = trajectory_map(
        states,
        sc,
        grid=grid,
        privacy="certified",
        run=MapRun(out=str(tmp_path / "traj"), block_states=2),
    )
    assert len(list((tmp_path / "traj").glob("block_*.npz"))) == 3  # 5 states, 2 a block
    np.testing.assert_array_equal(tm.verdict, ref.verdict)
    assert capsys.readouterr().err == ""  # progress False: no bar


def test_claim_options_reach_the_tight_and_sampled_maps(tmp_path):
    sc, z, pred, x, t = make_step(5)
    grid = MapGrid(betas=[0.5, 2.0], rhos=[0.2, 1.0])
    o = ClaimOptions(centre="nominal", cert_tol=2e-3, tight_radii=1, delta_r="ball")
    m = claim_map(z, pred, sc, x, t, claim="tight", grid=grid, options=o)
    assert {k: m.meta[k] for k in ("centre", "cert_tol", "tight_radii", "delta_r")} == {
        "centre": "nominal",
        "cert_tol": 2e-3,
        "tight_radii": 1,
        "delta_r": "ball",
    }
    assert (
        claim_map(
            z, pred, sc, x, t, claim="tight", grid=grid, options=ClaimOptions(tight_radii=1)
        ).meta["centre"]
        == sc.privacy.centre
    )
    # the sampled cells' draws are the scenario's; the map's meta says which
    sc = sc.with_(privacy={"samples": 20, "verify_draws": 250, "rounds": 1})
    s = ClaimOptions(seed=7, sampled_grid=(1, 2))
    m = claim_map(z, pred, sc, x, t, claim="sampled", grid=grid, options=s)
    assert m.verdict.shape == (1, 2) and m.meta["reduced"] == {"grid": [1, 2]}
    assert (m.meta["seed"], m.meta["samples"], m.meta["verify_draws"], m.meta["rounds"]) == (
        7, 20, 250, 1)
    # every k-th step of a trajectory, per claim, in claims_map; one sub-folder a claim
    states = [(z, pred, x, t)] * 4
    ms = claims_map(
        None,
        None,
        sc,
        grid=grid,
        claims=("sound", "sampled"),
        states=states,
        options=ClaimOptions(sampled_every=3),
        run=MapRun(out=tmp_path),
    )
    assert ms["sound"].n_states == 4 and ms["sound"].meta["reduced"] == {}
    assert ms["sampled"].n_states == 2 and ms["sampled"].meta["reduced"] == {"every": 3}
    assert (tmp_path / "sound" / "map.npz").exists()
    assert len(list((tmp_path / "sampled").glob("block_*.npz"))) == 2  # one state a block


# =========================================================================== a run's settings
@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"controller": "teleport"}, "controller"),
        ({"observer": "psychic"}, "observer"),
        ({"observer_model": "oracle"}, "observer_model"),
        ({"privacy": "exact"}, "privacy"),
        ({"backend": ""}, "backend"),
        ({"backend": 3}, "backend"),
        ({"time_budget": 0.0}, "time_budget"),
        ({"time_budget": True}, "time_budget"),
        ({"disturbance": "gale"}, "disturbance"),
        ({"fallback": "pray"}, "fallback"),
        ({"mu": 1.5}, "mu"),
        ({"mu": "half"}, "mu"),
        ({"horizon": -1.0}, "horizon"),
        ({"horizon": math.inf}, "horizon"),
        ({"seed": -1}, "seed"),
        ({"seed": 1.5}, "seed"),
        ({"seed": True}, "seed"),
        ({"proxy_seed": -3}, "proxy_seed"),
        ({"proxy_seed": "x"}, "proxy_seed"),
        ({"exact_kl_every": -2}, "exact_kl_every"),
        ({"exact_kl_samples": 1}, "exact_kl_samples"),
        ({"tol_x": 0.0}, "tol_x"),
        ({"tol_r": -1.0}, "tol_r"),
        ({"tol_t": math.nan}, "tol_t"),
    ],
)
def test_simulation_settings_refuse_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        SimulationSettings(**kw)
    assert e.value.field == field


def test_simulate_takes_only_settings():
    sc = Scenario.default().with_(observer={"N": 30, "N0": 15})
    with pytest.raises(ParameterError, match="settings"):
        simulate(sc, {"controller": "track"})
    assert SimulationSettings(seed=np.int64(3)).seed == 3
    assert SimulationSettings(mu=1).mu == 1.0 and isinstance(SimulationSettings(mu=1).mu, float)
    s = SimulationSettings(controller="track")
    assert s.replace(seed=2) == SimulationSettings(controller="track", seed=2)
    with pytest.raises(ParameterError, match="seed"):
        s.replace(seed=-2)


_TIMING = ("wall_s", "solve_time_s", "time_used_s")


def _log_equal(a: dict, b: dict) -> bool:
    for c in a:
        if c in _TIMING:
            continue
        x, y = np.asarray(a[c]), np.asarray(b[c])
        if x.dtype == object or y.dtype == object:
            if list(x) != list(y):
                return False
        elif not np.array_equal(x, y, equal_nan=True):
            return False
    return True


#: Each field that overrides a table of the scenario: (field, value, the scenario with it).
_OVERRIDES = [
    ("controller", "track", lambda sc: sc.with_(simulate={"controller": "track"})),
    ("seed", 4, lambda sc: sc.with_(simulate={"seed": 4})),
    ("horizon", 0.2, lambda sc: sc.with_(simulate={"horizon": 0.2})),
    ("observer_model", "proxy", lambda sc: sc.with_(simulate={"observer_model": "proxy"})),
    ("exact_kl_every", 1, lambda sc: sc.with_(simulate={"exact_kl_every": 1})),
    ("disturbance", "none", lambda sc: sc.with_(agent={"disturbance": "none"})),
    ("privacy", "certified", lambda sc: sc.with_(privacy={"privacy": "certified"})),
    ("fallback", "max_mu", lambda sc: sc.with_(simulate={"fallback": "max_mu"})),
    ("backend", "daqp", lambda sc: sc.with_(solver={"backend": "daqp"})),
    ("observer", "robust", robust_observer),
]


@pytest.mark.parametrize(("field", "value", "table"), _OVERRIDES, ids=[f for f, *_ in _OVERRIDES])
def test_each_setting_reaches_the_run(field, value, table):
    """A run with one setting is the run of the scenario that has that value in its table, and
    not the run without it: a setting silently dropped fails here."""
    sc = Scenario.default().with_(
        observer={"N": 40, "N0": 20},
        privacy={"objective": "privacy", "alpha": 0.9},
        simulate={"horizon": 0.4, "exact_kl_every": 0},
    )
    if field == "backend":
        pytest.importorskip("daqp")
    if field == "fallback":  # the certified program is empty here: every step falls back
        sc = sc.with_(privacy={"privacy": "certified"})
    base = SimulationSettings(exact_kl_samples=50)
    ref = simulate(sc, base).log
    got = simulate(sc, base.replace(**{field: value})).log
    want = simulate(table(sc), base).log
    assert _log_equal(got, want)
    if field == "backend":  # the same answers: the backend is in the Solutions, not the log
        return
    assert not _log_equal(got, ref), f"{field} = {value!r} changed nothing"


def test_the_settings_without_a_table_reach_the_run():
    sc = Scenario.default().with_(observer={"N": 40, "N0": 20}, simulate={"horizon": 0.4})
    base = SimulationSettings(exact_kl_every=1)
    r = simulate(sc, base.replace(controller="obfuscate"))
    capped = simulate(sc, base.replace(controller="obfuscate", mu=0.05))
    assert np.all(capped.log["mu"][:-1] <= 0.05) and np.any(r.log["mu"][:-1] > 0.05)
    few = simulate(sc, base.replace(exact_kl_samples=20)).log
    many = simulate(sc, base.replace(exact_kl_samples=4000)).log
    assert np.nanmean(few["exact_kl_se"]) > np.nanmean(many["exact_kl_se"])
    assert simulate(sc, base.replace(tol_x=3.0)).summary["tol_x"] == 3.0
    b = simulate(sc, base.replace(time_budget=5.0)).log
    assert set(b["outcome"][:-1]) == {"complete"}
    assert np.all(b["time_used_s"][:-1] > 0)
    proxy = base.replace(controller="obfuscate", observer_model="proxy")
    p1 = simulate(sc, proxy.replace(proxy_seed=1)).log
    p2 = simulate(sc, proxy.replace(proxy_seed=2)).log
    assert not np.array_equal(p1["u0"][:-1], p2["u0"][:-1])


def test_the_monte_carlo_and_the_demo_pass_the_settings_on(monkeypatch, tmp_path):
    """run_mc, run_closed_loop_mc and run_demo hand their one SimulationSettings to every run,
    with only the fields they own (controller, seed, exact KL, …) set by them."""
    import pcbfopt.experiments.montecarlo as mc
    import pcbfopt.experiments.simulate as sim
    from pcbfopt.experiments.demo import run_demo

    real, seen = sim.simulate, []

    def spy(sc, settings=None, **kw):
        seen.append(settings)
        return real(sc, settings, **kw)

    monkeypatch.setattr(sim, "simulate", spy)
    sc = Scenario.default().with_(observer={"N": 30, "N0": 15})
    mc.run_mc(
        sc,
        mc.MC_EPISODE.replace(horizon=0.2, disturbance="none", mu=0.1),
        episodes=2,
        chunk=2,
        n_jobs=1,
        progress=False,
        controllers=("track", "obfuscate"),
    )
    assert [s.controller for s in seen] == ["track", "track", "obfuscate", "obfuscate"]
    assert [s.mu for s in seen] == [None, None, 0.1, 0.1]  # μ caps the obfuscating agent only
    assert all(
        (s.disturbance, s.horizon, s.observer, s.exact_kl_every) == ("none", 0.2, "paper", 0)
        for s in seen
    )
    assert seen[0].seed == seen[2].seed != seen[1].seed  # the episodes' seeds
    seen.clear()
    mc.run_closed_loop_mc(
        sc,
        mc.CLOSED_LOOP_EPISODE.replace(horizon=0.1, backend="clarabel"),
        episodes=1,
        chunk=1,
        n_jobs=1,
        progress=False,
        seed=2,
    )
    prog = seen[-1]
    assert (prog.controller, prog.privacy, prog.backend, prog.observer, prog.horizon) == (
        "program",
        "sampled",
        "clarabel",
        "robust",
        0.1,
    )
    assert all(s.observer == "robust" for s in seen[:-1])  # the start's run: the same observer
    seen.clear()
    run_demo(
        tmp_path,
        seeds=[3],
        progress=False,
        sc=sc,
        n_jobs=1,
        plots=False,
        print_table=False,
        agents=("track",),
        observers=("robust",),
        settings=SimulationSettings(horizon=0.2, exact_kl_every=0, disturbance="none"),
    )
    (s,) = seen
    assert (s.controller, s.observer, s.seed, s.horizon, s.exact_kl_every, s.disturbance) == (
        "track",
        "robust",
        3,
        0.2,
        0,
        "none",
    )


# =========================================================================== the step's deadline
@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"seconds": 0.0}, "seconds"),
        ({"seconds": -1.0}, "seconds"),
        ({"seconds": math.inf}, "seconds"),
        ({"seconds": True}, "seconds"),
        ({"seconds": "1"}, "seconds"),
        ({"fallback": "hope"}, "fallback"),
        ({"previous": np.zeros(2)}, "previous"),
    ],
)
def test_step_deadline_refuses_bad_fields(kw, field):
    with pytest.raises(ParameterError) as e:
        StepDeadline(**kw)
    assert e.value.field == field


def test_each_deadline_field_reaches_the_step():
    """A deadline's seconds and fallback are the scenario's [solver] time_budget and
    budget_fallback with the same values; its previous Solution is the fallback "previous"."""
    sc, z, pred, x, t = make_step(7)
    with pytest.raises(ParameterError, match="deadline"):
        solve_step(z, pred, sc, x, t, deadline=0.1)
    free = solve_step(z, pred, sc, x, t)
    assert free.outcome is Outcome.complete and free.time_budget_s is None and free.ok
    for fallback, outcome in (("track", Outcome.track), ("none", Outcome.none)):
        got = solve_step(z, pred, sc, x, t, deadline=StepDeadline(1e-9, fallback=fallback))
        want = solve_step(
            z, pred, sc.with_(solver={"time_budget": 1e-9, "budget_fallback": fallback}), x, t
        )
        assert got.outcome is want.outcome is outcome
        assert got.time_budget_s == want.time_budget_s == 1e-9
        assert (got.u is None and want.u is None) or np.array_equal(got.u, want.u)
    prev = solve_step(z, pred, sc, x, t, deadline=StepDeadline(1e-9, previous=free))
    assert prev.outcome is Outcome.previous and np.array_equal(prev.u, free.u)
    # the scenario's budget holds where the deadline gives none; its fallback too
    sc2 = sc.with_(solver={"time_budget": 1e-9, "budget_fallback": "none"})
    assert solve_step(z, pred, sc2, x, t, deadline=StepDeadline(previous=free)).outcome is (
        Outcome.none
    )


# =========================================================================== the benchmark's solves
@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"time_limit": 0.0}, "time_limit"),
        ({"time_limit": math.nan}, "time_limit"),
        ({"time_limit": True}, "time_limit"),
        ({"repeats": 0}, "repeats"),
        ({"repeats": 2.0}, "repeats"),
        ({"grace": -1.0}, "grace"),
        ({"grace": math.inf}, "grace"),
        ({"dense_limit": 0}, "dense_limit"),
        ({"dense_limit": "big"}, "dense_limit"),
    ],
)
def test_solve_limits_refuse_bad_fields(kw, field):
    from pcbfopt.bench import SolveLimits

    with pytest.raises(ParameterError) as e:
        SolveLimits(**kw)
    assert e.value.field == field


def test_solve_limits_reach_every_row(tmp_path):
    """Each limit reaches the worker's job (time limit, repeats, the worker's timeout) or the
    row's route (the dense limit): a limit silently dropped fails here."""
    from pcbfopt.bench import SolveLimits, runner
    from pcbfopt.bench.problems import load_sets
    from pcbfopt.program.cone import Program

    folder = tmp_path / "sets" / "tiny"
    folder.mkdir(parents=True)
    Program.from_qp(
        P=np.eye(2), q=np.array([-1.0, -1.0]), G=np.array([[1.0, 1.0]]), h=np.array([1.0])
    ).save(folder / "p0.npz")
    seen = []

    class Spy(runner.InProcessWorker):
        def run(self, job, timeout):
            seen.append((job["time_limit"], job["repeats"], timeout))
            return super().run(job, timeout)

    sets = load_sets(tmp_path / "sets")
    lim = SolveLimits(time_limit=0.5, repeats=2, grace=1.5)
    runner.run_benchmark(
        sets,
        tmp_path / "out",
        backends=["clarabel"],
        levels=("mid",),
        starts=("cold",),
        limits=lim,
        progress=False,
        worker=Spy(),
        log=None,
    )
    assert seen == [(0.5, 2, (2 + 1) * 0.5 + 1.5)]
    with pytest.raises(ParameterError, match="limits"):
        runner.run_benchmark(
            sets,
            tmp_path / "x",
            backends=["clarabel"],
            limits={"repeats": 1},
            progress=False,
            log=None,
        )
