"""Commands from the cloud, applied on the car: once per id, journaled, answered, logged.

The uplink hands every COMMAND it receives to a :class:`CommandHandler` and sends back
what it returns. The handler applies a command at most once: the ids it applied and their
answers are kept in a journal in the vehicle directory (fsynced), so a command delivered
again (its answer was lost, or the gateway restarted) gets the same answer without being
applied a second time. Each applied command is published on ``/uplink/commands``.
"""

from __future__ import annotations

import base64
import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

from gateway.core.errors import SungateError
from gateway.core.record import Record
from gateway.uplink import protocol as p

log = logging.getLogger(__name__)

APPLIED_FILE = ".uplink-commands.jsonl"  # in the vehicle directory; ids applied, answers
JOURNAL_KEPT = 1000  # entries read back at start


class UplinkControls(Protocol):
    """What a command may change in the uplink itself."""

    def show_prompt(self, text: str) -> None: ...

    def apply_setting(self, key: str, value: Any) -> dict[str, Any] | None: ...


@dataclass
class CommandJournal:
    """The ids applied on this car and their answers (``.uplink-commands.jsonl``)."""

    vehicle_dir: Path
    _applied: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        path = self.vehicle_dir / APPLIED_FILE
        try:
            lines = path.read_text(encoding="utf-8").splitlines()
        except FileNotFoundError:
            return
        except OSError as exc:
            log.warning("commands: cannot read %s: %s", path, exc)
            return
        for line in lines[-JOURNAL_KEPT:]:
            with contextlib.suppress(ValueError, KeyError, TypeError):
                entry = json.loads(line)
                self._applied[entry["id"]] = entry

    def get(self, command_id: str) -> dict[str, Any] | None:
        """The entry of an applied command, or None."""
        return self._applied.get(command_id)

    def remember(self, entry: dict[str, Any]) -> None:
        """Record an applied command (fsynced before the answer goes out)."""
        self._applied[entry["id"]] = entry
        path = self.vehicle_dir / APPLIED_FILE
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a", encoding="utf-8") as f:
                f.write(json.dumps(entry, separators=(",", ":")) + "\n")
                f.flush()
                os.fsync(f.fileno())
        except OSError as exc:
            log.error("commands: cannot record applied command %s: %s", entry["id"], exc)


@dataclass
class CommandHandler:
    """Applies the command kinds a gateway understands (cloud/commands.py lists them)."""

    vehicle_dir: Path
    uplink: UplinkControls | None = None
    publish: Callable[[Record], None] | None = None
    on_set_config: Callable[[str, Any], dict[str, Any]] | None = None
    # The twin: a pushed model file's bytes to hot-swap, and a reload of the configured
    # one; each returns what it swapped in, or raises ValueError saying why not.
    on_twin_model: Callable[[bytes], dict[str, Any]] | None = None
    on_reload_twin: Callable[[], dict[str, Any]] | None = None
    now_ns: Callable[[], int] = time.time_ns
    journal: CommandJournal | None = None

    def __post_init__(self) -> None:
        if self.journal is None:
            self.journal = CommandJournal(Path(self.vehicle_dir))

    def __call__(self, cmd: p.Command) -> p.CommandResult:
        """Apply ``cmd`` once (by id), log it on /uplink/commands, and answer."""
        assert self.journal is not None
        entry = self.journal.get(cmd.id)
        if entry is None:
            now = self.now_ns()
            if cmd.expires_ns and now > cmd.expires_ns:
                ok, result = False, {"error": "expired before delivery; not applied"}
            else:
                try:
                    ok, result = self._apply(cmd)
                except Exception as exc:  # a failing command is an answer, not a crash
                    log.exception("command %s (%s) failed", cmd.id, cmd.kind)
                    ok, result = False, {"error": f"{type(exc).__name__}: {exc}"}
            entry = {"id": cmd.id, "kind": cmd.kind, "args": dict(cmd.args), "ok": ok,
                     "result": result, "t_ns": now}
            self.journal.remember(entry)
            if self.publish is not None:
                self.publish(Record("/uplink/commands", now,
                                    {"id": cmd.id, "kind": cmd.kind, "args": dict(cmd.args),
                                     "ok": ok, "result": result}))
            log.info("command %s (%s) applied: ok=%s", cmd.id, cmd.kind, ok)
        return p.CommandResult(cmd.id, bool(entry["ok"]), entry["result"])

    def _apply(self, cmd: p.Command) -> tuple[bool, dict[str, Any]]:
        args: Mapping[str, Any] = cmd.args
        if cmd.kind == "ping":
            return True, {"pong": True, "t_ns": self.now_ns()}
        if cmd.kind == "show_prompt":
            text = args.get("text")
            if not isinstance(text, str):
                return False, {"error": "show_prompt needs a string 'text'"}
            if self.uplink is not None:
                self.uplink.show_prompt(text)
            log.warning("prompt from the cloud: %s", text)
            return True, {"shown": True}
        if cmd.kind == "set_config":
            key, value = args.get("key"), args.get("value")
            if not isinstance(key, str):
                return False, {"error": "set_config needs a string 'key'"}
            return True, self._set_config(key, value)
        if cmd.kind == "reload_twin":
            if self.on_reload_twin is None:
                return False, {"error": "this gateway runs no twin"}
            try:
                return True, self.on_reload_twin()
            except (OSError, ValueError, SungateError) as exc:
                return False, {"error": f"twin model not reloaded: {exc}"}
        if cmd.kind == "twin-model":
            return self._twin_model(args)
        return False, {"error": f"unknown command kind {cmd.kind!r}"}

    def _twin_model(self, args: Mapping[str, Any]) -> tuple[bool, dict[str, Any]]:
        """A model file pushed from the cloud: checked against its sha256, then swapped."""
        if self.on_twin_model is None:
            return False, {"error": "this gateway runs no twin"}
        encoded, digest = args.get("model_b64"), args.get("sha256")
        if not isinstance(encoded, str) or not isinstance(digest, str):
            return False, {"error": "twin-model needs 'model_b64' and 'sha256' strings"}
        try:
            data = base64.b64decode(encoded, validate=True)
        except ValueError as exc:
            return False, {"error": f"model_b64 is not base64: {exc}"}
        if hashlib.sha256(data).hexdigest() != digest.lower():
            return False, {"error": "the model's sha256 does not match; not swapped"}
        try:
            return True, self.on_twin_model(data)
        except (ValueError, SungateError) as exc:
            return False, {"error": f"not a usable twin model: {exc}"}

    def _set_config(self, key: str, value: Any) -> dict[str, Any]:
        if self.uplink is not None:
            applied = self.uplink.apply_setting(key, value)
            if applied is not None:
                return applied
        if self.on_set_config is not None:
            return self.on_set_config(key, value)
        return {"key": key, "applied": False, "recorded": True, "restart_required": True}
