"""A small Foxglove WebSocket client for tests (protocol foxglove.sdk.v1, JSON channels):
advertised channels in, subscriptions out, binary message frames decoded."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from dataclasses import dataclass, field
from typing import Any

import aiohttp

SUBPROTOCOL = "foxglove.sdk.v1"
MESSAGE_DATA = 0x01  # binary opcode: u8 op, u32 subscription id, u64 log time, payload


@dataclass
class Seen:
    """What the client got: channels by topic, and per topic (log_time_ns, data)."""

    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)


async def _collect(url: str, topics: set[str], want: int, timeout_s: float) -> Seen:
    seen = Seen()
    by_sub: dict[int, str] = {}
    subscribed: set[str] = set()
    end = time.monotonic() + timeout_s
    async with aiohttp.ClientSession() as session, session.ws_connect(
            url, protocols=[SUBPROTOCOL]) as ws:
        while time.monotonic() < end:
            if topics <= subscribed and all(len(seen.messages.get(t, [])) >= want
                                            for t in topics):
                break
            try:
                msg = await ws.receive(timeout=max(0.05, end - time.monotonic()))
            except TimeoutError:
                break
            if msg.type == aiohttp.WSMsgType.TEXT:
                data = json.loads(msg.data)
                if data.get("op") == "advertise":
                    subs = []
                    for ch in data["channels"]:
                        seen.channels[ch["topic"]] = ch
                        if ch["topic"] in topics and ch["topic"] not in subscribed:
                            sub_id = len(by_sub) + 1
                            by_sub[sub_id] = ch["topic"]
                            subscribed.add(ch["topic"])
                            subs.append({"id": sub_id, "channelId": ch["id"]})
                    if subs:
                        await ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == MESSAGE_DATA:
                _op, sub_id, log_time = struct.unpack_from("<BIQ", msg.data)
                topic = by_sub.get(sub_id)
                if topic is not None:
                    seen.messages.setdefault(topic, []).append(
                        (log_time, json.loads(msg.data[13:])))
            elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                break
    return seen


async def _collect_when_up(url: str, topics: set[str], want: int, timeout_s: float) -> Seen:
    end = time.monotonic() + timeout_s
    while True:  # the server may still be starting (a gateway opening its devices)
        try:
            return await _collect(url, topics, want, max(0.1, end - time.monotonic()))
        except aiohttp.ClientConnectorError:
            if time.monotonic() > end:
                raise
            await asyncio.sleep(0.2)


def collect(url: str, topics: set[str], want: int = 3, timeout_s: float = 20.0) -> Seen:
    """Connect to ``url`` (retrying while nothing listens), subscribe to ``topics`` once
    advertised, and gather until each has ``want`` messages or ``timeout_s`` passes."""
    return asyncio.run(_collect_when_up(url, topics, want, timeout_s))
