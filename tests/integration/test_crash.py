"""SIGKILL the gateway at random moments; the next start recovers; at most one flush lost.

`make test` runs a few kills; `make soak` runs the campaign of 50
(test_campaign_gateway.py).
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
from tests import process_faults
from tests.polling import wait_for

pytestmark = pytest.mark.integration

FLUSH_S = 1.0


def _segments(data: Path) -> list[Path]:
    return sorted(data.glob("*/*/seg-*.mcap"))


def _crash_loop(procs, tmp_path: Path, kills: int, seed: int,
                power_cut: bool = False) -> dict[str, float]:
    """``kills`` SIGKILLs of ``sungate run --mock``, each checked; the campaign's figures.

    With ``power_cut`` the runs journal their fsyncs (tests/process_faults.py) and after
    each kill the disk is made what a power cut leaves: unsynced bytes dropped, junk
    where a page was half written, entries never synced gone."""
    rng = random.Random(seed)
    data = tmp_path / "data"
    data.mkdir(exist_ok=True)
    journal = tmp_path / "fsync-journal"
    env = {process_faults.ENV_ROOT: str(data), process_faults.ENV_FSYNC_JOURNAL: str(journal)}
    lost: list[float] = []  # seconds of data lost per kill (kill time - last record)
    recover: list[float] = []  # seconds from restart to a clean exit (repair included)
    records = duplicates = 0
    cuts_unsynced = unsynced_dropped = 0  # power cuts that found written, unsynced bytes
    args = ("run", "--mock", "--data", str(data), "--vehicle", "car1")
    for k in range(kills):
        run = process_faults.start(procs, env, *args) if power_cut else procs.start(*args)
        # Wait until this run's session exists, then let it log for a random while
        # (a loaded machine may take tens of seconds to start it).
        before = set(_segments(data))
        assert wait_for(lambda before=before, run=run: bool(set(_segments(data)) - before)
                        or run.poll() is not None, 120), f"kill {k}: no segment opened"
        assert run.poll() is None, f"kill {k}: {run.stderr.read()[-2000:]}"
        time.sleep(rng.uniform(1.2, 3.5))
        snapshot = {p: p.read_bytes() for p in _segments(data)}
        kill_ns = time.time_ns()
        run.send_signal(signal.SIGKILL)
        run.wait(10)
        if power_cut:
            # What must survive is what was fsynced, not what was written.
            synced, _ = process_faults.read_journal(journal)
            snapshot = {p: b[: synced.get(str(p.resolve()), 0)] for p, b in snapshot.items()}
            unsynced = sum(max(0, p.stat().st_size - synced.get(str(p.resolve()), 0))
                           for p in _segments(data))
            cuts_unsynced += unsynced > 0
            unsynced_dropped += unsynced
            process_faults.power_cut(data, journal, rng)
        torn = [p for p in _segments(data) if not is_sealed(p)]
        assert torn, f"kill {k}: the running segment should be torn"
        # The restart recovers the torn segments of earlier runs before logging.
        t_restart = time.monotonic()
        restart = (*args, "--duration", "0.5")
        res = (process_faults.run(env, *restart, timeout=180) if power_cut
               else procs.run(*restart, timeout=180))
        assert res.returncode == 0, res.stderr
        recover.append(time.monotonic() - t_restart)
        worst = 0.0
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
            worst = max(worst, lost_s)
            records += len(messages)
            seqs: dict[str, list[int]] = {}
            for m in messages:
                seqs.setdefault(m.topic, []).append(m.sequence)
            for topic, s in seqs.items():  # nothing duplicated, nothing missing inside
                duplicates += len(s) - len(set(s))
                assert s == list(range(s[0], s[0] + len(s))), topic
        lost.append(worst)
    segments = _segments(data)
    unsealed = [seg for seg in segments if not is_sealed(seg)]
    assert not unsealed, unsealed
    figures = {"kills": kills, "segments": len(segments), "unsealed": len(unsealed),
               "records_in_killed_segments": records, "duplicates": duplicates,
               "lost_s_max": max(lost), "lost_s_mean": sum(lost) / len(lost),
               "recovery_s_max": max(recover),
               "recovery_s_mean": sum(recover) / len(recover)}
    if power_cut:
        figures |= {"cuts_with_unsynced_bytes": cuts_unsynced,
                    "unsynced_bytes_dropped": unsynced_dropped}
    return figures


def test_crash_loop_short(procs, tmp_path):
    figures = _crash_loop(procs, tmp_path, kills=3, seed=11)
    assert figures["duplicates"] == 0 and figures["lost_s_max"] <= FLUSH_S + 0.6
    assert figures["segments"] == 6  # each kill's session, each restart's


# The long loop (50 kills) is the campaign in test_campaign_gateway.py.
