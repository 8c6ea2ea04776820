"""The copies' tails (pcbf.jitter_tail, method.md §7.4): each piece against an independent
computation — the moments and the tail probabilities against Monte Carlo of the observer's own
jitter (``observer.filter._jitter``: its reflections, its draws beyond 2R), the fresh
particles' against draws from π, the compiled passes against the numpy reference, and the whole
bound against the observer's own update + resample."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom

from pcbfopt import _compiled
from pcbfopt.leakage.bounds import barrier, log_kernel_matrix
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import _jitter, predict, resample, step, update
from pcbfopt.pcbf.jitter_point import (
    E_pi_gamma,
    E_pi_power,
    E_pi_square,
    bound_from_sums,
    kernel_bounds,
    kind_kernels,
    moments_from_sums,
    term_ceilings,
)
from pcbfopt.pcbf.jitter_tail import (
    TAIL_GRID,
    TAIL_K,
    block_moments,
    copies_tail_deviation,
    fresh_table,
    tail_deviation,
    tail_levels,
    tail_table,
)
from pcbfopt.scenario import Scenario

NUMBA = _compiled.ENABLED
ROWS = {"joint": 3, "x": 0, "r": 1, "t": 2}  # log_kernel_matrix's rows


def _sc(jitter: float = 0.1, goal=(6.0, 4.0), N: int = 200, fresh: float = 0.0) -> Scenario:
    return Scenario.from_dict({
        "observer": {"N": N, "N0": N // 2, "resampling": "systematic", "jitter": jitter,
                     "fresh": fresh},
        "task": {"goal": list(goal)}})


def _particles(sc: Scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Particles where the map into Θ matters: at the rim of the ball (toward and away from
    x*), at r_min, at t_max, inside, and at the origin (draws beyond 2R land there)."""
    d = sc.domain
    x = np.array([[9.95, 0.0], [0.0, 9.9], [3.0, 2.0], [7.0, 5.5], [0.0, 0.0], [-9.9, 0.5]])
    r = np.array([d.r_min, 1.0, 1.4, d.r_min + 0.01, 1.9, 0.8])
    t = np.array([12.0, d.t_max, 9.0, 10.5, 6.0, d.t_min])
    return x, r, t


def _mc_kernels(sc: Scenario, x, r, t, S: int, seed: int) -> np.ndarray:
    """(4, S, m): the kernels f(θ') (rows as log_kernel_matrix) at S jitters of each particle by
    the observer's own _jitter."""
    rng = np.random.default_rng(seed)
    m = x.shape[0]
    X, Rr, T = np.repeat(x, S, axis=0), np.repeat(r, S), np.repeat(t, S)
    xj, rj, tj = _jitter(sc, X, Rr, T, rng)
    return np.exp(log_kernel_matrix(xj, rj, tj, sc)).reshape(4, m, S).transpose(0, 2, 1)


@pytest.mark.parametrize("jitter", [0.1, 1.0])
def test_block_moments_bound_monte_carlo(jitter):
    """E f(θ')^k ≤ the product of the blocks' bounds, for every k of the grid and every term,
    at the rim (the radial reflection), at r_min and t_max (the folds), and with jitter 1
    (draws beyond 2R go to the origin). Dropping what the draws that leave Θ are worth (H)
    fails at the rim, where the reflection brings them back toward x*."""
    sc = _sc(jitter, goal=(9.8, 0.0))
    x, r, t = _particles(sc)
    f = _mc_kernels(sc, x, r, t, 200_000, 1)
    lx, lr, lt = block_moments(x, r, t, sc)
    logs = {"x": lx, "r": lr, "t": lt, "joint": lx + lr + lt}
    for i, k in enumerate(TAIL_K):
        for nu, row in ROWS.items():
            fk = f[row] ** k
            mc, se = fk.mean(axis=0), fk.std(axis=0) / np.sqrt(fk.shape[0])
            assert np.all(np.exp(logs[nu][i]) >= mc - 5 * se - 1e-300), (nu, k, mc,
                                                                         np.exp(logs[nu][i]))


