"""b♯(y0) and ∇b♯(y0) from the certificates' one pass (method.md §4, §5).

``certificates(..., sharp=True)`` returns ``b_sharp`` and ``grad_b_sharp`` from the same pass
over the particles as every other certificate (numba: :func:`pcbfopt._compiled.cloud.cloud_pass`
with its gradient sums; numpy: :func:`pcbfopt.pcbf.fused._stats_numpy`), and the step builder
uses them instead of two more passes. Checked here against computations that share none of that
code: the observer's own update and leakage's bounds for b♯, a per-term sum over the updated
weights for the gradient (and the library's ``barrier_sharp`` / ``barrier_sharp_gradient``),
central differences, and the whole ``solve_step`` against the unfused path.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcbfopt import _compiled
from pcbfopt.errors import ParameterError
from pcbfopt.leakage import bounds as leakage
from pcbfopt.observer.belief import Belief
from pcbfopt.observer.filter import predict, step, update
from pcbfopt.pcbf import fused, sharp
from pcbfopt.pcbf.step import certificates
from pcbfopt.program import builder
from pcbfopt.program.fast_path import StepQP
from pcbfopt.program.solve import solve_step
from pcbfopt.scenario import Scenario

TERMS = ("joint", "x", "r", "t")  # the sound bound's tie order


def _scenario(n: int, filt: str, N: int, **privacy) -> Scenario:
    return Scenario.default().with_(
        domain={"n": n},
        agent={"x0": [-4.0, -3.0] + [0.5] * (n - 2)},
        task={"goal": [6.0, 4.0] + [1.0] * (n - 2)},
        observer={"N": N, "N0": N // 2, "obs_std": 0.3, "filter": filt},
        **({"privacy": privacy} if privacy else {}),
    )


_BASE: dict = {}


def _base(n: int, filt: str):
    """A belief after a few tracking steps (diverse weights, x̂, P), cached per (n, filter)."""
    key = (n, filt)
    if key not in _BASE:
        sc = _scenario(n, filt, 160)
        rng = np.random.default_rng(11 + n)
        z = Belief.initial(sc, sc.agent.x0, rng)
        x = sc.agent.x0.copy()
        for k in range(4):
            x = sc.reference((k + 1) * sc.dt) + 0.02 * rng.standard_normal(n)
            z = step(z, x + 0.3 * rng.standard_normal(n), sc, rng)
        _BASE[key] = (sc, z, x, 4 * sc.dt)
    return _BASE[key]


#: kernel widths under which each term of the sound bound is the largest (the default: joint)
WIDTHS = {
    "joint": {},
    "x": {"sigma_r": 1e3, "sigma_t": 1e3},
    "r": {"sigma_x": 1e3, "sigma_t": 1e3},
    "t": {"sigma_x": 1e3, "sigma_r": 1e3},
}


def _random_state(n, filt, seed, dead, clones, spread, widths="joint"):
    """The base belief with some particles dead (w = 0), some cloned (θ, x̂, P and w of
    another particle) and the log-weights spread out; ``widths`` picks kernel widths (the
    observer's filter does not use them) under which that term of the sound bound wins."""
    sc, z, x, t = _base(n, filt)
    if WIDTHS[widths]:
        sc = sc.with_(observer=WIDTHS[widths])
    rng = np.random.default_rng(seed)
    N = z.N
    xs, r, tt, xh, P = z.x.copy(), z.r.copy(), z.t.copy(), z.xhat.copy(), z.P.copy()
    lw = z.logw + spread * rng.standard_normal(N)
    src = rng.integers(N, size=clones)
    dst = rng.choice(N, size=clones, replace=False)
    for i, j in zip(src, dst, strict=True):
        xs[j], r[j], tt[j], xh[j], P[j], lw[j] = xs[i], r[i], tt[i], xh[i], P[i], lw[i]
    lw[rng.random(N) < dead] = -np.inf
    lw[int(rng.integers(N))] = 0.0  # at least one particle with w > 0
    z = Belief(xs, r, tt, xh, P, lw - np.logaddexp.reduce(lw[np.isfinite(lw)]))
    return sc, z, predict(z, sc, rng), x, t


def _term_gradients(z, pred, sc, y0) -> dict:
    """∇ of each bound term C_ν − log S_ν(z♯(y)) at y0, from the observer's update:
    Σ_j (ŵ^ν_j − w♯_j) M_j (y0 − a_j), ŵ^ν ∝ w♯ γ_ν, a loop over the live particles."""
    w = update(z, pred, y0, sc).w
    L = leakage.log_kernel_matrix(z.x, z.r, z.t, sc)
    live = np.flatnonzero(w > 0)
    out = {}
    for q, nu in enumerate(("x", "r", "t", "joint")):
        lg = L[q, live] + np.log(w[live])
        wf = np.exp(lg - np.logaddexp.reduce(lg))
        g = np.zeros(sc.n)
        for k, j in enumerate(live):
            g += (wf[k] - w[j]) * (pred.M[j] @ (y0 - pred.a[j]))
        out[nu] = g
    return out


def _expected_gradients(z, pred, sc, y0, kind) -> list[np.ndarray]:
    """The gradient(s) of b♯ at y0 for ``kind``: the paper kind sums the three marginal terms,
    joint is its term, sound the active term's — every term within 1e-9 of the largest when
    they (nearly) tie, where b♯ has a kink and either side's gradient is b♯'s."""
    g = _term_gradients(z, pred, sc, y0)
    if kind == "paper":
        return [g["x"] + g["r"] + g["t"]]
    if kind == "joint":
        return [g["joint"]]
    terms = leakage.lower_bound_terms(update(z, pred, y0, sc), sc)
    top = max(terms.values())
    return [g[nu] for nu in TERMS if terms[nu] >= top - 1e-9]


def _scale(z, pred, y0) -> float:
    """The size of the summed vectors M_j (y0 − a_j) (the gradient is a difference of two of
    their weighted means): the scale of its rounding."""
    s = z.support
    return 1.0 + float(np.abs(np.einsum("jik,jk->ji", pred.M[s], y0 - pred.a[s])).max())


@pytest.fixture(params=[True, False], ids=["numba", "numpy"])
def engine(request, monkeypatch):
    if request.param and not _compiled.ENABLED:
        pytest.skip("numba not installed")
    monkeypatch.setitem(_compiled.FORCED, "cloud", request.param)
    return request.param


# ----------------------------------------------------------------------------- values
@settings(max_examples=60, deadline=None)
@given(
    n=st.sampled_from([2, 3]),
    filt=st.sampled_from(["consistent", "paper"]),
    seed=st.integers(0, 2**31 - 1),
    dead=st.sampled_from([0.0, 0.3, 0.9]),
    clones=st.integers(0, 60),
    spread=st.sampled_from([0.0, 1.0, 8.0]),
    kind=st.sampled_from(["sound", "joint", "paper"]),
    mode=st.sampled_from(["sound", "paper"]),
    chunk=st.sampled_from([4096, 37]),
    numba=st.booleans(),
    widths=st.sampled_from(sorted(WIDTHS)),
)
def test_fused_sharp_values_equal_the_references(
    n, filt, seed, dead, clones, spread, kind, mode, chunk, numba, widths
) -> None:
    """b♯(y0) against leakage's bound of the observer's z♯(y0) and ``barrier_sharp``; ∇b♯(y0)
    against the per-term loop and ``barrier_sharp_gradient``; on random beliefs with dead
    particles and clones, n = 2 and 3, both filters, every bound kind, one chunk or many."""
    if numba and not _compiled.ENABLED:
        return
    from pcbfopt._compiled import observer as _kernels

    sc, z, pred, x, t = _random_state(n, filt, seed, dead, clones, spread, widths)
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(_compiled.FORCED, "cloud", numba)
        mp.setattr(_kernels, "CHUNK", chunk)
        c = certificates(z, pred, sc, x, t, mode=mode, bound=kind, sharp=True)
    y0 = np.asarray(c.y0)
    zs = update(z, pred, y0, sc)
    ref_b = leakage.barrier(zs, sc, kind=kind)
    assert c.b_sharp == pytest.approx(ref_b, rel=1e-10, abs=1e-10)
    assert c.b_sharp == pytest.approx(sharp.barrier_sharp(z, pred, y0, sc, kind=kind),
                                      rel=1e-10, abs=1e-10)
    g = np.asarray(c.grad_b_sharp)
    tol = 1e-10 * _scale(z, pred, y0)
    cands = _expected_gradients(z, pred, sc, y0, kind)
    assert min(float(np.abs(g - e).max()) for e in cands) <= tol, (g, cands)
    if len(cands) == 1:
        lib = sharp.barrier_sharp_gradient(z, pred, y0, sc, kind=kind)
        np.testing.assert_allclose(g, lib, rtol=0, atol=tol)


def test_the_pass_with_the_gradient_leaves_every_other_certificate_unchanged(engine) -> None:
    for n in (2, 3):
        sc, z, pred, x, t = _random_state(n, "consistent", 5, 0.2, 10, 1.0)
        a = certificates(z, pred, sc, x, t, sharp=False).to_dict()
        b = certificates(z, pred, sc, x, t, sharp=True).to_dict()
        assert a.pop("b_sharp") is None and a.pop("grad_b_sharp") is None
        assert b.pop("b_sharp") is not None and b.pop("grad_b_sharp") is not None
        assert a.keys() == b.keys()
        for k in a:
            va, vb = a[k], b[k]
            if isinstance(va, float):
                assert vb == pytest.approx(va, rel=1e-12, abs=1e-12), k
            elif isinstance(va, list) and va and isinstance(va[0], float):
                np.testing.assert_allclose(vb, va, rtol=1e-12, atol=1e-12, err_msg=k)
            else:
                assert va == vb, k


def test_sharp_default_follows_the_scenarios_step_program(engine) -> None:
    sc, z, pred, x, t = _random_state(2, "consistent", 1, 0.0, 0, 0.0)
    assert sc.privacy.privacy == "linearised"
    assert certificates(z, pred, sc, x, t).grad_b_sharp is not None
    cert = sc.with_(privacy={"privacy": "certified", "objective": "track"})
    assert certificates(z, pred, cert, x, t).grad_b_sharp is None
    obj = sc.with_(privacy={"privacy": "certified", "objective": "privacy"})
    assert certificates(z, pred, obj, x, t).grad_b_sharp is not None
    for bad in ("yes", 1, np.bool_(True)):
        with pytest.raises(ParameterError, match="sharp"):
            certificates(z, pred, sc, x, t, sharp=bad)


def test_each_width_setting_makes_its_term_the_active_one() -> None:
    """The sound bound's active term at z♯(y0) under each of WIDTHS (so the tests above see
    every term's gradient, not only the joint one's)."""
    for widths in WIDTHS:
        sc, z, pred, x, t = _random_state(2, "consistent", 1, 0.1, 5, 1.0, widths)
        y0 = np.asarray(certificates(z, pred, sc, x, t, sharp=False).y0)
        terms = leakage.lower_bound_terms(update(z, pred, y0, sc), sc)
        assert max(terms, key=terms.get) == widths


@pytest.mark.parametrize("widths", sorted(WIDTHS))
@pytest.mark.parametrize("kind", ["sound", "joint", "paper"])
def test_fused_gradient_against_finite_differences(engine, kind, widths) -> None:
    """∇b♯(y0) of the pass against central differences of b♯ (the observer's update and
    leakage's bound at y0 ± h e_i), where no two terms of the sound bound are close."""
    for n in (2, 3):
        sc, z, pred, x, t = _random_state(n, "consistent", 3 + n, 0.1, 5, 1.0, widths)
        c = certificates(z, pred, sc, x, t, bound=kind, sharp=True)
        y0 = np.asarray(c.y0)
        terms = sorted(leakage.lower_bound_terms(update(z, pred, y0, sc), sc).values())
        assert terms[-1] - terms[-2] > 1e-3  # a smooth point of the sound bound
        h = 1e-5
        fd = np.empty(n)
        for i in range(n):
            e = np.zeros(n)
            e[i] = h
            fd[i] = (leakage.barrier(update(z, pred, y0 + e, sc), sc, kind=kind)
                     - leakage.barrier(update(z, pred, y0 - e, sc), sc, kind=kind)) / (2 * h)
        np.testing.assert_allclose(c.grad_b_sharp, fd, rtol=1e-6,
                                   atol=1e-6 * (1.0 + np.abs(fd).max()))


# ----------------------------------------------------------------------------- the step
def _no_pass(*_a, **_k):
    raise AssertionError("a second pass over the particles (barrier_sharp*) was made")


@pytest.mark.parametrize("n", [2, 3])
@pytest.mark.parametrize("objective", ["track", "privacy"])
def test_solve_step_uses_the_fused_values_and_equals_the_unfused_path(
    engine, n, objective, monkeypatch
) -> None:
    """From (z, pred) the step program reads b♯(y0) and ∇b♯(y0) from the certificates (no
    barrier_sharp* call), and its u (StepQP with DAQP, and the normal daqp path) equals the one
    of the unfused path (certificates without them, barrier_sharp* in the builder)."""
    pytest.importorskip("daqp")
    sc, z, pred, x, t = _random_state(n, "consistent", 0, 0.1, 8, 1.0)  # feasible
    sc = sc.with_(privacy={"objective": objective})
    qp = StepQP(sc, "daqp")
    old = [solve_step(z, pred, sc, x, t, certs=certificates(z, pred, sc, x, t, sharp=False),
                      solver=qp),
           solve_step(z, pred, sc, x, t, solver="daqp",
                      certs=certificates(z, pred, sc, x, t, sharp=False))]
    d_old = builder.step_data(z, pred, sc, x, t, certs=certificates(z, pred, sc, x, t,
                                                                    sharp=False))
    with monkeypatch.context() as mp:
        mp.setattr(builder, "barrier_sharp", _no_pass)
        mp.setattr(builder, "barrier_sharp_gradient", _no_pass)
        new = [solve_step(z, pred, sc, x, t, solver=qp), solve_step(z, pred, sc, x, t,
                                                                    solver="daqp")]
        d_new = builder.step_data(z, pred, sc, x, t)
    scale = _scale(z, pred, d_new.y0)
    np.testing.assert_allclose(d_new.grad, d_old.grad, rtol=0, atol=1e-10 * scale)
    assert d_new.bsharp0 == pytest.approx(d_old.bsharp0, rel=1e-10, abs=1e-10)
    for a, b in zip(old, new, strict=True):
        assert a.status == b.status
        assert a.status.name == "optimal"
        np.testing.assert_allclose(b.u, a.u, rtol=1e-8, atol=1e-8)


def test_step_data_falls_back_when_the_certificates_are_at_another_y0(engine) -> None:
    """Certificates taken at x_q(t_{k+1}) reused for a step with another u_nom (y0 = p(u_nom)):
    b♯ and ∇b♯ at the step's own y0 (the reference functions), not the certificates'."""
    sc, z, pred, x, t = _random_state(2, "consistent", 9, 0.0, 0, 1.0)
    c = certificates(z, pred, sc, x, t, sharp=True)
    u_nom = (np.asarray(c.envelope_center) - x) / sc.dt + np.array([0.3, -0.2])
    d = builder.step_data(z, pred, sc, x, t, u_nom, certs=c)
    y0 = x + sc.dt * u_nom
    assert d.bsharp0 == pytest.approx(sharp.barrier_sharp(z, pred, y0, sc), rel=1e-12)
    np.testing.assert_allclose(d.grad, sharp.barrier_sharp_gradient(z, pred, y0, sc),
                               rtol=1e-12, atol=1e-14)
    assert not np.allclose(d.grad, c.grad_b_sharp)
    # a u_nom given to step_data itself: the certificates are taken at its y0, fused
    d2 = builder.step_data(z, pred, sc, x, t, u_nom)
    assert np.array_equal(np.asarray(d2.certs.y0), y0)
    np.testing.assert_allclose(d2.grad, d.grad, rtol=0, atol=1e-10 * _scale(z, pred, y0))
    assert math.isfinite(d2.bsharp0)


def test_threaded_pass_gives_the_same_gradient(monkeypatch) -> None:
    """The threaded pass (prange over chunks, taken from PARALLEL_MIN_N particles on) with the
    gradient sums: the same b♯(y0) and ∇b♯(y0) as the per-term loop, many chunks."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    from pcbfopt._compiled import observer as _kernels

    monkeypatch.setitem(_compiled.FORCED, "cloud", True)
    monkeypatch.setattr(_kernels, "CHUNK", 37)
    monkeypatch.setattr(_kernels, "PARALLEL_MIN_N", 0)
    for n in (2, 3):
        sc, z, pred, x, t = _random_state(n, "consistent", 4, 0.2, 12, 1.0, "x")
        c = certificates(z, pred, sc, x, t, sharp=True)
        y0 = np.asarray(c.y0)
        assert c.b_sharp == pytest.approx(leakage.barrier(update(z, pred, y0, sc), sc),
                                          rel=1e-10, abs=1e-10)
        (g,) = _expected_gradients(z, pred, sc, y0, c.bound)
        np.testing.assert_allclose(c.grad_b_sharp, g, rtol=0, atol=1e-10 * _scale(z, pred, y0))


def test_non_finite_terms_at_dead_particles_take_the_numpy_reference(monkeypatch) -> None:
    """A particle with w = 0 whose likelihood is not finite (the pass's "None" case): the
    certificates' numpy reference drops it first and still gives b♯(y0) and ∇b♯(y0)."""
    if not _compiled.ENABLED:
        pytest.skip("numba not installed")
    monkeypatch.setitem(_compiled.FORCED, "cloud", True)
    sc, z, p0, x, t = _random_state(2, "consistent", 2, 0.3, 4, 1.0)
    dead = int(np.flatnonzero(~z.support)[0])
    a = p0.a.copy()
    a[dead] = np.inf
    pred = type(p0)(a, p0.M, p0.c, p0.Pminus, p0.Sinv, p0.filter)
    calls = []
    ref = fused._stats_numpy
    monkeypatch.setattr(fused, "_stats_numpy", lambda *a, **k: calls.append(1) or ref(*a, **k))
    c = certificates(z, pred, sc, x, t, sharp=True)
    assert calls  # the reference path was taken
    y0 = np.asarray(c.y0)  # references on the finite prediction (the dead particle has w = 0)
    zs = update(z, p0, y0, sc)
    assert c.b_sharp == pytest.approx(leakage.barrier(zs, sc), rel=1e-10, abs=1e-10)
    cands = _expected_gradients(z, p0, sc, y0, c.bound)
    assert min(float(np.abs(np.asarray(c.grad_b_sharp) - e).max()) for e in cands) <= (
        1e-10 * _scale(z, p0, y0))
