"""heap.trim: glibc's malloc_trim where there is one, a no-op elsewhere."""

from __future__ import annotations

import platform
import sys

from gateway.core import heap


def test_trim_is_malloc_trim_on_glibc_and_false_elsewhere() -> None:
    buffers = [bytearray(1 << 20) for _ in range(8)]  # freed below: something to return
    del buffers
    glibc = sys.platform.startswith("linux") and platform.libc_ver()[0] == "glibc"
    assert heap.trim() is glibc
