"""The machine a benchmark ran on: CPU, cores, OS, Python and package versions.

One description for every report (the script suites of ``benchmarks/`` and the solver
benchmark's ``run.json``). It names the hardware and the software, nothing about the run's
circumstances (no load, no paths).
"""

from __future__ import annotations

import os
import platform
from importlib import metadata

__all__ = ["cpu_model", "versions", "machine", "describe_machine"]

#: Packages every report names (more can be asked for).
CORE = ("numpy", "scipy", "numba", "pcbfopt")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def versions(*packages: str) -> dict[str, str]:
    """Python's version and each installed package's (the core ones first; absent ones skipped)."""
    out = {"python": platform.python_version()}
    for p in dict.fromkeys((*CORE, *packages)):
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            pass
    return out


def machine(*packages: str) -> dict:
    """``{"machine": {cpu, cores, platform}, "versions": {...}}`` for a JSON report."""
    return {"machine": {"cpu": cpu_model(), "cores": os.cpu_count(),
                        "platform": f"{platform.system()} {platform.release()}"},
            "versions": versions(*packages)}


def describe_machine(*packages: str) -> str:
    """The same as one Markdown paragraph."""
    m = machine(*packages)
    v = ", ".join(f"{k} {x}" for k, x in m["versions"].items())
    return (f"Machine: {m['machine']['cpu']}, {m['machine']['cores']} cores, "
            f"{m['machine']['platform']}; {v}.")
