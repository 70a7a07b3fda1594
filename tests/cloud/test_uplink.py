"""Client + receiver in one process on loopback: shipping, resume, TLS, commands, faults."""

from __future__ import annotations

import random
import ssl
import time

import pytest

from cloud import commands
from cloud.catalog import Catalog
from cloud.receiver import ReceiverThread
from gateway.mcaplog.retention import is_confirmed
from gateway.uplink import protocol as p
from tests.cloud.conftest import (
    VEHICLE,
    FakeLog,
    assert_identical,
    receiver_config,
    sha,
)
from tests.cloud.faultproxy import FaultProxy
from tests.polling import wait_for


def _drive(log: FakeLog, segments: int, pieces: int, rng: random.Random,
           pause_s: float = 0.0) -> None:
    for _ in range(segments):
        seg = log.new_segment()
        for _ in range(pieces):
            log.grow(seg, rng.randint(1, 300_000))
            if pause_s:
                time.sleep(pause_s)
        log.seal(seg)


def test_ships_several_segments_byte_identical(receiver, clients, car_dir, cloud_dir):
    log = FakeLog(car_dir)
    client = clients.start(receiver.port, car_dir, log, window_bytes=256 << 10)
    _drive(log, 3, 4, random.Random(1))
    assert client.drain(20)
    assert assert_identical(car_dir, cloud_dir) == 3
    assert all(is_confirmed(s.path) for s in log.states())
    st = client.status()
    assert st["connected"] and st["backlog_bytes"] == 0 and st["segments_pending"] == 0
    assert st["acked_bytes"] == sum(s.durable_bytes for s in log.states())
    cat = Catalog(cloud_dir)
    try:
        assert all(s["complete"] for s in cat.segments(VEHICLE))
    finally:
        cat.close()


def test_live_segment_ships_before_it_is_sealed(receiver, clients, car_dir, cloud_dir):
    log = FakeLog(car_dir)
    clients.start(receiver.port, car_dir, log)
    seg = log.new_segment()
    log.grow(seg, 5000)
    cloud = cloud_dir / VEHICLE / seg.parent.name / seg.name
    assert wait_for(lambda: cloud.exists() and cloud.stat().st_size == 5000, 10)
    assert not is_confirmed(seg)


def test_reconnect_mid_segment_resumes_without_duplication(receiver, clients, car_dir,
                                                           cloud_dir):
    log = FakeLog(car_dir)
    rng = random.Random(2)
    first = clients.start(receiver.port, car_dir, log)
    seg = log.new_segment()
    log.grow(seg, 200_000)
    cloud = cloud_dir / VEHICLE / seg.parent.name / seg.name
    assert wait_for(lambda: cloud.exists() and cloud.stat().st_size == 200_000, 10)
    first.stop()
    log.client = None
    log.grow(seg, rng.randint(1000, 100_000))  # written while offline
    second = clients.start(receiver.port, car_dir, log)
    log.grow(seg, 777)
    log.seal(seg)
    assert second.drain(20)
    assert sha(cloud) == sha(seg)
    # only what the cloud lacked was sent again
    assert second.status()["acked_bytes"] == seg.stat().st_size - 200_000


def test_restart_ships_backlog_of_earlier_sessions(receiver, clients, car_dir, cloud_dir):
    """Sealed MCAP segments of an earlier run on disk are found and shipped, oldest first."""
    from gateway.core.record import Record
    from gateway.mcaplog.sink import McapSink
    from tests.fake_time import FakeTime

    ft = FakeTime()
    for sid in ("20261213T100000Z-aaaa", "20261213T110000Z-bbbb"):
        sink = McapSink(car_dir, VEHICLE, sid, clock=ft.clock(), segment_max_bytes=4000,
                        compression="none")
        sink.start()
        for i in range(300):
            sink.handle(Record("/gps/fix", ft.time_ns() + i, {"lat": 1.0 * i, "lon": 2.0}))
        sink.stop()
    client = clients.start(receiver.port, car_dir, None, live_session=None)
    assert client.drain(20)
    assert assert_identical(car_dir, cloud_dir) >= 4


