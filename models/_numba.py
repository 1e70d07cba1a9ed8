"""One place that imports numba, so its on-disk cache always has somewhere to go.

numba's ``cache=True`` writes next to the source file or under ``~/.cache``; when neither is
writable, *importing* a decorated module raises. We point ``NUMBA_CACHE_DIR`` at a per-user
cache before numba is first imported when the package folder is read-only (a system install).
"""

from __future__ import annotations

import os
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


def _ensure_cache_dir() -> None:
    if "NUMBA_CACHE_DIR" in os.environ or "numba" in sys.modules:
        return
    if os.access(Path(__file__).parent, os.W_OK):
        return
    for base in (Path.home() / ".cache", Path(tempfile.gettempdir())):
        target = base / "hhpe" / "numba"
        try:
            target.mkdir(parents=True, exist_ok=True)
        except OSError:
            continue
        if os.access(target, os.W_OK):
            os.environ["NUMBA_CACHE_DIR"] = str(target)
            return


_ensure_cache_dir()

import numba  # noqa: E402
from numba.core import event as _event  # noqa: E402

#: fastmath without ``nnan``/``ninf``: we rely on NaN checks inside kernels (see NOTES-API).
SAFE_FASTMATH = {"contract", "arcp", "reassoc", "nsz"}


def kernel(*args, **kwargs):
    """``numba.njit`` with our defaults: cached, GIL released, NaN-safe fastmath."""
    kwargs.setdefault("cache", True)
    kwargs.setdefault("nogil", True)
    kwargs.setdefault("fastmath", set(SAFE_FASTMATH))
    return numba.njit(*args, **kwargs)


def cache_location() -> str:
    """Where numba keeps the compiled kernels: ``NUMBA_CACHE_DIR``, else ``__pycache__`` beside hhpe's sources."""
    return os.environ.get("NUMBA_CACHE_DIR") or f"__pycache__ beside {Path(__file__).parent.parent}"


#: Environment variable: a file that every process appends its compiled kernels to (``hhpe-bench``'s cold start).
COMPILE_LOG_ENV = "HHPE_COMPILE_LOG"


class _CompileWatch(_event.Listener):
    """numba's ``numba:compile`` events of hhpe's kernels. numba raises them only for a real
    compilation, not for a kernel it loads from its cache. A kernel's seconds exclude the hhpe
    kernels it compiled inside it (numba compiles a callee when it types its caller)."""

    def __init__(self, on_first: Callable[[str], None] | None, on_kernel: Callable[[str, float, float], None] | None,
                 prefix: str = "hhpe.") -> None:
        self.on_first = on_first
        self.on_kernel = on_kernel
        self.prefix = prefix
        self._local = threading.local()

    def _name(self, event) -> str | None:
        f = event.data["dispatcher"].py_func
        return f"{f.__module__}.{f.__qualname__}" if f.__module__.startswith(self.prefix) else None

    def on_start(self, event) -> None:
        name = self._name(event)
        if name is None:
            return
        stack = self._local.__dict__.setdefault("stack", [])
        stack.append([time.perf_counter(), time.thread_time(), 0.0, 0.0])
        if self.on_first is not None:
            first, self.on_first = self.on_first, None
            first(name)

    def on_end(self, event) -> None:
        name = self._name(event)
        stack = self._local.__dict__.get("stack")
        if name is None or not stack:
            return
        t0, c0, child_wall, child_cpu = stack.pop()
        wall, cpu = time.perf_counter() - t0, time.thread_time() - c0
        if stack:
            stack[-1][2] += wall
            stack[-1][3] += cpu
        if self.on_kernel is not None:
            self.on_kernel(name, wall - child_wall, cpu - child_cpu)


@contextmanager
def watch_compiles(on_first: Callable[[str], None] | None = None, *, prefix: str = "hhpe."
                   ) -> Iterator[list[tuple[str, float, float]]]:
    """Within the block, ``on_first(kernel)`` is called at the first kernel (of a module named
    ``prefix``...) that numba compiles, not one it loads from its cache, once; yields the list it
    fills with (kernel, wall s, CPU s) of each kernel compiled, in the order they finished."""
    compiled: list[tuple[str, float, float]] = []
    with _event.install_listener("numba:compile", _CompileWatch(on_first, lambda *k: compiled.append(k), prefix)):
        yield compiled


def _log_compiles(path: str) -> None:
    def write(name: str, wall: float, cpu: float) -> None:
        with open(path, "a") as f:   # one line per kernel, rare: a compilation takes seconds
            f.write(f"{os.getpid()}\t{name}\t{wall:.3f}\t{cpu:.3f}\n")

    _event.register("numba:compile", _CompileWatch(None, write))


if os.environ.get(COMPILE_LOG_ENV):
    _log_compiles(os.environ[COMPILE_LOG_ENV])


__all__ = ["COMPILE_LOG_ENV", "SAFE_FASTMATH", "cache_location", "kernel", "numba", "watch_compiles"]
