"""The ``sungate`` command: one entry point, a subcommand per job.

Exit status: 0 ok, 1 runtime failure, 2 bad usage or bad input (one line on stderr
naming the file, line or byte offset).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import runpy
import signal
import sys
import tempfile
import threading
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from gateway.errors import SungateError

log = logging.getLogger("sungate")

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


class UsageError(SungateError):
    """Bad usage or bad input: exit status 2."""


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0: {text!r}")
    return value


def _fault(text: str) -> tuple[str, Any]:
    from firmware_mocks.faults import Fault

    device, sep, spec = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(
            f"bad fault {text!r}: expected DEVICE:KIND@START+DURATION[:RATE], "
            "e.g. wtgahrs1:unplug@3+2")
    try:
        return device, Fault.parse(spec)
    except SungateError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


# -- decode ------------------------------------------------------------------------------

def cmd_decode(args: argparse.Namespace) -> int:
    """Decode a raw capture: JSON records on stdout, JSON stats on stderr."""
    if args.device == "can":
        return _decode_can(args)
    data = _read_input(args.file)
    if args.device == "wtgahrs1":
        from drivers.wtgahrs1 import decode_capture
    elif args.device == "daq":
        from drivers.daq.capture import decode_capture
    else:
        from drivers.nmea import decode_capture
    records, stats = decode_capture(data)
    out = sys.stdout
    for rec in records:
        out.write(rec.to_json())
        out.write("\n")
    out.flush()
    print(json.dumps(stats), file=sys.stderr)
    return EXIT_OK


def _decode_can(args: argparse.Namespace) -> int:
    """``decode can``: a python-can log file (the format comes from its suffix)."""
    from drivers.motor_can import decode_capture

    if args.file == "-":
        raise UsageError("decode can: needs a file (the log format comes from its suffix)")
    records, stats = decode_capture(args.file, args.dbc, args.base_address)
    out = sys.stdout
    for rec in records:
        out.write(rec.to_json())
        out.write("\n")
    out.flush()
    print(json.dumps(stats), file=sys.stderr)
    return EXIT_OK


def _can_address(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer (0x400 or 1024): {text!r}") from None


def _port_overrides(device: str, path: str, *, mock: bool = False) -> dict[str, Any]:
    """Config overrides that point ``device`` at ``path`` (CAN: an slcan adapter there)."""
    if device != "can":
        return {f"devices.{device}.port": path}
    out: dict[str, Any] = {"devices.can.interface": "slcan", "devices.can.channel": path}
    if mock:  # the emulated adapter needs no settle time after opening
        out["devices.can.sleep_after_open_s"] = 0.0
    return out


def _read_input(name: str) -> bytes:
    if name == "-":
        return sys.stdin.buffer.read()
    path = Path(name)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise UsageError(f"{path}: cannot read: {exc.strerror or exc}") from None


# -- emulate / run / demo -----------------------------------------------------------------

def _stack_options(args: argparse.Namespace, cfg: Any) -> Any:
    from firmware_mocks.faults import FaultSchedule
    from firmware_mocks.stack import DEVICES, StackOptions
    from firmware_mocks.wtgahrs1 import FactorySettings

    faults: dict[str, list[Any]] = {}
    for device, fault in getattr(args, "fault", None) or []:
        if device not in DEVICES:
            raise UsageError(f"--fault: unknown device {device!r}; devices: {', '.join(DEVICES)}")
        faults.setdefault(device, []).append(fault)
    baud = getattr(args, "wtgahrs1_baud", None) or cfg.mock.wtgahrs1_factory_baud
    return StackOptions(
        wtgahrs1=cfg.devices.wtgahrs1.enabled and not getattr(args, "no_wtgahrs1", False),
        nmea=cfg.devices.nmea.enabled and not getattr(args, "no_nmea", False),
        wtgahrs1_factory=FactorySettings(baud=baud),
        nmea_rate_hz=getattr(args, "nmea_rate", None) or cfg.devices.nmea.rate_hz,
        nmea_talker=cfg.mock.nmea_talker,
        nmea_baud=cfg.devices.nmea.baud,
        seed=args.seed if getattr(args, "seed", None) is not None else cfg.mock.seed,
        faults={d: FaultSchedule(tuple(f)) for d, f in faults.items()},
        can=cfg.devices.can.enabled and not getattr(args, "no_can", False),
        can_controller=cfg.devices.can.controller,
        can_base_address=0x400 if cfg.devices.can.base_address is None
        else cfg.devices.can.base_address,
        can_dc_base_address=cfg.devices.can.dc_base_address,
        can_driver_controls=not cfg.devices.can.drive.enabled,
        can_dbc=cfg.devices.can.dbc or None,
        daq=cfg.devices.daq.enabled and cfg.devices.daq.backend == "stream"
        and not getattr(args, "no_daq", False),
        daq_channels=cfg.devices.daq.channel_map(cfg.source),
        daq_noise_v=cfg.mock.daq_noise_v,
        daq_clock_error_ppm=cfg.mock.daq_clock_error_ppm,
    )


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event set by SIGINT/SIGTERM, the handlers restored afterwards."""
    stop = threading.Event()
    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

    def handler(signum: int, _frame: object) -> None:
        log.info("received %s; stopping", signal.Signals(signum).name)
        stop.set()

    for s in old:
        signal.signal(s, handler)
    try:
        yield stop
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _epoch(text: str) -> tuple[int, int]:
    mono, sep, utc = text.partition(":")
    if not sep or not mono.isdigit() or not utc.isdigit():
        raise argparse.ArgumentTypeError(f"expected MONOTONIC_NS:UTC_NS, got {text!r}")
    return int(mono), int(utc)


