"""The gateway with several destinations: one client each, retention waits for the required
ones, commands are applied once whichever destination sent them (no sockets: not started)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from gateway.core.clock import Clock
from gateway.core.record import Record
from gateway.runtime import config
from gateway.runtime.gateway import Gateway
from gateway.uplink import protocol as p

NO_DEVICES = "\n".join(f"[devices.{d}]\nenabled = false" for d in
                       ("wtgahrs1", "nmea", "can", "daq"))


class Published:
    """Stands in for the bus's sink: what the gateway published."""

    name = "published"

    def __init__(self) -> None:
        self.records: list[Record] = []

    def start(self) -> None: ...

    def stop(self) -> None: ...

    def handle(self, record: Record) -> None:
        self.records.append(record)


def _gateway(tmp_path: Path, uplink: str) -> Gateway:
    cfg = config.parse(f'[vehicle]\nid = "car1"\n{NO_DEVICES}\n[twin]\nenabled = false\n'
                       f"{uplink}", "car.toml")
    return Gateway(cfg, Clock(), tmp_path)


def test_one_client_per_destination_and_retention_waits_for_the_required(tmp_path):
    gw = _gateway(tmp_path, '[uplink]\ntoken = "t"\n'
                  '[[uplink.destinations]]\nname = "chase"\nhost = "127.0.0.1"\n'
                  'port = 7701\nrequired = false\n'
                  '[[uplink.destinations]]\nname = "cloud"\nhost = "127.0.0.1"\nport = 7702\n')
    up: Any = gw.uplink
    assert [c.name for c in up.clients] == ["chase", "cloud"]
    assert [c.settings.port for c in up.clients] == [7701, 7702]
    assert up.required == {"cloud"}
    assert gw.logger is not None and gw.logger._retention.required == ("cloud",)
    st = gw.health()["uplink"]
    assert st["destination"] == "chase" and st["configured"]
    assert [(d["destination"], d["required"]) for d in st["destinations"]] == [
        ("chase", False), ("cloud", True)]
    # a command is applied once, whichever destination delivers it, and says which did
    sink = Published()
    gw.bus.add_sink(sink)
    gw.bus.start()
    try:
        cmd = p.Command("cmd-1", "show_prompt", {"text": "box"}, 0)
        first = up.client("chase").on_command(cmd)
        again = up.client("cloud").on_command(cmd)
        assert first.ok and again == first
    finally:
        gw.bus.stop()
    recs = [r for r in sink.records if r.topic == "/uplink/commands"]
    assert len(recs) == 1 and recs[0].data["destination"] == "chase"
    assert up.client("chase").session.prompt == "box"


def test_a_single_uplink_host_is_one_destination_as_before(tmp_path):
    gw = _gateway(tmp_path, '[uplink]\nhost = "127.0.0.1"\nport = 7701\n')
    up: Any = gw.uplink
    assert [c.name for c in up.clients] == ["cloud"]
    st = gw.health()["uplink"]
    assert st["destination"] == "cloud" and "destinations" not in st
    assert gw.logger is not None and gw.logger._retention.required == ("cloud",)
    assert _gateway(tmp_path, "").uplink is None