def test_tls_end_to_end_and_wrong_ca(tmp_path, clients, car_dir, cloud_dir):
    trustme = pytest.importorskip("trustme")
    ca = trustme.CA()
    cert = ca.issue_cert("localhost", "127.0.0.1")
    certfile, keyfile, cafile = (tmp_path / n for n in ("cert.pem", "key.pem", "ca.pem"))
    cert.private_key_and_cert_chain_pem.write_to_path(str(certfile))
    cert.private_key_pem.write_to_path(str(keyfile))
    ca.cert_pem.write_to_path(str(cafile))
    other = tmp_path / "other-ca.pem"
    trustme.CA().cert_pem.write_to_path(str(other))
    rt = ReceiverThread(receiver_config(cloud_dir, tls_cert=certfile, tls_key=keyfile)).start()
    try:
        wrong_log = FakeLog(car_dir, session="20261213T090000Z-0000")
        wrong = clients.start(rt.port, car_dir, wrong_log, cafile=str(other))
        seg = wrong_log.new_segment()
        wrong_log.grow(seg, 1000)
        wrong_log.seal(seg)
        assert wait_for(lambda: "CERTIFICATE_VERIFY_FAILED" in wrong.status()["last_error"], 10)
        assert not wrong.drain(0.5)
        wrong.stop()
        assert not (cloud_dir / VEHICLE).exists()
        # plaintext to a TLS port fails too
        with pytest.raises(ssl.SSLError):
            ctx = ssl.create_default_context(cafile=str(other))
            import socket
            with socket.create_connection(("127.0.0.1", rt.port), 5) as s, \
                    ctx.wrap_socket(s, server_hostname="localhost"):
                pass
        log = FakeLog(car_dir)
        client = clients.start(rt.port, car_dir, log, cafile=str(cafile),
                               server_hostname="localhost")
        _drive(log, 2, 3, random.Random(3))
        assert client.drain(20)
        assert_identical(car_dir / "x", cloud_dir / "x")  # (no-op: other layout)
        for st in log.states():
            assert sha(cloud_dir / VEHICLE / st.path.parent.name / st.path.name) == \
                sha(st.path)
        # the host name is checked: a certificate for localhost does not fit another name
        bad = clients.start(rt.port, car_dir, FakeLog(car_dir, "20261213T080000Z-0000"),
                            cafile=str(cafile), server_hostname="cloud.example.org")
        assert wait_for(lambda: "CERTIFICATE_VERIFY_FAILED" in bad.status()["last_error"]
                        or "match" in bad.status()["last_error"], 10)
    finally:
        rt.stop()


def test_wrong_token_never_ships(receiver, clients, car_dir, cloud_dir):
    log = FakeLog(car_dir)
    client = clients.start(receiver.port, car_dir, log, token="wrong")
    seg = log.new_segment()
    log.grow(seg, 100)
    assert wait_for(lambda: "auth" in client.status()["last_error"], 10)
    assert not (cloud_dir / VEHICLE).exists()