def _mock_plant(args: argparse.Namespace, clock: Any) -> Any:
    """The vehicle plant of ``--scenario`` (default: the paper's track run), seeded."""
    import dataclasses

    from firmware_mocks.plant import VehiclePlant
    from firmware_mocks.scenario import load_scenario

    scenario = load_scenario(getattr(args, "scenario", None) or "paper-track-40kmh")
    if getattr(args, "seed", None) is not None:
        scenario = dataclasses.replace(scenario, run=dataclasses.replace(
            scenario.run, seed=args.seed))
    from firmware_mocks.stack import LIVE_HISTORY_S

    return VehiclePlant(scenario, start_utc_ns=clock.to_utc_ns(0), history_s=LIVE_HISTORY_S)


def _write_truth(plant: Any, path: Path, at_s: float | None) -> None:
    """The plant's totals (truth) at ``at_s`` (default: the scenario's duration),
    atomically."""
    import dataclasses

    t_s = at_s if at_s is not None else plant.scenario.run.duration_s
    totals = plant.totals(t_s)
    data = dataclasses.asdict(totals) if dataclasses.is_dataclass(totals) else dict(totals)
    data["t_s"] = t_s
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    tmp.replace(path)


def cmd_emulate(args: argparse.Namespace) -> int:
    """Run the plant and the emulators; write their paths; run until killed."""
    from firmware_mocks.stack import MockStack
    from gateway import config
    from gateway.clock import Clock

    cfg = config.load(args.config)
    clock = Clock(args.speedup, epoch=args.epoch)
    workdir = Path(args.dir) if args.dir else Path(tempfile.mkdtemp(prefix="sungate-emu-"))
    plant = _mock_plant(args, clock)
    stack = MockStack(clock, workdir, _stack_options(args, cfg), plant=plant)
    with _stop_on_signals() as stop:
        ports = stack.start()
        try:
            if args.ports:
                stack.write_ports(Path(args.ports))
            print(json.dumps(ports), flush=True)
            while not stop.wait(0.1):
                if args.duration is not None and clock.elapsed_s() >= args.duration:
                    break
        finally:
            stack.stop()
            if args.truth:
                _write_truth(plant, Path(args.truth), args.truth_at)
    return EXIT_OK


def _gateway_config(args: argparse.Namespace) -> Any:
    from gateway import config

    cfg = config.load(args.config)
    overrides: dict[str, Any] = {}
    if args.vehicle:
        overrides["vehicle.id"] = args.vehicle
    for item in args.port or []:
        device, sep, path = item.partition("=")
        if not sep:
            raise UsageError(f"--port {item!r}: expected DEVICE=PATH")
        overrides.update(_port_overrides(device, path))
    overrides.update(_uplink_overrides(args))
    return config.with_overrides(cfg, **overrides) if overrides else cfg


def _uplink_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """``--cloud HOST:PORT --token T --cafile CA --drain-timeout S`` as config overrides."""
    out: dict[str, Any] = {}
    cloud = getattr(args, "cloud", None)
    if cloud:
        host, sep, port = cloud.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise UsageError(f"--cloud {cloud!r}: expected HOST:PORT")
        out["uplink.host"], out["uplink.port"] = host.strip("[]"), int(port)
    for opt, key in (("token", "uplink.token"), ("cafile", "uplink.cafile"),
                     ("drain_timeout", "uplink.drain_timeout_s")):
        if getattr(args, opt, None) is not None:
            out[key] = getattr(args, opt)
    return out


