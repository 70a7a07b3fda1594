"""``/metrics``: the receiver's state in the Prometheus text format, via prometheus-client.

A custom collector reads one snapshot per scrape (no counters to keep in step with the
receiver's own); each receiver has its own registry, so several in one process (tests)
do not mix.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@dataclass
class VehicleFigures:
    """One vehicle's figures at a scrape."""

    online: bool
    bytes: int  # segment bytes the cloud holds
    records: int  # records in the decoded store
    lag_bytes: int | None  # the car's own unshipped backlog, from its latest health record
    last_seen_age_s: float | None


@dataclass
class Snapshot:
    """The receiver's figures at a scrape."""

    vehicles: dict[str, VehicleFigures] = field(default_factory=dict)
    connections: int = 0
    rejections: int = 0
    wire_bytes: int = 0
    decode_backlog_bytes: int = 0
    decode_jobs: int = 0
    decode_failures: int = 0
    decode_restarts: int = 0
    alerts_raised: int = 0
    alerts_active: int = 0
    live_clients: int = 0
    live_dropped: int = 0
    live_messages: int = 0


class ReceiverCollector(Collector):
    """Turns a :class:`Snapshot` into metric families."""

    def __init__(self, snapshot: Callable[[], Snapshot]) -> None:
        self.snapshot = snapshot

    def collect(self) -> Iterator[Metric]:
        """The families of one snapshot."""
        s = self.snapshot()
        per = [
            ("sungate_vehicle_online", "1 when the vehicle is connected", GaugeMetricFamily,
             lambda v: float(v.online)),
            ("sungate_vehicle_bytes", "segment bytes held in the cloud", GaugeMetricFamily,
             lambda v: float(v.bytes)),
            ("sungate_vehicle_records", "records in the decoded store",
             CounterMetricFamily, lambda v: float(v.records)),
            ("sungate_vehicle_lag_bytes", "the car's unshipped backlog (its health record)",
             GaugeMetricFamily, lambda v: v.lag_bytes),
            ("sungate_vehicle_last_seen_age_seconds", "seconds since the vehicle was seen",
             GaugeMetricFamily, lambda v: v.last_seen_age_s),
        ]
        for name, doc, kind, get in per:
            fam = kind(name, doc, labels=["vehicle"])
            for vid, fig in sorted(s.vehicles.items()):
                value = get(fig)
                if value is not None:
                    fam.add_metric([vid], value)
            yield fam
        plain = [
            ("sungate_connections", "car connections open", GaugeMetricFamily, s.connections),
            ("sungate_rejections", "connections refused", CounterMetricFamily, s.rejections),
            ("sungate_wire_bytes_received", "uplink frame bytes received",
             CounterMetricFamily, s.wire_bytes),
            ("sungate_decode_backlog_bytes", "durable bytes not decoded yet",
             GaugeMetricFamily, s.decode_backlog_bytes),
            ("sungate_decode_jobs", "decode jobs run", CounterMetricFamily, s.decode_jobs),
            ("sungate_decode_failures", "decode jobs that failed", CounterMetricFamily,
             s.decode_failures),
            ("sungate_decode_worker_restarts", "decode workers replaced",
             CounterMetricFamily, s.decode_restarts),
            ("sungate_alerts_raised", "alerts raised since the receiver started",
             CounterMetricFamily, s.alerts_raised),
            ("sungate_alerts_active", "alerts raised and not cleared", GaugeMetricFamily,
             s.alerts_active),
            ("sungate_live_clients", "live WebSocket clients", GaugeMetricFamily,
             s.live_clients),
            ("sungate_live_dropped_clients", "live clients dropped for reading too slowly",
             CounterMetricFamily, s.live_dropped),
            ("sungate_live_messages", "records pushed to live clients", CounterMetricFamily,
             s.live_messages),
        ]
        for name, doc, kind, value in plain:
            fam = kind(name, doc)
            fam.add_metric([], float(value))
            yield fam


def registry(snapshot: Callable[[], Snapshot]) -> CollectorRegistry:
    """A registry of its own holding the receiver's collector."""
    reg = CollectorRegistry(auto_describe=False)
    reg.register(ReceiverCollector(snapshot))
    return reg


def exposition(reg: CollectorRegistry) -> bytes:
    """The text exposition of ``reg``."""
    return generate_latest(reg)
