"""The sampled certificate of one step (method.md §6.4 "sampled"): draws of the observer's whole
step and the a-posteriori check :func:`verify_step`.

The event of one step is E = {b(z_{k+1}) ≥ level}, z_{k+1} the observer's *whole* step — the
Bayesian update z♯(y) and then its resampling with its real scheme (paper or systematic, with
jitter and fresh particles) — after the observation y = x_k + Δt(u + d) + ξ, ξ ~ N(0, Δ), d from a
stated law. One draw ω = (ξ, d, the resampling's random numbers). The statement of
:func:`verify_step`: with confidence ``confidence`` over its M draws, P[E | z_k, u] ≥ p_lo, and
the step is verified iff p_lo ≥ 1 − δ_f. It holds for any u (not only the step program's), under
the stated law of d, and for the observer as configured in the scenario.

level = α b(z) (budget ``"alpha"``) or b(z) − β (budget ``"beta"``), b the scenario's bound kind.
The scenario constraints of method.md §6.4 step 1 (:func:`sampled_rows`) linearise b♯ at K draws
made at a point (u_nom, or a failed u*); the solve with bounded re-solves is
:func:`pcbfopt.program.sampled.solve_sampled` (a program needs the builder, which is above this
layer).

How a draw is computed (:func:`draw_steps`): b♯(y_i), N_eff(z♯(y_i)) and ∇b♯(y_i) in one pass over
the particles per draw; where the resampling triggers, b(z'_i) from the scheme's ancestors, the
copies' jittered intents and the fresh particles (x̂ and P of z' do not enter b, so no belief is
built), with exactly the random numbers :func:`pcbfopt.observer.filter.resample` would draw from
the draw's generator. Engines (:data:`ENGINES`): the numba kernels of
:mod:`pcbfopt._compiled.sampled` (default), their numpy reference, and the observer's own
update + resample per draw (the independent computation the tests compare both with).
"""

from __future__ import annotations

import importlib
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy.special import betaincinv, logsumexp

from pcbfopt import _compiled
from pcbfopt._optional import flat as _flat
from pcbfopt.errors import ParameterError
from pcbfopt.leakage.bounds import (
    CHANNELS,
    barrier,
    bounds_from_log_S,
    log_kernel_matrix,
    log_S_batch,
)
from pcbfopt.observer.filter import _reflect, paper_copies, prior_std, resample, update
from pcbfopt.params import check_point
from pcbfopt.pcbf.common import _CHUNK_BYTES, _check_real, _check_unit, _check_zp, bound_kind
from pcbfopt.pcbf.jitter_point import (
    belief_kernels,
    bound_from_sums,
    kind_kernels,
    moments_from_sums,
    term_ceilings,
)
from pcbfopt.pcbf.jitter_tail import copies_tail_deviation
from pcbfopt.pcbf.sharp import (
    _barrier_of_rows,
    _sharp_rows,
    barrier_sharp_gradient,
    compiled_cloud,
)
from pcbfopt.pcbf.theorem2 import delta_f as _delta_f

if TYPE_CHECKING:
    from types import ModuleType

    from pcbfopt.observer.belief import Belief
    from pcbfopt.observer.filter import Prediction
    from pcbfopt.scenario import Scenario

__all__ = [
    "BOUND_TAIL",
    "DISTURBANCES",
    "ENGINES",
    "StepDraws",
    "Verification",
    "bounded_tail",
    "clopper_pearson_lower",
    "draw_generator",
    "draw_steps",
    "sampled_level",
    "sampled_rows",
    "verdict",
    "verify_step",
]

#: Laws of the disturbance d of one draw (method.md §6.4): uniform in the ball d̄𝔹, the first-order
#: worst case −d̄ ∇b♯/‖∇b♯‖, or none (d = 0).
DISTURBANCES = ("uniform", "worst", "none")
_SEED_HI = 2**63 - 1
#: η of a check's bounded draws (method.md §6.4 step 2): a triggered draw whose jittered bound at
#: its own counts, valid with probability ≥ 1 − η, clears the level counts as a success without
#: its jitter being drawn, and p_lo loses η. 1e-6: at most ~5e-4 of a 500-draw check's p_lo.
BOUND_TAIL = 1e-6


# ============================================================================ statistics
def clopper_pearson_lower(k: int, n: int, confidence: float) -> float:
    """One-sided Clopper–Pearson lower bound p_lo on a binomial proportion (method.md §6.4 step 2).

    p_lo = Beta⁻¹(1 − confidence; k, n − k + 1), 0 when k = 0: the p at which
    P[Bin(n, p) ≥ k] = 1 − confidence, so P[p_lo ≤ p] ≥ confidence for every p (exact, not
    asymptotic). One-sided: all of 1 − confidence in the lower tail.
    """
    for name, v in (("k", k), ("n", n)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer):
            raise ParameterError.of(name, v, "an integer")
    k, n = int(k), int(n)
    if n < 1:
        raise ParameterError.of("n", n, "an integer >= 1")
    if not 0 <= k <= n:
        raise ParameterError.of("k", k, f"an integer 0 <= k <= n = {n}")
    conf = _check_unit("confidence", confidence)
    # the Beta(k, n − k + 1) quantile (scipy.stats.beta.ppf is this function; importing
    # scipy.stats costs a script's first solve_step ~1.5 s)
    return 0.0 if k == 0 else float(betaincinv(k, n - k + 1, 1.0 - conf))


