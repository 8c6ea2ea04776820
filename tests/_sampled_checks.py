"""The sampled check's two looks, recomputed with scipy for the tests (method.md §6.4 step 2)."""

from __future__ import annotations

from scipy.stats import beta as beta_dist


def look_confidence(confidence: float, rounds: int) -> float:
    """The confidence of each look: 1 − ε/(2R)."""
    return 1.0 - (1.0 - confidence) / rounds / 2.0


def first_look_draws(confidence: float, rounds: int, delta_f: float) -> int:
    """The fewest draws m whose m successes of m verify at each look's confidence, by search
    over m with scipy's Beta quantile (Clopper–Pearson at c = m: Beta⁻¹(1 − c₂; m, 1))."""
    c2 = look_confidence(confidence, rounds)
    m = 1
    while beta_dist.ppf(1.0 - c2, m, 1) < 1.0 - delta_f:
        m += 1
    return m
