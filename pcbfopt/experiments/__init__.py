"""Closed loops built from the rooms below (method.md §9): :mod:`~pcbfopt.experiments.simulate`
(one episode), :mod:`~pcbfopt.experiments.montecarlo` (the probability claims checked over
many), :mod:`~pcbfopt.experiments.audit` (which of the paper's claims hold),
:mod:`~pcbfopt.experiments.demo` (the built-in study) and :mod:`~pcbfopt.experiments.plots`
(figures of their results; presentation only).

A run's settings are one :class:`SimulationSettings` (:mod:`~pcbfopt.experiments.settings`),
exported here (loaded on first use).
"""

from __future__ import annotations

from typing import Any

from pcbfopt._lazy import load

__all__ = ["SimulationSettings"]

_LAZY = {"SimulationSettings": "settings"}


def __getattr__(name: str) -> Any:
    return load(__name__, _LAZY, name)


def __dir__() -> list[str]:
    return sorted(__all__)