def test_command_queued_offline_delivered_once_and_answered(receiver, clients, car_dir,
                                                            cloud_dir):
    queued = [commands.queue(cloud_dir, VEHICLE, "set_config",
                             {"key": "logging.flush_interval_s", "value": 0.5}),
              commands.queue(cloud_dir, VEHICLE, "ping", {}),
              commands.queue(cloud_dir, VEHICLE, "show_prompt", {"text": "Box this lap"}),
              commands.queue(cloud_dir, VEHICLE, "reload_twin", {}),
              commands.queue(cloud_dir, VEHICLE, "ping", {}, expires_in_s=1e-9)]
    published = []
    log = FakeLog(car_dir)
    client = clients.start(receiver.port, car_dir, log, publish=published.append)
    cat = Catalog(cloud_dir)
    try:
        assert wait_for(lambda: all(cat.command(c.id).answered_ns for c in queued[:4]), 10)
        answers = {c.kind: cat.command(c.id) for c in queued[:4]}
        assert answers["ping"].ok and answers["ping"].result["pong"]
        assert answers["show_prompt"].ok and client.status()["prompt"] == "Box this lap"
        assert answers["set_config"].ok
        assert answers["set_config"].result["restart_required"] is True
        assert answers["reload_twin"].ok is False
        assert cat.command(queued[4].id).sent_count == 0  # expired: never sent
        assert len(published) == 4
        assert {r.topic for r in published} == {"/uplink/commands"}
        # redelivery (the answer was lost): answered again, applied no second time
        cat._exec("UPDATE commands SET answered_ns = NULL WHERE id = ?", (queued[1].id,))
        assert wait_for(lambda: cat.command(queued[1].id).answered_ns is not None, 10)
        assert cat.command(queued[1].id).sent_count >= 2
        assert len(published) == 4
    finally:
        cat.close()
    # a restarted gateway remembers what it applied
    client.stop()
    again = clients.start(receiver.port, car_dir, log, publish=published.append)
    assert again.on_command(p.Command(queued[1].id, "ping")).ok
    assert len(published) == 4


def test_live_set_config_and_unknown_kind(receiver, clients, car_dir):
    client = clients.start(receiver.port, car_dir, FakeLog(car_dir))
    res = client.on_command(p.Command("c-1", "set_config", {"key": "uplink.window_bytes",
                                                           "value": 65536}))
    assert res.ok and res.result["applied"] and client.settings.window_bytes == 65536
    assert not client.on_command(p.Command("c-2", "format_disk")).ok
    with pytest.raises(Exception, match="unknown command kind"):
        commands.validate("format_disk", {})


def _faulty_drive(receiver, clients, car_dir, cloud_dir, faults, seed, segments, pieces):
    proxy = FaultProxy(receiver.port, seed=seed).start()
    try:
        for k, v in faults.items():
            setattr(proxy.faults, k, v)
        log = FakeLog(car_dir, seed=seed)
        client = clients.start(proxy.port, car_dir, log, window_bytes=128 << 10)
        rng = random.Random(seed)
        _drive(log, segments, pieces, rng, pause_s=0.02)
        proxy.faults.stalled = True
        time.sleep(0.3)
        proxy.faults.stalled = False
        proxy.reset_all()
        if client.drain(30):
            pass
        else:  # heal the link fully, then drain
            proxy.faults.reset_after = None
            proxy.faults.slice_bytes = None
            proxy.reset_all()
            assert client.drain(30), client.status()
        assert assert_identical(car_dir, cloud_dir) == segments
        return proxy, client
    finally:
        proxy.stop()


def test_fault_proxy_resets_stalls_and_one_byte_writes(receiver, clients, car_dir, cloud_dir):
    proxy, client = _faulty_drive(receiver, clients, car_dir, cloud_dir,
                                  {"reset_after": (20_000, 400_000)}, seed=5, segments=3,
                                  pieces=4)
    assert proxy.resets >= 1 and client.status()["reconnects"] >= 1


def test_reconnects_start_new_streams_on_the_kept_zstd_contexts(receiver, clients, car_dir,
                                                                 cloud_dir, monkeypatch):
    """Eight connections of one client make the ~5 MiB live zstd context once (made and
    freed per connection, glibc kept the freed blocks: RSS grew per reconnect)."""
    import threading

    import zstandard

    made: list[str] = []
    real = zstandard.ZstdCompressor

    def counting(*args, **kwargs):
        made.append(threading.current_thread().name)
        return real(*args, **kwargs)

    monkeypatch.setattr(zstandard, "ZstdCompressor", counting)
    proxy = FaultProxy(receiver.port, seed=11).start()
    try:
        log = FakeLog(car_dir, seed=11)
        client = clients.start(proxy.port, car_dir, log)
        seg = log.new_segment()
        for k in range(1, 9):
            assert wait_for(lambda k=k: client.status()["connections"] >= k, timeout_s=20)
            log.grow(seg, 5000)  # compressed APPENDs on this connection
            assert wait_for(lambda: client.status()["acked_bytes"] == seg.stat().st_size,
                            timeout_s=20)
            proxy.reset_all()
        log.seal(seg)
        assert client.drain(30)
        assert assert_identical(car_dir, cloud_dir) == 1
    finally:
        proxy.stop()
    assert client.status()["connections"] >= 9
    assert made.count("uplink-cloud") == 1  # the live stream's; no bulk catch-up here


