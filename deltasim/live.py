"""A run's log channels streamed live to Foxglove over its WebSocket protocol, as they are written.

`LiveServer` is a Foxglove WebSocket server (``foxglove-sdk``, the optional extra ``live``) with one
channel per log channel, the same schema names and JSON schemas. `LiveRunLogWriter` stands where
a `deltasim.logs.RunLogWriter` stands (`deltasim.runlog.RunLog` wraps its writer in one when the
run is live): every message goes to the log as before, and the same message to the server, so
what Foxglove shows live is what the log will hold (``/reference``, ``/state``, ``/control`` at
every control step, ``/tf`` at 50 Hz, ``/scene``, ``/events``, ``/metadata``). It is called once a
block of control steps, wherever the log is written (in the log's child process when the run
forks one, so the loop's process pays nothing).

Time: message timestamps are the log's times (simulation time in ns from 0), and the server
advertises Foxglove's ``time`` capability and sends the simulation time as the run goes, so
Foxglove's clock follows the run. A run paced to real time (`LiveStream.paced`, ``--realtime``)
arrives here a block of 100 steps at a time; each message is then sent at its own simulated time
against the wall clock (a thread, `PACED_LAG_S` behind the loop), so Foxglove's 3D view moves at
the /tf rate rather than in 10 jumps a second. Unpaced, a block's messages go out at once. ``/metadata`` and ``/scene`` are latched: a client that
subscribes late is sent the last one at once. A step's messages are encoded for the server only
while a client subscribes to their channel.

The server binds to 127.0.0.1 unless another host is named (`LiveAddress`); the command line
warns when it is not a loopback address. It stops when the log closes (end of the run, Ctrl-C,
divergence); messages a slow client has not taken by then are dropped with the connection.

References
----------
Foxglove WebSocket protocol, https://github.com/foxglove/ws-protocol/blob/main/docs/spec.md;
foxglove-sdk, https://docs.foxglove.dev/docs/sdk/
"""

from __future__ import annotations

import heapq
import ipaddress
import socket
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import orjson

from deltasim.errors import ConfigError
from deltasim.foxglove import SCENE_TOPIC
from deltasim.logs.format import CHANNEL_SCHEMAS, EVENTS_TOPIC, METADATA_TOPIC
from deltasim.record import FIELDS_BY_TOPIC, TIME_FIELD

__all__ = [
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "LATCHED_TOPICS",
    "SUBPROTOCOL",
    "LiveAddress",
    "LiveRunLogWriter",
    "LiveServer",
    "LiveStream",
]

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
"""Foxglove's default WebSocket port."""
SUBPROTOCOL = "foxglove.sdk.v1"
"""The WebSocket subprotocol foxglove-sdk's server speaks (Foxglove's ws-protocol v1 messages)."""
LATCHED_TOPICS = frozenset({METADATA_TOPIC, SCENE_TOPIC})
"""Topics whose last message is sent to each client when it subscribes."""
MESSAGE_BACKLOG = 8192
"""Messages queued per client before the oldest is dropped: 2.6 s of a real-time run (3 per step
plus /tf), so a client that stalls for a moment loses nothing."""
SERVER_NAME = "deltasim"
PACED_LAG_S = 0.05
"""A paced stream sends each message this long after its simulated time (on the wall clock of its
first block): a block reaches the server just after the loop finished it, up to one block ahead."""
TIME_EVERY_NS = 10_000_000
"""A paced stream tells clients the time at most every 10 ms of simulated time."""
CLOSE_GRACE_S = 0.25
"""Closing waits this long while a client is subscribed: the server sends from its own threads, and
stopping it at once could drop the run's last messages on their way."""
_NS_PER_S = 1_000_000_000


