"""The compiled (numba) passes, private, and the one switch that chooses them.

**The switch.** :data:`ENABLED` is decided once, when this package is imported: numba is
importable and ``PCBFOPT_NO_NUMBA`` is not ``1``/``true``/``yes``. Every compiled pass is
reached through :func:`kernels` (``kernels("cloud")`` is the module or None), so nothing else
reads the environment or tries to import numba, and with the switch off nothing is compiled.

**A first run does not wait for the compiler.** Compiling every kernel takes minutes of one core;
a script's step takes seconds. So, with the switch on and numba's cache not yet holding the
kernels (the first run after an installation, an empty ``NUMBA_CACHE_DIR``), :func:`kernels`
returns None — the caller's numpy reference runs, the same results — and one background process
(``python -m pcbfopt.experiments.prepare``, its own session, low priority) compiles the kernels
into numba's cache, group by group (:data:`GROUPS`), leaving a marker file per group. From the
moment a group's marker exists, :func:`kernels` loads that group's modules (from the cache: no
compiling) and the compiled passes run. One line on stderr says so, once per process.
``PCBFOPT_KERNELS=compile`` compiles in the process on first use instead (the background
process itself and the tests).

The kernels and their numpy references:

- :mod:`~pcbfopt._compiled.observer` — predict, update, log-sum-exp (reference:
  :mod:`pcbfopt.observer.filter`'s ``_predict_numpy`` / ``_update_numpy``);
- :mod:`~pcbfopt._compiled.cloud` — the certificates' fused pass (reference:
  :func:`pcbfopt.pcbf.fused._stats_numpy`) and leakage's log S (reference:
  :mod:`pcbfopt.leakage.bounds`);
- :mod:`~pcbfopt._compiled.chebyshev` — the MEB and diameter passes (reference: the numpy
  branches of :mod:`pcbfopt.pcbf.chebyshev`);
- :mod:`~pcbfopt._compiled.kl` — the exact KL's summands (reference: the numpy engine of
  :func:`pcbfopt.leakage.bounds.exact_kl`);
- :mod:`~pcbfopt._compiled.certify` — the branch and bound's per-cell sums (reference:
  :func:`pcbfopt.pcbf.certify._sums_numpy`);
- :mod:`~pcbfopt._compiled.cells` — passes over the cells of a ball of observations: their
  weight brackets, Lemma 2's drop (systematic scheme), the greedy count maximum (references:
  :func:`pcbfopt.pcbf.jitter_ball._cell_weights_numpy`,
  :func:`pcbfopt.pcbf.drop_ball._cell_delta_r_numpy`, :func:`pcbfopt.pcbf.jitter_point.greedy_max`);
- :mod:`~pcbfopt._compiled.sampled` — the sampled mode's draws of the observer's whole step:
  b♯, N_eff, ∇b♯ per draw, the resampling's ancestor counts, b(z') of the resampled belief
  (reference: the numpy engine of :func:`pcbfopt.pcbf.sampled.draw_steps`);
- :mod:`~pcbfopt._compiled.kkt` — the residual and KKT checks (reference:
  :meth:`pcbfopt.program.cone.Program._check`'s numpy path);
- :mod:`~pcbfopt._compiled.step` — the fast path's build-and-check;
- :mod:`~pcbfopt._compiled.tiny`, :mod:`~pcbfopt._compiled.vmath` — small-matrix and order-key
  helpers inlined into the kernels above.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from types import ModuleType
from typing import Literal, TypedDict

__all__ = ["ENABLED", "FORCED", "GROUPS", "PASSES", "JitOptions", "kernels", "lock_path",
           "mark_ready", "prepare", "ready", "wait_until_ready"]


class JitOptions(TypedDict, total=False):
    """The ``numba.njit`` options the kernels' modules keep in a dict (``_JIT``) and pass as
    ``**options``: typed, so that those calls are checked against numba's signature."""

    cache: bool
    error_model: Literal["python", "numpy"]
    fastmath: bool | set[str]


def _switch() -> bool:
    if os.environ.get("PCBFOPT_NO_NUMBA", "").strip().lower() in ("1", "true", "yes"):
        return False
    return importlib.util.find_spec("numba") is not None


ENABLED: bool = _switch()
"""True when the compiled passes are used: numba importable and ``PCBFOPT_NO_NUMBA`` unset."""

#: ``PCBFOPT_KERNELS``: ``"background"`` (default: compile in a background process when the
#: cache is cold, numpy meanwhile) or ``"compile"`` (compile in this process on first use).
MODE: str = os.environ.get("PCBFOPT_KERNELS", "background").strip().lower() or "background"

#: The compiled passes: name → (module, group). A group's kernels are compiled together by the
#: background process, from the workload of :mod:`pcbfopt.experiments.prepare` of that name.
PASSES: dict[str, tuple[str, str]] = {
    "observer": ("pcbfopt._compiled.observer", "step"),
    "cloud": ("pcbfopt._compiled.cloud", "step"),
    "chebyshev": ("pcbfopt._compiled.chebyshev", "step"),
    "kl": ("pcbfopt._compiled.kl", "step"),
    "kkt": ("pcbfopt._compiled.kkt", "step"),
    "step": ("pcbfopt._compiled.step", "step"),
    "polish": ("pcbfopt.solvers._polish_nb", "step"),
    "sampled": ("pcbfopt._compiled.sampled", "sampled"),
    "certify": ("pcbfopt._compiled.certify", "certify"),
    "cells": ("pcbfopt._compiled.cells", "certify"),
}