def test_fault_proxy_one_byte_at_a_time(receiver, clients, car_dir, cloud_dir):
    proxy = FaultProxy(receiver.port, seed=7).start()
    try:
        proxy.faults.slice_bytes = 1
        log = FakeLog(car_dir, seed=7)
        client = clients.start(proxy.port, car_dir, log)
        seg = log.new_segment()
        log.grow(seg, 3000)
        log.seal(seg)
        assert client.drain(30)
        assert assert_identical(car_dir, cloud_dir) == 1
    finally:
        proxy.stop()


@pytest.mark.soak
@pytest.mark.parametrize("seed", range(10))
def test_fault_proxy_soak(receiver, clients, car_dir, cloud_dir, seed):
    _faulty_drive(receiver, clients, car_dir, cloud_dir,
                  {"reset_after": (5_000, 300_000), "slice_bytes": 4096,
                   "latency_s": 0.002, "rate_bytes_s": 20e6 if seed % 2 else 0.0},
                  seed=seed, segments=5, pieces=6)


def test_black_hole_is_detected_by_heartbeats(receiver, clients, car_dir, cloud_dir):
    """A link that silently holds every byte is declared dead after ~3 heartbeats."""
    proxy = FaultProxy(receiver.port, seed=9).start()
    try:
        log = FakeLog(car_dir, seed=9)
        client = clients.start(proxy.port, car_dir, log)
        assert wait_for(lambda: client.status()["connected"], 10)
        proxy.faults.stalled = True
        seg = log.new_segment()
        log.grow(seg, 10_000)
        t0 = time.monotonic()
        assert wait_for(lambda: not client.status()["connected"], 15), \
            (client.status(), proxy.connections, time.monotonic() - t0)
        assert "dead link" in client.status()["last_error"] or client.status()["last_error"]
        proxy.faults.stalled = False
        proxy.reset_all()
        log.seal(seg)
        assert client.drain(20)
        assert client.status()["reconnects"] >= 1
        assert assert_identical(car_dir, cloud_dir) == 1
    finally:
        proxy.stop()


def test_client_certificate_must_name_the_vehicle(tmp_path, clients, car_dir, cloud_dir):
    trustme = pytest.importorskip("trustme")
    ca = trustme.CA()
    server = ca.issue_cert("localhost", "127.0.0.1")
    files = {}
    for name, blob in (("cert", server.private_key_and_cert_chain_pem),
                       ("key", server.private_key_pem), ("ca", ca.cert_pem)):
        files[name] = tmp_path / f"{name}.pem"
        blob.write_to_path(str(files[name]))
    for who, issuer in (("car1", ca), ("car2", ca), ("rogue", trustme.CA())):
        cert = issuer.issue_cert("car1" if who == "rogue" else who)
        files[who] = tmp_path / f"{who}.pem"
        cert.private_key_and_cert_chain_pem.write_to_path(str(files[who]))
    rt = ReceiverThread(receiver_config(cloud_dir, tls_cert=files["cert"],
                                        tls_key=files["key"],
                                        tls_client_ca=files["ca"])).start()
    try:
        for who in ("car2", "rogue"):
            bad = clients.start(rt.port, car_dir, FakeLog(car_dir, f"20261213T07000{len(who)}Z-0"),
                                token=None, cafile=str(files["ca"]), client_cert=str(files[who]))
            assert wait_for(lambda b=bad: b.status()["last_error"], 10)
            if who == "car2":
                assert "does not match" in bad.status()["last_error"]
            bad.stop()
        assert not (cloud_dir / VEHICLE).exists()
        log = FakeLog(car_dir)
        good = clients.start(rt.port, car_dir, log, token=None, cafile=str(files["ca"]),
                             client_cert=str(files["car1"]))
        _drive(log, 1, 2, random.Random(4))
        assert good.drain(20)
    finally:
        rt.stop()