@dataclass(frozen=True)
class LiveAddress:
    """Where the live server listens: `host` (a name or an IP address) and `port`."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT

    @classmethod
    def parse(cls, text: str | None) -> LiveAddress:
        """``HOST:PORT``, ``HOST``, ``:PORT`` or ``PORT`` (``[::1]:8765`` for IPv6); None or "" is the default."""
        if text is None or not str(text).strip():
            return cls()
        text = str(text).strip()
        host, port_text = DEFAULT_HOST, str(DEFAULT_PORT)
        if text.startswith("["):  # [IPv6]:PORT
            close = text.find("]")
            if close < 0:
                raise ConfigError(f"--live {text!r}: expected [IPv6]:PORT")
            host, rest = text[1:close], text[close + 1:]
            if rest:
                if not rest.startswith(":"):
                    raise ConfigError(f"--live {text!r}: expected [IPv6]:PORT")
                port_text = rest[1:]
        elif text.isdigit():
            port_text = text
        elif text.count(":") == 1:
            host, port_text = text.split(":")
            host = host or DEFAULT_HOST
        elif ":" in text:  # a bare IPv6 address
            host = text
        else:
            host = text
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:  # 0 (any free port) could not be announced before the run
            raise ConfigError(f"--live {text!r}: the port must be a whole number in [1, 65535], got {port_text!r}")
        return cls(host, int(port_text))

    @property
    def is_loopback(self) -> bool:
        """True when only this machine can connect (127.0.0.0/8, ::1, ``localhost``)."""
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    @property
    def url(self) -> str:
        """The address to give Foxglove (Open connection → Foxglove WebSocket)."""
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    def check_available(self) -> None:
        """Raise `ConfigError` unless a server can listen at this address now (foxglove-sdk installed, port free, host local).

        Checked before a run starts (the server itself starts with the log, maybe in another
        process), so a taken port or a missing foxglove-sdk is one line at once rather than a
        failed run."""
        import importlib.util

        if importlib.util.find_spec("foxglove") is None:  # found, not imported: the server may start in a forked child
            raise ConfigError("--live needs foxglove-sdk: pip install 'deltasim[live]'")
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM)
        except socket.gaierror as exc:
            raise ConfigError(f"--live {self.host}: not a host name or address of this machine ({exc.strerror})") from None
        family, kind, proto, _, address = infos[0]
        with socket.socket(family, kind, proto) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server does: a closed server's port is free
            try:
                probe.bind(address)
            except OSError as exc:
                raise ConfigError(f"--live {self.host}:{self.port}: cannot listen there: {exc.strerror or exc}") from None


@dataclass(frozen=True)
class LiveStream:
    """A run's live stream: where its server listens, and whether the run is paced to real time."""

    address: LiveAddress = field(default_factory=LiveAddress)
    paced: bool = False
    """True when the loop is paced to the wall clock (``--realtime``): each message is then sent at
    its simulated time rather than with its block."""

    @property
    def url(self) -> str:
        return self.address.url

    def check_available(self) -> None:
        """`LiveAddress.check_available`."""
        self.address.check_available()


class LiveServer:
    """A Foxglove WebSocket server for one run's channels (its own foxglove-sdk context).

    Parameters
    ----------
    address : LiveAddress
        Where to listen.
    name : str
        The server name Foxglove shows.

    Raises
    ------
    ConfigError
        If foxglove-sdk is not installed or the server cannot start there.
    """

    def __init__(self, address: LiveAddress, name: str = SERVER_NAME):
        try:
            import foxglove
            from foxglove.websocket import Capability, ServerListener
        except ImportError:
            raise ConfigError("--live needs foxglove-sdk: pip install 'deltasim[live]'") from None
        self.address = address
        self._foxglove = foxglove
        self._context = foxglove.Context()
        self._latched: dict[str, tuple[Any, bytes, int]] = {}  # topic -> (channel, last message, its time in ns)
        latched = self._latched

        class _Latch(ServerListener):
            def on_subscribe(self, client, channel) -> None:
                last = latched.get(channel.topic)
                if last is not None:
                    last[0].log(last[1], log_time=last[2], sink_id=client.id)

        try:
            self._server = foxglove.start_server(
                name=name, host=address.host, port=address.port, capabilities=[Capability.Time],
                server_listener=_Latch(), context=self._context, message_backlog_size=MESSAGE_BACKLOG)
        except Exception as exc:  # foxglove raises RuntimeError with the OS's reason
            raise ConfigError(f"--live {address.host}:{address.port}: the Foxglove server could not start: {exc}") from None
        self._closed = False
        self._channels: list[Any] = []

    @property
    def port(self) -> int:
        """The port listened on (the chosen one when `address.port` is 0)."""
        return int(self._server.port)

    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]):
        """A JSON channel with a JSON schema, advertised to every client; returns the channel."""
        schema = self._foxglove.Schema(name=schema_name, encoding="jsonschema", data=orjson.dumps(dict(json_schema)))
        channel = self._foxglove.Channel(topic, schema=schema, message_encoding="json", context=self._context)
        self._channels.append(channel)
        return channel

    def log(self, channel, time_ns: int, data: bytes) -> None:
        """Send one JSON message on `channel` to its subscribers (and keep it if the topic is latched)."""
        topic = channel.topic()
        if topic in LATCHED_TOPICS:
            self._latched[topic] = (channel, bytes(data), time_ns)
        channel.log(bytes(data), log_time=time_ns)

    def broadcast_time(self, time_ns: int) -> None:
        """Tell every client the simulation time (Foxglove's clock follows it)."""
        self._server.broadcast_time(int(time_ns))

    def close(self) -> None:
        """Stop the server (every client is disconnected), after `CLOSE_GRACE_S` if one is subscribed. Idempotent."""
        if not self._closed:
            self._closed = True
            if any(channel.has_sinks() for channel in self._channels):
                time.sleep(CLOSE_GRACE_S)
            self._server.stop()


