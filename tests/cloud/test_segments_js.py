"""The JetStream segment store against a real nats-server: append, resume, fence, compact."""

from __future__ import annotations

import asyncio
import hashlib
from collections.abc import Iterator

import pytest

from cloud.segments_js import Fenced, JetStreamSegments, SegmentsUnavailable, connect
from cloud.storage import OffsetError
from tests.nats_server import NatsServer, nats_server

pytestmark = pytest.mark.integration
KEY = "s-1.a/seg-000001.mcap"


@pytest.fixture(scope="module")
def server() -> Iterator[NatsServer]:
    with nats_server() as s:
        yield s


def run(coro: object) -> object:
    return asyncio.run(asyncio.wait_for(coro, 60))  # type: ignore[arg-type]


def test_append_resume_read_compact(server: NatsServer) -> None:
    async def go() -> None:
        a = await connect(server.url, name="a")
        b = await connect(server.url, name="b")
        try:
            va = JetStreamSegments(a).vehicle("car.one")
            await va.take_over("A")
            body = bytes(range(256)) * 4000  # 1 MB: more than one message
            assert await va.append(KEY, 0, body[:300_000]) == (300_000, 300_000)
            assert await va.append(KEY, 0, body[:300_000]) == (300_000, 0)  # a resend
            with pytest.raises(OffsetError):
                await va.append(KEY, 10, b"x" * 5)  # differs from what is held
            with pytest.raises(OffsetError):
                await va.append(KEY, 300_001, b"x")  # a gap
            assert await va.append(KEY, 250_000, body[250_000:]) == (len(body), len(body) - 300_000)
            # another receiver sees the same bytes and lengths
            vb = JetStreamSegments(b).vehicle("car.one")
            assert await vb.length(KEY) == len(body)
            assert await vb.read(KEY) == body
            assert await vb.read(KEY, 5, 70_000) == body[5:70_000]
            assert await vb.keys() == {KEY: len(body)}
            sha = hashlib.sha256(body).hexdigest()
            assert await vb.verify(KEY, len(body), sha) == ""
            assert "length" in await vb.verify(KEY, len(body) + 1, sha)
            assert "sha256" in await vb.verify(KEY, len(body), "0" * 64)
            await va.compact(KEY)
            await va.compact(KEY)  # idempotent
            assert await vb.sealed_length(KEY) == len(body)
            assert await JetStreamSegments(b).vehicle("car.one").read(KEY) == body
            assert "car.one" in await JetStreamSegments(b).vehicles()
        finally:
            await a.close()
            await b.close()
    run(go())


def test_the_older_writer_is_fenced(server: NatsServer) -> None:
    async def go() -> None:
        a = await connect(server.url, name="a")
        b = await connect(server.url, name="b")
        try:
            va = JetStreamSegments(a).vehicle("split")
            vb = JetStreamSegments(b).vehicle("split")
            la = await va.take_over("A")
            await va.append(KEY, 0, b"a" * 100)
            lb = await vb.take_over("B")
            assert lb.epoch == la.epoch + 1
            assert await vb.holder() == lb
            with pytest.raises(Fenced):
                await va.append(KEY, 100, b"late")  # A's connection still thinks it writes
            with pytest.raises(Fenced):
                await va.append("s-2/seg-000001.mcap", 0, b"new")  # on another key too
            assert await vb.append(KEY, 100, b"b" * 10) == (110, 10)
            assert await vb.read(KEY) == b"a" * 100 + b"b" * 10
        finally:
            await a.close()
            await b.close()
    run(go())


def test_a_stopped_server_is_an_error_not_a_hang(server: NatsServer) -> None:
    async def go() -> None:
        a = await connect(server.url, name="a")
        try:
            va = JetStreamSegments(a).vehicle("downtime")
            await va.take_over("A")
            await va.append(KEY, 0, b"x" * 10)
            server.stop()
            with pytest.raises(SegmentsUnavailable):
                await va.append(KEY, 10, b"y" * 10)
            server.start()
            for _ in range(100):  # the client reconnects by itself
                try:
                    got = await va.append(KEY, 10, b"y" * 10)
                    break
                except SegmentsUnavailable:
                    await asyncio.sleep(0.2)
            assert got == (20, 10)
            assert await va.read(KEY) == b"x" * 10 + b"y" * 10
        finally:
            await a.close()
    run(go())


def test_tls_to_the_cluster(tmp_path) -> None:
    import trustme

    from cloud.segments_js import tls_context

    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1")
    chain, key, ca_file = tmp_path / "chain.pem", tmp_path / "key.pem", tmp_path / "ca.pem"
    cert.private_key_pem.write_to_path(key)
    cert.cert_chain_pems[0].write_to_path(chain)
    ca.cert_pem.write_to_path(ca_file)
    with nats_server(tls=(chain, key)) as server:
        assert server.url.startswith("tls://")

        async def go() -> None:
            with pytest.raises(SegmentsUnavailable):  # the system's CAs do not know ours
                await connect(server.url, name="x", tls=tls_context())
            nc = await connect(server.url, name="t", tls=tls_context(ca_file))
            try:
                v = JetStreamSegments(nc).vehicle("tls-car")
                await v.take_over("T")
                assert await v.append(KEY, 0, b"z" * 50) == (50, 50)
            finally:
                await nc.close()
        run(go())