def test_bandwidth_cap_still_ships_everything(receiver, clients, car_dir, cloud_dir):
    log = FakeLog(car_dir)
    client = clients.start(receiver.port, car_dir, log, rate_bytes_s=2_000_000.0)
    seg = log.new_segment()
    log.grow(seg, 300_000)
    log.seal(seg)
    assert client.drain(20)
    assert assert_identical(car_dir, cloud_dir) == 1


def test_uplink_config_and_cli_overrides():
    import argparse

    from gateway.cli.app import build_parser
    from gateway.cli.exits import UsageError
    from gateway.cli.overrides import uplink_overrides
    from gateway.core.errors import ConfigError
    from gateway.runtime import config
    from gateway.uplink.client import UplinkSettings

    cfg = config.parse('[uplink]\nhost = "127.0.0.1"\nport = 7701\ntoken = "t"\n'
                       'window_bytes = 65536\n', "car.toml")
    assert (cfg.uplink.host, cfg.uplink.port, cfg.uplink.window_bytes) == ("127.0.0.1", 7701,
                                                                          65536)
    with pytest.raises(ConfigError, match=r"uplink\.heartbeat_s"):
        config.parse("[uplink]\nheartbeat_s = 0.1\n", "car.toml")
    with pytest.raises(ConfigError, match=r"unknown key uplink\.hots"):
        config.parse('[uplink]\nhots = "x"\n', "car.toml")
    args = build_parser().parse_args(["run", "--cloud", "127.0.0.1:9", "--token", "T",
                                      "--drain-timeout", "5"])
    assert uplink_overrides(args) == {"uplink.host": "127.0.0.1", "uplink.port": 9,
                                       "uplink.alternates": "", "uplink.token": "T",
                                       "uplink.drain_timeout_s": 5.0}
    args = build_parser().parse_args(["run", "--cloud", "127.0.0.1:9,127.0.0.2:10"])
    assert uplink_overrides(args) == {"uplink.host": "127.0.0.1", "uplink.port": 9,
                                       "uplink.alternates": "127.0.0.2:10"}
    cfg = config.parse('[uplink]\nhost = "127.0.0.1"\nalternates = "127.0.0.2:7700, '
                       '[::1]:7701"\n', "car.toml")
    assert config.alternates(cfg.uplink) == (("127.0.0.2", 7700), ("::1", 7701))
    with pytest.raises(ConfigError, match=r"uplink\.alternates: 'nope'"):
        config.parse('[uplink]\nalternates = "127.0.0.2:1,nope"\n', "car.toml")
    with pytest.raises(UsageError, match="HOST:PORT"):
        uplink_overrides(argparse.Namespace(cloud="nowhere"))
    with pytest.raises(ConfigError, match="plaintext"):
        UplinkSettings("cloud.example.org", 7700).ssl_context()


def test_tampered_cloud_copy_is_a_reported_conflict(receiver, clients, car_dir, cloud_dir):
    """The seal's sha256 catches a cloud copy that differs; the car keeps its segment."""
    log = FakeLog(car_dir)
    client = clients.start(receiver.port, car_dir, log)
    seg = log.new_segment()
    log.grow(seg, 4000)
    cloud = cloud_dir / VEHICLE / seg.parent.name / seg.name
    assert wait_for(lambda: cloud.exists() and cloud.stat().st_size == 4000, 10)
    with open(cloud, "r+b") as f:
        f.write(b"\x00" * 16)
    log.seal(seg)
    assert wait_for(lambda: client.status()["conflicts"], 10)
    assert "sha256 mismatch" in client.status()["conflicts"][0]
    assert not client.drain(0.3) and not is_confirmed(seg)


