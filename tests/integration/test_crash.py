"""SIGKILL the gateway at random moments; the next start recovers; at most one flush lost.

`make test` runs a few kills; `make soak` runs the long loop (20+ kills).
"""

from __future__ import annotations

import random
import signal
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from gateway.mcaplog.reader import iter_messages
from gateway.mcaplog.repair import is_sealed

pytestmark = pytest.mark.integration

FLUSH_S = 1.0


def _segments(data: Path) -> list[Path]:
    return sorted(data.glob("*/*/seg-*.mcap"))


def _crash_loop(procs, tmp_path: Path, kills: int, seed: int) -> None:
    rng = random.Random(seed)
    data = tmp_path / "data"
    for k in range(kills):
        run = procs.start("run", "--mock", "--data", str(data), "--vehicle", "car1")
        # Wait until this run's session exists, then let it log for a random while.
        end = time.monotonic() + 20
        before = set(_segments(data))
        while time.monotonic() < end and not (set(_segments(data)) - before):
            time.sleep(0.05)
        time.sleep(rng.uniform(1.2, 3.5))
        snapshot = {p: p.read_bytes() for p in _segments(data)}
        kill_ns = time.time_ns()
        run.send_signal(signal.SIGKILL)
        run.wait(10)
        torn = [p for p in _segments(data) if not is_sealed(p)]
        assert torn, f"kill {k}: the running segment should be torn"
        # The restart recovers the torn segments of earlier runs before logging.
        res = procs.run("run", "--mock", "--data", str(data), "--vehicle", "car1",
                        "--duration", "0.5", timeout=60)
        assert res.returncode == 0, res.stderr
        for seg in torn:
            assert is_sealed(seg), seg
            # Nothing flushed was lost or rewritten: every byte the writer had flushed
            # (a snapshot just before the kill) is still there, unchanged.
            old = snapshot.get(seg, b"")
            assert seg.read_bytes()[: len(old)] == old, seg
            with open(seg, "rb") as f:
                reader = make_reader(f, validate_crcs=True)
                n_indexed = sum(1 for _ in reader.iter_messages())
            messages = list(iter_messages(seg))
            assert n_indexed == len(messages) > 0
            last_ns = max(m.log_time_ns for m in messages)
            lost_s = (kill_ns - last_ns) / 1e9
            assert lost_s <= FLUSH_S + 0.6, f"kill {k}: lost {lost_s:.2f} s"
            seqs: dict[str, list[int]] = {}
            for m in messages:
                seqs.setdefault(m.topic, []).append(m.sequence)
            for topic, s in seqs.items():  # nothing duplicated, nothing missing inside
                assert s == list(range(s[0], s[0] + len(s))), topic
    for seg in _segments(data):
        assert is_sealed(seg)


def test_crash_loop_short(procs, tmp_path):
    _crash_loop(procs, tmp_path, kills=3, seed=11)


@pytest.mark.soak
@pytest.mark.timeout(1800)
def test_crash_loop_long(procs, tmp_path):
    _crash_loop(procs, tmp_path, kills=22, seed=12)