def test_kernel_bounds_x_row_within_the_old_and_above_monte_carlo():
    """The x row of f̃ (k = 1) and f̃₂ (k = 2) with what the leaving draws are worth: never above
    the old G + P[out], and far below it at a rim copy far from x* (the reason), yet above
    Monte Carlo."""
    from pcbfopt.observer.filter import prior_std
    from pcbfopt.pcbf.jitter_point import p_out_ball

    sc = _sc(0.1)
    x, r, t = _particles(sc)
    jk = kernel_bounds(x, r, t, sc)
    sx = sc.observer.jitter * prior_std(sc)[0]
    pout = p_out_ball(np.linalg.norm(x, axis=1) / sx, sc.domain.R / sx, 2)
    old = np.minimum(1.0, (jk.g1[0] + pout) * (1 + 1e-9))
    assert np.all(jk.f1[0] <= old * (1 + 1e-12))
    far_rim = 5  # (-9.9, 0.5): P[out] ≈ 0.4, 16 from x*
    assert pout[far_rim] > 0.3 and jk.f1[0, far_rim] < 1e-9
    f = _mc_kernels(sc, x, r, t, 100_000, 2)
    for fk, bound in ((f[0], jk.f1[0]), (f[0] ** 2, jk.f2[0])):
        assert np.all(bound >= fk.mean(axis=0) - 5 * fk.std(axis=0) / np.sqrt(fk.shape[0]))


@pytest.mark.parametrize("jitter", [0.1, 1.0])
def test_tail_table_bounds_the_frequency_of_large_kernels(jitter):
    """P[f(θ') > e^{−g}] ≤ the table, for every g and term, against the observer's jitter; where
    the table is small it is still above the frequency (checked where MC can see it)."""
    sc = _sc(jitter, goal=(9.8, 0.0))
    x, r, t = _particles(sc)
    S = 200_000
    f = _mc_kernels(sc, x, r, t, S, 3)
    tab = tail_table(x, r, t, sc, "sound")  # rows joint, x, r, t
    assert np.all(tab[:, 0] == 0.0) and np.all((tab >= 0) & (tab <= 1))
    for i, nu in enumerate(("joint", "x", "r", "t")):
        for g in range(1, TAIL_GRID):
            freq = (f[ROWS[nu]] > np.exp(-g)).mean(axis=0)
            assert np.all(tab[i, g] >= freq - 5 * np.sqrt(freq * (1 - freq) / S) - 1e-12), (
                nu, g, freq, tab[i, g])
    # not vacuous: somewhere the table is well below 1 where the frequency is positive
    assert np.any((tab[0] < 0.5) & (tab[0] > 0))


def test_fresh_table_and_powers_against_draws_from_the_prior():
    sc = _sc(0.1)
    rng = np.random.default_rng(4)
    x, r, t = sc.domain.sample(rng, 400_000)
    f = np.exp(log_kernel_matrix(x, r, t, sc))
    for nu, row in ROWS.items():
        assert E_pi_power(nu, sc, 1.0) == pytest.approx(E_pi_gamma(nu, sc), rel=1e-9)
        assert E_pi_power(nu, sc, 2.0) == E_pi_square(nu, sc)
        for k in (3.0, 8.0):
            mc = (f[row] ** k).mean()
            se = (f[row] ** k).std() / np.sqrt(f.shape[1])
            assert E_pi_power(nu, sc, k) == pytest.approx(mc, abs=5 * se + 1e-12)
    pf = fresh_table(sc, "sound")
    for i, nu in enumerate(("joint", "x", "r", "t")):
        for g in range(1, TAIL_GRID):
            assert pf[i, g] >= (f[ROWS[nu]] > np.exp(-g)).mean() - 1e-3


