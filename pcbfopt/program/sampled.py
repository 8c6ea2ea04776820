"""The sampled step program with its a-posteriori check and bounded re-solves (method.md §6.4
"sampled", steps 1–3): :func:`solve_sampled`.

Round r = 1..R: K fresh draws at u_nom give the scenario constraints of
:func:`pcbfopt.pcbf.sampled.sampled_rows` (linear in u), added to the step program of method.md §5
(the envelope, family and input box; no Δ_r: the draws include the resampling); the configured
backend solves it; M fresh draws at the solution u* give the check of
:func:`pcbfopt.pcbf.sampled.verify_step` at confidence 1 − ε/R. Verified: done. Not verified:
round r + 1 re-solves — with the tracking objective after raising the margin (u* stays near
u_nom, where the rows are accurate, and the shortfall is statistical); with the privacy
objective (u* is driven to the envelope's edge, where the rows linearised at u_nom extrapolate
far and a resampling the draws at u_nom did not see costs up to ~1 nat) with K more rows
linearised at the failed u* from their own fresh draws, the old rows kept: cutting planes at the
points that failed. When they leave no u, once more without the resampling losses seen at those
points (nearer u_nom the draws need not resample), and when still none, that round tracks under
the rows at u_nom alone. The rows only steer the solve; the statement rests on the checks alone,
and the ε/R split (a union bound over the at most R checks) keeps it: with confidence 1 − ε, a
verified u* has P[b(z') ≥ level | z, u*] ≥ 1 − δ_f, under the stated law of d.

A check looks twice (:func:`first_look`, method.md §6.4 step 2): after the first M₁ of its M
draws, the fewest with which M₁ successes of M₁ verify at confidence 1 − ε/(2R), it stops when
they verify; otherwise it draws the other M − M₁ and decides on all M at 1 − ε/(2R). A wrong
verification needs one of the two looks to be wrong, each with probability ≤ ε/(2R): the union
bound keeps each check at 1 − ε/R. At the defaults M₁ = 319 of M = 500, so a step whose draws
all succeed takes 36 % fewer check draws; when M is too small for two looks, one look of M at
1 − ε/R.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from pcbfopt.errors import ParameterError
from pcbfopt.pcbf.common import _check_real
from pcbfopt.pcbf.sampled import (
    BOUND_TAIL,
    StepDraws,
    Verification,
    _check_rng,
    bounded_tail,
    draw_steps,
    sampled_rows,
    verdict,
)
from pcbfopt.pcbf.theorem2 import delta_f as _delta_f
from pcbfopt.program.builder import StepData, scenario_settings
from pcbfopt.program.dispatch import solve_data
from pcbfopt.program.solution import SampledRows, Solution, Status

__all__ = ["first_look", "raised_margin", "solve_sampled"]

#: Under a deadline the check's M draws (and the rows' K) are taken in this many pieces, the
#: deadline looked at between them (the verdict is on all M together, so the statement is the
#: same; the rows only steer the solve).
_PIECES = 8


def _pieces(M: int, deadline: float | None) -> list[int]:
    """The sizes M draws are taken in: all at once without a deadline, else :data:`_PIECES`."""
    if deadline is None:
        return [M]
    return [m for m in (M // _PIECES + (i < M % _PIECES) for i in range(_PIECES)) if m]


def _rows(d: StepData, p: np.ndarray, rng: np.random.Generator, K: int, level: float,
          disturbance: str, deadline: float | None):
    """(G, h, loss) of :func:`sampled_rows` at p for the step ``d``, or None when ``deadline``
    passes first."""
    assert d.source is not None  # solve_sampled checked it
    z, pred, sc = d.source
    parts = []
    for k in _pieces(K, deadline):
        if deadline is not None and time.perf_counter() >= deadline:
            return None
        G, h, dr = sampled_rows(z, pred, sc, d.x, d.t, p, rng, k, level=level,
                                disturbance=disturbance, kind=d.bound)
        parts.append((G, h, dr.loss))
    if len(parts) == 1:
        return parts[0]
    return tuple(np.concatenate([q[i] for q in parts]) for i in range(3))


def _check_draws(d: StepData, u: np.ndarray, M: int, rng: np.random.Generator,
                 disturbance: str, deadline: float | None, level: float) -> StepDraws | None:
    """The M check draws at u (:func:`draw_steps`, bounded at ``level`` against an observer
    with jitter: :data:`~pcbfopt.pcbf.sampled.BOUND_TAIL`) for the step ``d``, or None when
    ``deadline`` passes first."""
    assert d.source is not None  # solve_sampled checked it
    z, pred, sc = d.source
    parts: list[StepDraws] = []
    for m in _pieces(M, deadline):
        if deadline is not None and time.perf_counter() >= deadline:
            return None
        parts.append(draw_steps(z, pred, sc, d.x, d.t, u, m, rng, disturbance, kind=d.bound,
                                level=level, bound_tail=BOUND_TAIL))
    return _joined(parts)


def first_look(M: int, confidence: float, delta_f: float,
               tail: float = 0.0) -> tuple[int, float]:
    """(M₁, the confidence of each look) of a check of at most M draws at ``confidence``
    (method.md §6.4 step 2).

    Two looks at confidence c₂ = 1 − (1 − confidence)/2 each: M₁ = ⌈ln(1 − c₂)/ln(1 − δ)⌉, the
    fewest draws whose M₁ successes verify (Clopper–Pearson's p_lo at M₁ of M₁ is
    (1 − c₂)^{1/M₁} ≥ 1 − δ), when M₁ < M and M of M successes verify at c₂ too; δ = δ_f − the
    bounded draws' ``tail`` (p_lo loses it). Otherwise one look of all M at ``confidence``:
    (M, confidence).
    """
    c2 = 1.0 - 0.5 * (1.0 - confidence)
    d = delta_f - tail
    m1 = math.ceil(math.log(1.0 - c2) / math.log1p(-d)) if d > 0 else M
    if m1 < M and (1.0 - c2) ** (1.0 / M) >= 1.0 - d:
        return m1, c2
    return M, confidence


def _joined(parts: list[StepDraws]) -> StepDraws:
    """Draws taken in pieces at one u, as one StepDraws."""
    if len(parts) == 1:
        return parts[0]
    p0 = parts[0]
    return StepDraws(u=p0.u, grad=None, disturbance=p0.disturbance, kind=p0.kind,
                     tail=max(q.tail for q in parts), **{
        f: np.concatenate([getattr(q, f) for q in parts])
        for f in ("y", "d", "xi", "seeds", "b_sharp", "b_next", "resampled", "bounded")})


def raised_margin(margin: float, b_next: np.ndarray, level: float, delta_f: float) -> float:
    """The margin of the next round after a failed check (method.md §6.4 step 3).

    With s_i = level − b(z'_i) the shortfalls of the M check draws, the next margin is
    margin + max(Q_{1 − δ_f/2}(s), the median of the positive s_i): the shift that would leave
    about δ_f/2 of the draws failing if the law of b(z') only moved, and at least half of this
    round's failures mended. Strictly larger than ``margin`` when some draw failed.
    """
    b_next = np.asarray(b_next, dtype=np.float64)
    s = level - b_next
    fail = s[s > 0]
    if fail.size == 0:
        raise ParameterError.of("b_next", "no failed draw",
                                "the barriers of a check that had failures")
    q = float(np.quantile(s, 1.0 - 0.5 * delta_f))
    return float(margin + max(q, float(np.median(fail))))


def solve_sampled(
    d: StepData,
    rng: np.random.Generator,
    *,
    level: float | None = None,
    backend: str | None = None,
    deadline: float | None = None,
) -> tuple[Solution, Verification]:
    """Solve the sampled step program of ``d`` and verify its answer (method.md §6.4 "sampled",
    steps 1–3).

    Parameters
    ----------
    d : the step's data, built with privacy "sampled" (:func:`pcbfopt.program.builder.step_data`
        with ``privacy="sampled"``; it carries the belief, prediction and scenario the draws
        start from). The scenario's ``[privacy]`` samples K (the rows' draws), verify_draws M
        (the most draws of each check; it stops after :func:`first_look`'s M₁ when they
        verify), confidence 1 − ε (overall; each check at 1 − ε/R), rounds R and disturbance
        (the law of d in the draws) apply, and its ``[solver]`` settings.
    rng : the generator of every draw (rows and checks; each round's are fresh).
    level : the event's level (default α b(z) or b(z) − β by the step's budget).
    backend : the backend of every round's solve (default ``sc.solver.backend``).
    deadline : a ``time.perf_counter()`` value (or None): once passed, no new round, solve or
        piece of the rows or of a check starts (each is drawn in pieces then); a round whose
        check did not finish is not verified, and the Solution says ``budget_cut``
        (``status`` ``max_iter`` with no u when the first solve did not start in time).

    Returns
    -------
    (Solution, Verification)
        The last round's solution (``u`` None when its program is infeasible; then
        ``verified`` is False and p̂, p_lo are NaN) and its check; ``Solution.sampled``
        (:class:`~pcbfopt.program.solution.SampledRows`) holds the last round's rows G u ≤ h
        (margin included), the level, the margins and the points the rows linearise at (u_nom,
        then the failed u* of the privacy objective) and the objective the last round solved
        ("track" when the cuts left no u).
    """
    t0 = time.perf_counter()
    if not isinstance(d, StepData) or d.privacy != "sampled" or d.source is None:
        raise ParameterError.of(
            "d", getattr(d, "privacy", type(d).__name__),
            'the StepData of privacy "sampled" (step_data(..., privacy="sampled"))')
    z, pred, sc = d.source
    pv = sc.privacy
    K, M, conf, R = pv.samples, pv.verify_draws, pv.confidence, pv.rounds
    disturbance = pv.disturbance
    rng = _check_rng(rng)
    if level is None:
        level = d.tight_level()  # α b(z) or b(z) − β by the budget
    level = _check_real("level", level, "a finite number (the event's level) or None")
    conf_r = 1.0 - (1.0 - conf) / R
    df = _delta_f(pv.delta1, pv.delta2)
    tail = bounded_tail(sc)  # what the check's bounded draws cost
    m1, conf_look = first_look(M, conf_r, df, tail)
    best = (1.0 - conf_r) ** (1.0 / M) - tail  # p_lo when every check draw succeeds
    if best < 1.0 - df:
        raise ParameterError.of(
            "privacy.verify_draws", M, f"enough check draws that M of M successes verify: p_lo "
            f"would be at most {best:.4f} < 1 - delta_f = {1.0 - df:.4f} at confidence "
            f"{conf_r:.4g}")
    name = backend or sc.solver.backend
    sets = scenario_settings(sc, {})
    privacy_objective = d.objective == "privacy"
    margin = 0.0
    margins: list[float] = []
    points: list[np.ndarray] = [d.u_nom]  # where the rows linearise b♯
    rows: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (G, h at margin 0, loss r_i)
    if deadline is not None:
        deadline = _check_real("deadline", deadline, "None or a time.perf_counter() value")

    def late() -> bool:
        return deadline is not None and time.perf_counter() >= deadline

    def unverified(r: int) -> Verification:
        return Verification(
            verified=False, p_hat=math.nan, p_lo=math.nan, draws=0, failures=0, rounds=r,
            margin=margin, seconds=time.perf_counter() - t0, level=level, confidence=conf_look,
            delta_f=df, disturbance=disturbance, margins=tuple(margins))

    sol: Solution | None = None
    for r in range(1, R + 1):
        if late():
            if sol is None:
                sol = Solution.failed(name, "time budget spent before the first solve",
                                      status=Status.max_iter)
            return dataclasses.replace(sol, budget_cut=True), unverified(r - 1)
        for p in points[len(rows):]:  # fresh draws at every new point
            got = _rows(d, p, rng, K, level, disturbance, deadline)
            if got is None:
                if sol is None:
                    sol = Solution.failed(name, "time budget spent before the first solve",
                                          status=Status.max_iter)
                return dataclasses.replace(sol, budget_cut=True), unverified(r - 1)
            rows.append(got)
        G = np.vstack([g for g, _, _ in rows])
        h = np.concatenate([hh for _, hh, _ in rows]) - margin
        margins.append(margin)
        sol = solve_data(dataclasses.replace(d, rows=(G, h)), name, **sets)
        if sol.u is None and len(rows) > 1:
            # the cuts' resampling losses were seen at the failed u* only: nearer u_nom the
            # draws need not resample, so the cuts without them (b♯ linearised) are retried
            h = h + np.concatenate([np.zeros(K)] + [ls for _, _, ls in rows[1:]])
            sol = solve_data(dataclasses.replace(d, rows=(G, h)), name, **sets)
        if sol.u is None and len(rows) > 1:
            # still none: this round tracks, under the rows at u_nom alone
            G, h = rows[0][0], rows[0][1] - margin
            sol = solve_data(dataclasses.replace(d, rows=(G, h), objective="track"), name,
                             **sets)  # fmt: skip
            objective = "track"
        else:
            objective = d.objective
        sol.sampled = SampledRows(G=G, h=h, level=level, margins=list(margins),
                                  points=[np.array(p) for p in points], objective=objective)
        if sol.u is None:
            ver = unverified(r)
            break
        # the check's first look (M₁ draws), and the rest of its M when that did not verify
        vd = _check_draws(d, sol.u, m1, rng, disturbance, deadline, level)
        if vd is None:
            return dataclasses.replace(sol, budget_cut=True), unverified(r)
        ver = verdict(vd, level, conf_look, sc, rounds=r, margins=tuple(margins), t0=t0)
        if not ver.verified and m1 < M:
            rest = _check_draws(d, sol.u, M - m1, rng, disturbance, deadline, level)
            if rest is None:
                return dataclasses.replace(sol, budget_cut=True), unverified(r)
            vd = _joined([vd, rest])
            ver = verdict(vd, level, conf_look, sc, rounds=r, margins=tuple(margins), t0=t0,
                          looks=2)
        if ver.verified or r == R:
            break
        if privacy_objective:
            # the objective drives u* to the envelope's edge, far from where the rows linearise:
            # the next round adds rows linearised at u* (its own fresh draws) and keeps the old
            # ones — cutting planes at the points that failed
            points.append(np.array(sol.u, dtype=np.float64))
        else:
            margin = raised_margin(margin, vd.b_next, level, df)
    if sol is None:  # R ≥ 1 rounds ran, each solved
        raise RuntimeError("solve_sampled ran no round")
    return sol, ver
