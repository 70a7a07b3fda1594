"""Thin asyncio transport helpers shared by the uplink client and the cloud receiver."""

from __future__ import annotations

import asyncio
import ipaddress

from gateway.uplink import protocol as p


def is_loopback(host: str) -> bool:
    """True for localhost and loopback addresses (the only place plaintext is allowed)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


async def read_frame(reader: asyncio.StreamReader, dec: p.FrameDecoder,
                     timeout_s: float) -> p.Message:
    """One whole frame within ``timeout_s`` (a per-frame deadline defeats slow drips).

    The header goes through the decoder first, so an oversized length is refused before
    a byte of its payload is read. Raises ProtocolError, TimeoutError or
    IncompleteReadError.
    """
    async def frame() -> p.Message:
        head = await reader.readexactly(p.HEADER.size)
        dec.feed(head)
        if dec.error is not None:
            raise dec.error
        msgs = dec.feed(await reader.readexactly(p.HEADER.unpack(head)[4] + p.TRAILER.size))
        if dec.error is not None:
            raise dec.error
        return msgs[0]

    async with asyncio.timeout(timeout_s):  # not wait_for: it can swallow a cancel (3.11)
        return await frame()
