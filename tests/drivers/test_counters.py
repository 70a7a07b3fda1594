"""Device counters: what a driver in trouble says, and how often."""

from __future__ import annotations

import logging

from drivers.counters import TROUBLE_REPEAT_S, DeviceCounters


class Seconds:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_trouble_is_said_at_once_then_at_most_once_a_minute_and_recovery_once(caplog):
    t = Seconds()
    c = DeviceCounters("wtgahrs1", monotonic=t)
    with caplog.at_level(logging.INFO, logger="sungate.devices"):
        for _ in range(50):  # a retry every second for 50 s: one line
            c.trouble("cannot open /dev/ttyUSB9: no such file")
            t.now += 1.0
        t.now += TROUBLE_REPEAT_S
        c.trouble("cannot open /dev/ttyUSB9: no such file")  # still: said again
        c.fine("opened /dev/ttyUSB9")
        c.fine("opened /dev/ttyUSB9")  # nothing to recover from: silent
    lines = [r.getMessage() for r in caplog.records]
    assert lines == ["wtgahrs1: cannot open /dev/ttyUSB9: no such file",
                     "wtgahrs1: cannot open /dev/ttyUSB9: no such file (for 110 s now, 51 times)",
                     "wtgahrs1: opened /dev/ttyUSB9 after 110.0 s"]
    assert all(r.levelno == logging.WARNING for r in caplog.records)


def test_a_stall_is_counted_once_flagged_and_cleared():
    c = DeviceCounters("can")
    for _ in range(5):
        c.stall("no frame on socketcan can0 for 3 s")
    assert c.errors["stall"] == 1 and c.snapshot()["stalled"] is True
    c.unstall()
    assert c.snapshot()["stalled"] is False
    c.stall("no frame on socketcan can0 for 3 s")
    assert c.errors["stall"] == 2
