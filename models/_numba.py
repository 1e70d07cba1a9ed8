"""One place that imports numba, so its on-disk cache always has somewhere to go.

numba's ``cache=True`` writes next to the source file or under ``~/.cache``; when neither is
writable, *importing* a decorated module raises. We point ``NUMBA_CACHE_DIR`` at a per-user
cache before numba is first imported when the package folder is read-only (a system install).
"""

from __future__ import annotations

import os
import sys
import tempfile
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

#: fastmath without ``nnan``/``ninf``: we rely on NaN checks inside kernels (see NOTES-API).
SAFE_FASTMATH = {"contract", "arcp", "reassoc", "nsz"}


def kernel(*args, **kwargs):
    """``numba.njit`` with our defaults: cached, GIL released, NaN-safe fastmath."""
    kwargs.setdefault("cache", True)
    kwargs.setdefault("nogil", True)
    kwargs.setdefault("fastmath", set(SAFE_FASTMATH))
    return numba.njit(*args, **kwargs)


__all__ = ["SAFE_FASTMATH", "kernel", "numba"]
