"""Keep what a native solver prints out of the user's output, without losing it.

Some solvers print even with their verbose setting off (OSQP 1.x: "Polishing not needed - no
active set detected at optimal point", an open upstream bug; qpOASES: its licence banner when a
solver memory is created; qpsolvers: Python warnings about the sub-solver's status).
:func:`capture` collects, around one call,

- what is written to **file descriptors 1 and 2** (C ``printf``/``std::cout``): each is
  ``os.dup``-ed and ``os.dup2``-ed onto one temporary file (kept open and truncated after each
  use). C stdio buffers its output when fd 1 is not a terminal, so libc ``fflush(NULL)`` is
  called *before* the descriptors are restored — otherwise the buffered text would be flushed
  later, after the restore, into the user's pipe — and also before redirecting (text the user's
  own C code left buffered goes where it was meant to);
- what is written to **sys.stdout / sys.stderr** (OSQP's and CasADi's Python modules print
  through ``PySys_WriteStdout``, which writes to the ``sys.stdout`` object, not to fd 1: under
  a notebook or a redirected ``sys.stdout`` an fd capture alone would miss it). They are
  swapped for one ``io.StringIO``; with the fd capture they are flushed first;
- optionally the **Python warnings** raised inside (``warnings.catch_warnings(record=True)``),
  each kept as ``"Category: message"``.

The text is available after the block as ``Captured.text`` (``""`` when nothing was said); the
backends put a non-empty one into ``Solution.solver_output``. If the block raises, the
text is attached to the exception as a note (``add_note``).

Each backend decides whether it needs a capture (module flag ``CAPTURE_OUTPUT``) and skips it
when the user asked for the solver's log (its own verbose setting), so the log reaches the
terminal as usual. Cost: ~µs per call (measured in ``benchmarks/bench_solvers.py``), which is
why only the backends that print anyway use it.

Limitations: file descriptors, ``sys.stdout`` and the warnings filters are process-wide state.
Captures are serialised by a lock (concurrent captured solves in threads run one at a time in
their capture window), and text that *another* thread prints while a capture is open is
captured with it (it lands in that solution's ``solver_output``, not on the terminal).
"""

from __future__ import annotations

import io
import os
import sys
import threading
import warnings
from types import TracebackType
from typing import Any

__all__ = ["capture", "Captured", "stdout_to_stderr"]

_LOCK = threading.RLock()
_DEPTH = [0]  # open fd captures (nested ones in the thread holding _LOCK)
_TMP: list[int] = []  # [fd]: one temporary file per process, opened on first use
_FFLUSH: list[Any] = []  # [libc fflush or None]: looked up on first use


def _fflush() -> Any:
    """libc's ``fflush`` (called with NULL: every C output stream), or None if not found."""
    if not _FFLUSH:
        fn = None
        try:
            import ctypes
            import ctypes.util

            if os.name == "nt":  # pragma: no cover - not this project's platform
                lib = ctypes.CDLL(ctypes.util.find_library("ucrtbase") or "msvcrt")
            else:
                lib = ctypes.CDLL(None)
            fn = lib.fflush
            fn.argtypes = [ctypes.c_void_p]
            fn.restype = ctypes.c_int
        except (OSError, AttributeError):  # pragma: no cover - no C runtime to flush
            fn = None
        _FFLUSH.append(fn)
    return _FFLUSH[0]


def _tmpfile() -> int:
    """This process's capture file descriptor: a raw descriptor of an unlinked file (the OS
    closes it at exit). A forked child opens its own (``os.register_at_fork``): parent and
    child would share the file offset otherwise."""
    if not _TMP:
        import tempfile

        fd, path = tempfile.mkstemp(prefix="pcbfopt-solver-output-")
        try:
            os.unlink(path)
        except OSError:  # pragma: no cover - e.g. Windows: removed at exit instead
            import atexit

            atexit.register(os.unlink, path)
        _TMP.append(fd)
    return _TMP[0]


def _forget_tmpfile() -> None:  # in a forked child: the parent's file stays the parent's
    _TMP.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_tmpfile)


def _flush_python_streams() -> None:
    for s in (sys.stdout, sys.stderr):
        if s is not None:
            try:
                s.flush()
            except (OSError, ValueError):  # closed or broken stream: nothing to flush
                pass