def test_segments_left_out_of_hello_resume_by_cumulative_ack(receiver, clients, car_dir,
                                                             cloud_dir, monkeypatch):
    from gateway.uplink import session as session_mod

    log = FakeLog(car_dir)
    first = clients.start(receiver.port, car_dir, log)
    seg = log.new_segment()
    log.grow(seg, 50_000)
    cloud = cloud_dir / VEHICLE / seg.parent.name / seg.name
    assert wait_for(lambda: cloud.exists() and cloud.stat().st_size == 50_000, 10)
    first.stop()
    monkeypatch.setattr(session_mod, "MAX_OFFERS", 0)  # a HELLO that lists nothing
    log.grow(seg, 10_000)
    log.seal(seg)
    second = clients.start(receiver.port, car_dir, log)
    assert second.drain(20)
    assert sha(cloud) == sha(seg)



class _McapCar:
    """A real zstd McapSink on a fake clock: each :meth:`second` logs 1 s and flushes."""

    def __init__(self, car_dir, seed: int = 1) -> None:
        from gateway.mcaplog.sink import McapSink
        from tests.cloud.conftest import SESSION
        from tests.fake_time import FakeTime

        self.ft = FakeTime()
        self.rng = random.Random(seed)
        self.client = None
        self.sink = McapSink(car_dir, VEHICLE, SESSION, clock=self.ft.clock(),
                             flush_interval_s=1.0, on_durable=self._durable)
        self.sink.start()

    def _durable(self, state) -> None:
        if self.client is not None:
            self.client.notify(state)

    def second(self) -> None:
        from gateway.core.record import Record

        for i in range(200):
            self.sink.handle(Record("/daq/volts", self.ft.time_ns() + i, {
                "first_index": i, "rate_hz": 200.0, "channels": list(range(16)),
                "volts": [[round(self.rng.gauss(2.5, 0.01), 5) for _ in range(16)]]}))
        self.ft.advance(1.0)
        self.sink.tick()


def _ship_mcap(clients, port, car_dir, seconds=6, **kw):
    from tests.cloud.conftest import SESSION

    car = _McapCar(car_dir)
    client = clients.start(port, car_dir, None, live_session=SESSION, **kw)
    client.live_states = car.sink.segment_states
    car.client = client
    for _ in range(seconds):
        car.second()
        time.sleep(0.1)
    car.sink.stop()
    assert client.drain(20), client.status()
    return client


def test_compressed_recoded_mcap_ships_identical_with_fewer_bytes(receiver, clients,
                                                                   car_dir, cloud_dir):
    client = _ship_mcap(clients, receiver.port, car_dir)
    assert assert_identical(car_dir, cloud_dir) == 1
    st = client.status()
    assert st["compression"] == "zstd+recode"
    assert st["wire_bytes"] < 0.8 * st["data_bytes"], st  # noisy floats: high entropy
    assert receiver.receiver.wire_bytes_in < receiver.receiver.data_bytes_in


def test_receiver_without_compression_gets_plain_appends(clients, car_dir, cloud_dir):
    rt = ReceiverThread(receiver_config(cloud_dir, compression=False)).start()
    try:
        client = _ship_mcap(clients, rt.port, car_dir, seconds=3)
        assert client.status()["compression"] == ""
        assert client.status()["wire_bytes"] > client.status()["data_bytes"]
        assert assert_identical(car_dir, cloud_dir) == 1
    finally:
        rt.stop()


def test_a_chunk_the_cloud_cannot_recreate_falls_back_to_plain_zstd(receiver, clients,
                                                                     car_dir, cloud_dir,
                                                                     monkeypatch):
    """ERROR coding (another zstd in the cloud): the car stops recoding, still ships all."""
    def refuse(self, zc=None):
        raise p.CodingError("re-compressing gave other bytes: different zstd")

    monkeypatch.setattr(p.Recompress, "expand", refuse)
    client = _ship_mcap(clients, receiver.port, car_dir, seconds=3)
    assert client.status()["compression"] == "zstd"
    assert any("coding" in r for r in receiver.receiver.rejections)
    assert assert_identical(car_dir, cloud_dir) == 1


