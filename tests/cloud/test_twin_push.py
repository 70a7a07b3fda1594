"""A twin model pushed from the cloud (``cloud send VEHICLE twin-model FILE``) reaches a
running gateway, is checked, hot-swapped, answered and logged; a bad one changes nothing."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from cloud import commands
from cloud.catalog import Catalog
from gateway.core.clock import Clock
from gateway.core.errors import ConfigError
from gateway.runtime import config
from gateway.runtime.gateway import Gateway
from tests.cloud.conftest import TOKEN, VEHICLE
from tests.polling import wait_for
from twin_runtime.model import default_model, save_model

NO_DEVICES = "\n".join(f"[devices.{d}]\nenabled = false" for d in
                       ("wtgahrs1", "nmea", "can", "daq"))


@pytest.fixture
def gateway(receiver, car_dir: Path):
    cfg = config.parse(f'[vehicle]\nid = "{VEHICLE}"\n{NO_DEVICES}\n[uplink]\n'
                       f'host = "127.0.0.1"\nport = {receiver.port}\ntoken = "{TOKEN}"\n'
                       "heartbeat_s = 1\ndrain_timeout_s = 5\n", "car.toml")
    gw = Gateway(cfg, Clock(), car_dir)
    gw.start()
    try:
        yield gw
    finally:
        gw.stop()


def _answer(cloud_dir: Path, command_id: str):
    cat = Catalog(cloud_dir)
    try:
        assert wait_for(lambda: cat.command(command_id).answered_ns is not None, 15)
        return cat.command(command_id)
    finally:
        cat.close()


def test_pushed_model_is_swapped_in_and_answered(gateway, cloud_dir: Path,
                                                 tmp_path: Path) -> None:
    model = default_model().with_id("pushed-from-cloud")
    path = tmp_path / "model.json"
    save_model(model, path)
    queued = commands.queue(cloud_dir, VEHICLE, "twin-model", commands.twin_model_args(path))
    answer = _answer(cloud_dir, queued.id)
    assert answer.ok, answer.result
    assert answer.result["model_id"] == "pushed-from-cloud"
    assert answer.result["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert wait_for(lambda: gateway.twin.twin.model.model_id == "pushed-from-cloud", 5)
    assert gateway.twin.status()["swaps"] == 1


def test_a_bad_model_is_refused_and_nothing_changes(gateway, cloud_dir: Path,
                                                    tmp_path: Path) -> None:
    before = gateway.twin.twin.model.model_id
    bad = tmp_path / "bad.json"
    bad.write_text('{"format_version": 999}')
    wrong_hash = dict(commands.twin_model_args(bad), sha256="0" * 64)
    q1 = commands.queue(cloud_dir, VEHICLE, "twin-model", commands.twin_model_args(bad))
    q2 = commands.queue(cloud_dir, VEHICLE, "twin-model", wrong_hash)
    a1, a2 = _answer(cloud_dir, q1.id), _answer(cloud_dir, q2.id)
    assert not a1.ok and "not a usable twin model" in a1.result["error"]
    assert not a2.ok and "sha256" in a2.result["error"]
    assert gateway.twin.twin.model.model_id == before and gateway.twin.status()["swaps"] == 0


def test_cloud_send_refuses_unreadable_or_huge_files(cloud_dir: Path, tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        commands.twin_model_args(tmp_path / "missing.json")
    huge = tmp_path / "huge.json"
    huge.write_bytes(b"x" * (commands.MAX_MODEL_BYTES + 1))
    with pytest.raises(ConfigError, match="at most"):
        commands.twin_model_args(huge)
    with pytest.raises(ConfigError, match="FILE"):
        commands.queue(cloud_dir, VEHICLE, "twin-model", {})
