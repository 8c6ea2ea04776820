"""Why a step is (in)feasible, and where (method.md §5, §10): the feasibility analyser
(:mod:`~pcbfopt.analysis.feasibility`), the one-step report of ``pcbfopt step``
(:mod:`~pcbfopt.analysis.report`) and the feasibility maps over (β, ϱ)
(:mod:`~pcbfopt.analysis.maps`). Asks the solver registry, never a particular backend.

The maps' parameter objects are exported here (loaded on first use): :class:`MapGrid` (a map's
rows, columns and budget), :class:`MapRun` (where it is kept, how its blocks run) and
:class:`ClaimOptions` (the tight and sampled claims' maps).
"""

from __future__ import annotations

from typing import Any

from pcbfopt._lazy import load

__all__ = ["ClaimOptions", "MapGrid", "MapRun"]

_LAZY = {"ClaimOptions": "claim_maps", "MapGrid": "maps", "MapRun": "maps"}


def __getattr__(name: str) -> Any:
    return load(__name__, _LAZY, name)


def __dir__() -> list[str]:
    return sorted(__all__)