def _run_gateway(args: argparse.Namespace, *, mock: bool, status_every_s: float | None
                 ) -> tuple[int, Any]:
    from gateway import config
    from gateway.clock import Clock
    from gateway.runtime import Gateway

    cfg = _gateway_config(args)
    clock = Clock(args.speedup)
    data_dir = Path(args.data or cfg.logging.data_dir)
    stack = None
    with contextlib.ExitStack() as exits:
        if mock:
            from firmware_mocks.stack import MockStack

            workdir = Path(exits.enter_context(tempfile.TemporaryDirectory(
                prefix="sungate-mock-")))
            stack = MockStack(clock, workdir, _stack_options(args, cfg),
                              plant=_mock_plant(args, clock))
            ports = stack.start()
            exits.callback(stack.stop)
            cfg = config.with_overrides(cfg, **{k: v for d, p in ports.items()
                                                for k, v in _port_overrides(d, p, mock=True)
                                                .items()})
        gw = Gateway(cfg, clock, data_dir)
        stop = exits.enter_context(_stop_on_signals())
        gw.start()
        try:
            if status_every_s:
                _wait_with_status(gw, args.duration, stop, status_every_s)
            else:
                gw.wait(args.duration, stop)
        finally:
            gw.stop()
    return (EXIT_FAILURE if gw.uplink_shipped is False else EXIT_OK), gw


def _wait_with_status(gw: Any, duration_s: float | None, stop: threading.Event,
                      every_s: float) -> None:
    start = gw.clock.monotonic_ns()
    while True:
        left = None if duration_s is None else duration_s - (gw.clock.monotonic_ns() - start) / 1e9
        if left is not None and left <= 0:
            return
        chunk = every_s if left is None else min(every_s, left)
        gw.wait(chunk, stop)
        if stop.is_set():
            return
        print(_status_line(gw), flush=True)


def _status_line(gw: Any) -> str:
    h = gw.health()
    parts = [f"t={gw.clock.monotonic_ns() / 1e9:6.1f}s"]
    for name, d in h["devices"].items():
        state = "up" if d.get("connected") else "DOWN"
        parts.append(f"{name}:{state} frames={d['frames']} err={d['errors']}")
    lg = h["logger"]
    parts.append(f"log: {lg.get('messages', 0)} msgs, {lg.get('durable_bytes', 0)} B durable")
    return "  ".join(parts)


def cmd_run(args: argparse.Namespace) -> int:
    """The gateway: read the devices, log to MCAP, until the duration or a signal."""
    code, gw = _run_gateway(args, mock=args.mock, status_every_s=None)
    for seg in gw.segments:
        print(seg)
    return code


def cmd_demo(args: argparse.Namespace) -> int:
    """The paper's experiment on emulated hardware: plant + emulators in their own process,
    the gateway on them, a cloud receiver on 127.0.0.1, the twin; the table at the end."""
    from gateway.demo import plan_from_args, run_demo

    code, _ = run_demo(plan_from_args(args))
    return code


# -- bench -------------------------------------------------------------------------------

def _bench_dir() -> Path | None:
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (base / "bench").is_dir():
            return base / "bench"
    return None


def cmd_bench(args: argparse.Namespace) -> int:
    """Run benchmarks from bench/ and print their figures."""
    bench = _bench_dir()
    if bench is None:
        raise UsageError("no bench/ folder found (run from a source checkout)")
    available = sorted(p.stem.removeprefix("bench_") for p in bench.glob("bench_*.py"))
    names = args.names or available
    for name in names:
        if name not in available:
            raise UsageError(f"unknown benchmark {name!r}; available: {', '.join(available)}")
    for name in names:
        print(f"== bench {name}", flush=True)
        sys.argv = [f"bench_{name}.py"]
        runpy.run_path(str(bench / f"bench_{name}.py"), run_name="__main__")
    return EXIT_OK


# -- parser ------------------------------------------------------------------------------

def _add_gateway_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", metavar="DIR", help="log folder (default: logging.data_dir of "
                   "the car file, 'data'); segments go to DIR/<vehicle>/<session>/")
    p.add_argument("--duration", type=_positive_float, metavar="S",
                   help="stop after S seconds of gateway time (default: until SIGINT/SIGTERM)")
    p.add_argument("--speedup", type=_positive_float, default=1.0, metavar="X",
                   help="run the clock X times faster than real time (mock stack)")


