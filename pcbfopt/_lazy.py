"""Names a package exports from its modules, imported on first use (PEP 562 module
``__getattr__``): the package stays light to import, and ``from pcbfopt.analysis import MapGrid``
works."""

from __future__ import annotations

import importlib
import sys
from typing import Any


def load(package: str, names: dict[str, str], name: str) -> Any:
    """The attribute ``name`` of the package ``package``: imported from its module
    ``names[name]`` (relative to the package) on first use and kept in the package."""
    mod = names.get(name)
    if mod is None:
        raise AttributeError(f"module {package!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{mod}", package), name)
    setattr(sys.modules[package], name, value)
    return value