def _step_encoder(fields):
    keys = [f.key for f in fields]
    dumps = orjson.dumps

    def encode(columns: list[list]) -> list[bytes]:
        # The log's encoding (`deltasim.logs`): one JSON object per step, keys in field-table order.
        return [dumps(dict(zip(keys, values))) for values in zip(*columns)]

    return encode


class _PacedSender(threading.Thread):
    """Sends queued messages, each at its simulated time on the wall clock (plus `PACED_LAG_S`),
    in time order, and the server's time every `TIME_EVERY_NS` of it (never backwards); a message
    already late goes at once (a block's /tf can then follow its later steps). `close` waits until every queued message is sent (at most a block and the lag)."""

    def __init__(self, server: LiveServer):
        super().__init__(name="deltasim-live", daemon=True)
        self.server = server
        self._queue: list[tuple[int, int, Any, bytes]] = []  # heap of (time ns, order, channel, data)
        self._order = 0
        self._origin: tuple[float, int] | None = None  # (wall clock, simulated ns) of the first message
        self._wake = threading.Condition()
        self._closing = False
        self.start()

    def put(self, messages: list[tuple[int, Any, bytes]]) -> None:
        if not messages:
            return
        with self._wake:
            if self._origin is None:
                self._origin = (time.monotonic() + PACED_LAG_S, min(t for t, _, _ in messages))
            for t, channel, data in messages:
                heapq.heappush(self._queue, (t, self._order, channel, data))
                self._order += 1
            self._wake.notify()

    def run(self) -> None:
        told = -TIME_EVERY_NS
        while True:
            with self._wake:
                while not self._queue and not self._closing:
                    self._wake.wait()
                if not self._queue:
                    return
                t = self._queue[0][0]
                assert self._origin is not None
                wait_s = self._origin[0] + (t - self._origin[1]) / _NS_PER_S - time.monotonic()
                if wait_s > 0:
                    self._wake.wait(wait_s)  # woken early by a new block: look at the queue again
                    continue
                t, _, channel, data = heapq.heappop(self._queue)
            self.server.log(channel, t, data)
            if t - told >= TIME_EVERY_NS or (not self._queue and t > told):  # the clock only goes forward
                self.server.broadcast_time(t)
                told = t

    def close(self) -> None:
        with self._wake:
            self._closing = True
            self._wake.notify()
        self.join()