# ============================================================================ results
@dataclass(frozen=True, eq=False)
class StepDraws:
    """K draws of the observer's whole step at one u (:func:`draw_steps`).

    y (K, n) the observations x + Δt(u + d) + ξ; d (K, n), xi (K, n) their parts; seeds (K,)
    the seed of each draw's resampling generator (``np.random.default_rng(seed)``);
    b_sharp (K,) b♯(y_i) = b(z♯(y_i)); b_next (K,) b(z'_i), the barrier after the resampling
    (b_sharp itself where it did not trigger); resampled (K,) whether it triggered;
    grad (K, n) ∇b♯(y_i) (None unless asked for); u the control, kind the bound kind.
    bounded (K,) whether draw i was decided by the jittered bound at its own counts (a check's
    draws, :func:`draw_steps` with a level; its b_next is then that bound, which the real b(z'_i)
    is above with probability ≥ 1 − tail); tail η the bound's failure probability (0: every draw
    was computed whole).
    """

    u: np.ndarray
    y: np.ndarray
    d: np.ndarray
    xi: np.ndarray
    seeds: np.ndarray
    b_sharp: np.ndarray
    b_next: np.ndarray
    resampled: np.ndarray
    grad: np.ndarray | None
    disturbance: str
    kind: str
    bounded: np.ndarray
    tail: float = 0.0

    @property
    def K(self) -> int:
        return int(self.y.shape[0])

    @property
    def loss(self) -> np.ndarray:
        """r_i = b♯(y_i) − b(z'_i), the resampling loss of each draw (0 where not triggered)."""
        return self.b_sharp - self.b_next


@dataclass(frozen=True)
class Verification:
    """The a-posteriori check of one step's u (method.md §6.4 step 2, ``Verification``).

    verified : p_lo ≥ 1 − δ_f.
    p_hat, p_lo : c/M and the one-sided Clopper–Pearson lower bound at ``confidence``.
    draws, failures : M and M − c (c = #{b(z'_i) ≥ level}).
    rounds : the solves it took (1 for a plain :func:`verify_step`); margin the final margin of
        the scenario constraints (0 for a plain check), margins the margin of every round.
    seconds : wall time. level, confidence, delta_f : the event's level, the confidence of
        p_lo, δ_f = 1 − (1 − δ1)(1 − δ2). disturbance : the law of d the claim holds under.
    looks : the looks the check took (2: its first look did not verify and it drew the rest,
        :func:`pcbfopt.program.sampled.first_look`).
    bounded : how many of the draws were decided by the jittered bound at their own counts
        (:func:`draw_steps` with a level); bound_tail η : what that may cost, already taken
        off p_lo (p_lo = the Clopper–Pearson bound − η; 0 when no draw could be bounded).
    The statement: with confidence ``confidence`` over the draws, P[b(z') ≥ level | z, u] ≥ p_lo.
    """

    verified: bool
    p_hat: float
    p_lo: float
    draws: int
    failures: int
    rounds: int
    margin: float
    seconds: float
    level: float
    confidence: float
    delta_f: float
    disturbance: str
    margins: tuple[float, ...] = ()
    looks: int = 1
    bounded: int = 0
    bound_tail: float = 0.0

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict (non-finite numbers as None)."""
        out = asdict(self)
        out["margins"] = list(self.margins)
        for k, v in out.items():
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = None
        return out


# ============================================================================ validation
def _privacy_option(sc: Scenario, name: str, default):
    """``sc.privacy.<name>`` where the scenario has that option, else the method.md §6.4 default."""
    v = getattr(sc.privacy, name, None)
    return default if v is None else v


def _check_count(name: str, v: object, lo: int = 1) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or int(v) < lo:
        raise ParameterError.of(name, v, f"an integer >= {lo}")
    return int(v)


def _check_disturbance(sc: Scenario, v: object) -> str:
    if v is None:
        v = _privacy_option(sc, "disturbance", "uniform")
    if v not in DISTURBANCES:
        raise ParameterError.of("disturbance", v, "one of " + ", ".join(map(repr, DISTURBANCES)))
    return str(v)


def _check_rng(rng: object) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ParameterError.of("rng", rng, "a numpy.random.Generator (seeded by the caller)")
    return rng


def _check_step(z, pred, sc, x, t, u) -> tuple[np.ndarray, float, np.ndarray]:
    _check_zp(z, pred, sc)
    x = check_point("x", x, sc.n)
    t = _check_real("t", t, "a finite time >= 0", lo=0.0)
    u = check_point("u", u, sc.n)
    return x, t, u


def sampled_level(z: Belief, sc: Scenario, kind: str | None = None) -> float:
    """level = α b(z) (``budget="alpha"``) or b(z) − β (``budget="beta"``) (method.md §6.4), from
    the scenario's ``[privacy]`` options; b the barrier of ``kind`` (default the scenario's)."""
    pv = sc.privacy
    b = barrier(z, sc, bound_kind(sc, None, kind))
    if pv.budget == "beta":
        if pv.beta is None:  # Privacy.__post_init__ refuses budget "beta" without a β
            raise RuntimeError('privacy.beta is None with budget "beta"')
        return b - float(pv.beta)
    return pv.alpha * b


# ============================================================================ the draws
#: Engines of :func:`draw_steps`: ``"numba"`` (:mod:`pcbfopt._compiled.sampled`), ``"numpy"``
#: (its reference, the same algorithm as numpy expressions) and ``"observer"`` (per draw the
#: observer's own update and resample, with whole beliefs: the independent computation the
#: other two are tested against). None: numba when it can be used, else numpy.
ENGINES = ("numba", "numpy", "observer")
_KIND_CODE = {"sound": 0, "joint": 1, "paper": 2}


def _check_engine(engine: object) -> str:
    if engine is None:
        return "numba" if _compiled.kernels("sampled") is not None else "numpy"
    if engine not in ENGINES:
        raise ParameterError.of("engine", engine, "None or one of " + ", ".join(map(repr, ENGINES)))
    if engine == "numba" and not _compiled.ENABLED:
        raise ParameterError.of("engine", engine, "'numpy', 'observer' or None (numba is missing "
                                "or disabled by PCBFOPT_NO_NUMBA)")
    return str(engine)


def bounded_tail(sc: Scenario, bound_tail: float = BOUND_TAIL, engine: str = "numba") -> float:
    """η a check's bounded draws cost against sc's observer (:func:`draw_steps`): ``bound_tail``
    where the observer jitters (its bound, method.md §7) and the engine is not the observer's
    own, else 0 (every draw whole). ``bound_tail`` checked: a number in [0, 1)."""
    t = _check_real("bound_tail", bound_tail, "a number in [0, 1)", lo=0.0)
    if not t < 1.0:
        raise ParameterError.of("bound_tail", bound_tail, "a number in [0, 1)")
    return t if sc.observer.jitter > 0 and engine != "observer" else 0.0


def draw_generator(seed: int) -> np.random.Generator:
    """The generator of one draw's resampling: ``numpy.random.default_rng(seed)`` (the same
    stream; built without default_rng's argument handling, half its cost)."""
    return np.random.Generator(np.random.PCG64(int(seed)))


