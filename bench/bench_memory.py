"""Memory of the car and the cloud under reconnects and segment rolls, in minutes.

Runs ``sungate cloud serve`` and ``sungate run --mock --cloud`` through the soak's fault
proxy and prints RSS (MiB/min), fds and threads slopes of both processes. Modes:
``reconnect`` resets the link every ``--reset-s`` (0: never, the control) with the
default 10-minute segments; ``segment`` rolls a segment every ``--segment-s`` (the
reference car otherwise unchanged) and never resets. ``--trace DIR`` runs the gateway
under tracemalloc and writes a snapshot to DIR every ``--trace-every-s``; ``--diff DIR``
prints the traced total of every snapshot and the top growth from ``--diff-from`` (the
first snapshot after the start-up) to the last.

The mock plant fills its history arrays page by page for its first 750 s (600 s kept
+ a quarter), about 1.3 MiB/min of RSS that is neither a reconnect nor a segment: the
default warm-up skips it, and a run of a few minutes measures it as much as anything.

    .venv/bin/python bench/bench_memory.py reconnect --duration 1200 --reset-s 2
    .venv/bin/python bench/bench_memory.py reconnect --duration 1200 --reset-s 0
    .venv/bin/python bench/bench_memory.py segment --duration 1200 --segment-s 15
    MALLOC_ARENA_MAX=2 .venv/bin/python bench/bench_memory.py reconnect
    .venv/bin/python bench/bench_memory.py reconnect --trace /tmp/tm && \
        .venv/bin/python bench/bench_memory.py --diff /tmp/tm
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.cloud.faultproxy import FaultProxy  # noqa: E402

TOKEN = "bench-memory-token"
# the gateway under tracemalloc: a daemon thread dumps a snapshot every N s
TRACED = """
import sys, threading, time, tracemalloc
from pathlib import Path
out, every = Path(sys.argv[1]), float(sys.argv[2])
tracemalloc.start(int(sys.argv[3]))
def dump():
    i = 0
    while True:
        time.sleep(every)
        tracemalloc.take_snapshot().dump(str(out / f"snap-{i:04d}.tm"))
        i += 1
