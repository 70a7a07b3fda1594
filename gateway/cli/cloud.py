"""``sungate cloud serve|send|reindex|export``: run the receiver (alone, or one of a fleet),
queue a command for a vehicle, rebuild the decoded store from the MCAP copies, copy a
vehicle's segments out."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from cloud import commands
from cloud.alerts import default_alerts, load_alerts
from cloud.auth import load_api_tokens
from cloud.export import export, export_fleet
from cloud.receiver import ReceiverConfig, load_tokens, serve
from cloud.reindex import reindex
from gateway.cli.arguments import host_port
from gateway.core.errors import ConfigError

log = logging.getLogger(__name__)

DEFAULT_DATA = "cloud-data"


def workers(text: str) -> int:
    """A count of worker processes, 1 to 64."""
    if not text.isdigit() or not 1 <= int(text) <= 64:
        raise argparse.ArgumentTypeError(f"{text!r}: give a number of workers from 1 to 64")
    return int(text)


def lap_gate(text: str) -> tuple[float, float, float]:
    """``LAT,LON[,RADIUS_M]`` of ``--lap-gate``."""
    parts = text.split(",")
    try:
        nums = [float(x) for x in parts]
    except ValueError:
        nums = []
    if len(nums) not in (2, 3) or not (-90 <= nums[0] <= 90 and -180 <= nums[1] <= 180) \
            or (len(nums) == 3 and not 1 <= nums[2] <= 1000):
        raise argparse.ArgumentTypeError(f"{text!r}: give LAT,LON or LAT,LON,RADIUS_M "
                                         "(degrees; a radius of 1 to 1000 m)")
    return nums[0], nums[1], nums[2] if len(nums) == 3 else 15.0


def cmd_serve(args: argparse.Namespace) -> int:
    """Run the receiver until SIGINT/SIGTERM."""
    host, port = args.listen
    http_host, http_port = args.http if args.http else (None, 0)
    cfg = ReceiverConfig(
        Path(args.data), host, port,
        tls_cert=Path(args.tls_cert) if args.tls_cert else None,
        tls_key=Path(args.tls_key) if args.tls_key else None,
        tls_client_ca=Path(args.tls_client_ca) if args.tls_client_ca else None,
        tokens=load_tokens(Path(args.tokens)) if args.tokens else None,
        heartbeat_s=args.heartbeat, handshake_timeout_s=args.handshake_timeout,
        max_vehicle_bytes=int(args.max_vehicle_mb * 2**20) if args.max_vehicle_mb else None,
        prompt=args.prompt, http_host=http_host, http_port=http_port,
        decode=not args.no_decode, decode_workers=args.decode_workers,
        lap_gate=args.lap_gate,
        alerts=load_alerts(Path(args.alerts)) if args.alerts else default_alerts(),
        api_tokens=load_api_tokens(Path(args.api_tokens)) if args.api_tokens else None,
        http_rate=args.http_rate,
        decoded_retention_s=args.retention_days * 86400 if args.retention_days else None,
        db_url=args.db, nats_url=args.nats, receiver_id=args.receiver_id or "",
        nats_replicas=args.nats_replicas,
        nats_ca=Path(args.nats_ca) if args.nats_ca else None,
        nats_cert=Path(args.nats_cert) if args.nats_cert else None,
        nats_key=Path(args.nats_key) if args.nats_key else None)
    if cfg.tokens is None:
        log.warning(
            "no --tokens file: any vehicle id is accepted without a token")
    return serve(cfg)


def cmd_reindex(args: argparse.Namespace) -> int:
    """Rebuild the decoded store; print what was decoded as JSON."""
    alerts = load_alerts(Path(args.alerts)) if args.alerts else default_alerts()
    print(json.dumps(reindex(Path(args.data), alerts).to_json_obj()))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Copy a vehicle's segments out; print what was written as JSON."""
    if (args.db is None) != (args.nats is None):
        raise ConfigError("a fleet's copy needs both --db and --nats")
    if args.db is not None:
        report = export_fleet(args.db, args.nats, args.vehicle, Path(args.out_dir))
    else:
        report = export(Path(args.data), args.vehicle, Path(args.out_dir))
    print(json.dumps(report.to_json_obj()))
    return 0


