"""Uplink soak: real `sungate cloud serve` + `sungate run --mock` through a fault proxy
that resets the link now and then; RSS, open fds and threads of both processes are
sampled, and their slopes must be ~0 (no leak per reconnect or per second).

`make test` runs 30 s (resets every 5 s); `make soak` runs the hour (resets every 30 s).
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import IO

import pytest

from tests.cloud.faultproxy import FaultProxy
from tests.integration.test_uplink_end_to_end import TOKEN, _identical, _serve

pytestmark = pytest.mark.integration


def _sample(pid: int) -> dict[str, float]:
    """RSS (MiB), open fds and threads of a live process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_mib": int(fields["VmRSS"].split()[0]) / 1024,
            "fds": len(os.listdir(f"/proc/{pid}/fd")),
            "threads": int(fields["Threads"])}


def _slope(ts: list[float], ys: list[float]) -> float:
    """Least-squares slope of ys over ts (per second)."""
    n = len(ts)
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den if den else 0.0


def _drain(stream: IO[str] | None) -> deque[str]:
    """Read a child's log as it comes (an unread pipe fills in an hour and blocks the
    child's logging); the last lines are kept for a failure message."""
    tail: deque[str] = deque(maxlen=60)

    def read() -> None:
        with contextlib.suppress(ValueError, OSError):  # closed at teardown
            for line in stream or ():
                tail.append(line)

    threading.Thread(target=read, daemon=True).start()
    return tail


def _soak(procs, tmp_path: Path, duration_s: float, reset_every_s: float,
          sample_every_s: float, warmup_s: float) -> dict[str, dict[str, float]]:
    cloud, car = tmp_path / "cloud", tmp_path / "car"
    server, port = _serve(procs, tmp_path, cloud)
    proxy = FaultProxy(port, seed=3).start()
    try:
        run = procs.start("run", "--mock", "--vehicle", "car1", "--data", str(car),
                          "--cloud", f"127.0.0.1:{proxy.port}", "--token", TOKEN,
                          "--duration", str(duration_s), "--drain-timeout", "60")
        _drain(server.stderr)
        run_log = _drain(run.stderr)
        samples: dict[str, list[tuple[float, dict[str, float]]]] = {"gateway": [],
                                                                     "receiver": []}
        t0 = time.monotonic()
        up_s = None  # when the gateway first connected: the warm-up counts from there
        next_reset = t0 + reset_every_s
        while run.poll() is None and time.monotonic() - t0 < duration_s:
            now = time.monotonic()
            if up_s is None and proxy.connections:
                up_s = now - t0
            for name, proc in (("gateway", run), ("receiver", server)):
                with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                    samples[name].append((now - t0, _sample(proc.pid)))
            if now >= next_reset:
                proxy.reset_all()  # the link drops: both sides reconnect / clean up
                next_reset = now + reset_every_s
            time.sleep(sample_every_s)
        assert run.wait(duration_s + 120) == 0, "".join(run_log)[-3000:]
        assert proxy.connections >= 2  # it did reconnect
    finally:
        proxy.stop()
    assert _identical(car, cloud) >= 1
    out: dict[str, dict[str, float]] = {}
    for name, rows in samples.items():
        # imports, first segment, caches; a loaded machine takes seconds to start
        rows = [r for r in rows if r[0] >= (up_s or 0.0) + warmup_s]
        assert len(rows) >= 5, f"{name}: {len(rows)} samples after the warm-up"
        ts = [t for t, _ in rows]
        out[name] = {}
        for key in ("rss_mib", "fds", "threads"):
            ys = [s[key] for _, s in rows]
            out[name][key + "_per_min"] = _slope(ts, ys) * 60
            out[name][key + "_range"] = max(ys) - min(ys)
    return out


def _check(result: dict[str, dict[str, float]], rss_mib_per_min: float,
           count_range: float, count_per_min: float | None) -> None:
    print({n: {k: round(v, 3) for k, v in m.items()} for n, m in result.items()})  # (-s)
    for name, m in result.items():
        assert m["rss_mib_per_min"] < rss_mib_per_min, (name, m)
        for key in ("fds", "threads"):
            # counts move with each reconnect but must come back: a bounded range (a leak
            # per reset grows without bound) and, over a long run, a slope ~0
            assert m[f"{key}_range"] <= count_range, (name, key, m)
            if count_per_min is not None:
                assert m[f"{key}_per_min"] < count_per_min, (name, key, m)


def test_uplink_soak_short(procs, tmp_path):
    result = _soak(procs, tmp_path, duration_s=30, reset_every_s=5, sample_every_s=0.5,
                   warmup_s=10)
    # the first minutes grow by start-up, not by reconnects: the mock plant fills its
    # history for 750 s (~1.3 MiB/min), more when the machine is loaded; 60 MiB/min
    # catches a leak per reconnect (a lost zstd context was 33 MiB each, 400 MiB/min at
    # these resets)
    _check(result, rss_mib_per_min=60.0, count_range=4, count_per_min=None)


@pytest.mark.soak
@pytest.mark.timeout(3600 + 900)
def test_uplink_soak_hour(procs, tmp_path):
    result = _soak(procs, tmp_path, duration_s=3600, reset_every_s=30, sample_every_s=5,
                   warmup_s=600)
    # over 5 segment rotations (10 min each) the logger's per-segment sawtooth averages
    # out (its chunk index is ~0.25 MiB a segment); docs/RELIABILITY.md, "Hour soak"
    _check(result, rss_mib_per_min=0.2, count_range=8, count_per_min=0.1)