class LiveRunLogWriter:
    """A `deltasim.logs.RunLogWriter` whose every message also goes to a `LiveServer`.

    It has the writer's methods (`add_channel`, `write_message`, `write_steps`, `write_event`,
    `close`, `abandon`) and forwards each call to `writer` first, so the log is the same byte for
    byte; then it sends the message to `server`, at once or, `paced`, at its simulated time
    (`_PacedSender`). Closing (or abandoning) the log stops the server.

    Parameters
    ----------
    writer : RunLogWriter
        The open log (its built-in channels and /metadata are already written).
    server : LiveServer
        The running server.
    metadata : dict
        The run's metadata, sent on ``/metadata`` (latched).
    paced : bool
        Send each message at its simulated time against the wall clock (a run paced to real time).
    """

    def __init__(self, writer, server: LiveServer, metadata: Mapping[str, Any], paced: bool = False):
        self.writer, self.server = writer, server
        self._channels = {topic: server.add_channel(topic, name, schema) for topic, (name, schema) in CHANNEL_SCHEMAS.items()}
        self._steps = [(self._channels[topic], _step_encoder(fields), [f.name for f in fields]) for topic, fields in FIELDS_BY_TOPIC.items()]
        self._by_id: dict[int, Any] = {}  # writer channel id -> server channel, for channels added later
        server.log(self._channels[METADATA_TOPIC], 0, orjson.dumps(dict(metadata), option=orjson.OPT_SERIALIZE_NUMPY))
        self._sender = _PacedSender(server) if paced else None

    @classmethod
    def open(cls, writer, stream: LiveStream, metadata: Mapping[str, Any]) -> LiveRunLogWriter:
        """Start the server of `stream` and wrap `writer` (see the class)."""
        server = LiveServer(stream.address)
        try:
            return cls(writer, server, metadata, stream.paced)
        except BaseException:
            server.close()
            raise

    @property
    def path(self) -> str:
        return self.writer.path

    @property
    def partial_path(self) -> str:
        return self.writer.partial_path

    def _send(self, messages: list[tuple[int, Any, bytes]]) -> None:
        if self._sender is not None:
            self._sender.put(messages)
            return
        for t, channel, data in messages:
            self.server.log(channel, t, data)

    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """`RunLogWriter.add_channel`, advertised live too."""
        channel_id = self.writer.add_channel(topic, schema_name, json_schema)
        self._by_id[channel_id] = self.server.add_channel(topic, schema_name, json_schema)
        return channel_id

    def write_message(self, channel_id: int, time_s: float, payload: Mapping[str, Any] | bytes) -> None:
        """`RunLogWriter.write_message`, and the same message live."""
        self.writer.write_message(channel_id, time_s, payload)
        channel = self._by_id.get(channel_id)
        if channel is not None:
            data = payload if isinstance(payload, (bytes, bytearray)) else orjson.dumps(payload, option=orjson.OPT_SERIALIZE_NUMPY)
            self._send([(_ns(time_s), channel, bytes(data))])

    def write_steps(self, rows: Mapping[str, np.ndarray]) -> None:
        """`RunLogWriter.write_steps`, then the block's step messages to the channels a client
        subscribes to (and, unpaced, the block's last time as the server's time)."""
        self.writer.write_steps(rows)
        times = np.asarray(rows[TIME_FIELD], dtype=float).tolist()
        if not times:
            return
        stamps = [_ns(t) for t in times]
        messages: list[tuple[int, Any, bytes]] = []
        for channel, encode, names in self._steps:
            if channel.has_sinks():
                messages += [(t, channel, data) for t, data in zip(stamps, encode([np.asarray(rows[name], dtype=float).tolist() for name in names]))]
        if self._sender is not None:
            self._sender.put(messages)
            return
        for t, channel, data in messages:
            channel.log(data, log_time=t)
        self.server.broadcast_time(stamps[-1])

    def write_event(self, time_s: float, kind: str, message: str, **details: str) -> None:
        """`RunLogWriter.write_event`, and the event live on ``/events``."""
        self.writer.write_event(time_s, kind, message, **details)
        self._send([(_ns(time_s), self._channels[EVENTS_TOPIC], orjson.dumps({"kind": kind, "message": message, **details}))])

    def flush(self) -> None:
        self.writer.flush()

    def close(self, complete: bool = True, reason: str = "") -> None:
        """`RunLogWriter.close`, then send what is queued and stop the server."""
        try:
            self.writer.close(complete=complete, reason=reason)
        finally:
            self._stop()

    def abandon(self) -> None:
        """`RunLogWriter.abandon`, then send what is queued and stop the server."""
        try:
            self.writer.abandon()
        finally:
            self._stop()

    def _stop(self) -> None:
        try:
            if self._sender is not None:
                self._sender.close()
        finally:
            self.server.close()


def _ns(time_s: float) -> int:
    return int(time_s * _NS_PER_S + 0.5)  # the log's rounding of log_time
