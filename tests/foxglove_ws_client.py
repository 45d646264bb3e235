"""A Foxglove WebSocket client for the tests, written from the protocol's specification (not from
foxglove-sdk): it subscribes to every channel the server advertises and keeps what arrives.

Protocol (https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md): JSON text messages
``serverInfo`` and ``advertise`` (``channels``: id, topic, encoding, schemaName, schema,
schemaEncoding) from the server; the client sends ``{"op": "subscribe", "subscriptions": [{"id",
"channelId"}]}``; the server then sends binary Message Data (opcode 0x01, uint32 subscription id,
uint64 timestamp ns, payload) and Time (opcode 0x02, uint64 ns), little-endian.
"""

from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from dataclasses import dataclass, field

import websockets

SUBPROTOCOL = "foxglove.sdk.v1"  # foxglove-sdk's server; Foxglove's app offers it too
MESSAGE_DATA, TIME = 0x01, 0x02


@dataclass
class Received:
    server_info: dict | None = None
    channels: dict[int, dict] = field(default_factory=dict)  # channel id -> advertised channel
    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # (topic, timestamp ns, payload)
    times_ns: list[int] = field(default_factory=list)
    arrivals_s: list[float] = field(default_factory=list)  # time.monotonic() at each message of `messages`
    subscribed: threading.Event = field(default_factory=threading.Event)
    closed: threading.Event = field(default_factory=threading.Event)
    error: BaseException | None = None

    def by_topic(self) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {}
        for topic, t, data in self.messages:
            out.setdefault(topic, []).append((t, data))
        return out


async def _client(url: str, received: Received, want_topics: int, connect_timeout_s: float, run_timeout_s: float) -> None:
    deadline = time.monotonic() + connect_timeout_s
    while True:  # the server starts when the run's log opens: retry until it listens
        try:
            ws = await websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, max_queue=None, open_timeout=2)
            break
        except (OSError, websockets.exceptions.InvalidHandshake, TimeoutError):
            if time.monotonic() > deadline:
                raise
            await asyncio.sleep(0.02)
    subscriptions: dict[int, str] = {}
    async with ws:
        end = time.monotonic() + run_timeout_s
        while time.monotonic() < end:
            try:
                message = await asyncio.wait_for(ws.recv(), timeout=max(0.01, end - time.monotonic()))
            except websockets.exceptions.ConnectionClosed:
                return
            except TimeoutError:
                return
            if isinstance(message, str):
                document = json.loads(message)
                if document["op"] == "serverInfo":
                    received.server_info = document
                elif document["op"] == "advertise":
                    new = []
                    for channel in document["channels"]:
                        received.channels[channel["id"]] = channel
                        sub = len(subscriptions) + 1
                        subscriptions[sub] = channel["topic"]
                        new.append({"id": sub, "channelId": channel["id"]})
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
                    if len(subscriptions) >= want_topics:
                        received.subscribed.set()
                continue
            opcode = message[0]
            if opcode == MESSAGE_DATA:
                sub, t = struct.unpack_from("<IQ", message, 1)
                received.messages.append((subscriptions[sub], t, bytes(message[13:])))
                received.arrivals_s.append(time.monotonic())
            elif opcode == TIME:
                received.times_ns.append(struct.unpack_from("<Q", message, 1)[0])


def listen(url: str, want_topics: int = 7, connect_timeout_s: float = 30.0, run_timeout_s: float = 60.0) -> tuple[threading.Thread, Received]:
    """Connect to `url` (retrying) in a thread, subscribe to everything; returns (thread, what arrives).

    `received.subscribed` is set once `want_topics` channels are subscribed; the thread ends when
    the server closes the connection (or after `run_timeout_s`)."""
    received = Received()

    def run() -> None:
        try:
            asyncio.run(_client(url, received, want_topics, connect_timeout_s, run_timeout_s))
        except BaseException as exc:  # reported by the test
            received.error = exc
        finally:
            received.subscribed.set()
            received.closed.set()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, received
