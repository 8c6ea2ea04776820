"""Describe the machine a benchmark ran on (for the Markdown reports)."""

from __future__ import annotations

import os
import platform
from importlib import metadata


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def versions(*packages: str) -> dict[str, str]:
    out = {}
    for p in ("numpy", "scipy", "numba", *packages):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def describe_machine(*packages: str) -> str:
    """A Markdown paragraph: CPU, cores, OS, Python and package versions."""
    v = ", ".join(f"{k} {x}" for k, x in versions(*packages).items())
    return (
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, {platform.system()} "
        f"{platform.release()}, Python {platform.python_version()}; {v}."
    )
