"""``sungate report LOG... -o report.html``: one self-contained HTML page about a drive.

Tables (span, distance, topics and rates, energy measured vs twin, device health) and
plots (speed, bus and array power, light, energy, SOC, the track coloured by power),
drawn with matplotlib's Agg backend and embedded as PNG, so the page travels alone.
"""

from __future__ import annotations

import argparse
import base64
import html
import io
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path
from typing import Any

from gateway.cli.exits import EXIT_OK, fail
from gateway.cli.log import format_utc
from gateway.cli.paths import expand_paths
from gateway.core.errors import LogError
from gateway.mcaplog.reader import iter_messages

PROG = "sungate report"
# (topic, field) series the plots use; everything else is only counted.
SERIES = {
    ("/gps/velocity", "speed_m_s"), ("/motor/state", "speed_m_s"),
    ("/power/bus", "power_w"), ("/power/pv", "power_w"), ("/env/light", "lux"),
    ("/env/light", "irradiance_w_m2"), ("/twin/state", "soc"),
    ("/twin/energy", "measured_consumed_kwh"), ("/twin/energy", "twin_consumed_kwh"),
    ("/twin/energy", "measured_solar_kwh"), ("/twin/energy", "twin_solar_kwh"),
    ("/gps/fix", "latitude"), ("/gps/fix", "longitude"),
}


@dataclass
class DriveData:
    """What the report needs of a set of segments, gathered in one pass."""

    files: list[Path]
    counts: dict[str, int] = field(default_factory=lambda: defaultdict(int))
    series: dict[tuple[str, str], list[tuple[float, float]]] = field(
        default_factory=lambda: defaultdict(list))
    t0_ns: int | None = None
    t1_ns: int | None = None
    last: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def span_s(self) -> float:
        """Seconds between the first and the last record."""
        return 0.0 if self.t0_ns is None or self.t1_ns is None else \
            (self.t1_ns - self.t0_ns) / 1e9


def gather(files: Sequence[Path]) -> DriveData:
    """Read ``files`` once: counts per topic, the plotted series, the last health/energy."""
    d = DriveData(list(files))
    wanted = {topic for topic, _ in SERIES} | {"/gateway/health", "/twin/energy"}
    for path in files:
        for m in iter_messages(path):
            d.counts[m.topic] += 1
            t = m.publish_time_ns
            d.t0_ns = t if d.t0_ns is None else min(d.t0_ns, t)
            d.t1_ns = t if d.t1_ns is None else max(d.t1_ns, t)
            if m.topic not in wanted:
                continue
            d.last[m.topic] = m.data
            for key in ("speed_m_s", "power_w", "lux", "irradiance_w_m2", "soc",
                        "measured_consumed_kwh", "twin_consumed_kwh", "measured_solar_kwh",
                        "twin_solar_kwh", "latitude", "longitude"):
                v = m.data.get(key)
                if (m.topic, key) in SERIES and isinstance(v, (int, float)):
                    d.series[(m.topic, key)].append((t / 1e9, float(v)))
    for values in d.series.values():
        values.sort()
    return d


def energy_kwh(samples: Sequence[tuple[float, float]]) -> float:
    """Trapezoid integral of (t_s, power_w) samples, in kWh (eq. 15 of the paper)."""
    return sum((t1 - t0) * (p0 + p1) / 2
               for (t0, p0), (t1, p1) in pairwise(samples)) / 3.6e6


def distance_m(samples: Sequence[tuple[float, float]]) -> float:
    """Trapezoid integral of (t_s, speed_m_s) samples."""
    return sum((t1 - t0) * (v0 + v1) / 2 for (t0, v0), (t1, v1) in pairwise(samples))


