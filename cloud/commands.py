"""Downlink commands: the kinds a gateway understands, and queueing one for a vehicle."""

from __future__ import annotations

import base64
import hashlib
import os
import time
from pathlib import Path
from typing import Any

from cloud.catalog import Catalog, CatalogStore, QueuedCommand
from gateway.core.errors import ConfigError
from gateway.uplink.protocol import check_id

KINDS = ("ping", "set_config", "show_prompt", "reload_twin", "twin-model")
# A pushed model travels base64 in one command frame (1 MiB by default): keep it well
# inside so the frame limit, not the model, never decides.
MAX_MODEL_BYTES = 600 * 1024


def new_command_id(now_ns: int | None = None) -> str:
    """A unique, sortable command id such as ``c-1797192900123-3fa9c1``."""
    now = time.time_ns() if now_ns is None else now_ns
    return f"c-{now // 1_000_000}-{os.urandom(3).hex()}"


def validate(kind: str, args: Any) -> dict[str, Any]:
    """The args of a ``kind`` command, checked; ConfigError names what is wrong."""
    if kind not in KINDS:
        raise ConfigError(f"unknown command kind {kind!r}; allowed: {', '.join(KINDS)}")
    if not isinstance(args, dict):
        raise ConfigError(f"{kind}: arguments must be a JSON object, got {args!r}")
    if kind == "set_config" and (not isinstance(args.get("key"), str) or "value" not in args):
        raise ConfigError('set_config: arguments must be {"key": "section.name", "value": ...}')
    if kind == "show_prompt" and not isinstance(args.get("text"), str):
        raise ConfigError('show_prompt: arguments must be {"text": "..."}')
    if kind == "twin-model" and not (isinstance(args.get("model_b64"), str)
                                     and isinstance(args.get("sha256"), str)):
        raise ConfigError("twin-model: give the model FILE (sungate cloud send VEHICLE "
                          "twin-model FILE)")
    return args


def twin_model_args(path: Path) -> dict[str, Any]:
    """The arguments of a ``twin-model`` command: the file's bytes (base64), its sha256
    and name. The gateway checks the hash and the model before it swaps anything."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ConfigError(f"twin-model {path}: cannot read: {exc.strerror or exc}") from None
    if not data:
        raise ConfigError(f"twin-model {path}: the file is empty")
    if len(data) > MAX_MODEL_BYTES:
        raise ConfigError(f"twin-model {path}: {len(data)} bytes; at most {MAX_MODEL_BYTES} "
                          "fit one command (fit with fewer support vectors)")
    return {"model_b64": base64.b64encode(data).decode("ascii"),
            "sha256": hashlib.sha256(data).hexdigest(), "name": Path(path).name,
            "bytes": len(data)}


def _checked(vehicle: str, kind: str, args: Any) -> dict[str, Any]:
    """The command's args once the vehicle id and the command are valid (ConfigError)."""
    try:
        check_id(vehicle, "vehicle id")
    except Exception as exc:
        raise ConfigError(str(exc)) from None
    return validate(kind, args)


def _queue_checked(catalog: CatalogStore, vehicle: str, kind: str, args: dict[str, Any],
                   expires_in_s: float | None) -> QueuedCommand:
    now = time.time_ns()
    expires = 0 if not expires_in_s else now + int(expires_in_s * 1e9)
    return catalog.queue_command(new_command_id(now), vehicle, kind, args, expires)


def queue_in(catalog: CatalogStore, vehicle: str, kind: str, args: Any,
             expires_in_s: float | None = None) -> QueuedCommand:
    """Queue a command in ``catalog`` (SQLite or a fleet's PostgreSQL), validated."""
    return _queue_checked(catalog, vehicle, kind, _checked(vehicle, kind, args),
                          expires_in_s)


def queue(data_dir: Path, vehicle: str, kind: str, args: Any,
          expires_in_s: float | None = None) -> QueuedCommand:
    """Queue a command in the receiver's catalog under ``data_dir`` (checked before the
    catalog is opened, so a wrong command creates no file)."""
    args = _checked(vehicle, kind, args)
    catalog = Catalog(data_dir, durable_commits=True)
    try:
        return _queue_checked(catalog, vehicle, kind, args, expires_in_s)
    finally:
        catalog.close()


def queue_fleet(db_url: str, vehicle: str, kind: str, args: Any,
                expires_in_s: float | None = None) -> QueuedCommand:
    """Queue a command in a fleet's catalog (PostgreSQL): whichever receiver holds the car
    delivers it."""
    from cloud.catalog_pg import PgCatalog  # psycopg only where a fleet is used

    args = _checked(vehicle, kind, args)
    try:
        catalog = PgCatalog(db_url)
    except ConnectionError as exc:
        raise ConfigError(str(exc)) from None
    try:
        return _queue_checked(catalog, vehicle, kind, args, expires_in_s)
    finally:
        catalog.close()
