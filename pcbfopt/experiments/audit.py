"""The paper audit: each claim method.md §11 lists as false, and each that holds,
reproduced with numbers.

:func:`run_audit` returns :class:`AuditRow` (claim, what the paper says, what is measured, holds?)
rows; :func:`to_markdown` prints them as a table. Every number comes from the library's own
functions (leakage, certificates, observer, closed loop) evaluated on explicit examples, random
beliefs or Monte-Carlo draws, all seeded.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.observer.belief import Belief
from pcbfopt.scenario import Scenario

__all__ = [
    "AuditRow",
    "run_audit",
    "run_audit_command",
    "to_markdown",
    "AUDITS",
    "theorem1_example",
    "theorem1_random",
    "unit_dependence",
    "effective_mass",
    "gradient_formula",
    "u_b_scaling",
    "lemma1",
    "lemma1_state",
    "lemma2",
    "lemma2_state",
    "sup_infinite",
    "theorem2_iteration",
    "freezing",
]


@dataclass(frozen=True)
class AuditRow:
    """One audited claim: ``holds`` is True when the paper's statement is confirmed; ``ref`` is
    its section of docs/method.md (§11 for the paper's errata)."""

    claim: str
    paper_says: str
    measured: str
    holds: bool
    ref: str = ""
    values: dict[str, Any] = field(default_factory=dict)

    def row(self) -> dict[str, Any]:
        return {
            "ref": self.ref,
            "claim": self.claim,
            "paper_says": self.paper_says,
            "measured": self.measured,
            "holds": self.holds,
        }


def to_markdown(rows: list[AuditRow]) -> str:
    """The audit as a markdown table (ref, claim, paper says, measured, holds?)."""
    out = ["| method.md | claim | the paper says | measured | holds? |", "|---|---|---|---|---|"]
    for r in rows:
        cells = [r.ref, r.claim, r.paper_says, r.measured, "yes" if r.holds else "**no**"]
        out.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- helpers
def _belief(x, r, t, w, xhat=None, P=None) -> Belief:
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    N, n = x.shape
    xhat = np.zeros((N, n)) if xhat is None else np.asarray(xhat, dtype=np.float64)
    P = np.broadcast_to(np.eye(n), (N, n, n)).copy() if P is None else np.asarray(P, float)
    w = np.asarray(w, dtype=np.float64)
    with np.errstate(divide="ignore"):
        lw = np.log(w / w.sum())
    return Belief(x, np.asarray(r, float), np.asarray(t, float), xhat, P, lw)


def _random_belief(rng: np.random.Generator, sc: Scenario, K: int) -> Belief:
    """K particles around θ*, each at its own log-uniform spread (0.1–5 σ per channel), with
    Gaussian log-weights (sd 2)."""
    n, ob = sc.n, sc.observer
    s = np.exp(rng.uniform(np.log(0.1), np.log(5.0), size=(K, 3)))
    x = sc.task.x + ob.sigma_x * s[:, :1] * rng.standard_normal((K, n))
    r = np.abs(sc.task.r + ob.sigma_r * s[:, 1] * rng.standard_normal(K)) + 1e-6
    t = np.abs(sc.task.t + ob.sigma_t * s[:, 2] * rng.standard_normal(K)) + 1e-6
    w = np.exp(2.0 * rng.standard_normal(K))
    return _belief(x, r, t, w)


def _fmt(v: float, p: int = 3) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return str(v)
    return f"{v:.{p}g}"


# --------------------------------------------------------------- method.md §11.1 Theorem 1
def theorem1_example(samples: int = 20000, seed: int = 0) -> AuditRow:
    """method.md §11.1's example: n = 2, σ_x = 1, σ_r = σ_t = 0.5, θ* = (6, 4, 1, 10); particles θ*
    (weight 0.01) and (−6, −6, 2, 20) (0.99). Exact KL ≈ log 100 = 4.61."""
    from pcbfopt.leakage.bounds import exact_kl, lower_bound

    sc = Scenario.default()
    z = _belief([[6.0, 4.0], [-6.0, -6.0]], [1.0, 2.0], [10.0, 20.0], [0.01, 0.99])
    kl, se = exact_kl(z, sc, samples=samples, rng=np.random.default_rng(seed))
    lb = {k: lower_bound(z, sc, kind=k) for k in ("paper", "joint", "sound")}
    return AuditRow(
        claim="Theorem 1: H(z) ≥ C − Σ_ν log S_ν(z) (two-particle example)",
        paper_says="lower bound on the leakage",
        measured=(
            f"exact KL {kl:.2f} (± {se:.1g}); printed bound {lb['paper']:.2f}, "
            f"joint {lb['joint']:.2f}, sound {lb['sound']:.2f}"
        ),
        holds=bool(lb["paper"] <= kl + 3 * se),
        ref="§11.1, Thm 1",
        values={"exact_kl": kl, "se": se, **lb},
    )


def theorem1_random(
    beliefs: int = 300, samples: int = 20000, seed: int = 0, max_particles: int = 6
) -> list[AuditRow]:
    """Theorem 1's printed bound, the valid bounds (joint, marginals, sound) and the upper bound
    H̄ against a Monte-Carlo KL on random beliefs (1–``max_particles`` particles around θ*).

    A bound "exceeds" the KL when it is above it by more than 3 standard errors + 1e-9.
    """
    from pcbfopt.leakage.bounds import exact_kl, lower_bound, lower_bound_terms, upper_bound

    sc = Scenario.default()
    rng = np.random.default_rng(seed)
    ex: dict[str, list[float]] = {"paper": [], "sound": [], "joint": [], "marg": [], "upper": []}
    for _ in range(beliefs):
        z = _random_belief(rng, sc, int(rng.integers(1, max_particles + 1)))
        kl, se = exact_kl(z, sc, samples=samples, rng=rng)
        tol = 3 * se + 1e-9
        terms = lower_bound_terms(z, sc)
        ex["paper"].append(lower_bound(z, sc, "paper") - kl - tol)
        ex["sound"].append(lower_bound(z, sc, "sound") - kl - tol)
        ex["joint"].append(terms["joint"] - kl - tol)
        ex["marg"].append(max(terms["x"], terms["r"], terms["t"]) - kl - tol)
        ex["upper"].append(kl - upper_bound(z, sc) - tol)
    a = {k: np.array(v) for k, v in ex.items()}
    cnt = {k: int(np.sum(v > 0)) for k, v in a.items()}
    mx = {k: float(np.max(v + 0)) for k, v in a.items()}
    paper_row = AuditRow(
        claim="Theorem 1 on random beliefs",
        paper_says="C − Σ_ν log S_ν ≤ H(z) for every z",
        measured=(
            f"exceeds the Monte-Carlo KL in {cnt['paper']} of {beliefs} beliefs "
            f"(by up to {max(mx['paper'], 0):.2f} nats beyond 3 s.e.)"
        ),
        holds=cnt["paper"] == 0,
        ref="§11.1, Thm 1",
        values={"exceed": cnt["paper"], "max_excess": mx["paper"], "beliefs": beliefs},
    )
    valid_row = AuditRow(
        claim="valid lower bounds (joint, marginal, sound = max) and upper bound H̄",
        paper_says="H̄ ≥ H (§4.1); joint/marginal bounds are pcbfopt's corrections",
        measured=(
            f"violations beyond 3 s.e. in {beliefs} beliefs: joint {cnt['joint']}, "
            f"marginals {cnt['marg']}, sound {cnt['sound']}, H̄ {cnt['upper']}"
        ),
        holds=cnt["joint"] == cnt["marg"] == cnt["sound"] == cnt["upper"] == 0,
        ref="§3.3",
        values=cnt,
    )
    return [paper_row, valid_row]


def unit_dependence(scale: float = 100.0, samples: int = 20000, seed: int = 0) -> AuditRow:
    """Theorem 1's constant carries σ_x^{n−1}: measuring lengths in a unit ``scale`` times
    smaller (R, goals, σ_x, particles × scale) leaves the KL unchanged but moves the printed
    bound by (n − 1) log scale."""
    from pcbfopt.leakage.bounds import exact_kl, lower_bound

    sc = Scenario.default()
    d, ob = sc.domain, sc.observer
    sc2 = sc.with_(
        domain={"R": d.R * scale},
        task={"goal": (sc.task.x * scale).tolist()},
        agent={"x0": (sc.agent.x0 * scale).tolist()},
        observer={"sigma_x": ob.sigma_x * scale},
    )
    x = np.array([[5.0, 3.0], [-2.0, 4.0], [6.5, 4.5]])
    r, t, w = [1.2, 0.8, 1.0], [9.0, 15.0, 11.0], [0.5, 0.2, 0.3]
    z1 = _belief(x, r, t, w)
    z2 = _belief(x * scale, r, t, w)
    kl1, _ = exact_kl(z1, sc, samples=samples, rng=np.random.default_rng(seed))
    kl2, _ = exact_kl(z2, sc2, samples=samples, rng=np.random.default_rng(seed))
    p1, p2 = lower_bound(z1, sc, "paper"), lower_bound(z2, sc2, "paper")
    s1, s2 = lower_bound(z1, sc, "sound"), lower_bound(z2, sc2, "sound")
    return AuditRow(
        claim="Theorem 1's bound is independent of the unit of length",
        paper_says="C = −log(σ_x^{1−n}(e/2)^{(n+2)/2}) is 'a constant depending only on "
        "system parameters'",
        measured=(
            f"lengths ×{scale:g}: exact KL {kl1:.3f} → {kl2:.3f}; printed bound {p1:.3f} → "
            f"{p2:.3f} (shift {p2 - p1:.3f} = (n−1) log {scale:g} = {math.log(scale):.3f}); "
            f"sound bound {s1:.3f} → {s2:.3f}"
        ),
        holds=bool(abs(p2 - p1) < 1e-9),
        ref="§11.1",
        values={"kl": (kl1, kl2), "paper": (p1, p2), "sound": (s1, s2)},
    )


# --------------------------------------------------------------- method.md §11.5
def effective_mass() -> AuditRow:
    """method.md §11.5: N = 10, w = (0.501, 0.499, ε, …): N_eff = 1, 1 − w_eff = 0.499 > bound."""
    from pcbfopt.leakage.bounds import effective_mass_bound
    from pcbfopt.observer.filter import effective_sample_size

    N = 10
    eps = 1e-12
    w = np.array([0.501, 0.499] + [eps] * (N - 2))
    w /= w.sum()
    neff = effective_sample_size(w)
    top = np.sort(w)[::-1][:neff]
    lhs = 1.0 - top.sum()
    rhs = effective_mass_bound(N, neff)
    return AuditRow(
        claim="effective-mass bound [wang2025effective, Prop. 1]",
        paper_says="1 − w_eff ≤ ((N−N_eff)/N)(1 − sqrt((N−N_eff−1)/((N_eff+1)(N−1))))",
        measured=f"N = {N}, w = (0.501, 0.499, ≈0, …): N_eff = {neff}, 1 − w_eff = {lhs:.3f} > "
        f"{rhs:.3f}",
        holds=bool(lhs <= rhs),
        ref="§11.5",
        values={"N_eff": neff, "lhs": lhs, "rhs": rhs},
    )


# --------------------------------------------------------------- method.md §11.3 gradient
def _grad_fd(f: Callable[[np.ndarray], np.ndarray], y: np.ndarray, h: float) -> np.ndarray:
    """Central finite differences of a vector function f: (n,) → (N,), returns (N, n)."""
    n = y.size
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        cols.append((f(y + e) - f(y - e)) / (2 * h))
    return np.column_stack(cols)


def gradient_formula(seed: int = 0) -> list[AuditRow]:
    """method.md §11.3: ∇_y log r_j(y) = Δ⁻¹(x̂_j − μ♯(y)) against finite differences, for the
    fixed-x̂ likelihood N(y; x̂_j, Δ), the innovation likelihood N(y; x̂⁻_j, P⁻+Δ) (with x̂♯),
    and the paper filter's printed posterior likelihood N(y; x̂♯_j(y), Δ); and the growth of
    the gradient with ‖y‖ when the M_j differ (no global Lipschitz constant)."""
    from pcbfopt.observer.filter import Prediction, log_likelihood_ratio, predict

    sc = Scenario.default()
    Delta = sc.Delta
    Dinv = np.linalg.inv(Delta)
    rng = np.random.default_rng(seed)
    n = sc.n
    N = 4
    xhat = np.array([2.0, 1.0]) + 0.1 * rng.standard_normal((N, n))
    xg = np.tile(sc.task.x, (N, 1))
    w = np.array([0.4, 0.3, 0.2, 0.1])
    P_eq = np.broadcast_to(4.0 * Delta, (N, n, n)).copy()
    z_eq = _belief(xg, [1.0] * N, [10.0] * N, w, xhat=xhat, P=P_eq)  # equal λ, equal P
    y0 = xhat.mean(axis=0) + np.array([0.03, -0.02])

    def formula(centres: np.ndarray, z: Belief, pred, y: np.ndarray) -> np.ndarray:
        lr = log_likelihood_ratio(z, pred, y)
        ws = z.w * np.exp(lr)
        mu = ws @ centres
        return (centres - mu) @ Dinv.T

    def rel_err(z: Belief, pred, centres_of_y) -> float:
        f = lambda yy: log_likelihood_ratio(z, pred, yy)  # noqa: E731
        g_fd = _grad_fd(f, y0, 1e-6)
        g_f = formula(centres_of_y(y0), z, pred, y0)
        return float(np.max(np.abs(g_fd - g_f)) / np.max(np.abs(g_fd)))

    # fixed-x̂: a = x̂, M = Δ⁻¹
    Sinv = np.linalg.inv(P_eq + Delta)
    fixed = Prediction(
        a=xhat, M=np.broadcast_to(Dinv, (N, n, n)).copy(), c=np.zeros(N), prior=P_eq,
        Sinv=Sinv, filter="consistent",
    )
    e_fixed = rel_err(z_eq, fixed, lambda y: xhat)
    # innovation likelihood (consistent filter), formula with x̂♯_j(y) = a_j + K_j (y − a_j)
    pc = predict(z_eq, sc)
    K = pc.Pminus @ pc.Sinv

    def sharp(pred):
        return lambda y: pred.a + np.einsum("jik,jk->ji", K, y - pred.a)

    e_innov = rel_err(z_eq, pc, sharp(pc))
    # printed posterior likelihood (paper filter): N(y; x̂♯_j(y), Δ)
    scp = sc.with_(observer={"filter": "paper"})
    pp = predict(z_eq, scp, rng=np.random.default_rng(seed))
    Kp = pp.Pminus @ pp.Sinv
    e_post = rel_err(
        z_eq, pp, lambda y: pp.a + np.einsum("jik,jk->ji", Kp, y - pp.a)
    )
    # unequal M_j: gradient norm at ‖y‖ growing, against the paper's L = ‖Δ⁻¹‖ D
    P_un = np.array([(1.0 + 3.0 * j) * Delta for j in range(N)])
    z_un = _belief(xg, [1.0] * N, [10.0] * N, w, xhat=xhat, P=P_un)
    pu = predict(z_un, sc)
    D = max(np.linalg.norm(xhat[i] - xhat[j]) for i in range(N) for j in range(N))
    L = float(np.linalg.norm(Dinv, 2) * D)
    gnorm = []
    for s in (1.0, 10.0, 100.0):
        yy = y0 + s * np.array([1.0, 0.0])
        g = _grad_fd(lambda v: log_likelihood_ratio(z_un, pu, v), yy, 1e-5 * max(1.0, s))
        gnorm.append(float(np.max(np.linalg.norm(g, axis=1))))
    rows = [
        AuditRow(
            claim="gradient ∇_y log r_j = Δ⁻¹(x̂_j − μ♯) for the fixed-x̂ likelihood N(y; x̂_j, Δ)",
            paper_says="exact (a direct computation)",
            measured=f"relative error against finite differences {e_fixed:.1g}",
            holds=e_fixed < 1e-5,
            ref="§11.3",
            values={"rel_err": e_fixed},
        ),
        AuditRow(
            claim="same formula for the innovation likelihood N(y; x̂⁻_j, P⁻+Δ), with x̂♯_j",
            paper_says="(not stated; method.md §11.3: exact)",
            measured=f"relative error {e_innov:.1g} (equal P⁻_j)",
            holds=e_innov < 1e-5,
            ref="§11.3",
            values={"rel_err": e_innov},
        ),
        AuditRow(
            claim="same formula for the printed posterior likelihood N(y; x̂♯_j(y), Δ)",
            paper_says="p(y | x̂_j) ~ N(x̂_j, Δ) 'by the weight update'",
            measured=f"relative error {e_post:.2g}",
            holds=e_post < 1e-5,
            ref="§11.3",
            values={"rel_err": e_post},
        ),
        AuditRow(
            claim="‖∇_y log r_j(y)‖ ≤ L = ‖Δ⁻¹‖ D uniformly in y (eq. lip)",
            paper_says="a global Lipschitz constant",
            measured=(
                f"unequal M_j: max_j ‖∇ log r_j‖ = {gnorm[0]:.3g}, {gnorm[1]:.3g}, "
                f"{gnorm[2]:.3g} at ‖y − ȳ‖ ≈ 1, 10, 100 vs L = {L:.3g}"
            ),
            holds=bool(max(gnorm) <= L * (1 + 1e-6)),
            ref="§11.3",
            values={"grad_norms": gnorm, "L": L},
        ),
    ]
    return rows


# --------------------------------------------------------------- method.md §11.2 u_b
def u_b_scaling() -> AuditRow:
    """method.md §11.2: the printed u_b = μu_p + (1−μ)(x_q(t_{k+1}) − x_k) lacks 1/Δt. At μ = 0 on
    the default scenario (line reference, no disturbance) it lags the reference and leaves the
    envelope; with the 1/Δt it tracks exactly. A direct loop, independent of the library."""
    sc = Scenario.default()
    dt = sc.dt
    K = int(round(sc.task.t / dt))
    x_pr = sc.agent.x0.copy()
    x_ok = sc.agent.x0.copy()
    worst_pr = worst_ok = 0.0
    first_out = None
    for k in range(K):
        xq = sc.reference((k + 1) * dt)
        x_pr = x_pr + dt * (xq - x_pr)  # printed u_b, μ = 0
        x_ok = x_ok + dt * (xq - x_ok) / dt  # with 1/Δt
        rho = sc.envelope((k + 1) * dt)
        e_pr = float(np.linalg.norm(x_pr - xq))
        worst_pr = max(worst_pr, e_pr - rho)
        worst_ok = max(worst_ok, float(np.linalg.norm(x_ok - xq)) - rho)
        if first_out is None and e_pr > rho:
            first_out = round((k + 1) * dt, 10)
    return AuditRow(
        claim="u_b = μu_p + (1−μ)(x_q(t_{k+1}) − x_k) with x_k + Δt u_p = ȳ",
        paper_says="x_{k+1} ≈ μȳ + (1−μ)x_q(t_{k+1}) (proof of Lemma 1)",
        measured=(
            f"μ = 0, Δt = {dt:g}: the printed u_b leaves the envelope at t = {first_out} s "
            f"(max excess {worst_pr:.2f}); with 1/Δt the excess is {worst_ok:.1g} (never out)"
        ),
        holds=first_out is None,
        ref="§11.2",
        values={"first_out": first_out, "excess": worst_pr},
    )


# --------------------------------------------------------------- method.md §11.2 Lemma 1
def _cp_text(k: int, n: int, bound: float) -> tuple[str, bool]:
    """'p̂ (95 % CP lower/upper)' and whether the one-sided lower bound reaches ``bound``."""
    from pcbfopt.experiments.montecarlo import clopper_pearson

    lo = clopper_pearson(k, n, 0.95, "lower")[0]
    hi = clopper_pearson(k, n, 0.95, "upper")[1]
    p = k / n
    if lo >= bound:
        return f"{p:.4f} (95 % CP ≥ {lo:.4f})", True
    return f"{p:.4f} (95 % CP ≤ {hi:.4f})", False


def lemma1_state(sc: Scenario | None = None, s: float = 0.1, t: float = 2.0):
    """A one-step state where the reference passes through the Chebyshev centre (method.md §11.2).

    Three particles with x̂ at p* = x_q(t_{k+1}) and p* ± (s, 0); θ* on the centre particle, two
    far intents on the others; equal weights. The prediction is the fixed-x̂ likelihood
    N(y; x̂_j, Δ) of the paper's reading (a = x̂, M = Δ⁻¹), so the paper mode's r_j are exactly
    the update's and only the Δ_b formula is under test. Returns (sc, z, pred, x_k, t_k).
    """
    from pcbfopt.observer.filter import Prediction

    sc = Scenario.default() if sc is None else sc
    n, dt = sc.n, sc.dt
    p = sc.reference(t + dt)
    off = np.zeros(n)
    off[0] = s
    xhat = np.array([p, p + off, p - off])
    far = [sc.task.x, -np.full(n, 5.0) / np.sqrt(n) * 1.2, np.r_[-5.0, 5.0, np.zeros(n - 2)]]
    z = _belief(far, [sc.task.r, 2.0, 0.5], [sc.task.t, 20.0, 5.0], [1, 1, 1], xhat=xhat,
                P=np.broadcast_to(sc.Delta, (3, n, n)).copy())
    Dinv = np.linalg.inv(sc.Delta)
    _, logdet = np.linalg.slogdet(2 * np.pi * sc.Delta)
    P = z.P
    pred = Prediction(
        a=xhat.copy(), M=np.broadcast_to(Dinv, (3, n, n)).copy(), c=np.full(3, -0.5 * logdet),
        prior=P.copy(), Sinv=np.linalg.inv(P + sc.Delta), filter="consistent",
    )
    return sc, z, pred, sc.reference(t), t


def _lemma1_draws(sc, z, pred, x, t, mu, ybar, draws, rng):
    """b(z♯) for ``draws`` observations y = u_b(μ) landing + Δt d + ξ (d uniform, ξ ~ N(0, Δ))."""
    from pcbfopt.experiments.simulate import uniform_ball
    from pcbfopt.leakage.bounds import bounds_from_log_S, log_S
    from pcbfopt.observer.filter import update

    dt = sc.dt
    target = mu * np.asarray(ybar) + (1 - mu) * sc.reference(t + dt)
    chol = np.linalg.cholesky(sc.Delta)
    out = {"sound": [], "paper": []}
    for _ in range(draws):
        y = target + dt * uniform_ball(rng, sc.n, sc.dbar) + chol @ rng.standard_normal(sc.n)
        zs = update(z, pred, y, sc)
        bd = bounds_from_log_S(log_S(zs, sc), sc.n, sc.observer.sigma_x)
        out["sound"].append(bd["sound"] - sc.privacy.gamma)
        out["paper"].append(bd["paper"] - sc.privacy.gamma)
    return {k: np.array(v) for k, v in out.items()}


def lemma1(draws: int = 2000, seed: int = 0, mu: float = 0.0) -> list[AuditRow]:
    """Lemma 1 by Monte Carlo (``draws`` one-step draws) at :func:`lemma1_state`: the printed
    Δ_b = μA1 + (1−μ)B1, the proof's A1 + (1−μ)B1 and the sound Δ_b, each against 1 − δ1;
    and the sound Δ_b under the real (consistent) filter at the same belief."""
    from pcbfopt.leakage.bounds import lower_bound
    from pcbfopt.observer.filter import predict
    from pcbfopt.pcbf.step import certificates

    sc, z, pred, x, t = lemma1_state()
    rng = np.random.default_rng(seed)
    bound = 1 - sc.privacy.delta1
    cp = certificates(z, pred, sc, x=x, t=t, mode="paper", mu=mu)
    cs = certificates(z, pred, sc, x=x, t=t, mode="sound", mu=mu)
    bsharp = _lemma1_draws(sc, z, pred, x, t, mu, cs.chebyshev_center, draws, rng)
    b0p = lower_bound(z, sc, "paper") - sc.privacy.gamma
    b0s = lower_bound(z, sc, "sound") - sc.privacy.gamma
    printed = cp.Delta_b
    A1, B1 = cp.A1, cp.B1
    if A1 is None or B1 is None:  # None: not finite
        raise TypeError("the paper-mode certificates give no A1, B1 at Lemma 1's state")
    proof = A1 + (1 - mu) * B1
    tp, ts = 1e-9 * (1 + abs(b0p)), 1e-9 * (1 + abs(b0s))  # rounding slack
    k_pr = int(np.sum(bsharp["paper"] >= b0p - printed - tp))
    k_pf = int(np.sum(bsharp["paper"] >= b0p - proof - tp))
    k_s = int(np.sum(bsharp["sound"] >= b0s - cs.Delta_b - ts))
    t_pr, h_pr = _cp_text(k_pr, draws, bound)
    t_pf, h_pf = _cp_text(k_pf, draws, bound)
    t_s, h_s = _cp_text(k_s, draws, bound)
    drop = b0p - bsharp["paper"]
    # the real filter at the same belief: its own prediction, sound certificates
    pr = predict(z, sc)
    cr = certificates(z, pr, sc, x=x, t=t, mode="sound", mu=mu)
    br = _lemma1_draws(sc, z, pr, x, t, mu, cr.chebyshev_center, draws, rng)
    k_r = int(np.sum(br["sound"] >= b0s - cr.Delta_b - ts))
    t_r, h_r = _cp_text(k_r, draws, bound)
    where = (
        f"D_q = {cp.D_q:.2g} (x_q(t_k+1) = ȳ), μ = {mu:g}, {draws} draws"
    )
    return [
        AuditRow(
            claim="Lemma 1 with the printed Δ_b = μA1 + (1−μ)B1",
            paper_says=f"P[b(z♯) ≥ b(z) − Δ_b] ≥ 1 − δ1 = {bound:g}",
            measured=(
                f"{where}: Δ_b = {printed:.3g}, median drop of b {np.median(drop):.3g}; "
                f"P = {t_pr}"
            ),
            holds=h_pr,
            ref="§11.2, Lemma 1",
            values={"printed": printed, "successes": k_pr, "draws": draws},
        ),
        AuditRow(
            claim="Lemma 1 with the proof's Δ_b = A1 + (1−μ)B1 (linear G)",
            paper_says="(what the proof shows)",
            measured=f"{where}: Δ_b = {proof:.3g}; P = {t_pf}",
            holds=h_pf,
            ref="§11.2, Lemma 1",
            values={"proof": proof, "successes": k_pf},
        ),
        AuditRow(
            claim="sound Δ_b = c_B(ψ + g((1−μ)D_q + e)), same state",
            paper_says="(pcbfopt's correction)",
            measured=f"Δ_b = {cs.Delta_b:.3g}; P = {t_s}; under the real consistent filter "
            f"(Δ_b = {cr.Delta_b:.3g}): P = {t_r}",
            holds=h_s and h_r,
            ref="§4.7, Lemma 1",
            values={"sound": cs.Delta_b, "successes": (k_s, k_r)},
        ),
    ]


# --------------------------------------------------------------- method.md §11.4 Lemma 2
def lemma2_state(sc: Scenario | None = None, seed: int = 0, steps: int = 3):
    """A belief z whose update z♯ triggers the paper's resampling (N_eff(z♯) ≤ N0): a few
    observer steps along the reference from the prior (N = 200, N0 = 100, paper resampling).
    Returns (sc, z, pred, y)."""
    from pcbfopt.observer.filter import effective_sample_size, predict, resample, update

    sc = Scenario.default().with_(observer={"N": 200, "N0": 100}) if sc is None else sc
    rng = np.random.default_rng(seed)
    chol = np.linalg.cholesky(sc.Delta)
    z = Belief.initial(sc, sc.agent.x0, rng)
    k = 0
    while True:
        pred = predict(z, sc, rng)
        y = sc.reference((k + 1) * sc.dt) + chol @ rng.standard_normal(sc.n)
        zs = update(z, pred, y, sc)
        if k >= steps and effective_sample_size(zs) <= sc.observer.N0:
            return sc, z, pred, y
        z = resample(zs, sc, rng, y=y)
        k += 1
        if k > 200:  # pragma: no cover - the default scenario resamples within a few steps
            raise RuntimeError("no resampling state found")


def lemma2(draws: int = 2000, seed: int = 0) -> list[AuditRow]:
    """Lemma 2 by Monte Carlo: ``draws`` resamplings of one z♯ ∈ Z0, event b(z') ≥ b(z♯) − Δ_r
    against 1 − δ2 (paper and sound), and how conservative Δ_r is: the empirical (1 − δ2)
    quantile of b(z♯) − b(z')."""
    from pcbfopt.leakage.bounds import bounds_from_log_S, log_S
    from pcbfopt.observer.filter import resample, update
    from pcbfopt.pcbf.lemma2 import Delta_r

    sc, z, pred, y = lemma2_state(seed=seed)
    zs = update(z, pred, y, sc)
    rng = np.random.default_rng(seed + 1)
    bound = 1 - sc.privacy.delta2
    gam = sc.privacy.gamma

    def bounds(zz):
        return bounds_from_log_S(log_S(zz, sc), sc.n, sc.observer.sigma_x)

    bsh = bounds(zs)
    drops: dict[str, list[float]] = {"sound": [], "paper": []}
    for _ in range(draws):
        bz = bounds(resample(zs, sc, rng, y=y))
        for m in drops:
            drops[m].append(bsh[m] - bz[m])
    rows = []
    for m in ("paper", "sound"):
        dr = Delta_r(z, pred, sc, y, mode=m)
        if dr.value is None:  # no Lemma 2 certificate for the configured resampling
            raise TypeError(f"Lemma 2 gives no Δ_r ({m}) at the audit's state")
        d = np.array(drops[m])
        k = int(np.sum(d <= dr.value + 1e-9 * (1 + abs(bsh[m]))))
        txt, ok = _cp_text(k, draws, bound)
        q = float(np.quantile(d, bound))
        rows.append(
            AuditRow(
                claim=f"Lemma 2 ({m} Δ_r) holds, and how tight it is",
                paper_says=f"P[b(z') ≥ b(z♯) − Δ_r] ≥ 1 − δ2 = {bound:g}",
                measured=(
                    f"N_eff(z♯) = {dr.N_eff}, N' = {dr.N_prime}, {draws} resamplings: "
                    f"P = {txt}; Δ_r = {dr.value:.3g} vs the empirical {bound:g}-quantile of "
                    f"the drop {q:.3g} (conservative by {dr.value - q:.3g} nats)"
                ),
                holds=ok,
                ref="§11.4, Lemma 2",
                values={"Delta_r": dr.value, "quantile": q, "successes": k, "gamma": gam},
            )
        )
    return rows


# --------------------------------------------------------------- method.md §11.6
def sup_infinite(spacings: tuple[float, ...] = (0.1, 1.0, 10.0)) -> AuditRow:
    """method.md §11.6: ψ and L grow without limit with the cloud's spread: three particles on a
    line at spacing a give ψ ≈ a²/(2‖Δ‖) − log 3 (paper mode, x̂ cloud), L = ‖Δ⁻¹‖ 2a."""
    from pcbfopt.observer.filter import predict
    from pcbfopt.pcbf.lemma1 import L_paper, psi

    sc = Scenario.default()
    vals = []
    for a in spacings:
        xhat = np.array([[0.0, 0.0], [a, 0.0], [2 * a, 0.0]])
        z = _belief(np.tile(sc.task.x, (3, 1)), [1.0] * 3, [10.0] * 3, [1, 1, 1], xhat=xhat)
        pred = predict(z, sc)
        ps = psi(z, pred, sc, mode="paper")
        approx = a * a / (2 * np.linalg.norm(sc.Delta, 2)) - math.log(3)
        vals.append((a, ps, approx, L_paper(sc.Delta, 2 * a)))
    txt = "; ".join(f"a = {a:g}: ψ = {p:.4g} (a²/2‖Δ‖ − log 3 = {q:.4g}), L = {L:.3g}"
                    for a, p, q, L in vals)
    return AuditRow(
        claim="A1, B1, Δ_r are finite sup's over 𝒵",
        paper_says="A1 = sup_z 3ψ(z) + 3L(z)(d̄Δt + κ), B1 = sup_z 3L(z)‖x_q − ȳ‖, Δ_r = sup …",
        measured=txt + " — unbounded, so pcbfopt evaluates pointwise",
        holds=False,
        ref="§11.6",
        values={"psi": [v[1] for v in vals]},
    )


def theorem2_iteration(seeds: int = 6, n_jobs: int | None = None) -> AuditRow:
    """method.md §11.6: Theorem 2 cannot be iterated — b(z') ≥ αb(z) lets z' leave C^β, where the
    theorem no longer applies. Measured on closed-loop runs (track, paper observer, default
    scenario): with β = b(z_0) and α = 0.5, steps whose PCBF event held while z_{k+1} left
    C^β; and the precondition β > Δ_tot (sound certificates at every step)."""
    from joblib import Parallel, delayed

    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = Scenario.default().with_(observer={"N": 200, "N0": 100}, privacy={"alpha": 0.5})

    def one(s):
        r = simulate(sc, SimulationSettings(controller="track", seed=s, observer="paper",
                                            exact_kl_every=0, horizon=3.0),
                     certify_modes=("sound",))
        return r.log

    logs = Parallel(n_jobs=n_jobs or -1)(delayed(one)(s) for s in range(seeds))
    left = held = inside = pre = 0
    for L in logs:
        b = L["b_sound"]
        beta = b[0]
        tot = L["Delta_b_sound"][:-1] + np.nan_to_num(L["Delta_r_sound"][:-1])
        b0, b1 = b[:-1], b[1:]
        ins = b0 >= beta
        ev = b1 >= 0.5 * b0
        inside += int(ins.sum())
        held += int((ins & ev).sum())
        left += int((ins & ev & (b1 < beta)).sum())
        pre += int((ins & (beta > tot)).sum())
    return AuditRow(
        claim="Theorem 2 iterated over a horizon on C^β",
        paper_says="for z ∈ C^β: P[b(z') ≥ αb(z)] ≥ 1 − δ_f, α = 1 − Δ_tot/β",
        measured=(
            f"{seeds} runs × 30 steps, β = b(z_0), α = 0.5: of {inside} steps in C^β the "
            f"event b' ≥ αb held in {held}, and z' left C^β in {left} of those (no guarantee "
            f"after); β > Δ_tot (sound) held in {pre} of {inside} steps. What holds: "
            "b(z_H) ≥ b(z_0) − Σ Δ_tot,k w.p. ≥ (1−δ_f)^H (see `pcbfopt mc`)"
        ),
        holds=left == 0,
        ref="§11.6, Thm 2",
        values={"inside": inside, "held": held, "left": left, "precondition": pre},
    )


# ----------------------------------------------------------------- method.md §2 freezing
def freezing(seeds: int = 6, controller: str = "track", n_jobs: int | None = None) -> AuditRow:
    """method.md §2.5: the paper's resampling freezes the observer in closed loop (default
    scenario); the robust observer (systematic + jitter 0.1) does not."""
    from joblib import Parallel, delayed

    from pcbfopt.experiments.settings import SimulationSettings
    from pcbfopt.experiments.simulate import simulate

    sc = Scenario.default()

    def one(obs: str, s: int) -> dict:
        r = simulate(sc, SimulationSettings(controller=controller, seed=s, observer=obs,
                                            exact_kl_every=0))
        return r.summary

    jobs = [(o, s) for o in ("paper", "robust") for s in range(seeds)]
    out = Parallel(n_jobs=n_jobs or -1)(delayed(one)(o, s) for o, s in jobs)
    pap = [s for (o, _), s in zip(jobs, out, strict=True) if o == "paper"]
    rob = [s for (o, _), s in zip(jobs, out, strict=True) if o == "robust"]
    fp = sum(s["froze"] for s in pap)
    fr = sum(s["froze"] for s in rob)
    ge_p = float(np.median([s["goal_err_end"] for s in pap]))
    ge_r = float(np.median([s["goal_err_end"] for s in rob]))
    return AuditRow(
        claim="the RBPF with the paper's resampling keeps inferring the intent",
        paper_says="copies of the N_eff best particles, the rest re-initialised (§2)",
        measured=(
            f"{controller}, {seeds} seeds: froze (N_eff over distinct θ < 1.5 to the end) in "
            f"{fp}/{seeds} runs, median final goal error {ge_p:.2f}; robust observer: froze "
            f"{fr}/{seeds}, median goal error {ge_r:.2f}"
        ),
        holds=fp == 0,
        ref="§2.6",
        values={"froze_paper": fp, "froze_robust": fr, "goal_err": (ge_p, ge_r)},
    )


# --------------------------------------------------------------------------- registry
AUDITS: dict[str, Callable[..., Any]] = {}


def run_audit(
    *,
    draws: int = 2000,
    beliefs: int = 300,
    seeds: int = 6,
    seed: int = 0,
    n_jobs: int | None = None,
    only: list[str] | None = None,
) -> list[AuditRow]:
    """Run the whole audit (method.md §11 and what holds) and return its rows in a fixed order.

    Parameters
    ----------
    draws : Monte-Carlo draws of the one-step lemma checks (≥ 2000 for the committed table).
    beliefs : random beliefs of the Theorem 1 check.
    seeds : closed-loop runs per observer in the freezing check.
    seed : root seed of every random draw.
    only : names of :data:`AUDITS` to run (default: all).
    """
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 10:
        raise ParameterError.of("draws", draws, "an integer >= 10")
    names = list(AUDITS) if only is None else list(only)
    for nm in names:
        if nm not in AUDITS:
            raise ParameterError.of("only", nm, "names among " + ", ".join(AUDITS))
    kw = {"draws": draws, "beliefs": beliefs, "seeds": seeds, "seed": seed, "n_jobs": n_jobs}
    rows: list[AuditRow] = []
    for nm in names:
        out = AUDITS[nm](**kw)
        rows += out if isinstance(out, list) else [out]
    return rows


AUDITS.update(
    {
        "theorem1_example": lambda **k: theorem1_example(seed=k["seed"]),
        "theorem1_random": lambda **k: theorem1_random(beliefs=k["beliefs"], seed=k["seed"]),
        "unit_dependence": lambda **k: unit_dependence(seed=k["seed"]),
        "gradient_formula": lambda **k: gradient_formula(seed=k["seed"]),
        "u_b_scaling": lambda **k: u_b_scaling(),
        "effective_mass": lambda **k: effective_mass(),
        "lemma1": lambda **k: lemma1(draws=k["draws"], seed=k["seed"]),
        "lemma2": lambda **k: lemma2(draws=k["draws"], seed=k["seed"]),
        "sup_infinite": lambda **k: sup_infinite(),
        "theorem2_iteration": lambda **k: theorem2_iteration(seeds=k["seeds"],
                                                             n_jobs=k["n_jobs"]),
        "freezing": lambda **k: freezing(seeds=k["seeds"], n_jobs=k["n_jobs"]),
    }
)


def run_audit_command(args: Any) -> list[AuditRow]:
    """``pcbfopt audit [--out FILE.md] [--seed S]``: print the audit table (and write it).

    Optional attributes read when present: ``draws`` (default 2000), ``beliefs`` (300),
    ``seeds`` (6), ``jobs``.
    """
    rows = run_audit(
        draws=int(getattr(args, "draws", None) or 2000),
        beliefs=int(getattr(args, "beliefs", None) or 300),
        seeds=int(getattr(args, "seeds", None) or 6),
        seed=int(getattr(args, "seed", 0) or 0),
        n_jobs=getattr(args, "jobs", None),
    )
    text = to_markdown(rows)
    print(text)
    out = getattr(args, "out", None)
    if out:
        from pathlib import Path

        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text)
    return rows