@pytest.mark.skipif(not NUMBA, reason="numba not installed")
def test_compiled_tail_passes_agree_with_numpy():
    from pcbfopt._compiled import sampled as nbk

    sc = _sc(0.3)
    rng = np.random.default_rng(5)
    x, r, t = sc.domain.sample(rng, 300)
    for kind in ("sound", "joint", "paper"):
        a = tail_table(x, r, t, sc, kind)
        b = tail_table(x, r, t, sc, kind, nbk)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-300)
    tab = tail_table(x, r, t, sc, "sound")
    T = 20
    counts = rng.multinomial(300, np.full(300, 1 / 300), size=T).astype(float)
    F = rng.integers(0, 5, T).astype(float)
    pf = fresh_table(sc, "sound")
    for eta in (1e-9, 1e-4, 0.05):
        want = tail_levels(counts, F, tab, pf, eta)
        src = np.zeros((T, 300), dtype=np.int64)
        cnt = np.zeros((T, 300), dtype=np.int64)
        ns = np.zeros(T, dtype=np.int64)
        for i in range(T):
            nz = np.flatnonzero(counts[i])
            src[i, : nz.size], cnt[i, : nz.size], ns[i] = nz, counts[i, nz], nz.size
        got = np.empty((T, 4), dtype=np.int64)
        nbk.tail_levels(src, cnt, ns, np.arange(300), tab, pf, F, np.ones((T, 4), bool), eta,
                        got)
        np.testing.assert_array_equal(got, want)
        assert np.all(want >= 0) and np.all(want < TAIL_GRID)


def test_tail_levels_is_the_largest_qualifying_level_by_a_direct_loop():
    sc = _sc(0.1)
    rng = np.random.default_rng(6)
    x, r, t = sc.domain.sample(rng, 50)
    tab = tail_table(x, r, t, sc, "sound")
    counts = rng.integers(0, 4, (6, 50)).astype(float)
    F = np.array([0, 1, 0, 2, 0, 0], dtype=float)
    pf = fresh_table(sc, "sound")
    eta = 1e-5
    got = tail_levels(counts, F, tab, pf, eta)
    for i in range(6):
        for j in range(4):
            ok = [sum(counts[i, q] * tab[j, g, q] for q in range(50)) + F[i] * pf[j, g] <= eta
                  for g in range(TAIL_GRID)]
            want = next((g - 1 for g in range(TAIL_GRID) if not ok[g]), TAIL_GRID - 1)
            assert got[i, j] == want


def test_tail_deviation_is_bennett_of_the_truncated_terms():
    """t = τ · bennett_t(V/τ², ℓ): P[Σ(Y − EY) ≥ t] = e^{−ℓ} by Bennett for range τ, i.e.
    (V/τ²) h(tτ/V) = ℓ at the returned t (checked in closed form), and t grows with τ."""
    V = np.array([[1e-12, 1e-6, 1e-2]])
    eta = 1e-6
    ell = np.log(1 / eta)
    prev = None
    for g in (20, 12, 6, 0):
        tt = tail_deviation(np.full((1, 3), g), V, eta)
        tau = np.exp(-g)
        u = tt * tau / V
        val = (V / tau**2) * ((1 + u) * np.log1p(u) - u)
        np.testing.assert_allclose(val, ell, rtol=1e-9)
        if prev is not None:
            assert np.all(tt >= prev)
        prev = tt


@pytest.fixture(scope="module")
def far():
    """A belief after 40 steps along the reference, N = 1000, the robust observer without fresh
    particles: most copies far from θ* (b(z') 10–12 nats where the resampling triggers)."""
    sc = _sc(0.1, N=1000)
    rng = np.random.default_rng(0)
    x = np.array(sc.agent.x0, dtype=float)
    z = Belief.initial(sc, x, rng)
    t = 0.0
    sd = np.sqrt(np.diag(sc.observer.Delta))
    for _ in range(40):
        xn = sc.reference(t + sc.dt)
        z = step(z, xn + sd * rng.standard_normal(sc.n), sc, rng)
        x, t = xn, t + sc.dt
    return sc, z, predict(z, sc, rng), x, t


def _one_y(sc, z, pred, x, S, eta, level):
    """At one y where the resampling triggers (the first of a pilot's): S seeds' bounded
    values (the numpy engine) and the observer's z♯(y)."""
    from pcbfopt.pcbf.sampled import _Cloud, _whole_steps, draw_steps

    u = (sc.reference(2.6) - x) / sc.dt
    pilot = draw_steps(z, pred, sc, x, 2.5, u, 50, np.random.default_rng(5))
    y = pilot.y[np.flatnonzero(pilot.resampled)[0]]
    zs = update(z, pred, y, sc)
    seeds = np.arange(1, S + 1, dtype=np.int64)
    cl = _Cloud(z, pred, sc, "sound", "numpy")
    _, bnd, res, bounded, _ = _whole_steps(cl, np.repeat(y[None], S, axis=0), seeds, False,
                                           level, eta)
    return y, zs, seeds, bnd, res, bounded