#: The groups in the order the background process compiles them: a step's passes (the
#: observer, the certificates, the program's checks), the sampled mode's draws, the branch
#: and bound of ``certify`` and the tight mode.
GROUPS: tuple[str, ...] = ("step", "sampled", "certify")

#: The tests' way to run one pass's numpy reference (False) or compiled form (True) through
#: the whole call stack: ``monkeypatch.setitem(_compiled.FORCED, "cloud", False)``.
FORCED: dict[str, bool] = {}

_LOADED: dict[str, ModuleType] = {}
_READY: set[str] = set()
_POLL_S = 0.5  # how often a cold process looks for new markers
_state = {"next_poll": 0.0, "started": False, "noticed": False}
_NOTICED = "PCBFOPT_KERNELS_NOTICE_GIVEN"


def kernels(name: str) -> ModuleType | None:
    """The compiled module of pass ``name`` (a key of :data:`PASSES`), or None: then the
    caller runs the pass's numpy reference. None when the switch is off, and, on a first run,
    until the background process has compiled the pass's group."""
    if FORCED and name in FORCED:
        if not FORCED[name] or not ENABLED:
            return None
    mod = _LOADED.get(name)
    if mod is not None or not ENABLED:
        return mod
    module, group = PASSES[name]
    if MODE != "compile" and not FORCED.get(name) and not ready(group):
        return None
    mod = importlib.import_module(module)
    _LOADED[name] = mod
    return mod


def ready(group: str) -> bool:
    """True when the kernels of ``group`` are in numba's cache (their marker exists); on the
    first False of a process, starts the background compile (:func:`prepare`)."""
    if group in _READY:
        return True
    now = time.monotonic()
    if now < _state["next_poll"]:
        return False
    _state["next_poll"] = now + _POLL_S
    for g in GROUPS:
        if g not in _READY and _marker(g).exists():
            _READY.add(g)
    if group in _READY:
        return True
    prepare()
    return False


def prepare(notice: bool = True) -> bool:
    """Start the background compile unless the cache holds every group or one is running for
    this cache (a lock file); with ``notice``, say so on stderr (once per process). True when
    every group is ready."""
    if not ENABLED or MODE == "compile":
        return ENABLED
    if all(_marker(g).exists() for g in GROUPS):
        _READY.update(GROUPS)
        return True
    if not _state["started"]:
        _state["started"] = True
        if not _compiling():
            env = {**os.environ, "PCBFOPT_KERNELS": "compile"}
            try:
                subprocess.Popen(  # noqa: S603 - our own module, no shell
                    [sys.executable, "-m", "pcbfopt.experiments.prepare"], env=env,
                    stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL, start_new_session=True)
            except OSError:  # pragma: no cover - cannot start a process: numpy throughout
                pass
    if notice and not _state["noticed"]:
        _state["noticed"] = True
        if os.environ.get(_NOTICED) == "1":  # said by the process that started this one
            return False
        os.environ[_NOTICED] = "1"  # inherited by worker processes started from here on
        print("pcbfopt: compiling the numba kernels in a background process (first run with "
              "this cache: ~5 min of one core, longer on a busy machine); numpy paths "
              "meanwhile, same results", file=sys.stderr, flush=True)
    return False


def wait_until_ready(group: str, timeout: float) -> bool:
    """Wait (at most ``timeout`` seconds) for ``group``'s kernels while a background compile
    runs; True when they are ready."""
    t_end = time.monotonic() + timeout
    while True:
        _state["next_poll"] = 0.0
        if not ENABLED or ready(group):
            return ENABLED
        if time.monotonic() >= t_end or not _compiling():
            _state["next_poll"] = 0.0
            return ready(group)
        time.sleep(_POLL_S)


def mark_ready(group: str) -> None:
    """Leave ``group``'s marker (the background process, once its kernels are cached)."""
    p = _marker(group)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.touch()
    _READY.add(group)


# ------------------------------------------------------------ where numba's cache and markers are
def _cache_dir() -> Path:
    """The folder numba caches this package's kernels in: ``NUMBA_CACHE_DIR`` when set, else
    ``__pycache__`` beside the kernels when writable (numba's in-tree cache), else the user's
    cache folder. The markers live there, so that emptying the cache removes them too."""
    env = os.environ.get("NUMBA_CACHE_DIR", "")
    if env:
        return Path(env)
    here = Path(__file__).resolve().parent / "__pycache__"
    try:
        here.mkdir(exist_ok=True)
        if os.access(here, os.W_OK):
            return here
    except OSError:
        pass
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "pcbfopt"


def _key() -> str:
    """What the cached kernels depend on: the kernels' sources (size and time, as numba's own
    index), numba's and Python's versions."""
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256(sys.version.encode())
    try:
        h.update(version("numba").encode())
    except PackageNotFoundError:  # pragma: no cover - numba without metadata
        pass
    for p in sorted(Path(__file__).resolve().parent.glob("*.py")):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


_KEY: list[str] = []


def _marker(group: str) -> Path:
    if not _KEY:
        _KEY.append(_key())
    return _cache_dir() / f"pcbfopt-kernels-{_KEY[0]}-{group}.ready"


def lock_path() -> Path:
    """The lock the background process holds while it compiles (one per cache)."""
    if not _KEY:
        _KEY.append(_key())
    h = hashlib.sha256(f"{_cache_dir()}|{_KEY[0]}".encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"pcbfopt-kernels-{h}.lock"


def _compiling() -> bool:
    """True while a background compile for this cache holds :func:`lock_path`."""
    import fcntl

    p = lock_path()
    if not p.exists():
        return False
    with open(p, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            return True
        fcntl.flock(fh, fcntl.LOCK_UN)
    return False