def _add_mock_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fault", action="append", type=_fault, metavar="DEVICE:KIND@START+DUR",
                   help="inject a fault into an emulator: KIND is corrupt, stall or unplug "
                   "(can also: error_frames, bus_off; daq also: drop_blocks, bad_crc, "
                   "overrun); START and DUR in seconds; corrupt "
                   "takes :RATE (bit-flip probability per byte), error_frames :RATE (share of "
                   "frames hit). Example: wtgahrs1:unplug@3+2. Repeatable")
    p.add_argument("--seed", type=int, help="random seed of the emulators")
    p.add_argument("--wtgahrs1-baud", type=int, metavar="BAUD",
                   help="baud the emulated WTGAHRS1 starts at (its 'factory' baud)")
    p.add_argument("--nmea-rate", type=_positive_float, metavar="HZ",
                   help="epochs per second of the emulated NMEA receiver")


def build_parser() -> argparse.ArgumentParser:
    """The whole command line."""
    parser = argparse.ArgumentParser(
        prog="sungate",
        description="Data-acquisition gateway and digital twin for solar and light electric "
        "vehicles: drivers for the car's instruments, one clock, an MCAP logger, and emulated "
        "devices so the whole stack runs without hardware.",
        epilog="Start with 'sungate demo'. Each command has its own --help.",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", help="run the gateway on the car's devices (or --mock)",
                       description="The gateway: reads every configured device, stamps each "
                       "reading with the gateway clock and logs it to rolling MCAP segments "
                       "until --duration passes or SIGINT/SIGTERM; then seals the open segment "
                       "and prints the segment paths.")
    p.add_argument("-c", "--config", metavar="CAR.toml",
                   help="car file (default: the built-in reference car)")
    p.add_argument("--mock", action="store_true",
                   help="start emulated devices on ptys and read them through the real drivers")
    p.add_argument("--scenario", metavar="NAME|FILE", help="with --mock: the plant's scenario "
                   "(default: paper-track-40kmh)")
    p.add_argument("--vehicle", metavar="ID", help="vehicle id (overrides vehicle.id)")
    p.add_argument("--port", action="append", metavar="DEVICE=PATH",
                   help="override a device's serial port, e.g. wtgahrs1=/dev/ttyUSB0")
    _add_gateway_options(p)
    _add_mock_options(p)
    p.add_argument("--cloud", metavar="HOST:PORT", help="ship the log to this cloud receiver "
                   "(overrides [uplink] host/port); plaintext only to loopback")
    p.add_argument("--token", metavar="T", help="the vehicle's uplink token")
    p.add_argument("--cafile", metavar="CA", help="pin the cloud's CA (PEM); implies TLS")
    p.add_argument("--drain-timeout", type=float, metavar="S", help="after stopping, keep "
                   "shipping up to S seconds (default 30); exit 1 if not all was shipped")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("demo", help="the paper's track experiment on emulated hardware",
                       description="Runs the vehicle plant and every device emulator (WTGAHRS1, "
                       "NMEA GPS, USB-2000 DAQ, WaveSculptor22 over slcan) in their own "
                       "process, the gateway on them through the real drivers, a cloud "
                       "receiver on 127.0.0.1 and the twin; shows a live status line and ends "
                       "with the paper-vs-sungate energy table. The car's log goes to "
                       "DIR/car/, the cloud's copy to DIR/cloud/.")
    p.add_argument("--scenario", default="paper-track-40kmh", metavar="NAME|FILE",
                   help="built-in scenario name or a scenario TOML file (default: "
                   "paper-track-40kmh, the paper's 30-minute run at 40 km/h)")
    p.add_argument("--duration", type=_positive_float, metavar="S",
                   help="simulated seconds (default: the scenario's run.duration_s)")
    p.add_argument("--speedup", type=_positive_float, metavar="X",
                   help="run the whole mock stack's clock X times faster than real time "
                   "(default: so that the run takes about a minute)")
    p.add_argument("--data", metavar="DIR", help="where the logs go (default: demo-data)")
    p.add_argument("--summary", metavar="FILE", help="write the summary JSON here")
    p.add_argument("--seed", type=int, help="random seed of the plant and the emulators")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("emulate", help="run only the emulated devices (for another gateway)",
                       description="Runs the vehicle plant (a scenario) and the emulators on "
                       "ptys until killed. Prints the device paths as JSON and writes them to "
                       "--ports; point 'sungate run --port DEVICE=PATH' at them.")
    p.add_argument("-c", "--config", metavar="CAR.toml", help="car file (which devices)")
    p.add_argument("--ports", metavar="FILE.json", help="write {device: path} here")
    p.add_argument("--dir", metavar="DIR", help="folder for the stable device links "
                   "(default: a new temporary folder)")
    p.add_argument("--speedup", type=_positive_float, default=1.0, metavar="X",
                   help="run the emulators' clock X times faster than real time")
    p.add_argument("--duration", type=_positive_float, metavar="S",
                   help="stop after S seconds of emulated time")
    p.add_argument("--no-nmea", action="store_true", help="no NMEA receiver")
    p.add_argument("--no-wtgahrs1", action="store_true", help="no WTGAHRS1")
    p.add_argument("--no-can", action="store_true", help="no CAN motor controller")
    p.add_argument("--no-daq", action="store_true", help="no DAQ board")
    p.add_argument("--scenario", metavar="NAME|FILE", help="the plant's scenario (default: "
                   "paper-track-40kmh)")
    p.add_argument("--truth", metavar="FILE.json", help="on exit, write the plant's energy "
                   "totals (its truth) here")
    p.add_argument("--truth-at", type=_positive_float, metavar="S", help="the simulated time "
                   "the --truth totals are taken at (default: the scenario's duration)")
    p.add_argument("--epoch", type=_epoch, help=argparse.SUPPRESS)  # MONO_NS:UTC_NS of t=0
    _add_mock_options(p)
    p.set_defaults(func=cmd_emulate)

    p = sub.add_parser("decode", help="decode a raw capture to JSON records",
                       description="Decodes a raw device capture: one JSON record per line on "
                       "stdout ({topic, t_ns, data}), a JSON stats object on stderr (frames, "
                       "errors by kind, skipped_bytes). t_ns is null where the capture has no "
                       "time.")
    p.add_argument("device", choices=("wtgahrs1", "nmea", "can", "daq"),
                   help="wtgahrs1: WIT binary packets; nmea: NMEA 0183 text; can: a python-can "
                   "log (.log candump, .asc, .blf, .csv, .trc); daq: the DAQ stream protocol's "
                   "device-to-host bytes")
    p.add_argument("file", metavar="FILE", help="the capture ('-' for stdin, not for can)")
    p.add_argument("--dbc", metavar="F", help="can: decode with this DBC (default: the "
                   "built-in WaveSculptor22 DBC at base 0x400)")
    p.add_argument("--base-address", type=_can_address, metavar="N",
                   help="can: the WaveSculptor22 base address on the wire (e.g. 0x600); with "
                   "--dbc it moves that DBC's lowest 32-id window there")
    p.set_defaults(func=cmd_decode)

    p = sub.add_parser("log", help="inspect and print MCAP logs",
                       description="Tools for the gateway's MCAP segments; they read torn "
                       "(crashed) segments too.")
    from gateway.log_tools import configure_parser

    configure_parser(p)

    p = sub.add_parser("cloud", help="the cloud receiver: serve, send commands",
                       description="The cloud side of the uplink (docs/protocols/uplink.md).")
    from cloud.cli import configure_parser as configure_cloud

    configure_cloud(p)

    p = sub.add_parser("twin", help="the digital twin off the car: simulate, replay, fit",
                       description="The hybrid twin (twin_runtime, docs/TWIN.md) on a "
                       "scenario (forward), on logged drives (shadow replay), or fitted from "
                       "logged drives.")
    from gateway.twin_cli import configure_parser as configure_twin

    configure_twin(p)

    p = sub.add_parser("report", help="an HTML page of plots and tables of a drive",
                       description="Reads MCAP segments (or folders of them) and writes one "
                       "self-contained HTML page: span, distance, energy measured vs twin, "
                       "device health, plots of speed, power, light, energy, SOC and the "
                       "track, and the topics with their rates.")
    from gateway.report import configure_parser as configure_report

    configure_report(p)

    p = sub.add_parser("bench", help="run the benchmarks and print their figures",
                       description="Runs bench/bench_NAME.py from the source checkout.")
    p.add_argument("names", nargs="*", metavar="NAME", help="benchmarks (default: all)")
    p.set_defaults(func=cmd_bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``sungate`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    if args.command in ("run", "demo", "emulate", "cloud") and not args.verbose:
        level = logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args) or 0)
    except SungateError as exc:
        print(f"sungate {args.command}: {exc}", file=sys.stderr)
        return EXIT_USAGE if _is_input_error(exc) else EXIT_FAILURE
    except BrokenPipeError:
        return EXIT_OK  # `sungate log cat | head` is a normal way to use it
    except KeyboardInterrupt:
        return EXIT_FAILURE


def _is_input_error(exc: SungateError) -> bool:
    """Bad usage or bad input (exit 2) as opposed to a runtime failure (exit 1)."""
    from gateway.errors import ConfigError, DecodeError, LogError

    return isinstance(exc, (UsageError, ConfigError, DecodeError, LogError))


if __name__ == "__main__":
    sys.exit(main())