threading.Thread(target=dump, daemon=True).start()
from gateway.cli.app import main
sys.exit(main(sys.argv[4:]))
"""


def sample(pid: int) -> dict[str, float]:
    """RSS (MiB), open fds and threads of a live process, from /proc."""
    status = Path(f"/proc/{pid}/status").read_text()
    fields = dict(line.split(":", 1) for line in status.splitlines() if ":" in line)
    return {"rss_mib": int(fields["VmRSS"].split()[0]) / 1024,
            "fds": len(os.listdir(f"/proc/{pid}/fd")),
            "threads": int(fields["Threads"])}


def slope(ts: list[float], ys: list[float]) -> float:
    """Least-squares slope of ys over ts (per second)."""
    n = len(ts)
    mt, my = sum(ts) / n, sum(ys) / n
    den = sum((t - mt) ** 2 for t in ts)
    return sum((t - mt) * (y - my) for t, y in zip(ts, ys, strict=True)) / den if den else 0.0


def run(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """One run of the chosen mode; the slopes after the warm-up, per process."""
    tmp = Path(tempfile.mkdtemp(prefix="bench-memory-"))
    tokens = tmp / "tokens.toml"
    tokens.write_text(f'[vehicles]\ncar1 = "{TOKEN}"\n')
    py = [sys.executable]
    server = subprocess.Popen([*py, "-m", "gateway.cli", "cloud", "serve", "--listen",
                               "127.0.0.1:0", "--data", str(tmp / "cloud"), "--tokens",
                               str(tokens), "--heartbeat", "2"], stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True, cwd=ROOT)
    port = int(json.loads(server.stdout.readline())["listen"].rsplit(":", 1)[1])
    proxy = FaultProxy(port, seed=3).start()
    car_args = ["run", "--mock", "--vehicle", "car1", "--data", str(tmp / "car"), "-q",
                "--cloud", f"127.0.0.1:{proxy.port}", "--token", TOKEN,
                "--duration", str(args.duration), "--drain-timeout", "60"]
    if args.mode == "segment":
        # the whole default car file with one key changed: a file with [logging] alone
        # would be a car without devices
        defaults = subprocess.run([*py, "-m", "gateway.cli", "config", "--defaults"],
                                  capture_output=True, text=True, check=True, cwd=ROOT).stdout
        car = tmp / "car.toml"
        car.write_text(re.sub(r"(?m)^segment_max_s = .*$", f"segment_max_s = {args.segment_s}",
                              defaults))
        car_args += ["-c", str(car)]
    if args.trace:
        Path(args.trace).mkdir(parents=True, exist_ok=True)
        cmd = [*py, "-c", TRACED, args.trace, str(args.trace_every_s), "12", *car_args]
    else:
        cmd = [*py, "-m", "gateway.cli", *car_args]
    gw = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
    rows: dict[str, list[tuple[float, dict[str, float]]]] = {"car": [], "cloud": []}
    t0 = time.monotonic()
    resets = args.mode == "reconnect" and args.reset_s > 0
    next_reset = t0 + args.reset_s
    resets_done = 0
    try:
        while gw.poll() is None and time.monotonic() - t0 < args.duration:
            now = time.monotonic()
            for name, proc in (("car", gw), ("cloud", server)):
                with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                    rows[name].append((now - t0, sample(proc.pid)))
            if resets and now >= next_reset:
                proxy.reset_all()
                resets_done += 1
                next_reset = now + args.reset_s
            if args.verbose and rows["car"]:
                print(f"{now - t0:7.1f} s  car {rows['car'][-1][1]}  "
                      f"cloud {rows['cloud'][-1][1]}", flush=True)
            time.sleep(args.sample_s)
        gw.wait(args.duration + 120)
    finally:
        proxy.stop()
        for proc in (gw, server):
            if proc.poll() is None:
                proc.terminate()
                proc.wait(30)
        shutil.rmtree(tmp, ignore_errors=True)
    out: dict[str, dict[str, float]] = {}
    for name, series in rows.items():
        series = [r for r in series if r[0] >= args.warmup]
        if len(series) < 3:
            raise SystemExit(f"{name}: {len(series)} samples after the {args.warmup:g} s "
                             "warm-up; run longer (--duration) or warm up less (--warmup)")
        ts = [t for t, _ in series]
        out[name] = {}
        for key in ("rss_mib", "fds", "threads"):
            ys = [s[key] for _, s in series]
            out[name][f"{key}_per_min"] = round(slope(ts, ys) * 60, 3)
            out[name][f"{key}_range"] = round(max(ys) - min(ys), 2)
            out[name][f"{key}_last"] = round(ys[-1], 1)
    out["run"] = {"connections": proxy.connections, "resets": resets_done,
                  "duration_s": args.duration}
    return out


def diff(folder: str, top: int, start: int) -> None:
    """Print the traced heap of every snapshot, then what grew most from ``start`` on."""
    snaps = sorted(Path(folder).glob("snap-*.tm"))
    loaded = [tracemalloc.Snapshot.load(str(f)) for f in snaps]
    for f, snap in zip(snaps, loaded, strict=True):
        print(f"{f.name}: {sum(s.size for s in snap.statistics('filename')) / 2**20:.2f} "
              "MiB traced")
    first, last = loaded[min(start, len(loaded) - 1)], loaded[-1]
    for stat in last.compare_to(first, "traceback")[:top]:
        print(f"{stat.size_diff / 1024:+9.1f} KiB {stat.count_diff:+7d} blocks")
        for line in stat.traceback.format()[-12:]:
            print("    " + line)


def main() -> None:
    """Command line: a mode and its knobs, or ``--diff DIR``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", nargs="?", choices=("reconnect", "segment"), default="reconnect")
    ap.add_argument("--duration", type=float, default=1200)
    ap.add_argument("--reset-s", type=float, default=2.0)
    ap.add_argument("--segment-s", type=float, default=15.0)
    ap.add_argument("--sample-s", type=float, default=2.0)
    ap.add_argument("--warmup", type=float, default=780.0,
                    help="seconds not counted in the slopes (start-up, the plant's fill)")
    ap.add_argument("--trace", metavar="DIR")
    ap.add_argument("--trace-every-s", type=float, default=60.0)
    ap.add_argument("--diff", metavar="DIR")
    ap.add_argument("--diff-from", type=int, default=1, metavar="I",
                    help="the snapshot the growth is counted from (0 is mid start-up)")
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    if args.diff:
        diff(args.diff, args.top, args.diff_from)
        return
    print(json.dumps({"mode": args.mode, "MALLOC_ARENA_MAX": os.environ.get(
        "MALLOC_ARENA_MAX", ""), **run(args)}, indent=1))


if __name__ == "__main__":
    main()
