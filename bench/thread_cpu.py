"""CPU time per thread of this process, by thread name (for the benchmarks' figures)."""

from __future__ import annotations

import os
import threading


def thread_cpu_s() -> dict[str, float]:
    """CPU seconds of each live thread of this process, by thread name (Linux only)."""
    names = {t.native_id: t.name for t in threading.enumerate()}
    tick = os.sysconf("SC_CLK_TCK")
    out: dict[str, float] = {}
    try:
        tids = os.listdir("/proc/self/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        name = names.get(int(tid)) or _comm(tid)
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / tick
    return out


def _comm(tid: str) -> str:
    """The kernel's name of a thread Python did not start (a native library's)."""
    try:
        with open(f"/proc/self/task/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return f"tid {tid}"