def test_whole_bound_with_tails_holds_against_the_observer(far):
    """One y, 1500 seeds of the observer's own update + resample: with the tails the bound at
    η = 0.01 is more than a nat above the mean-and-variance bound (it is what decides these
    draws), and the real b(z') is below it for at most a fraction η of the seeds. Taking every
    τ as if no copy could exceed it (no union term) puts the bound near the mean's ceiling,
    above many real values, and fails here."""
    sc, z, pred, x, t = far
    S, eta = 1500, 0.01
    y, zs, seeds, bnd0, res, b0 = _one_y(sc, z, pred, x, S, eta, -1e300)  # mean and variance
    assert res.all() and b0.all()
    level = float(np.median(bnd0)) + 1.0
    _, _, _, bnd, _, bounded = _one_y(sc, z, pred, x, S, eta, level)
    assert bounded.mean() > 0.9  # the tails decide them
    assert np.median(bnd[bounded] - bnd0[bounded]) > 1.0
    real = np.array([barrier(resample(zs, sc, np.random.default_rng(int(s)), y=y), sc)
                     for s in seeds])
    assert np.count_nonzero(real[bounded] < bnd[bounded]) <= binom.ppf(0.999, S, eta)


def test_tail_bound_at_small_eta_below_every_real_value(far):
    """η = 10⁻⁶ (the check's): above the bound without tails, and no seed of the observer's own
    resample falls below it."""
    sc, z, pred, x, t = far
    S = 300
    _, _, _, bnd0, _, _ = _one_y(sc, z, pred, x, S, 1e-6, -1e300)
    level = float(np.median(bnd0)) + 0.2
    y, zs, seeds, bnd, _, bounded = _one_y(sc, z, pred, x, S, 1e-6, level)
    assert bounded.mean() > 0.5
    real = np.array([barrier(resample(zs, sc, np.random.default_rng(int(s)), y=y), sc)
                     for s in seeds[bounded]])
    assert np.all(real >= bnd[bounded])


