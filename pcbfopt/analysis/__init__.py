"""Why a step is (in)feasible, and where (method.md §5, §10): the feasibility analyser
(:mod:`~pcbfopt.analysis.feasibility`), the one-step report of ``pcbfopt step``
(:mod:`~pcbfopt.analysis.report`) and the feasibility maps over (β, ϱ)
(:mod:`~pcbfopt.analysis.maps`). Asks the solver registry, never a particular backend.

The maps' parameter objects are exported here (loaded on first use): :class:`MapGrid` (a map's
rows, columns and budget), :class:`MapRun` (where it is kept, how its blocks run) and
:class:`ModeOptions` (the tight and sampled modes' maps).
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["MapGrid", "MapRun", "ModeOptions"]

_LAZY = {"MapGrid": "maps", "MapRun": "maps", "ModeOptions": "mode_maps"}


def __getattr__(name: str) -> Any:
    mod = _LAZY.get(name)
    if mod is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)
