"""Freed C heap back to the operating system: glibc's ``malloc_trim``, where there is one."""

from __future__ import annotations

import ctypes
import sys
from collections.abc import Callable


def _find_malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` of this process, or None (musl, macOS, Windows)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_size_t], ctypes.c_int
    return fn


_MALLOC_TRIM = _find_malloc_trim()  # looked up once; a constant of the process


def trim() -> bool:
    """Return free pages of every malloc arena to the OS; False when there is no trim.

    glibc keeps memory freed inside its arenas (a connection's buffers and zstd context,
    a sealed segment's index) resident until the top of a heap is free; a long-running
    gateway calls this after such a release so its RSS stays flat.
    """
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True