def _sharp_and_neff(z: Belief, pred: Prediction, Y: np.ndarray, sc: Scenario, kind: str):
    """b♯(y_i) (as :func:`~pcbfopt.pcbf.sharp.barrier_sharp`) and q_i = (1 + 1e-9)/Σ_j w♯_j²
    (N_eff(z♯(y_i)) = ⌊q_i⌋, method.md §2) from one evaluation of the likelihoods per chunk."""
    L4 = log_kernel_matrix(z.x, z.r, z.t, sc)
    bs = np.empty(Y.shape[0])
    q = np.empty(Y.shape[0])
    for sl, lw in _sharp_rows(z, pred, Y):
        bs[sl] = _barrier_of_rows(lw, L4, sc, kind)
        m = lw.max(axis=1, keepdims=True)
        e = np.exp(lw - m)
        s1 = e.sum(axis=1)
        q[sl] = (1.0 + 1e-9) * s1 * s1 / np.einsum("kj,kj->k", e, e)
    return bs, q


class _Cloud:
    """What every draw of one call shares: the kernels of the particles, the observer's
    scheme and its constants (method.md §2, §3)."""

    def __init__(self, z: Belief, pred: Prediction, sc: Scenario, kind: str, engine: str):
        ob, d = sc.observer, sc.domain
        self.z, self.pred, self.sc, self.kind, self.engine = z, pred, sc, kind, engine
        self.N, self.n = z.N, z.n
        self.L4 = log_kernel_matrix(z.x, z.r, z.t, sc)  # (4, N): x, r, t, joint; all ≤ 0
        self.N0 = ob.N0
        self.paper = ob.resampling == "paper"
        self.nk = self.N - int(round(ob.fresh * self.N))  # copies kept at most
        self.jitter = ob.jitter > 0
        self.sds = tuple(float(ob.jitter * s) for s in prior_std(sc))
        self.dom = (float(d.R), float(d.r_min), float(d.r_max), float(d.t_min), float(d.t_max))
        th, (sgx, sgr, sgt) = sc.task, (ob.sigma_x, ob.sigma_r, ob.sigma_t)
        self.task = (tuple(float(v) for v in th.x), float(th.r), float(th.t))
        self.coefs = (-1.0 / (4.0 * sgx * sgx), -1.0 / (4.0 * sgr * sgr), -1.0 / (4.0 * sgt * sgt))
        z0 = bounds_from_log_S({c: 0.0 for c in CHANNELS}, self.n, ob.sigma_x)
        self.consts = (z0["joint"], z0["x"], z0["r"], z0["t"])
        if engine == "numba":
            self.kexp = np.exp(self.L4)
            self.a, self.M, self.c, self.lw = compiled_cloud(z, pred)
            self.xf = _flat(z.x)
            self.r = np.ascontiguousarray(z.r, dtype=np.float64)
            self.t = np.ascontiguousarray(z.t, dtype=np.float64)

    def numbers(self, L: int) -> tuple[int, int]:
        """(normals, uniforms) one triggered draw takes with L copies kept: the jitter of the
        copies (x, r, t: L(n + 2)) and the N − L fresh particles (directions (N − L) n; radii,
        r and t: 3 (N − L)), in the order :func:`pcbfopt.observer.filter.resample` draws them."""
        nf = self.N - L
        return (L * (self.n + 2) if self.jitter else 0) + nf * self.n, 3 * nf

    # ------------------------------------------------------------------ b♯, q, ∇b♯, w♯
    def sharp(self, Y: np.ndarray, gradient: bool, trigger: bool):
        """(log S♯ (K, 4), q (K,), ∇b♯ (K, n) or None, w♯ of the triggered draws (T, N), their
        indices (T,)) at the rows of Y."""
        K, N, n = Y.shape[0], self.N, self.n
        if self.engine == "numba":
            from pcbfopt._compiled import sampled as _k

            logS, q = np.empty((K, 4)), np.empty(K)
            G = np.empty((K, n)) if gradient else np.empty((1, n))
            W = np.empty((K if trigger else 1, N))
            trig = np.empty(K, dtype=np.int64)
            nt = _k.sharp_draws(
                _flat(Y), (0.0,) * n, self.a, self.M, self.c, self.lw, self.kexp, self.L4,
                _KIND_CODE[self.kind], self.consts, bool(gradient),
                int(self.N0) if trigger else -1, logS, q, G, W, trig,
            )  # fmt: skip
            return logS, q, (G if gradient else None), W[:nt], trig[:nt]
        return _sharp_numpy(self, Y, gradient, trigger)

    # ------------------------------------------------------------------ b(z') of triggered draws
    def resampled(self, W: np.ndarray, q: np.ndarray, seeds: np.ndarray,
                  level: float | None = None, tail: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(b(z'_t) (T,), bounded (T,)) of the triggered draws with weights W (T, N), q (T,) and
        the seeds of their generators (:func:`draw_generator`).

        With a ``level`` and a ``tail`` η > 0 (the check's bounded draws, :data:`BOUND_TAIL`;
        the caller allows them only with jitter): a draw whose jittered bound at its own counts
        (:func:`~pcbfopt.pcbf.jitter_point.bound_from_sums`, δ = η) is ≥ level is *bounded*: its
        jitter and fresh particles are not drawn and its b(z') is that bound, which holds with
        probability ≥ 1 − η over them. Every other draw is computed whole."""
        T, N = W.shape[0], self.N
        gens = [draw_generator(s) for s in seeds]
        u0 = np.zeros(T) if self.paper else np.array([g.random() for g in gens])
        numba = self.engine == "numba"
        if numba:
            from pcbfopt._compiled import sampled as _k

            src = np.empty((T, N), dtype=np.int64)
            cnt = np.empty((T, N), dtype=np.int64)
            ns = np.empty(T, dtype=np.int64)
            L = np.empty(T, dtype=np.int64)
            ordered = self.jitter or self.nk < N
            _k.ancestors(W, u0, np.ascontiguousarray(q, dtype=np.float64), self.paper, self.nk,
                         ordered, src, cnt, ns, L)  # fmt: skip
        else:
            ancs = [_ancestors_numpy(self, W[i], float(u0[i])) for i in range(T)]
            L = np.array([a.shape[0] for a in ancs], dtype=np.int64)
        b = np.empty(T)
        bounded = np.zeros(T, dtype=bool)
        if level is not None and tail > 0.0 and T:
            if numba:
                bnd = self._bounds(L, level, tail, ancestors=(src, cnt, ns))
            else:
                bnd = self._bounds(L, level, tail, counts=np.stack(
                    [np.bincount(a, minlength=N) for a in ancs]).astype(float))
            bounded = bnd >= level
            b[bounded] = bnd[bounded]
        ex = np.flatnonzero(~bounded)
        if ex.size == 0:
            return b, bounded
        if not numba:
            logS = np.empty((ex.size, 4))
            for k, i in enumerate(ex):
                ng, nu = self.numbers(int(L[i]))
                g = gens[i]
                logS[k] = _resampled_numpy(self, ancs[i], g.standard_normal(ng), g.random(nu))
            b[ex] = self.barrier(logS)
            return b, bounded
        src, cnt, ns, L = src[ex], cnt[ex], ns[ex], L[ex]
        sizes = [self.numbers(int(Li)) for Li in L]
        gauss = np.empty((ex.size, max(1, max(s[0] for s in sizes))))
        unif = np.empty((ex.size, max(1, max(s[1] for s in sizes))))
        _fill([gens[i] for i in ex], sizes, gauss, unif)
        logS = np.empty((ex.size, 4))
        _k.resampled_log_S(self.xf, self.r, self.t, self.L4, self.kexp, src, cnt, ns, L, gauss,
                           unif, self.jitter, self.sds, self.dom, self.task, self.coefs, logS)
        b[ex] = self.barrier(logS)
        return b, bounded

    def _bounds(self, L: np.ndarray, level: float, tail: float, *,
                counts: np.ndarray | None = None,
                ancestors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                ) -> np.ndarray:
        """The jittered bound (δ = ``tail``) of each triggered draw at its own counts, L[t]
        copies kept: from the counts' means and variances (:func:`bound_from_sums`), and where
        that does not clear ``level`` but a term's mean could, with the copies' tails
        (:func:`~pcbfopt.pcbf.jitter_tail.copies_tail_deviation`). The counts dense (numpy) or
        as the compiled ancestors (src, cnt, ns)."""
        z, sc, N = self.z, self.sc, self.N
        kk = kind_kernels(belief_kernels(z, sc), self.kind)
        nbk: ModuleType | None = None
        if ancestors is not None:
            nbk = importlib.import_module("pcbfopt._compiled.sampled")
            sums = np.empty((L.shape[0], kk.shape[1]))
            nbk.copies_sums(*ancestors, kk, sums)
        else:
            assert counts is not None
            sums = counts @ kk
        F = (N - L).astype(np.float64)
        bnd = bound_from_sums(sums, F, N, sc, self.kind, tail)
        M, V = moments_from_sums(sums, F, sc, self.kind)
        use = term_ceilings(M, N, sc, self.kind, level) & (bnd < level)[:, None]
        low = np.flatnonzero(use.any(axis=1))
        if low.size:
            if ancestors is not None:
                src, cnt, ns = ancestors
                t_alt = copies_tail_deviation(z, sc, self.kind, tail, V[low], F[low], use[low],
                                              ancestors=(src[low], cnt[low], ns[low]), nbk=nbk)
            else:
                assert counts is not None
                t_alt = copies_tail_deviation(z, sc, self.kind, tail, V[low], F[low], use[low],
                                              counts=counts[low])
            bnd[low] = bound_from_sums(sums[low], F[low], N, sc, self.kind, tail, t_alt)
        return bnd

    def barrier(self, logS: np.ndarray) -> np.ndarray:
        """b = the bound of the call's kind from log S (K, 4), minus γ (method.md §3)."""
        bd = bounds_from_log_S({c: logS[:, i] for i, c in enumerate(CHANNELS)}, self.n,
                               self.sc.observer.sigma_x)  # fmt: skip
        return np.asarray(bd[self.kind], dtype=np.float64) - self.sc.privacy.gamma


#: From this many random numbers on, the triggered draws' buffers are filled by two threads
#: (numpy's generators release the GIL while they fill; each draw has its own generator, so the
#: numbers do not depend on the threads). The jitter's normals are most of a triggered draw's
#: time at N ≥ 1e4; two threads took 0.2 s against 0.4 s for 4e6 normals on 2 busy cores.
_THREAD_MIN = 200_000
_POOL: list = []


def _fill(gens: list, sizes: list, gauss: np.ndarray, unif: np.ndarray) -> None:
    """Row i of ``gauss``/``unif``: the normals and uniforms draw i's resampling takes from its
    generator, in the order :func:`pcbfopt.observer.filter.resample` draws them."""

    def rows(lo: int, hi: int) -> None:
        for i in range(lo, hi):
            ng, nu = sizes[i]
            if ng:
                gens[i].standard_normal(out=gauss[i, :ng])
            if nu:
                gens[i].random(out=unif[i, :nu])

    T = len(gens)
    total = sum(a + b for a, b in sizes)
    if T < 2 or total < _THREAD_MIN or (os.cpu_count() or 1) < 2:
        rows(0, T)
        return
    if not _POOL:
        from concurrent.futures import ThreadPoolExecutor

        _POOL.append(ThreadPoolExecutor(max_workers=2, thread_name_prefix="pcbfopt-draws"))
    # split by count: the two halves take about the same number of random numbers
    cum = np.cumsum([a + b for a, b in sizes])
    mid = int(np.searchsorted(cum, cum[-1] / 2.0)) + 1
    other = _POOL[0].submit(rows, mid, T)
    rows(0, mid)
    other.result()


def _sharp_numpy(cl: _Cloud, Y: np.ndarray, gradient: bool, trigger: bool):
    """Reference of :func:`pcbfopt._compiled.sampled.sharp_draws`: log S♯ by log-sum-exp
    (:func:`~pcbfopt.leakage.bounds.log_S_batch`), q from the shifted weights, ∇b♯ by
    :func:`~pcbfopt.pcbf.sharp.barrier_sharp_gradient`, w♯ = exp(v − logsumexp v)."""
    K = Y.shape[0]
    logS, q = np.empty((K, 4)), np.empty(K)
    Ws, idx = [], []
    for sl, lw in _sharp_rows(cl.z, cl.pred, Y):
        logS[sl] = log_S_batch(lw, cl.L4)
        m = lw.max(axis=1, keepdims=True)
        e = np.exp(lw - m)
        s1 = e.sum(axis=1)
        q[sl] = (1.0 + 1e-9) * s1 * s1 / np.einsum("kj,kj->k", e, e)
        if trigger:
            rows = np.flatnonzero(q[sl] < cl.N0 + 1.0)  # ⌊q⌋ ≤ N0
            if rows.size:
                v = lw[rows]
                Ws.append(np.exp(v - logsumexp(v, axis=1, keepdims=True)))
                idx.append(rows + sl.start)
    G = None
    if gradient:
        G = np.asarray(barrier_sharp_gradient(cl.z, cl.pred, Y, cl.sc, kind=cl.kind))
        G = G.reshape(K, cl.n)
    W = np.concatenate(Ws) if Ws else np.empty((0, cl.N))
    trig = np.concatenate(idx) if idx else np.empty(0, dtype=np.int64)
    return logS, q, G, W, trig


def _ancestors_numpy(cl: _Cloud, w: np.ndarray, u0: float) -> np.ndarray:
    """Reference of :func:`pcbfopt._compiled.sampled.ancestors`: the copies' sources in the
    observer's order — systematic as :func:`~pcbfopt.observer.filter.systematic_ancestors`
    with its uniform u0, paper :func:`~pcbfopt.observer.filter.paper_copies` repeated."""
    N = cl.N
    if cl.paper:
        idx, counts = paper_copies(w, N)
        return np.repeat(idx, counts)[: cl.nk]
    cw = np.cumsum(w)
    cw /= cw[-1]
    u = (u0 + np.arange(cl.nk)) / cl.nk
    return np.minimum(np.searchsorted(cw, u, side="right"), N - 1)


def _resampled_numpy(cl: _Cloud, anc: np.ndarray, gauss: np.ndarray, unif: np.ndarray):
    """Reference of :func:`pcbfopt._compiled.sampled.resampled_log_S` for one draw: the copies'
    θ jittered (as :func:`pcbfopt.observer.filter._jitter`, with the normals given), the fresh
    particles (as :meth:`~pcbfopt.params.Domain.sample`), log S_ν of the uniform weights."""
    z, n, N = cl.z, cl.n, cl.N
    R, rmin, rmax, tmin, tmax = cl.dom
    L = anc.shape[0]
    nf = N - L
    x, r, t = z.x[anc], z.r[anc], z.t[anc]
    off = 0
    if cl.jitter:
        sx, sr, st = cl.sds
        x = x + sx * gauss[: L * n].reshape(L, n)
        norm = np.linalg.norm(x, axis=1, keepdims=True)
        out = norm > R
        if np.any(out):
            refl = np.clip(2.0 * R - norm, 0.0, R) / np.where(norm > 0, norm, 1.0)
            x = np.where(out, x * refl, x)
        r = _reflect(r + sr * gauss[L * n : L * n + L], rmin, rmax)
        t = _reflect(t + st * gauss[L * n + L : L * (n + 2)], tmin, tmax)
        off = L * (n + 2)
    if nf:
        g = gauss[off : off + nf * n].reshape(nf, n).copy()
        g /= np.linalg.norm(g, axis=1, keepdims=True)
        xf = g * (R * unif[:nf] ** (1.0 / n))[:, None]
        rf = rmin + (rmax - rmin) * unif[nf : 2 * nf]
        tf = tmin + (tmax - tmin) * unif[2 * nf :]
        x, r, t = np.concatenate([x, xf]), np.concatenate([r, rf]), np.concatenate([t, tf])
    Lk = log_kernel_matrix(x, r, t, cl.sc)
    return logsumexp(Lk, axis=1) - math.log(N)


def _whole_steps(cl: _Cloud, Y: np.ndarray, seeds: np.ndarray, gradient: bool,
                 level: float | None = None, tail: float = 0.0):
    """b♯(y_i), b(z'_i), whether draw i resampled, whether it was bounded
    (:meth:`_Cloud.resampled`), ∇b♯(y_i) (or None), in chunks of draws."""
    K, N, n = Y.shape[0], cl.N, cl.n
    b_sharp, b_next = np.empty(K), np.empty(K)
    resampled = np.zeros(K, dtype=bool)
    bounded = np.zeros(K, dtype=bool)
    grad = np.empty((K, n)) if gradient else None
    rows = max(1, _CHUNK_BYTES // (8 * N * (n + 4)))  # w♯ rows and the draws' normals
    for k0 in range(0, K, rows):
        sl = slice(k0, min(K, k0 + rows))
        logS, q, G, W, trig = cl.sharp(Y[sl], gradient, trigger=True)
        b_sharp[sl] = cl.barrier(logS)
        b_next[sl] = b_sharp[sl]
        if grad is not None:
            grad[sl] = G
        if trig.size:
            b_next[trig + k0], bounded[trig + k0] = cl.resampled(W, q[trig], seeds[sl][trig],
                                                                  level, tail)
            resampled[trig + k0] = True
    return b_sharp, b_next, resampled, bounded, grad


def _whole_steps_observer(z, pred, sc, Y, seeds, kind):
    """The ``"observer"`` engine: b♯ and N_eff vectorised, then for each draw that may trigger
    the observer's own update and resample (whole beliefs, the draw's generator) and b(z')."""
    ob = sc.observer
    K = Y.shape[0]
    b_sharp, q = _sharp_and_neff(z, pred, Y, sc, kind)
    b_next = b_sharp.copy()
    resampled = np.zeros(K, dtype=bool)
    # triggered iff ⌊q⌋ ≤ N0 iff q < N0 + 1; the band 1e-10 covers the rounding of q here
    # against the update's own weights (resample decides on those).
    maybe = np.flatnonzero(q < (ob.N0 + 1.0) * (1.0 + 1e-10))
    for i in maybe:
        zs = update(z, pred, Y[i], sc)
        z1 = resample(zs, sc, draw_generator(int(seeds[i])), y=Y[i])
        if z1 is not zs:
            resampled[i] = True
            b_next[i] = barrier(z1, sc, kind)
    return b_sharp, b_next, resampled


def _gradients(z, pred, sc, Y, kind, engine):
    """∇b♯ at the rows of Y with the engine's arithmetic."""
    if engine == "numba":
        return _Cloud(z, pred, sc, kind, engine).sharp(Y, True, trigger=False)[2]
    return np.asarray(barrier_sharp_gradient(z, pred, Y, sc, kind=kind)).reshape(Y.shape)


def draw_steps(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u: np.ndarray,
    K: int,
    rng: np.random.Generator,
    disturbance: str | None = "uniform",
    *,
    gradient: bool = False,
    kind: str | None = None,
    engine: str | None = None,
    level: float | None = None,
    bound_tail: float = 0.0,
) -> StepDraws:
    """K independent draws of the observer's whole step after y = x + Δt(u + d) + ξ
    (method.md §6.4).

    ξ_i ~ N(0, Δ); d_i from ``disturbance``: ``"uniform"`` in the ball d̄𝔹, ``"worst"``
    d_i = −d̄ ∇b♯(y⁰_i)/‖∇b♯(y⁰_i)‖ at the drawn y⁰_i = x + Δt u + ξ_i (0 where the gradient is
    0), ``"none"`` d = 0. Then the observer's update z♯(y_i) and its resampling (its real scheme,
    as :func:`pcbfopt.observer.filter.update` and :func:`~pcbfopt.observer.filter.resample`
    compute them, with the draw's own generator :func:`draw_generator` (seeds[i])), and b(z'_i)
    with the bound ``kind`` (default the scenario's). ``t`` is t_k: the step's law does not
    depend on it (kept so that every per-step call takes (x, t, u)).

    Vectorised over draws: b♯(y_i), N_eff(z♯(y_i)) (and ∇b♯(y_i) with ``gradient``) in one pass
    over the particles per draw; where the resampling does not trigger, z' = z♯ and
    b(z'_i) = b♯(y_i); where it does, b(z'_i) from the ancestors of the scheme (systematic: a
    merge of the draw's uniforms with the cumulative weights; paper: the copies' counts), the
    jittered intents of the copies and the fresh particles — the Kalman parts x̂, P of z' do not
    enter b, so no belief is built. ``engine`` (:data:`ENGINES`): "numba", "numpy" (the same
    random numbers, results equal to ~1e-12) or "observer" (the observer's own update and
    resample per triggered draw, the independent computation; the same random numbers too).
    Random numbers, all from ``rng`` in this order: ξ (K, n), d's direction (K, n) and radius
    (K,) (uniform only), the K resampling seeds; each triggered draw's resampling then draws from
    its own generator exactly what ``resample`` draws (the systematic uniform, the copies'
    jitter normals, the fresh particles' normals and uniforms).

    Bounded draws (a check's, method.md §6.4 step 2): with a ``level``, a ``bound_tail`` η > 0,
    an observer with jitter and the "numba" or "numpy" engine, a triggered draw whose jittered
    bound at its own counts (method.md §7, δ = η) is ≥ level is decided by it: its U is drawn,
    its jitter and fresh particles are not, ``bounded[i]`` is True and ``b_next[i]`` is the
    bound (P[b(z'_i) < b_next[i] | y_i, U_i] ≤ η). The draws and their seeds are the same as
    without it; the StepDraws's ``tail`` is η then, else 0.
    """
    x, t, u = _check_step(z, pred, sc, x, t, u)
    K = _check_count("K", K)
    rng = _check_rng(rng)
    disturbance = _check_disturbance(sc, disturbance)
    kind = bound_kind(sc, None, kind)
    engine = _check_engine(engine)
    tail = bounded_tail(sc, bound_tail, engine)
    if level is None:
        tail = 0.0
    else:
        level = _check_real("level", level, "None or a finite number (the event's level)")
    n, dt, dbar = sc.n, sc.dt, sc.dbar
    chol = np.linalg.cholesky(sc.observer.Delta)
    xi = rng.standard_normal((K, n)) @ chol.T
    y0 = x + dt * u + xi
    if disturbance == "uniform":
        g = rng.standard_normal((K, n))
        nrm = np.linalg.norm(g, axis=1, keepdims=True)
        rad = dbar * rng.random(K) ** (1.0 / n)
        d = g / np.where(nrm > 0, nrm, 1.0) * rad[:, None]
    elif disturbance == "worst":
        gw = _gradients(z, pred, sc, y0, kind, engine)
        nrm = np.linalg.norm(gw, axis=1, keepdims=True)
        d = np.where(nrm > 0, -dbar * gw / np.where(nrm > 0, nrm, 1.0), 0.0)
    else:
        d = np.zeros((K, n))
    seeds = rng.integers(0, _SEED_HI, size=K, dtype=np.int64)
    y = y0 + dt * d
    if engine == "observer":
        b_sharp, b_next, resampled = _whole_steps_observer(z, pred, sc, y, seeds, kind)
        bounded = np.zeros(K, dtype=bool)
        grad = _gradients(z, pred, sc, y, kind, engine) if gradient else None
    else:
        cl = _Cloud(z, pred, sc, kind, engine)
        b_sharp, b_next, resampled, bounded, grad = _whole_steps(cl, y, seeds, gradient, level,
                                                                 tail)
    return StepDraws(
        u=u, y=y, d=d, xi=xi, seeds=seeds, b_sharp=b_sharp, b_next=b_next, resampled=resampled,
        grad=grad, disturbance=disturbance, kind=kind, bounded=bounded, tail=tail,
    )


# ============================================================================ the rows (step 1)
def sampled_rows(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    x: np.ndarray,
    t: float,
    u_nom: np.ndarray,
    rng: np.random.Generator,
    K: int = 200,
    *,
    level: float | None = None,
    margin: float = 0.0,
    disturbance: str | None = None,
    kind: str | None = None,
    engine: str | None = None,
    bound_tail: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, StepDraws]:
    """The scenario constraints of method.md §6.4 step 1 as rows ``G u ≤ h`` (G (K, n), h (K,)).

    K draws ω_i at u_nom (common random numbers: the same ω_i for every u), r_i the resampling
    loss b♯(y_i) − b(z'_i) of draw i, and the constraint linear in u

        b♯(y_i) + Δt ∇b♯(y_i)ᵀ(u − u_nom) − r_i − margin ≥ level,

    i.e. G_i = −Δt ∇b♯(y_i), h_i = b(z'_i) − Δt ∇b♯(y_i)ᵀ u_nom − margin − level. ``level``
    None takes :func:`sampled_level`; ``engine`` as for :func:`draw_steps`; ``bound_tail`` η > 0:
    a triggered draw whose jittered bound clears the level takes that bound as its b(z'_i)
    (:func:`draw_steps`), a row more cautious than the whole draw's, its jitter not drawn
    (:func:`pcbfopt.program.sampled.solve_sampled` keeps 0: docs/performance.md). Returns (G,
    h, the draws).
    """
    x, t, u_nom = _check_step(z, pred, sc, x, t, u_nom)
    margin = _check_real("margin", margin, "a finite number >= 0", lo=0.0)
    kind = bound_kind(sc, None, kind)
    if level is None:
        level = sampled_level(z, sc, kind)
    level = _check_real("level", level, "a finite number (the event's level) or None")
    dr = draw_steps(z, pred, sc, x, t, u_nom, K, rng, disturbance, gradient=True, kind=kind,
                    engine=engine, level=level, bound_tail=bound_tail)
    assert dr.grad is not None
    G = -sc.dt * dr.grad
    h = dr.b_next - sc.dt * (dr.grad @ u_nom) - margin - level
    return G, h, dr


# ============================================================================ the check (step 2)
def verify_step(
    z: Belief,
    pred: Prediction,
    sc: Scenario,
    *,
    x: np.ndarray,
    t: float,
    u: np.ndarray,
    rng: np.random.Generator,
    M: int = 500,
    confidence: float = 0.99,
    level: float | None = None,
    disturbance: str | None = None,
    kind: str | None = None,
    bound_tail: float = BOUND_TAIL,
) -> Verification:
    """The a-posteriori check of any control u for one step (method.md §1.4 ``po.verify_step``,
    §6.4 step 2).

    M fresh draws of the observer's whole step at u (:func:`draw_steps`), c = #{b(z'_i) ≥ level},
    p̂ = c/M, p_lo = the one-sided Clopper–Pearson lower bound at ``confidence``
    (:func:`clopper_pearson_lower`); verified iff p_lo ≥ 1 − δ_f, δ_f = 1 − (1 − δ1)(1 − δ2)
    from the scenario. ``level`` None: α b(z) or b(z) − β (:func:`sampled_level`).
    ``disturbance`` None: the scenario's (``"uniform"`` when it has none). The statement, under
    that law of d and against the observer as configured: with confidence ``confidence`` over
    the draws, P[b(z') ≥ level | z, u] ≥ p_lo. With M draws p_lo ≤ (1 − confidence)^{1/M}, so
    a check can only succeed when that is ≥ 1 − δ_f (M ≥ 230 at the defaults).

    Against an observer with jitter the draws may be bounded (:func:`draw_steps`, η =
    ``bound_tail``; 0 computes every draw whole): x_i = 1 for a bounded draw, else 1{b(z'_i) ≥
    level}. The x_i are i.i.d. with E x ≤ P[E] + P[bounded, not E] ≤ P[E] + η, so
    P[E] ≥ p_lo_CP − η, and p_lo is that.
    """
    t0 = time.perf_counter()
    x, t, u = _check_step(z, pred, sc, x, t, u)
    M = _check_count("M", M)
    conf = _check_unit("confidence", confidence)
    disturbance = _check_disturbance(sc, disturbance)
    kind = bound_kind(sc, None, kind)
    if level is None:
        level = sampled_level(z, sc, kind)
    level = _check_real("level", level, "a finite number (the event's level) or None")
    rng = _check_rng(rng)
    dr = draw_steps(z, pred, sc, x, t, u, M, rng, disturbance, kind=kind, level=level,
                    bound_tail=bound_tail)
    return verdict(dr, level, conf, sc, t0=t0)


def verdict(
    draws: StepDraws,
    level: float,
    confidence: float,
    sc: Scenario,
    *,
    rounds: int = 1,
    margins: tuple[float, ...] = (0.0,),
    t0: float | None = None,
    looks: int = 1,
) -> Verification:
    """The :class:`Verification` of fresh ``draws`` at ``level`` (method.md §6.4 step 2): c =
    #{b(z'_i) ≥ level}, p_lo = :func:`clopper_pearson_lower` (c, M, ``confidence``) − the
    draws' tail η (their bounded draws', :func:`verify_step`), verified iff p_lo ≥ 1 − δ_f.
    ``margins`` the margin of every round so far (the last is ``margin``);
    ``t0`` the ``time.perf_counter()`` the seconds count from (default: now); ``looks`` the looks
    the check took."""
    if not isinstance(draws, StepDraws):
        raise ParameterError.of("draws", type(draws).__name__, "the StepDraws of draw_steps")
    conf = _check_unit("confidence", confidence)
    level = _check_real("level", level, "a finite number (the event's level)")
    t0 = time.perf_counter() if t0 is None else t0
    disturbance, margin = draws.disturbance, (margins[-1] if margins else 0.0)
    b_next = draws.b_next
    M = int(b_next.shape[0])
    c = int(np.count_nonzero(b_next >= level))
    p_lo = max(0.0, clopper_pearson_lower(c, M, conf) - draws.tail)
    df = _delta_f(sc.privacy.delta1, sc.privacy.delta2)
    return Verification(
        verified=bool(p_lo >= 1.0 - df), p_hat=c / M, p_lo=p_lo, draws=M, failures=M - c,
        rounds=rounds, margin=float(margin), seconds=time.perf_counter() - t0, level=float(level),
        confidence=conf, delta_f=df, disturbance=disturbance, margins=tuple(margins),
        looks=looks, bounded=int(np.count_nonzero(draws.bounded)), bound_tail=draws.tail,
    )