def test_terms_that_cannot_reach_the_level_are_not_computed(far):
    """term_ceilings: a term is used iff its mean alone (t = 0) reaches the level, i.e. iff
    the bound with a zero deviation does; elsewhere t_alt = +inf (step 2's t stays)."""
    sc, z, pred, x, t = far
    kk = kind_kernels(kernel_bounds(z.x, z.r, z.t, sc), "sound")
    C = np.random.default_rng(9).multinomial(z.N, z.w, size=5).astype(float)
    F = np.zeros(5)
    sums = C @ kk
    M, V = moments_from_sums(sums, F, sc, "sound")
    level = float(np.median(bound_from_sums(sums, F, z.N, sc, "sound", 1e-6))) + 0.5
    use = term_ceilings(M, z.N, sc, "sound", level)
    assert use.any() and not use.all()
    for j in range(4):
        zero = np.full((5, 4), np.inf)
        zero[:, j] = 0.0
        only = bound_from_sums(sums, F, z.N, sc, "sound", 1e-6, zero)
        assert np.all((only >= level) | ~use[:, j])
    t_alt = copies_tail_deviation(z, sc, "sound", 1e-6, V, F, use, counts=C)
    assert np.all(np.isinf(t_alt[~use])) and np.all(np.isfinite(t_alt[use]))
    # the compiled ancestors give the same t
    if NUMBA:
        from pcbfopt._compiled import sampled as nbk

        src = np.zeros((5, z.N), dtype=np.int64)
        cnt = np.zeros((5, z.N), dtype=np.int64)
        ns = np.zeros(5, dtype=np.int64)
        for i in range(5):
            nz = np.flatnonzero(C[i])
            src[i, : nz.size], cnt[i, : nz.size], ns[i] = nz, C[i, nz], nz.size
        got = copies_tail_deviation(z, sc, "sound", 1e-6, V, F, use, ancestors=(src, cnt, ns),
                                    nbk=nbk)
        np.testing.assert_allclose(got, t_alt, rtol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_out_moment_bounds_the_integral_over_the_jitter_length(n):
    """H_k ≥ E[h(‖ε‖)^k], h(ρ) = e^{−(D − σρ)₊²/(4s²)}, by quadrature over the χ_n density of
    ‖ε‖ (an independent computation), for distances from 0 to far and jitter small and large;
    and it is not vacuous (within a factor e^{3} of the integral somewhere far)."""
    from scipy.integrate import quad
    from scipy.stats import chi

    from pcbfopt.pcbf.jitter_point import out_log_moment

    s = 1.0
    close = False
    for sigma in (0.3, 0.5, 2.0):
        for D in (0.0, 1.0, 3.0, 6.0, 10.0):
            for k in TAIL_K:
                def f(rho, D=D, sigma=sigma, k=k):
                    return np.exp(-k * max(D - sigma * rho, 0.0) ** 2 / (4 * s * s)
                                  ) * chi.pdf(rho, n)
                exact = quad(f, 0.0, np.inf, limit=200, epsabs=0.0, epsrel=1e-10)[0]
                bound = float(np.exp(out_log_moment(np.array([D]), sigma, s, n, k))[0])
                assert bound >= exact * (1 - 1e-7), (sigma, D, k, bound, exact)
                close |= D >= 6.0 and bound <= exact * np.exp(3.0)
    assert close


# --------------------------------------------------------------------------- the box bound's tails
def test_box_tail_levels_cover_every_count_vector_of_the_box():
    """Brute force over every integer count vector of small boxes (floors ≤ c ≤ floors + extra,
    Σ (c − floors) ≤ units): at the level g the box pass returns each vector's tail sum is
    ≤ η₁ (valid for all counts the cell allows), and g is the largest at which the box's most
    (floors + extra) qualifies (a direct loop)."""
    import itertools

    from pcbfopt.pcbf.jitter_point import _box_tail_levels_numpy

    sc = _sc(0.1)
    rng = np.random.default_rng(11)
    x, r, t = sc.domain.sample(rng, 6)
    x[:2] = sc.task.x + 0.5 * rng.standard_normal((2, 2))  # two near x*, tails that matter
    tab = tail_table(x, r, t, sc, "sound")
    pf = fresh_table(sc, "sound")
    floors = rng.integers(0, 3, (4, 6)).astype(float)
    extra = rng.integers(0, 2, (4, 6)).astype(float)
    units = np.array([1.0, 2.0, 0.0, 3.0])
    nf = np.array([0.0, 1.0, 0.0, 2.0])
    use = np.ones((4, 4), dtype=bool)
    for eta in (1e-6, 1e-3, 0.1):
        g = _box_tail_levels_numpy(floors, extra, nf, tab, pf, use, eta)
        for k in range(4):
            vecs = [floors[k] + np.array(add)
                    for add in itertools.product(*[range(int(e) + 1) for e in extra[k]])
                    if sum(add) <= units[k]]
            for c in range(4):
                most = (floors[k] + extra[k]) @ tab[c].T + nf[k] * pf[c]
                want = next((gg - 1 for gg in range(TAIL_GRID) if most[gg] > eta),
                            TAIL_GRID - 1)
                assert g[c, k] == want
                for v in vecs:
                    assert v @ tab[c, g[c, k]] + nf[k] * pf[c, g[c, k]] <= eta
    assert np.any(g > 0)


@pytest.mark.skipif(not NUMBA, reason="numba not installed")
def test_box_tail_levels_compiled_agrees():
    from pcbfopt._compiled import cells
    from pcbfopt.pcbf.jitter_point import _box_tail_levels_numpy

    sc = _sc(0.3)
    rng = np.random.default_rng(12)
    x, r, t = sc.domain.sample(rng, 200)
    tab = tail_table(x, r, t, sc, "sound")
    pf = fresh_table(sc, "sound")
    floors = rng.integers(0, 4, (30, 200)).astype(float)
    extra = rng.integers(0, 2, (30, 200)).astype(float)
    nf = rng.integers(0, 3, 30).astype(float)
    use = rng.random((4, 30)) < 0.7
    V = rng.random((4, 30)) * 10.0 ** rng.integers(-12, 1, (4, 30))
    for eta in (1e-8, 1e-3):
        want = _box_tail_levels_numpy(floors, extra, nf, tab, pf, use, eta)
        got = np.empty((4, 30), dtype=np.int64)
        t = np.empty((4, 30))
        cells.box_tail_levels(floors, extra, nf, tab, np.arange(4), pf, use, V, eta,
                              np.log(1 / eta), got, t)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_allclose(t, np.where(use, tail_deviation(want, V, eta), np.inf),
                                   rtol=1e-10)


@pytest.fixture(scope="module")
def private_states():
    """The privacy agent's tight closed loop against the robust observer (N = 1000, as the
    realtime benchmark): its beliefs at steps 16–28, where tight's balls have their jittered
    bound near the level."""
    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = Scenario.from_dict({"observer": {"N": 1000, "N0": 500, "resampling": "systematic",
                                          "jitter": 0.1}, "privacy": {"objective": "privacy"}})
    times = tuple(round(k * sc.dt, 10) for k in range(16, 29, 2))
    res = simulate(sc, SimulationSettings(controller="program", privacy="tight", seed=0,
                                          horizon=29 * sc.dt, exact_kl_every=0),
                   snapshot_times=times)
    log = res.log
    out = []
    for t, z in res.snapshots:
        k = int(round(t / sc.dt))
        x = np.array([log["x0"][k], log["x1"][k]])
        out.append((z, predict(z, sc, np.random.default_rng(0)), x, t))
    return sc, out


def test_box_bound_with_tails_holds_against_the_observer(private_states):
    """The box bound over tight's ball (every y of it, every offset U) with the tails
    (``resampling_bound(…, target=…)``, a target above the bound without them) at δ₂: never
    below it without them, above it on some of the states, and the observer's own resample at
    the worst cell's centre falls below it for at most a fraction δ₂ of 600 seeds."""
    from pcbfopt.pcbf.jitter_ball import resampling_bound
    from pcbfopt.program.builder import step_data

    sc, states = private_states
    d2 = sc.privacy.delta2
    gains = []
    for z, pred, x, t in states:
        d = step_data(z, pred, sc, x, t, privacy="tight")
        tb, level = d.tight, d.tight_level()
        if tb is None or tb.radius is None:
            continue
        ball = (tb.centre, tb.radius + tb.e)
        plain = resampling_bound(z, pred, sc, ball, d2)
        if not np.isfinite(plain.value):
            continue
        tails = resampling_bound(z, pred, sc, ball, d2, target=max(level, plain.value + 0.3))
        assert tails.value >= plain.value - 1e-12
        gains.append(tails.value - plain.value)
        if tails.value - plain.value > 0.05 and len(gains) <= 3:
            y = tails.y_low
            zs = update(z, pred, y, sc)
            real = np.array([barrier(resample(zs, sc, np.random.default_rng(s), y=y), sc)
                             for s in range(1, 601)])
            assert np.count_nonzero(real < tails.value) <= binom.ppf(0.999, 600, d2)
    assert max(gains) > 0.05, gains


def test_a_deadline_too_near_for_the_table_goes_without_the_tails(private_states):
    """Under a deadline a term's tail table (not interruptible) is built only when it fits: with
    the deadline already passed the cells' values are those without the tails, with time
    enough they are at least those."""
    import time

    from pcbfopt.pcbf.jitter_ball import _JitterCells
    from pcbfopt.pcbf.resampling import delta_less_fp_slack
    from pcbfopt.program.builder import step_data

    sc, states = private_states
    z, pred, x, t = states[len(states) // 2]
    d = step_data(z, pred, sc, x, t, privacy="tight")
    c, R = d.tight_centre(), 0.6
    dd = delta_less_fp_slack(sc, z.N, sc.privacy.delta2)
    lo, hi = np.full((16, 2), -R), np.full((16, 2), R)
    lo[:, 0] = np.linspace(-R, R, 17)[:-1]
    hi[:, 0] = np.linspace(-R, R, 17)[1:]
    plain = _JitterCells(z, pred, sc, c, R, "sound", dd).values(lo, hi)[0]
    finite = np.isfinite(plain)
    assert finite.any()
    level = float(np.max(plain[finite])) + 0.3
    late = _JitterCells(z, pred, sc, c, R, "sound", dd, level=level,
                        deadline=time.perf_counter() - 1.0).values(lo, hi)[0]
    np.testing.assert_array_equal(late, plain)
    early = _JitterCells(z, pred, sc, c, R, "sound", dd, level=level,
                         deadline=time.perf_counter() + 60.0).values(lo, hi)[0]
    assert np.all(early[finite] >= plain[finite] - 1e-12)