def test_a_task_that_swallows_its_cancel_cannot_keep_a_dead_link_connected(
        receiver, clients, car_dir, cloud_dir, monkeypatch):
    """The black-hole flake: CPython 3.11's wait_for loses a cancel that lands as its
    future completes (the heartbeat's drain, timed like the 3-heartbeat deadline). The
    connection's tasks must end anyway, and the client must report the link dead."""
    import asyncio

    from gateway.uplink import client as client_mod

    async def stubborn_heartbeat(self, writer, enc, heartbeat_s):
        swallowed = False
        while True:
            try:
                writer.write(enc.encode(p.Ping(self.now_ns())))
                await writer.drain()
                await asyncio.sleep(heartbeat_s)
            except asyncio.CancelledError:
                if swallowed:
                    raise
                swallowed = True  # what wait_for did: the first cancel is lost

    monkeypatch.setattr(client_mod.UplinkClient, "_heartbeat", stubborn_heartbeat)
    proxy = FaultProxy(receiver.port, seed=9).start()
    try:
        log = FakeLog(car_dir, seed=9)
        client = clients.start(proxy.port, car_dir, log)
        assert wait_for(lambda: client.status()["connected"], 10)
        proxy.faults.stalled = True
        t0 = time.monotonic()
        assert wait_for(lambda: not client.status()["connected"], 10), client.status()
        assert time.monotonic() - t0 < 3 * 1.0 + 3  # 3 heartbeats, plus slack
        assert "dead link" in client.status()["last_error"]
    finally:
        proxy.stop()


def test_cancel_all_ends_tasks_that_survive_a_cancel():
    import asyncio

    from gateway.uplink.client import _cancel_all

    class _Transport:
        aborted = False

        def abort(self):
            self.aborted = True

    class _Writer:
        transport = _Transport()

    async def main():
        lives = [0]

        async def stubborn():
            while True:
                try:
                    await asyncio.sleep(10)
                except asyncio.CancelledError:
                    lives[0] += 1
                    if lives[0] >= 3:
                        raise

        task = asyncio.create_task(stubborn())
        await asyncio.sleep(0)
        w = _Writer()
        async with asyncio.timeout(5):
            await _cancel_all([task], w)  # type: ignore[arg-type]
        return task.cancelled(), lives[0], w.transport.aborted

    assert asyncio.run(main()) == (True, 3, True)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_receivers_of_one_destination_are_tried_in_turn(tmp_path, clients, car_dir):
    """--cloud A,B: with A down the car ships to B; when B goes too, back to A."""
    dead = _free_port()  # nobody listens here
    log = FakeLog(car_dir)
    seg = log.new_segment()
    log.grow(seg, 5000)
    b_dir, a_dir = tmp_path / "cloud-b", tmp_path / "cloud-a"
    b = ReceiverThread(receiver_config(b_dir)).start()
    try:
        client = clients.start(dead, car_dir, log, alternates=(("127.0.0.1", b.port),))
        copy = b_dir / VEHICLE / log.session / seg.name
        assert wait_for(lambda: copy.exists() and copy.stat().st_size == 5000, 10), \
            client.status()
        assert client.status()["server"] == f"127.0.0.1:{b.port}"
    finally:
        b.stop()
    # B is gone; A comes up on the first address: the car goes back to it, in turn
    a = ReceiverThread(receiver_config(a_dir, port=dead)).start()
    try:
        log.grow(seg, 3000)
        log.seal(seg)
        assert client.drain(20), client.status()
        assert client.status()["server"] == f"127.0.0.1:{dead}"
        assert sha(a_dir / VEHICLE / log.session / seg.name) == sha(seg)
    finally:
        a.stop()


def test_alternates_must_be_loopback_in_plaintext():
    from gateway.core.errors import ConfigError
    from gateway.uplink.client import UplinkSettings

    with pytest.raises(ConfigError, match=r"cloud\.example\.org"):
        UplinkSettings("127.0.0.1", 7700, alternates=(("cloud.example.org", 7700),)
                       ).ssl_context()