class Captured:
    """A capture of fds 1/2, ``sys.stdout``/``sys.stderr`` and, optionally, warnings.

    Use through :func:`capture`; ``text`` holds everything after the ``with`` block.
    """

    __slots__ = ("text", "_fds", "_streams", "_warnings", "_saved", "_py", "_old", "_wctx",
                 "_wlog", "_file", "_start")

    def __init__(self, fds: bool = True, streams: bool = True, warns: bool = False) -> None:
        self.text = ""
        self._fds, self._streams, self._warnings = fds, streams, warns
        self._saved: list[tuple[int, int]] = []
        self._py: io.StringIO | None = None
        self._old: tuple[Any, Any] | None = None
        self._wctx: Any = None
        self._wlog: list | None = None
        self._file = -1
        self._start = 0

    def __enter__(self) -> Captured:
        _LOCK.acquire()
        try:
            if self._fds:
                # Python's buffered text and C's to where they were meant to go first (a
                # swap of sys.stdout alone needs no flush: the old object keeps its buffer)
                _flush_python_streams()
                flush = _fflush()
                if flush is not None:
                    flush(None)
                tmp = self._file = _tmpfile()
                # the outermost capture finds the file empty at offset 0; a nested one (same
                # thread) shares it and keeps what follows its start
                self._start = os.lseek(tmp, 0, os.SEEK_END) if _DEPTH[0] else 0
                _DEPTH[0] += 1
                for fd in (1, 2):
                    try:
                        saved = os.dup(fd)
                    except OSError:  # fd closed (a daemon): nothing to redirect
                        continue
                    os.dup2(tmp, fd)
                    self._saved.append((fd, saved))
            if self._streams:
                self._py = io.StringIO()
                self._old = (sys.stdout, sys.stderr)
                sys.stdout = sys.stderr = self._py
            if self._warnings:
                self._wctx = warnings.catch_warnings(record=True)
                self._wlog = self._wctx.__enter__()
                warnings.simplefilter("always")
        except BaseException:
            self._restore()
            _LOCK.release()
            raise
        return self

    def _restore(self) -> str:
        parts: list[str] = []
        if self._wctx is not None:
            self._wctx.__exit__(None, None, None)
            self._wctx = None
        if self._old is not None:
            sys.stdout, sys.stderr = self._old
            self._old = None
        if self._saved:
            _flush_python_streams()  # with streams=False Python's text is still buffered
            flush = _fflush()
            if flush is not None:
                flush(None)  # C stdio's buffered text into the file, not after the restore
            for fd, saved in self._saved:
                os.dup2(saved, fd)
                os.close(saved)
            self._saved = []
        if self._file >= 0:
            _DEPTH[0] -= 1
            tmp, start = self._file, self._start
            self._file = -1
            size = os.lseek(tmp, 0, os.SEEK_END) - start
            if size > 0:
                parts.append(os.pread(tmp, size, start).decode("utf-8", errors="replace"))
                os.ftruncate(tmp, start)
                os.lseek(tmp, start, os.SEEK_SET)
        if self._py is not None:
            parts.append(self._py.getvalue())
            self._py = None
        if self._wlog:
            parts.extend(f"{w.category.__name__}: {w.message}\n" for w in self._wlog)
        self._wlog = None
        return "".join(p for p in parts if p)

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        try:
            self.text = self._restore()
        finally:
            _LOCK.release()
        if ev is not None and self.text and hasattr(ev, "add_note"):
            ev.add_note(f"solver output: {self.text.strip()}")


def capture(fds: bool = True, streams: bool = True, warns: bool = False) -> Captured:
    """A context manager collecting what the block prints (see the module docstring).

    Parameters
    ----------
    fds : redirect file descriptors 1 and 2 (native ``printf`` / ``std::cout``).
    streams : swap ``sys.stdout`` and ``sys.stderr`` (text written through Python).
    warns : record the Python warnings raised in the block.

    Examples
    --------
    >>> with capture() as out:
    ...     print("hello")
    >>> out.text
    'hello\\n'
    """
    return Captured(fds, streams, warns)


class _StdoutToStderr:
    """Context manager: fd 1 and ``sys.stdout`` point at stderr while the block runs."""

    __slots__ = ("_saved", "_old")

    def __enter__(self) -> _StdoutToStderr:
        _flush_python_streams()
        flush = _fflush()
        if flush is not None:
            flush(None)
        try:
            self._saved: int | None = os.dup(1)
        except OSError:  # fd 1 closed: only the Python stream is redirected
            self._saved = None
        if self._saved is not None:
            os.dup2(2, 1)
        self._old = sys.stdout
        sys.stdout = sys.stderr
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        sys.stdout = self._old
        _flush_python_streams()
        flush = _fflush()
        if flush is not None:
            flush(None)  # C stdio's buffered text to stderr, before fd 1 is the user's again
        if self._saved is not None:
            os.dup2(self._saved, 1)
            os.close(self._saved)


def stdout_to_stderr() -> _StdoutToStderr:
    """While the block runs, whatever is written to stdout — by Python (``sys.stdout``) or by
    native code (fd 1) — goes to stderr instead.

    For a command whose stdout must be one machine-readable document (``pcbfopt … --json``):
    the document is printed after the block, so that nothing a library prints, even a
    backend's log the user asked for, can land in it. The user still sees that text (on
    stderr). C stdio is flushed (``fflush(NULL)``) before fd 1 is restored.
    """
    return _StdoutToStderr()