def cmd_send(args: argparse.Namespace) -> int:
    """Queue a command; print it as JSON."""
    if args.kind == "twin-model":  # the third argument is the model file
        if not args.json:
            raise ConfigError("twin-model: give the model FILE")
        cmd_args = commands.twin_model_args(Path(args.json))
    else:
        try:
            cmd_args = json.loads(args.json) if args.json else {}
        except ValueError as exc:
            raise ConfigError(f"command arguments are not JSON: {exc}") from None
    if args.db is not None:
        queued = commands.queue_fleet(args.db, args.vehicle, args.kind, cmd_args,
                                      args.expires)
    else:
        queued = commands.queue(Path(args.data), args.vehicle, args.kind, cmd_args,
                                args.expires)
    print(json.dumps(queued.to_obj()))
    return 0


def configure_parser(p: argparse.ArgumentParser) -> None:
    """The ``cloud`` subcommands."""
    sub = p.add_subparsers(dest="cloud_command", metavar="SUBCOMMAND", required=True)
    s = sub.add_parser("serve", help="run the cloud receiver",
                       description="Receives the cars' MCAP segments over the uplink protocol "
                       "(docs/protocols/uplink.md) and stores them under DIR/<vehicle>/"
                       "<session>/, byte-identical to the car's. Without TLS options it "
                       "refuses to listen on a non-loopback address. With --db and --nats it "
                       "is one receiver of a fleet: the bytes go to NATS JetStream, the "
                       "catalog, commands and series to PostgreSQL, and any receiver serves "
                       "any car (docs/FLEET.md).")
    s.add_argument("--listen", type=host_port, default=("127.0.0.1", 7700),
                   metavar="HOST:PORT", help="where to listen (default 127.0.0.1:7700; "
                   "port 0 picks one, printed as JSON on stdout)")
    s.add_argument("--data", required=True, metavar="DIR",
                   help="where the copies go (with --db/--nats: only a local cache for "
                   "decoding)")
    s.add_argument("--db", metavar="URL", help="fleet: PostgreSQL (postgresql://...) holding "
                   "catalog, commands, decoded series and alerts for every receiver")
    s.add_argument("--nats", metavar="URL", help="fleet: NATS with JetStream (nats://...) "
                   "holding segment bytes and carrying the live records; any receiver "
                   "then serves any car (docs/FLEET.md)")
    s.add_argument("--receiver-id", metavar="NAME", help="this receiver's name in the "
                   "fleet's leases and catalog (default HOST-PID)")
    s.add_argument("--nats-replicas", type=int, default=1, choices=(1, 3, 5), metavar="N",
                   help="JetStream replicas of the segment streams (1 default; 3 on a "
                   "3-node cluster)")
    s.add_argument("--nats-ca", metavar="F", help="CA (PEM) of a tls:// NATS cluster "
                   "(default: the system's CAs)")
    s.add_argument("--nats-cert", metavar="F", help="client certificate (PEM) for a NATS "
                   "cluster that verifies clients")
    s.add_argument("--nats-key", metavar="F", help="its private key (PEM)")
    s.add_argument("--tls-cert", metavar="F", help="server certificate chain (PEM)")
    s.add_argument("--tls-key", metavar="F", help="server private key (PEM)")
    s.add_argument("--tls-client-ca", metavar="F", help="also accept client certificates "
                   "from this CA; the certificate must name the vehicle (SAN or CN)")
    s.add_argument("--tokens", metavar="F", help='TOML file: [vehicles] car1 = "s3cret"; '
                   "a vehicle not listed or with the wrong token is refused")
    s.add_argument("--http", type=host_port, metavar="HOST:PORT",
                   help="serve the pit-crew dashboard (/), the HTTP API v1 (/api/v1/..., "
                   "OpenAPI at /api/v1/openapi.json), the live WebSocket and /metrics; "
                   "loopback only unless --api-tokens and TLS are given")
    s.add_argument("--api-tokens", metavar="F", help='TOML file: [viewers] name = "token", '
                   '[operators] name = "token"; sent as Authorization: Bearer TOKEN. '
                   "Viewers read; operators also send commands")
    s.add_argument("--alerts", metavar="F", help="alert rules (TOML, docs/ALERTS.md); "
                   "default: the built-ins (offline > 60 s, device errors rising, "
                   "uplink lag > 50 MB)")
    s.add_argument("--retention-days", type=float, metavar="D",
                   help="drop decoded series points older than D days (default: keep; the "
                   "MCAP copies are kept either way)")
    s.add_argument("--http-rate", type=float, default=50.0, metavar="N",
                   help="API requests per second per caller (bursts of 4N; default 50)")
    s.add_argument("--lap-gate", type=lap_gate, metavar="LAT,LON[,RADIUS_M]",
                   help="the track's start/finish line for the dashboard's laps (a circle "
                   "around it, default radius 15 m; default: the session's first position)")
    s.add_argument("--decode-workers", type=workers, default=1, metavar="N",
                   help="decode worker processes (default 1; one decodes ~100 reference cars "
                   "per core, docs/PERFORMANCE.md); vehicles are spread over them")
    s.add_argument("--no-decode", action="store_true",
                   help="store the copies only: no decoded store, live stream or alerts")
    s.add_argument("--heartbeat", type=float, default=20.0, metavar="S",
                   help="heartbeat interval announced to the cars (default 20 s)")
    s.add_argument("--handshake-timeout", type=float, default=10.0, metavar="S",
                   help="a HELLO must arrive within S seconds (default 10)")
    s.add_argument("--max-vehicle-mb", type=float, metavar="MB",
                   help="disk quota per vehicle (default: none)")
    s.add_argument("--prompt", default="", metavar="TEXT",
                   help="the prompt sent to every car on connect")
    s.set_defaults(func=cmd_serve)

    s = sub.add_parser("reindex", help="rebuild the decoded store from the MCAP copies",
                       description="Clears DIR/.decoded.sqlite3 and decodes every segment "
                       "under DIR again (the series, latest values and alert events the "
                       "API serves). Refused while a receiver decodes in DIR.")
    s.add_argument("--data", required=True, metavar="DIR", help="the receiver's --data")
    s.add_argument("--alerts", metavar="F", help="the alert rules to evaluate (as serve)")
    s.set_defaults(func=cmd_reindex)

    s = sub.add_parser("export", help="the cloud's copy of a vehicle, laid out as the car's log",
                       description="Copies every segment of VEHICLE under DIR to OUT_DIR/"
                       "VEHICLE/<session>/seg-NNNNNN.mcap, as the car's log is laid out: a "
                       "sealed segment is byte-identical to the car's, one still shipping is "
                       "copied as far as the cloud holds it. Prints a JSON summary.")
    s.add_argument("vehicle", metavar="VEHICLE")
    s.add_argument("out_dir", metavar="OUT_DIR")
    s.add_argument("--data", default=DEFAULT_DATA, metavar="DIR",
                   help=f"the receiver's --data (default {DEFAULT_DATA})")
    s.add_argument("--db", metavar="URL", help="a fleet's PostgreSQL (with --nats)")
    s.add_argument("--nats", metavar="URL", help="a fleet's NATS JetStream (with --db)")
    s.set_defaults(func=cmd_export)

    s = sub.add_parser("send", help="queue a command for a vehicle",
                       description="Queues a command in the receiver's catalog; it is "
                       "delivered now or when the vehicle next connects, and re-sent until "
                       "answered or expired. Kinds: ping, set_config "
                       '{"key": K, "value": V}, show_prompt {"text": T}, reload_twin (the '
                       "car re-reads its [twin] model file), twin-model FILE (push a model "
                       "from 'sungate twin fit'; the car checks it and hot-swaps it).")
    s.add_argument("vehicle", metavar="VEHICLE")
    s.add_argument("kind", metavar="KIND")
    s.add_argument("json", nargs="?", metavar="JSON|FILE", help="arguments (a JSON object); "
                   "for twin-model the model file")
    s.add_argument("--data", default=DEFAULT_DATA, metavar="DIR",
                   help=f"the receiver's --data (default {DEFAULT_DATA})")
    s.add_argument("--db", metavar="URL", help="queue in a fleet's PostgreSQL instead "
                   "(any receiver delivers it)")
    s.add_argument("--expires", type=float, metavar="S",
                   help="drop the command if not delivered within S seconds")
    s.set_defaults(func=cmd_send)