def _png(fig: Any) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def plots(d: DriveData) -> list[tuple[str, str]]:
    """(title, base64 PNG) of each plot the data allow."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t0 = (d.t0_ns or 0) / 1e9
    out: list[tuple[str, str]] = []

    def line_plot(title: str, ylabel: str, items: list[tuple[tuple[str, str], str, float]]
                  ) -> None:
        present = [(k, label, scale) for k, label, scale in items if d.series.get(k)]
        if not present:
            return
        fig, ax = plt.subplots(figsize=(9, 3))
        for key, label, scale in present:
            ts = [t for t, _ in d.series[key]]
            vs = [v for _, v in d.series[key]]
            ax.plot([(t - t0) / 60 for t in ts], [v * scale for v in vs], label=label, lw=0.8)
        ax.set_xlabel("minutes")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
        out.append((title, _png(fig)))

    line_plot("Speed", "km/h", [(("/gps/velocity", "speed_m_s"), "GPS", 3.6),
                                (("/motor/state", "speed_m_s"), "motor controller", 3.6)])
    line_plot("Power", "W", [(("/power/bus", "power_w"), "bus (U·I)", 1.0),
                             (("/power/pv", "power_w"), "array", 1.0)])
    line_plot("Light", "lux", [(("/env/light", "lux"), "illuminance", 1.0)])
    line_plot("Energy", "kWh", [
        (("/twin/energy", "measured_consumed_kwh"), "consumed, measured", 1.0),
        (("/twin/energy", "twin_consumed_kwh"), "consumed, twin", 1.0),
        (("/twin/energy", "measured_solar_kwh"), "solar, measured", 1.0),
        (("/twin/energy", "twin_solar_kwh"), "solar, twin", 1.0)])
    line_plot("State of charge (twin)", "%", [(("/twin/state", "soc"), "SOC", 100.0)])
    lat, lon = d.series.get(("/gps/fix", "latitude")), d.series.get(("/gps/fix", "longitude"))
    if lat and lon:
        fig, ax = plt.subplots(figsize=(5, 5))
        ax.plot([v for _, v in lon], [v for _, v in lat], lw=0.6)
        ax.set_xlabel("longitude °")
        ax.set_ylabel("latitude °")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        out.append(("Track (GPS)", _png(fig)))
    return out


def _table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in headers)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row) + "</tr>"
                   for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def render(d: DriveData) -> str:
    """The whole HTML page."""
    span = d.span_s
    bus = energy_kwh(d.series.get(("/power/bus", "power_w"), []))
    pv = energy_kwh(d.series.get(("/power/pv", "power_w"), []))
    speed = d.series.get(("/gps/velocity", "speed_m_s")) or \
        d.series.get(("/motor/state", "speed_m_s"), [])
    twin = d.last.get("/twin/energy", {})
    summary = [("files", len(d.files)), ("from", format_utc(d.t0_ns)),
               ("to", format_utc(d.t1_ns)), ("duration", f"{span / 60:.1f} min"),
               ("distance", f"{distance_m(speed) / 1000:.2f} km"),
               ("records", sum(d.counts.values()))]
    energy_rows = [("consumed (bus U·I)", f"{bus:.4f}", _fmt(twin.get("twin_consumed_kwh")),
                    _fmt(twin.get("consumed_error_pct"), "%")),
                   ("solar (array)", f"{pv:.4f}", _fmt(twin.get("twin_solar_kwh")),
                    _fmt(twin.get("solar_error_pct"), "%"))]
    topic_rows = [(t, n, f"{n / span:.2f}" if span > 0 else "-")
                  for t, n in sorted(d.counts.items())]
    devices = (d.last.get("/gateway/health") or {}).get("devices") or {}
    health_rows = [(name, h.get("frames"), h.get("errors"), h.get("reconnects"),
                    h.get("drops")) for name, h in sorted(devices.items())]
    parts = ["<!doctype html><html><head><meta charset='utf-8'><title>sungate report</title>",
             "<style>body{font-family:sans-serif;margin:2em;max-width:70em}table{border-"
             "collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:.2em .6em;"
             "text-align:right}th{background:#eee}td:first-child{text-align:left}</style>",
             "</head><body><h1>sungate drive report</h1>",
             _table(("", ""), summary),
             "<h2>Energy (eq. 15)</h2>",
             _table(("", "measured kWh", "twin kWh", "twin error"), energy_rows),
             "<h2>Devices</h2>",
             _table(("device", "frames", "errors", "reconnects", "drops"), health_rows)
             if health_rows else "<p>no /gateway/health records</p>"]
    for title, png in plots(d):
        parts.append(f"<h2>{html.escape(title)}</h2><img alt='{html.escape(title)}' "
                     f"src='data:image/png;base64,{png}'>")
    parts += ["<h2>Topics</h2>", _table(("topic", "records", "per second"), topic_rows),
              "<h2>Files</h2><ul>", *(f"<li>{html.escape(str(f))}</li>" for f in d.files),
              "</ul></body></html>"]
    return "\n".join(parts)


def _fmt(v: Any, unit: str = "") -> str:
    if not isinstance(v, (int, float)):
        return "-"
    return f"{v:+.2f} {unit}" if unit else f"{v:.4f}"


def configure_parser(p: argparse.ArgumentParser) -> None:
    """``sungate report`` options."""
    p.add_argument("paths", nargs="+", type=Path, metavar="LOG",
                   help="MCAP segments or folders of them")
    p.add_argument("-o", "--output", required=True, type=Path, metavar="report.html")
    p.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    """Write the report; exit 2 with a reason for bad paths or unreadable logs."""
    try:
        files = expand_paths(args.paths)
        data = gather(files)
    except LogError as exc:
        return fail(PROG, str(exc))
    if not data.counts:
        return fail(PROG, f"no records in {len(files)} file(s)")
    args.output.write_text(render(data), encoding="utf-8")
    print(f"wrote {args.output}: {sum(data.counts.values())} records, "
          f"{data.span_s / 60:.1f} min")
    return EXIT_OK
