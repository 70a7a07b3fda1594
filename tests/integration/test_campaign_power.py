"""Campaign (issue #20): ≥ 20 power cuts on the car and ≥ 20 on the cloud.

Car: `sungate run --mock` journals its fsyncs (tests/process_faults.py); it is SIGKILLed
at a random moment and the disk is made what a power cut leaves (unsynced bytes dropped,
a half-written page of junk, entries never synced gone); the restart repairs: every
synced byte kept unchanged, ≤ 1 flush interval lost, no duplicates, all sealed
(``test_crash._crash_loop`` with ``power_cut``).

Cloud: the receiver of tests/cloud/test_power_loss.py (its model of what ``fsync``
made durable, its catalog snapshots) is cut ≥ 20 times while a car ships: every ACK,
WELCOME length and SEALED sent before a cut is still backed by the restored files; after
a drain the cloud is byte-identical to the car.
`make test` runs one cut of the car and two of the cloud.
"""

from __future__ import annotations

import os
import random
import threading
import time
from pathlib import Path

import pytest

from cloud.receiver import Receiver, ReceiverThread
from gateway.mcaplog.retention import is_confirmed
from tests.campaign_checks import print_figures
from tests.cloud.conftest import VEHICLE, Clients, FakeLog, assert_identical, receiver_config
from tests.cloud.test_power_loss import CatalogSnapshots, PowerModel, _drive
from tests.integration.test_crash import _crash_loop

pytestmark = pytest.mark.integration


def test_car_power_cut_campaign_short(procs, tmp_path):
    print_figures("car power cut (short)",
                  _crash_loop(procs, tmp_path, kills=1, seed=31, power_cut=True))


@pytest.mark.soak
@pytest.mark.timeout(3600)
def test_car_power_cut_campaign(procs, tmp_path):
    figures = _crash_loop(procs, tmp_path, kills=20, seed=30, power_cut=True)
    print_figures("car power cut", figures)


def _cloud_power_cuts(monkeypatch, tmp_path: Path, cuts: int, seed: int) -> dict[str, object]:
    """The loop of ``test_power_cuts_never_lose_an_acked_byte``, ``cuts`` times."""
    car_dir, cloud_dir = tmp_path / "car", tmp_path / "cloud"
    cloud_dir.mkdir(parents=True)
    power = PowerModel(cloud_dir)
    real_fsync, real_send = os.fsync, Receiver._send
    monkeypatch.setattr(os, "fsync", lambda fd: power.fsync(real_fsync, fd))

    async def send(self, conn, msg):
        power.sent(msg)
        await real_send(self, conn, msg)

    monkeypatch.setattr(Receiver, "_send", send)
    rng = random.Random(seed)
    n_segments = 2 * cuts
    snaps = CatalogSnapshots(cloud_dir, tmp_path).start()
    rt = ReceiverThread(receiver_config(cloud_dir)).start()
    port = rt.port
    log = FakeLog(car_dir, seed=seed)
    clients = Clients()
    client = clients.start(port, car_dir, log, window_bytes=256 << 10)
    stop = threading.Event()
    driver = threading.Thread(target=_drive, args=(log, random.Random(seed), n_segments, stop))
    driver.start()
    acked_checked = sealed_checked = 0
    cut_while_driving = 0
    try:
        for cut in range(cuts):
            time.sleep(rng.uniform(0.1, 0.6))
            cut_while_driving += driver.is_alive()
            power.cut()
            rt.stop()
            snaps.stop()
            lengths = power.restore()
            snaps.restore(rng)
            for key, n in power.acked.items():  # nothing acked is missing
                assert lengths.get(key, 0) >= n, f"cut {cut}: {key}: acked {n} B, " \
                                                 f"{lengths.get(key)} B survived"
                acked_checked += n
            for key in power.sealed:
                car = car_dir / VEHICLE / key
                assert lengths.get(key) == car.stat().st_size, f"{key} sealed, then lost"
                sealed_checked += 1
            (tmp_path / f"s{cut}").mkdir()
            snaps = CatalogSnapshots(cloud_dir, tmp_path / f"s{cut}").start()
            rt = ReceiverThread(receiver_config(cloud_dir, port=port)).start()
        driver.join(120)
        assert client.drain(120), client.status()
        assert power.messages > 0
        assert assert_identical(car_dir, cloud_dir) == n_segments
        assert all(is_confirmed(st.path) for st in log.states())
    finally:
        stop.set()
        driver.join(10)
        clients.stop_all()
        snaps.stop()
        rt.stop()
    return {"cloud_power_cuts": cuts, "cuts_while_the_car_wrote": cut_while_driving,
            "segments_identical": n_segments,
            "bytes_identical": sum(st.path.stat().st_size for st in log.states()),
            "acked_bytes_checked": acked_checked, "sealed_checks": sealed_checked,
            "messages_sent": power.messages,
            "segments_acked": len(power.acked), "client_reconnects":
                client.status().get("reconnects")}


def test_cloud_power_cut_campaign_short(monkeypatch, tmp_path):
    print_figures("cloud power cut (short)",
                  _cloud_power_cuts(monkeypatch, tmp_path, cuts=2, seed=33))


@pytest.mark.soak
@pytest.mark.timeout(1800)
def test_cloud_power_cut_campaign(monkeypatch, tmp_path):
    figures = _cloud_power_cuts(monkeypatch, tmp_path, cuts=25, seed=32)
    print_figures("cloud power cut", figures)
    assert figures["cloud_power_cuts"] >= 20
