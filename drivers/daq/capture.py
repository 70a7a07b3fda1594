"""``sungate decode daq FILE``: a captured device → host byte stream back into records.

The capture (``sungate log raw --device daq``, or a USB/serial sniff) holds reply, event
and data frames. Replies tell the rate and the queue when the capture saw the
configuration; otherwise the reference car's map is assumed when the channel count
fits, and plain ``ai<N>`` volts (±5 V) otherwise. A counter gap or a new run starts a new
segment, exactly as in the live driver. Nothing raises on bad bytes: they are counted.
"""

from __future__ import annotations

import contextlib
import re
from collections import Counter
from typing import Any

from drivers.daq.api import Block, ScanChannel, limits_arrays, volts_from_counts
from drivers.daq.records import RecordBuilder
from drivers.daq.sensors import Channel, ChannelMap, Linear, reference_channels
from drivers.daq.stream_protocol import DataBlock, Event, Reply, StreamDecoder
from gateway.core.record import Record

_QUEUE_REPLY = re.compile(r"AIQUEUE\{(\d+)\}:(CHAN|RANGE|CHMODE)=(\S+)")


def _plain_map(n: int, queue: dict[int, dict[str, str]]) -> ChannelMap:
    chans = []
    for i in range(n):
        q = queue.get(i, {})
        ai = int(q.get("CHAN", i))
        chans.append(Channel(f"ai{ai}", ai, Linear(), q.get("RANGE", "BIP5V"),
                             q.get("CHMODE", "SE")))
    return ChannelMap(tuple(chans), "<capture>")


def decode_capture(data: bytes, channels: ChannelMap | None = None,
                   publish_hz: float | None = 10.0) -> tuple[list[Record], dict[str, Any]]:
    """Records (``t_ns`` null: a capture has no host time) and decode stats."""
    dec = StreamDecoder()
    frames = dec.feed(data)
    dec.flush()
    rate: float | None = None
    queue: dict[int, dict[str, str]] = {}
    for f in frames:
        if isinstance(f, Reply):
            if f.text.startswith("AISCAN:RATE="):
                with contextlib.suppress(ValueError):
                    rate = float(f.text.partition("=")[2])
            m = _QUEUE_REPLY.fullmatch(f.text)
            if m:
                queue.setdefault(int(m[1]), {})[m[2]] = m[3]
    errors: Counter[str] = Counter(dec.errors)
    records: list[Record] = []
    builder: RecordBuilder | None = None
    cmap: ChannelMap | None = None
    run = expect = None
    segment = blocks = scans = lost = 0
    for f in frames:
        if isinstance(f, Event):
            if f.text == "AISCAN:STATUS=OVERRUN":
                errors["overrun"] += 1
                expect = None  # the next block belongs to a restarted scan
            continue
        if not isinstance(f, DataBlock):
            continue
        if cmap is None or len(cmap) != f.n_channels:
            if channels is not None and len(channels) == f.n_channels:
                cmap = channels
            else:
                ref = reference_channels()
                cmap = ref if len(ref) == f.n_channels and not queue else _plain_map(
                    f.n_channels, queue)
            builder = RecordBuilder(cmap, publish_hz=publish_hz, rate_hz=rate or 200.0)
        assert builder is not None
        if f.run != run or expect is None or f.first_scan != expect:
            if run is not None and f.run == run and expect is not None:
                if f.first_scan > expect:
                    errors["gap"] += 1
                    lost += f.first_scan - expect
                else:
                    errors["stale"] += 1
                    continue
            segment += 1
            records += builder.flush()
        run, expect = f.run, f.first_scan + f.n_scans
        scan_list = tuple(ScanChannel(c.ai, c.range, c.mode) for c in cmap.channels)
        low, lsb = limits_arrays(scan_list)
        block = Block(f.first_scan, volts_from_counts(f.counts, low, lsb), f.counts, f.run,
                      f.backlog)
        records.append(builder.volts_record(block, None, segment, None, rate))
        values, bad = cmap.convert(block.volts)
        records += builder.add(values, bad, None, segment, None)
        blocks += 1
        scans += f.n_scans
    if builder is not None:
        records += builder.flush()
    stats = dec.stats()
    stats["errors"] = dict(errors)
    stats.update({"blocks": blocks, "scans": scans, "lost_scans": lost, "segments": segment,
                  "rate_hz": rate})
    return records, stats
