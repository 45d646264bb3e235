"""MCAP run logs: one message per control step on `/reference`, `/state` and `/control`.

A run log is an MCAP file (https://mcap.dev) with JSON messages on JSON-schema channels, so any
MCAP tool (the `mcap` CLI, Foxglove, the `mcap` Python package) can open it. The format, the
units and the frames are described in ``docs/log-format.md``; this module owns them.

Writing is on the 1 kHz loop's critical path, so `RunLogWriter` does not go through
`mcap.writer.Writer.add_message` (measured 4.7 us per message on this machine, 14 us for a
step's three). It packs each Message record itself into the open chunk (about 1.5 us a
message including the orjson encoding) and uses the `mcap` package's record classes for every
other record (header, schemas, channels, chunks, indexes, metadata, statistics, summary,
footer), so the file is a standard indexed, chunked MCAP. Chunks are closed and the file
flushed every `flush_period_s` of simulated time (or `chunk_size` bytes), so a killed process
loses at most that much of the run. The log is written as ``<stem>.partial.mcap`` and renamed to
its own name only by ``close(complete=True)``: a log under its own name is always whole and
complete, and a run that stops early never replaces an earlier run's log.

Reading streams the file and never holds more of it than one record: the 8 magic bytes first,
then the summary and the chunk index when the file has them (footer -> summary offset), else
record by record, keeping everything before a cut. Every length is checked against the file's
size (and chunks against `MAX_RECORD_BYTES`) before anything is allocated.

References
----------
MCAP format specification, https://mcap.dev/spec
"""

from __future__ import annotations

import os
import stat
import struct
import zlib
from array import array
from collections.abc import Iterable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from io import BytesIO
from itertools import starmap
from typing import Any

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from deltasim.errors import LogError
from deltasim.outputs import partial_path, remove_quietly
from deltasim.record import (
    CONTROL_TOPIC,
    FIELDS,
    FIELDS_BY_TOPIC,
    REFERENCE_TOPIC,
    STATE_TOPIC,
    TIME_FIELD,
    TOPIC_DESCRIPTIONS,
    Field,
    StepRecord,
)

try:  # zstd is the default; the `mcap` package reads it only with `zstandard` installed
    import zstandard
except ImportError:  # pragma: no cover - exercised only on machines without zstandard
    zstandard = None  # type: ignore[assignment]
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

__all__ = [
    "CHANNEL_SCHEMAS",
    "CONTROL_TOPIC",
    "EVENTS_TOPIC",
    "METADATA_NAME",
    "METADATA_TOPIC",
    "REFERENCE_TOPIC",
    "STATE_TOPIC",
    "STATUS_NAME",
    "RunLog",
    "RunLogWriter",
    "list_channels",
    "read_channel",
    "read_metadata",
    "read_run",
]

MCAP_MAGIC = b"\x89MCAP0\r\n"

METADATA_TOPIC = "/metadata"
EVENTS_TOPIC = "/events"
METADATA_NAME = "deltasim"
STATUS_NAME = "deltasim.status"

_NS_PER_S = 1_000_000_000


def _field_schema(f: Field) -> dict:
    # "null" because JSON has no NaN/Infinity: a non-finite value is written as null
    # (orjson's behaviour) and read back as NaN.
    number = {"type": ["number", "null"]}
    if f.shape == ():
        return {**number, "description": f.description}
    schema: dict = number
    for size in reversed(f.shape):
        schema = {"type": "array", "items": schema, "minItems": size, "maxItems": size}
    return {**schema, "description": f.description}


def _topic_schema(topic: str) -> tuple[str, dict]:
    title, description = TOPIC_DESCRIPTIONS[topic]
    properties = {f.key: _field_schema(f) for f in FIELDS_BY_TOPIC[topic]}
    return title, {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": properties,
        "required": list(properties),
    }


#: topic -> (schema name, JSON schema) of the four channels every run log has, built from the
#: per-step field table `deltasim.record.FIELDS` (plus the free-form /metadata channel).
CHANNEL_SCHEMAS: dict[str, tuple[str, dict]] = {
    **{topic: _topic_schema(topic) for topic in TOPIC_DESCRIPTIONS},
    METADATA_TOPIC: (
        "deltasim.Metadata",
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "deltasim.Metadata",
            "description": "Free-form description of the run (geometry, gains, scenario, seed, versions).",
            "type": "object",
        },
    ),
    EVENTS_TOPIC: (
        "deltasim.Event",
        {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "deltasim.Event",
            "description": "Something that happened during the run, at the message's time (e.g. a joint reaching its mechanical stop).",
            "type": "object",
            "properties": {
                "kind": {"type": "string", "description": "what happened: mechanical_stop"},
                "message": {"type": "string", "description": "one line saying it"},
                "joint": {"type": "string", "description": "the MuJoCo joint concerned, if any"},
            },
            "required": ["kind", "message"],
        },
    ),
}

_REQUIRED_TOPICS = tuple(TOPIC_DESCRIPTIONS)


def _message_encoder(fields: tuple[Field, ...]):
    """``encode(v1, ..., vn) -> JSON bytes`` of one step's message with the fields' keys.

    Generated from the field table as a dict display: building the dict with ``dict(zip(keys,
    values))`` instead costs about 0.7 us more per message, on the loop's critical path.
    """
    args = ", ".join(f"v{i}" for i in range(len(fields)))
    items = ", ".join(f"k{i}: v{i}" for i in range(len(fields)))
    namespace = {"dumps": orjson.dumps, **{f"k{i}": f.key for i, f in enumerate(fields)}}
    return eval(f"lambda {args}: dumps({{{items}}})", namespace)


_STEP_ENCODERS = tuple(_message_encoder(fields) for fields in FIELDS_BY_TOPIC.values())

_MESSAGE_HEADER = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log, publish
_MESSAGE_FIXED_LEN = 2 + 4 + 8 + 8
_MESSAGE_OPCODE = int(Opcode.MESSAGE)
_RECORD_PREFIX = struct.Struct("<BQ")
_JSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_COMPRESSIONS = ("zstd", "lz4", "none")
_KNOWN_OPCODES = {int(op) for op in Opcode}


@lru_cache(maxsize=1)
def _library_identifier() -> str:
    try:
        return f"deltasim/{version('deltasim')} mcap-python/{version('mcap')}"
    except PackageNotFoundError:  # an uninstalled checkout
        return "deltasim"


def _json_default(obj: Any) -> Any:
    # orjson serialises C-contiguous float arrays natively; views (e.g. a column slice) and
    # numpy scalars of other kinds come here.
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _dumps(obj: Any) -> bytes:
    return orjson.dumps(obj, default=_json_default, option=_JSON_OPTIONS)


def _encode_metadata_record(values: Mapping[str, Any]) -> dict[str, str]:
    # MCAP metadata records are str -> str maps; every value is stored as JSON text so nested
    # objects survive and one rule (json.loads each value) decodes them all.
    return {str(key): _dumps(value).decode() for key, value in values.items()}


def _decode_metadata_record(values: Mapping[str, str]) -> dict[str, Any]:
    out = {}
    for key, text in values.items():
        try:
            out[key] = orjson.loads(text)
        except orjson.JSONDecodeError:
            out[key] = text  # written by another tool: keep the raw string
    return out


class RunLogWriter:
    """Writer of one run's MCAP log, called once per control step by the closed loop.

    Parameters
    ----------
    path : str or os.PathLike
        Where the complete log goes. It is written as ``<stem>.partial<suffix>`` beside it
        (`partial_path`, overwritten if it exists) and renamed onto `path` by
        ``close(complete=True)``; ``close(complete=False)`` and a killed process leave it under
        the partial name, and an earlier file at `path` is never touched by either.
    metadata : dict
        JSON-serialisable description of the run (geometry, gains, scenario, seed, versions).
        Written as the `/metadata` message at t = 0 and as the MCAP metadata record
        ``"deltasim"`` (each top-level value as JSON text).
    chunk_size : int, default 262144
        Uncompressed bytes after which the open chunk is closed and written. A step's messages
        take about 1 kB, so a chunk is normally closed by `flush_period_s` first.
    flush_period_s : float, default 0.125
        Simulated time after which the open chunk is closed and handed to the writer thread,
        which compresses it, writes it and flushes the file. At most one chunk is in flight, so
        a killed process loses at most two flush periods (0.25 s of simulated time).
    compression : {"zstd", "lz4", "none"}, default "zstd"
        Chunk compression. zstd runs at level 1 (about 2.5 us per step here, ~4x smaller).

    Notes
    -----
    Flushing hands the bytes to the operating system (survives a killed process) but does not
    fsync (a power cut can still lose the tail). Times are stored as integer nanoseconds
    (log_time = publish_time = round(time_s * 1e9)). Array arguments are checked for length 3
    on the first step only, to keep the per-step cost down.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        metadata: Mapping[str, Any],
        chunk_size: int = 256 * 1024,
        flush_period_s: float = 0.125,
        compression: str = "zstd",
    ):
        if not isinstance(metadata, Mapping):
            raise LogError(f"metadata must be a dict, got {type(metadata).__name__}")
        if chunk_size <= 0:
            raise LogError(f"chunk_size must be positive, got {chunk_size}")
        if not flush_period_s > 0:
            raise LogError(f"flush_period_s must be positive, got {flush_period_s}")
        if compression not in _COMPRESSIONS:
            raise LogError(f"compression must be one of {_COMPRESSIONS}, got {compression!r}")
        if compression == "zstd" and zstandard is None:
            raise LogError("compression 'zstd' needs the zstandard package; use 'lz4' or 'none'")
        if compression == "lz4" and lz4_frame is None:
            raise LogError("compression 'lz4' needs the lz4 package; use 'zstd' or 'none'")
        try:
            metadata_json = _dumps(dict(metadata))
            metadata_record = _encode_metadata_record(metadata)
        except TypeError as exc:
            raise LogError(f"metadata is not JSON-serialisable: {exc}") from None

        self.path = os.fspath(path)
        self.partial_path = os.fspath(partial_path(path))
        self._compression = compression
        self._compress = (
            zstandard.ZstdCompressor(level=1).compress if compression == "zstd"
            else lz4_frame.compress if compression == "lz4"
            else None
        )
        self._chunk_size = int(chunk_size)
        self._flush_period_ns = int(round(flush_period_s * _NS_PER_S))
        self._deadline_ns = self._flush_period_ns
        self._stream = open(self.partial_path, "wb")
        # Chunk compression and file writes run on one background thread, in submission order:
        # zstd and file I/O release the GIL, so they overlap the simulation's next steps.
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-writer")
        self._io_future: Future | None = None
        self._closed = False
        self._published = False
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk = bytearray()
        self._indexes: dict[int, array] = {}  # channel id -> interleaved (log_time, offset)
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}
        self._start_ns: int | None = None
        self._end_ns = 0
        self._metadata_count = 0
        self._step = 0
        self._last_time_s = 0.0
        self._checked = False

        try:
            self._stream.write(MCAP_MAGIC)
            self._write_record(Header(profile="", library=_library_identifier()))
            ids = {topic: self.add_channel(topic, name, schema)
                   for topic, (name, schema) in CHANNEL_SCHEMAS.items()}
            self._add_metadata(METADATA_NAME, metadata_record)
            self.write_message(ids[METADATA_TOPIC], 0.0, metadata_json)
            self._events_id = ids[EVENTS_TOPIC]
            self._submit_io(self._stream.flush)
            self._wait_io()  # the header, channels and metadata are on disk before the first step
        except BaseException:  # Ctrl-C or a full disk before the log holds anything: leave no file
            self._closed = True
            self._io.shutdown(wait=True)
            try:
                self._stream.close()
            except OSError:
                pass
            remove_quietly(self.partial_path)
            raise
        # (channel id, message index) of each per-step channel, in `FIELDS_BY_TOPIC` order.
        self._step_channels = [(ids[topic], self._indexes.setdefault(ids[topic], array("Q")))
                               for topic in FIELDS_BY_TOPIC]

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close(complete=True)
        else:
            self.close(complete=False, reason=f"{exc_type.__name__}: {exc}")

    # -- public API ------------------------------------------------------------------------
    def add_channel(self, topic: str, schema_name: str, json_schema: Mapping[str, Any]) -> int:
        """Register a JSON channel with a JSON schema; returns its id for `write_message`.

        Used for the four built-in channels and for later ones (e.g. Foxglove's
        ``foxglove.FrameTransforms`` or ``foxglove.SceneUpdate`` JSON schemas).
        """
        self._check_open()
        if any(ch.topic == topic for ch in self._channels.values()):
            raise LogError(f"channel {topic!r} is already registered")
        schema_id = len(self._schemas) + 1
        schema = Schema(id=schema_id, name=schema_name, encoding="jsonschema",
                        data=_dumps(dict(json_schema)))
        self._schemas[schema_id] = schema
        channel_id = len(self._channels) + 1
        channel = Channel(id=channel_id, topic=topic, message_encoding="json",
                          schema_id=schema_id, metadata={})
        self._channels[channel_id] = channel
        self._message_counts[channel_id] = 0
        # Written outside chunks, straight to the file, so that a log cut anywhere after the
        # header still declares every channel whose messages it holds.
        self._write_record(schema)
        self._write_record(channel)
        return channel_id

    def write_message(self, channel_id: int, time_s: float, payload: Mapping[str, Any] | bytes) -> None:
        """Append one message (a dict, or already-encoded JSON bytes) at simulation time `time_s`."""
        self._check_open()
        if channel_id not in self._channels:
            raise LogError(f"unknown channel id {channel_id}")
        if not time_s >= 0.0:
            raise LogError(f"time_s must be a non-negative number, got {time_s}")
        data = payload if isinstance(payload, (bytes, bytearray)) else _dumps(payload)
        t = int(time_s * _NS_PER_S + 0.5)
        chunk = self._chunk
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = array("Q")
        index.append(t)
        index.append(len(chunk))
        chunk += _MESSAGE_HEADER.pack(Opcode.MESSAGE, _MESSAGE_FIXED_LEN + len(data),
                                      channel_id, 0, t, t)
        chunk += data
        if len(chunk) >= self._chunk_size or t >= self._deadline_ns:
            self._finish_chunk(t)

    def write_steps(self, rows: Mapping[str, np.ndarray]) -> None:
        """Log a block of m control steps: one message per step on each per-step channel.

        `rows` maps ``"time_s"`` (m,) and every field name of `deltasim.record.FIELDS` to its
        values, (m,) + the field's shape (e.g. `StepRecord.rows`). Values are encoded
        immediately, so the caller may reuse its buffers. Shapes are checked on the first call.
        """
        if self._closed:
            raise LogError(f"{self.path}: write_steps after close")
        try:
            times = np.asarray(rows[TIME_FIELD], dtype=float).tolist()
            columns = {f.name: np.asarray(rows[f.name], dtype=float) for f in FIELDS}
        except KeyError as exc:
            raise LogError(f"write_steps: missing field {exc}") from None
        if not times:
            return
        if not self._checked:
            for f in FIELDS:
                if columns[f.name].shape != (len(times), *f.shape):
                    raise LogError(f"write_steps: {f.name} must have shape {(len(times), *f.shape)}, "
                                   f"got {columns[f.name].shape}")
            self._checked = True
        if not times[0] >= 0.0:
            raise LogError(f"time_s must be a non-negative number, got {times[0]}")
        # One numpy -> list conversion per field and block; then one JSON text per message.
        payloads = [list(starmap(encode, zip(*(columns[f.name].tolist() for f in fields))))
                    for encode, fields in zip(_STEP_ENCODERS, FIELDS_BY_TOPIC.values())]
        pack, chunk, channels = _MESSAGE_HEADER.pack, self._chunk, self._step_channels
        seq = self._step
        for i, ts in enumerate(times):
            t = int(ts * _NS_PER_S + 0.5)
            for (channel_id, index), messages in zip(channels, payloads):
                data = messages[i]
                index.append(t)
                index.append(len(chunk))
                chunk += pack(_MESSAGE_OPCODE, _MESSAGE_FIXED_LEN + len(data), channel_id, seq, t, t) + data
            seq += 1
            if t >= self._deadline_ns or len(chunk) >= self._chunk_size:
                self._step, self._last_time_s = seq, ts
                self._finish_chunk(t)
        self._step, self._last_time_s = seq, times[-1]

    def write_event(self, time_s: float, kind: str, message: str, **details: str) -> None:
        """Log an event on ``/events`` at simulation time `time_s` (written with the next chunk)."""
        self.write_message(self._events_id, time_s, {"kind": kind, "message": message, **details})

    def flush(self) -> None:
        """Close the open chunk and hand everything written so far to the operating system."""
        self._check_open()
        self._finish_chunk(None)
        self._wait_io()

    def close(self, complete: bool = True, reason: str = "") -> None:
        """Write the status record and the summary, close the file and, if `complete`, publish it. Idempotent.

        Parameters
        ----------
        complete : bool
            False if the run stopped early (divergence, interruption); readers report it, and
            the log stays under its partial name (`partial_path`).
        reason : str
            Why the run stopped early (empty for a complete run).
        """
        if self._closed:
            return
        published = False
        failure: OSError | None = None
        try:
            self._finish_chunk(None, flush=False)
            self._add_metadata(STATUS_NAME, _encode_metadata_record(
                {"complete": bool(complete), "reason": str(reason),
                 "end_time_s": float(self._last_time_s)}))
            self._wait_io()
            self._write_summary()
            if complete:
                self._stream.flush()
                os.fsync(self._stream.fileno())  # the published name never points at data still in flight
                published = True
        except OSError as exc:
            failure = exc
        finally:
            self._closed = True
            self._io.shutdown(wait=True)
            try:
                self._stream.close()  # flushes: a full disk can fail here too
            except OSError as exc:
                failure = failure or exc
                published = False
        if failure is not None:
            raise LogError(f"{self.partial_path}: writing failed: {failure.strerror or failure}") from None
        if published:
            try:
                os.replace(self.partial_path, self.path)
            except OSError as exc:
                raise LogError(f"cannot publish {self.partial_path} as {self.path}: {exc.strerror or exc}") from None
            self._published = True

    def abandon(self) -> None:
        """Write every step received so far, then close the file without its status and summary,
        as a killed process leaves it (readers report the log "never closed"). For a writer whose
        feeder is gone (`deltasim.runlog`). Idempotent."""
        if self._closed:
            return
        try:
            self._finish_chunk(None)
            self._wait_io()
        finally:
            self._closed = True
            self._io.shutdown(wait=True)
            self._stream.close()

    @property
    def written_path(self) -> str:
        """Where the log is now: `path` once published, `partial_path` before and after an incomplete close."""
        return self.path if self._published else self.partial_path

    @property
    def steps_written(self) -> int:
        """Number of control steps logged so far."""
        return self._step

    # -- internals -------------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise LogError(f"{self.path}: writer is closed")

    def _submit_io(self, fn, *args) -> None:
        """Run `fn(*args)` on the writer thread after everything submitted before it."""
        previous = self._io_future
        if previous is not None and previous.done() and previous.exception() is not None:
            raise LogError(f"{self.partial_path}: writing failed: {previous.exception()}")
        self._io_future = self._io.submit(fn, *args)

    def _wait_io(self) -> None:
        """Block until the writer thread has written everything submitted so far."""
        if self._io_future is not None:
            try:
                self._io_future.result()
            except OSError as exc:
                raise LogError(f"{self.partial_path}: writing failed: {exc}") from None

    def _write_record(self, record) -> None:
        builder = RecordBuilder()
        record.write(builder)
        self._submit_io(self._stream.write, builder.end())

    def _add_metadata(self, name: str, values: dict[str, str]) -> None:
        builder = RecordBuilder()
        Metadata(name=name, metadata=values).write(builder)
        self._metadata_count += 1
        self._submit_io(self._write_metadata, name, builder.end())

    def _write_metadata(self, name: str, data: bytes) -> None:  # writer thread
        offset = self._stream.tell()
        self._stream.write(data)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(data), name=name))

    def _finish_chunk(self, trigger_ns: int | None, flush: bool = True) -> None:
        if trigger_ns is not None:
            self._deadline_ns = trigger_ns + self._flush_period_ns
        if self._chunk:
            chunk_data = bytes(self._chunk)
            indexes = {}
            for cid, idx in self._indexes.items():
                if idx:
                    indexes[cid] = (idx.tobytes(), min(idx[0::2]), max(idx[0::2]))
                    self._message_counts[cid] += len(idx) // 2
                    del idx[:]
            start = min(v[1] for v in indexes.values())
            end = max(v[2] for v in indexes.values())
            self._start_ns = start if self._start_ns is None else min(self._start_ns, start)
            self._end_ns = max(self._end_ns, end)
            self._chunk.clear()
            # At most one chunk in flight: a killed process loses at most two flush periods.
            self._wait_io()
            self._submit_io(self._write_chunk, chunk_data, indexes, start, end, flush)
        elif flush:
            self._submit_io(self._stream.flush)

    def _write_chunk(self, chunk_data: bytes, indexes: dict, start: int, end: int, flush: bool) -> None:  # writer thread
        if self._compress is None:
            compression, data = "", chunk_data
        else:
            compression, data = self._compression, self._compress(chunk_data)
        chunk = Chunk(compression=compression, data=data, message_start_time=start,
                      message_end_time=end, uncompressed_crc=zlib.crc32(chunk_data),
                      uncompressed_size=len(chunk_data))
        builder = RecordBuilder()
        chunk.write(builder)
        chunk_record = builder.end()
        chunk_offset = self._stream.tell()
        self._stream.write(chunk_record)
        index_offset = chunk_offset + len(chunk_record)
        index_offsets: dict[int, int] = {}
        index_bytes = bytearray()
        for cid, (entries, _, _) in indexes.items():
            index_offsets[cid] = index_offset + len(index_bytes)
            # MessageIndex: channel id, byte length of the (time, offset) array, the array
            index_bytes += _RECORD_PREFIX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(entries))
            index_bytes += struct.pack("<HI", cid, len(entries)) + entries
        self._stream.write(index_bytes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_offset,
            chunk_length=len(chunk_record), message_index_offsets=index_offsets,
            message_index_length=len(index_bytes), compression=compression,
            compressed_size=len(data), uncompressed_size=len(chunk_data)))
        if flush:
            self._stream.flush()

    def _write_summary(self) -> None:
        builder = RecordBuilder()
        DataEnd(data_section_crc=0).write(builder)
        self._stream.write(builder.end())
        summary_start = self._stream.tell()
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            begin = summary.count
            for record in records:
                record.write(summary)
            if summary.count > begin:
                offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + begin,
                                             group_length=summary.count - begin))

        group(Opcode.SCHEMA, self._schemas.values())
        group(Opcode.CHANNEL, self._channels.values())
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(self._message_counts.values()),
            schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=0, metadata_count=self._metadata_count,
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_ns or 0, message_end_time=self._end_ns,
            channel_message_counts={cid: n for cid, n in self._message_counts.items() if n})])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        summary_data = summary.end()
        footer_fields = struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                    summary_offset_start)
        summary_crc = zlib.crc32(footer_fields, zlib.crc32(summary_data))
        self._stream.write(summary_data)
        footer = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=summary_crc).write(footer)
        self._stream.write(footer.end())
        self._stream.write(MCAP_MAGIC)


# ------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------

MAX_RECORD_BYTES = 256 * 1024 * 1024
"""Largest record (a chunk, compressed or not, or a summary section) the reader holds in memory.
deltasim's chunks are about 256 KiB; a file declaring more is refused, not allocated."""

_FOOTER_STRUCT = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, CRC
_FOOTER_TAIL = _FOOTER_STRUCT.size + len(MCAP_MAGIC)
_MESSAGE_FIELDS = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_FIELDS = struct.Struct("<QQQI")  # message start, end, uncompressed size, uncompressed CRC


@dataclass
class _Messages:
    """The messages kept of one channel: log times (ns) and JSON payloads, in file order."""

    times: array = field(default_factory=lambda: array("q"))
    data: list[bytes] = field(default_factory=list)


@dataclass(frozen=True)
class _Scan:
    """What a pass over an MCAP file found."""

    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    messages: dict[int, _Messages]  # only the channels asked for
    counts: dict[int, int]  # messages per channel id, every channel
    metadata: dict[str, dict[str, str]]
    truncated_at: int | None  # byte offset of the first incomplete record, None if whole
    has_footer: bool


class _LogFile:
    """An open log: the magic checked with one 8-byte read, the size known, reads bounded by it."""

    def __init__(self, path: str | os.PathLike):
        self.name = os.fspath(path)
        try:
            self.file = open(path, "rb")
        except OSError as exc:
            raise LogError(f"{self.name}: cannot read: {exc.strerror or exc}") from None
        try:
            magic = self.file.read(len(MCAP_MAGIC))
            if not magic:
                raise LogError(f"{self.name}: empty file, not an MCAP log")
            if magic != MCAP_MAGIC:
                if MCAP_MAGIC.startswith(magic):
                    raise LogError(f"{self.name}: truncated inside the MCAP magic ({len(magic)} bytes)")
                raise LogError(f"{self.name}: not an MCAP file (bad magic bytes)")
            info = os.fstat(self.file.fileno())
            if not stat.S_ISREG(info.st_mode):
                raise LogError(f"{self.name}: not a regular file (a run log is a file of known size)")
            self.size = info.st_size
        except OSError as exc:
            self.file.close()
            raise LogError(f"{self.name}: cannot read: {exc.strerror or exc}") from None
        except BaseException:
            self.file.close()
            raise

    def read_at(self, offset: int, length: int) -> bytes | None:
        """`length` bytes at `offset`, or None if the file ends first (it was cut or is shrinking)."""
        if offset < 0 or length < 0 or offset + length > self.size:
            return None
        if length > MAX_RECORD_BYTES:
            raise LogError(f"{self.name}: corrupted: a record of {length} bytes at byte {offset} "
                           f"(deltasim reads records of at most {MAX_RECORD_BYTES >> 20} MiB)")
        self.file.seek(offset)
        data = self.file.read(length)
        return data if len(data) == length else None

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> _LogFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _stream(data, offset: int = 0, end: int | None = None) -> ReadDataStream:
    return ReadDataStream(BytesIO(memoryview(data)[offset:end]))


def _corrupted(name: str, what: str, offset: int, exc: BaseException | None = None) -> LogError:
    detail = f": {type(exc).__name__}: {exc}" if exc is not None else ""
    return LogError(f"{name}: corrupted {what} at byte {offset}{detail}")


def _decompress(name: str, offset: int, compression: str, data, size: int) -> bytes:
    """A chunk's records: decompressed to exactly the `size` it declares (checked first), never more."""
    if size > MAX_RECORD_BYTES:
        raise LogError(f"{name}: corrupted: the chunk at byte {offset} declares {size} bytes uncompressed "
                       f"(deltasim reads chunks of at most {MAX_RECORD_BYTES >> 20} MiB)")
    if compression == "":
        return bytes(data)
    if compression == "zstd":
        if zstandard is None:
            raise LogError(f"{name}: zstd-compressed chunks need the zstandard package")
        declared = zstandard.frame_content_size(bytes(data[:18]))
        if declared not in (-1, size):
            raise _corrupted(name, f"chunk (its zstd frame holds {declared} bytes, the chunk says {size})", offset)
        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        if lz4_frame is None:
            raise LogError(f"{name}: lz4-compressed chunks need the lz4 package")
        decompressor = lz4_frame.LZ4FrameDecompressor()
        out = decompressor.decompress(bytes(data), max_length=size)
        if not decompressor.eof:
            raise _corrupted(name, f"chunk (more than the {size} bytes it declares)", offset)
        return out
    raise LogError(f"{name}: chunk at byte {offset} uses compression {compression!r}; deltasim reads zstd, lz4 or none")


class _Collector:
    """Gathers channels, schemas, message counts and the messages of the channels asked for."""

    def __init__(self, topics: frozenset[str] | None):
        self.topics = topics  # None: every channel's messages
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.messages: dict[int, _Messages] = {}
        self.counts: dict[int, int] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self._keep: dict[int, _Messages | None] = {}

    def channel(self, channel: Channel) -> None:
        self.channels[channel.id] = channel
        self._keep.pop(channel.id, None)

    def sink(self, channel_id: int) -> _Messages | None:
        try:
            return self._keep[channel_id]
        except KeyError:
            channel = self.channels.get(channel_id)
            wanted = self.topics is None or (channel is not None and channel.topic in self.topics)
            sink = self.messages.setdefault(channel_id, _Messages()) if wanted else None
            self._keep[channel_id] = sink
            return sink

    def chunk(self, name: str, offset: int, body: bytes) -> None:
        """Parse one Chunk record's body (at file offset `offset`): decompress, check, collect its records."""
        try:
            _, _, size, crc = _CHUNK_FIELDS.unpack_from(body, 0)
            (n,) = struct.unpack_from("<I", body, 28)
            compression = bytes(body[32:32 + n]).decode()
            (length,) = struct.unpack_from("<Q", body, 32 + n)
            start = 40 + n
            if start + length > len(body):
                raise ValueError("its records run past the end of the record")
            data = _decompress(name, offset, compression, memoryview(body)[start:start + length], size)
        except LogError:
            raise
        except Exception as exc:  # struct.error, zstd errors, bad UTF-8, ...
            raise _corrupted(name, "chunk", offset, exc) from None
        if len(data) != size:
            raise _corrupted(name, f"chunk (decompressed to {len(data)} bytes, not the {size} it declares)", offset)
        if crc and zlib.crc32(data) != crc:
            raise _corrupted(name, "chunk (CRC mismatch)", offset)
        self.records(name, offset, data)

    def records(self, name: str, offset: int, data: bytes) -> None:
        """The Message, Channel and Schema records inside a decompressed chunk."""
        pos, end, counts = 0, len(data), self.counts
        unpack_prefix, unpack_message = _RECORD_PREFIX.unpack_from, _MESSAGE_FIELDS.unpack_from
        try:
            while pos < end:
                opcode, length = unpack_prefix(data, pos)
                stop = pos + 9 + length
                if stop > end:
                    raise ValueError(f"a record of {length} bytes runs past the end of the chunk")
                if opcode == _MESSAGE_OPCODE:
                    channel_id, _, log_time, _ = unpack_message(data, pos + 9)
                    counts[channel_id] = counts.get(channel_id, 0) + 1
                    sink = self.sink(channel_id)
                    if sink is not None:
                        sink.times.append(log_time)
                        sink.data.append(data[pos + 9 + _MESSAGE_FIXED_LEN:stop])
                elif opcode == Opcode.CHANNEL:
                    self.channel(Channel.read(_stream(data, pos + 9, stop)))
                elif opcode == Opcode.SCHEMA:
                    schema = Schema.read(_stream(data, pos + 9, stop))
                    self.schemas[schema.id] = schema
                pos = stop
        except Exception as exc:
            raise _corrupted(name, "chunk", offset, exc) from None

    def result(self, truncated_at: int | None, has_footer: bool) -> _Scan:
        return _Scan(channels=self.channels, schemas=self.schemas, messages=self.messages, counts=self.counts,
                     metadata=self.metadata, truncated_at=truncated_at, has_footer=has_footer)


@dataclass(frozen=True)
class _Summary:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunk_indexes: list[ChunkIndex]
    metadata_indexes: list[MetadataIndex]


def _read_summary(log: _LogFile) -> _Summary | None:
    """The summary section through the footer, or None if the file has no usable one (cut, or written without)."""
    footer_start = log.size - _FOOTER_TAIL
    if footer_start < len(MCAP_MAGIC):
        return None
    tail = log.read_at(footer_start, _FOOTER_TAIL)
    if tail is None or tail[_FOOTER_STRUCT.size:] != MCAP_MAGIC:
        return None
    opcode, length, summary_start, _, crc = _FOOTER_STRUCT.unpack_from(tail, 0)
    if opcode != Opcode.FOOTER or length != 20 or summary_start == 0 or not len(MCAP_MAGIC) < summary_start <= footer_start:
        return None  # the record-by-record scan tells a cut from corruption
    if footer_start - summary_start > MAX_RECORD_BYTES:
        return None
    data = log.read_at(summary_start, footer_start - summary_start)
    if data is None:
        return None
    if crc and zlib.crc32(tail[:_FOOTER_STRUCT.size - 4], zlib.crc32(data)) != crc:
        raise _corrupted(log.name, "summary (CRC mismatch)", summary_start)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    statistics = None
    chunk_indexes: list[ChunkIndex] = []
    metadata_indexes: list[MetadataIndex] = []
    pos = 0
    try:
        while pos < len(data):
            opcode, length = _RECORD_PREFIX.unpack_from(data, pos)
            stop = pos + 9 + length
            if stop > len(data):
                raise ValueError(f"a record of {length} bytes runs past the end of the summary")
            body = _stream(data, pos + 9, stop)
            if opcode == Opcode.SCHEMA:
                schema = Schema.read(body)
                schemas[schema.id] = schema
            elif opcode == Opcode.CHANNEL:
                channel = Channel.read(body)
                channels[channel.id] = channel
            elif opcode == Opcode.STATISTICS:
                statistics = Statistics.read(body)
            elif opcode == Opcode.CHUNK_INDEX:
                chunk_indexes.append(ChunkIndex.read(body))
            elif opcode == Opcode.METADATA_INDEX:
                metadata_indexes.append(MetadataIndex.read(body))
            pos = stop
    except Exception as exc:
        raise _corrupted(log.name, "summary", summary_start + pos, exc) from None
    return _Summary(schemas, channels, statistics, chunk_indexes, metadata_indexes)


def _read_record(log: _LogFile, offset: int, length: int, opcode: int, what: str) -> bytes:
    """The body of the record of total `length` bytes the summary places at `offset` (checked to be one)."""
    record = log.read_at(offset, length)
    if record is None or length < 9:
        raise _corrupted(log.name, f"{what} index (points past the end of the file)", offset)
    found, body_length = _RECORD_PREFIX.unpack_from(record, 0)
    if found != opcode or body_length != length - 9:
        raise _corrupted(log.name, f"{what} index (no {what} record where it points)", offset)
    return record[9:]


def _scan_indexed(log: _LogFile, summary: _Summary, topics: frozenset[str] | None, metadata_only: str | None) -> _Scan | None:
    """Read through the summary: metadata by its index, only the chunks holding the channels asked for.

    None if the summary cannot account for every message (no statistics, or messages outside the
    indexed chunks): then the caller scans the file record by record.
    """
    if summary.statistics is None:
        return None
    collect = _Collector(topics)
    collect.schemas.update(summary.schemas)
    for channel in summary.channels.values():
        collect.channel(channel)
    for entry in summary.metadata_indexes:
        if metadata_only is not None and entry.name != metadata_only:
            continue
        body = _read_record(log, entry.offset, entry.length, Opcode.METADATA, "metadata")
        try:
            record = Metadata.read(_stream(body))
        except Exception as exc:
            raise _corrupted(log.name, "metadata record", entry.offset, exc) from None
        collect.metadata[record.name] = record.metadata
    if metadata_only is not None:
        return collect.result(None, True) if metadata_only in collect.metadata else None
    wanted = {cid for cid in summary.channels if collect.sink(cid) is not None}
    for index in sorted(summary.chunk_indexes, key=lambda i: i.chunk_start_offset):
        if not wanted & set(index.message_index_offsets):
            continue
        body = _read_record(log, index.chunk_start_offset, index.chunk_length, Opcode.CHUNK, "chunk")
        collect.chunk(log.name, index.chunk_start_offset, body)
    expected = dict(summary.statistics.channel_message_counts)
    for cid in wanted:
        if len(collect.messages[cid].data) != expected.get(cid, 0):
            return None
    # Counts of the channels not read come from the statistics (the chunks read counted theirs).
    collect.counts = {cid: expected.get(cid, 0) for cid in summary.channels}
    return collect.result(None, True)


_BODY_NEEDED = {int(op) for op in (Opcode.HEADER, Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA, Opcode.METADATA)}


def _scan_stream(log: _LogFile, topics: frozenset[str] | None, metadata_only: str | None) -> _Scan:
    """Parse the file record by record, stopping quietly at a cut and loudly at corruption.

    A record whose declared length runs past the end of the file is a cut (a killed writer):
    everything before it is kept, and nothing of its declared size is allocated. A record that is
    whole but does not parse (bad CRC, bad compressed data, unknown opcode in the reserved range)
    is corruption: LogError. With `metadata_only`, stops at the metadata record of that name.
    """
    name, size, f = log.name, log.size, log.file
    collect = _Collector(topics)
    pos = len(MCAP_MAGIC)
    truncated_at: int | None = None
    has_footer = False
    seen_header = False
    f.seek(pos)
    while pos < size:
        prefix = f.read(9) if pos + 9 <= size else b""
        if len(prefix) < 9:
            truncated_at = pos
            break
        opcode, length = _RECORD_PREFIX.unpack(prefix)
        end = pos + 9 + length
        if end > size:
            truncated_at = pos
            break
        if not seen_header and opcode != Opcode.HEADER:
            raise LogError(f"{name}: corrupted: first record is opcode {opcode:#x}, not a header")
        if opcode < 0x80 and opcode not in _KNOWN_OPCODES:
            raise LogError(f"{name}: corrupted: unknown record opcode {opcode:#x} at byte {pos}")
        if opcode not in _BODY_NEEDED:
            if opcode == Opcode.FOOTER:
                has_footer = True
                f.seek(end)
                if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                    truncated_at = end
                break
            f.seek(end)  # indexes, attachments, statistics, data end: nothing needed
            pos = end
            continue
        if length > MAX_RECORD_BYTES:
            raise LogError(f"{name}: corrupted: a record of {length} bytes at byte {pos} "
                           f"(deltasim reads records of at most {MAX_RECORD_BYTES >> 20} MiB)")
        body = f.read(length)
        if len(body) < length:  # the file shrank under us
            truncated_at = pos
            break
        try:
            if opcode == Opcode.HEADER:
                Header.read(_stream(body))
                seen_header = True
            elif opcode == Opcode.CHUNK:
                collect.chunk(name, pos, body)
            elif opcode == Opcode.MESSAGE:
                channel_id, _, log_time, _ = _MESSAGE_FIELDS.unpack_from(body, 0)
                collect.counts[channel_id] = collect.counts.get(channel_id, 0) + 1
                sink = collect.sink(channel_id)
                if sink is not None:
                    sink.times.append(log_time)
                    sink.data.append(body[_MESSAGE_FIXED_LEN:])
            elif opcode == Opcode.CHANNEL:
                collect.channel(Channel.read(_stream(body)))
            elif opcode == Opcode.SCHEMA:
                schema = Schema.read(_stream(body))
                collect.schemas[schema.id] = schema
            elif opcode == Opcode.METADATA:
                record = Metadata.read(_stream(body))
                collect.metadata[record.name] = record.metadata
                if record.name == metadata_only:
                    return collect.result(None, False)
        except LogError:
            raise
        except Exception as exc:  # struct.error, EndOfFile, bad UTF-8, ...
            raise LogError(f"{name}: corrupted record (opcode {opcode:#x}) at byte {pos}: "
                           f"{type(exc).__name__}: {exc}") from None
        pos = end
    else:
        truncated_at = pos if not has_footer else None
    if not seen_header:
        raise LogError(f"{name}: no MCAP header: file ends after {size} bytes")
    return collect.result(truncated_at, has_footer)


def _scan(path: str | os.PathLike, topics: Iterable[str] | None = None, metadata_only: str | None = None) -> _Scan:
    """Read a log: channels, message counts, metadata, and the messages of `topics` (None: all; empty: none).

    Uses the summary and the chunk index when the file has them, else (a cut log) scans it
    record by record.
    """
    wanted = None if topics is None else frozenset(topics)
    with _LogFile(path) as log:
        summary = _read_summary(log)
        if summary is not None:
            scan = _scan_indexed(log, summary, wanted, metadata_only)
            if scan is not None:
                return scan
        return _scan_stream(log, wanted, metadata_only)


def list_channels(path: str | os.PathLike) -> dict[str, tuple[str, int]]:
    """Map each topic of a log to (schema name, message count), for an ``--info`` view.

    Works on truncated logs (counts what the file holds). A whole log is answered from its
    summary without reading the messages.
    """
    scan = _scan(path, topics=())
    return _channel_info(scan)


def _channel_info(scan: _Scan) -> dict[str, tuple[str, int]]:
    out = {}
    for cid, channel in sorted(scan.channels.items()):
        schema = scan.schemas.get(channel.schema_id)
        out[channel.topic] = (schema.name if schema else "", scan.counts.get(cid, 0))
    return out


def read_metadata(path: str | os.PathLike) -> dict:
    """The run's description (the ``deltasim`` metadata record, else the first `/metadata` message), read without the steps.

    Raises
    ------
    LogError
        If the file is not a readable log or holds no run description.
    """
    name = os.fspath(path)
    scan = _scan(path, topics=(), metadata_only=METADATA_NAME)
    if METADATA_NAME in scan.metadata:
        return _decode_metadata_record(scan.metadata[METADATA_NAME])
    scan = _scan(path, topics=(METADATA_TOPIC,))
    for cid, channel in scan.channels.items():
        if channel.topic == METADATA_TOPIC and scan.messages.get(cid) and scan.messages[cid].data:
            return _decode_payloads(name, METADATA_TOPIC, scan.messages[cid].data[:1])[0]
    raise LogError(f"{name}: holds no run description (no '{METADATA_NAME}' metadata record, no {METADATA_TOPIC} message)")


def _decode_payloads(name: str, topic: str, payloads: list[bytes]) -> list[dict]:
    try:
        decoded = orjson.loads(b"[" + b",".join(payloads) + b"]")
    except orjson.JSONDecodeError as exc:
        raise LogError(f"{name}: {topic} holds a message that is not valid JSON: {exc}") from None
    return decoded


def read_channel(path: str | os.PathLike, topic: str) -> tuple[np.ndarray, list[dict]]:
    """Times (s) and decoded JSON payloads of every message on `topic`, in file order."""
    name = os.fspath(path)
    scan = _scan(path, topics=(topic,))
    ids = [cid for cid, ch in scan.channels.items() if ch.topic == topic]
    if not ids:
        raise LogError(f"{name}: no channel {topic!r} (has: {', '.join(sorted(ch.topic for ch in scan.channels.values()))})")
    msgs = scan.messages.get(ids[0]) or _Messages()
    times = np.frombuffer(msgs.times, dtype=np.int64) / _NS_PER_S if len(msgs.times) else np.zeros(0)
    return times, _decode_payloads(name, topic, msgs.data)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


@dataclass(frozen=True, eq=False)
class RunLog:
    """One run read back from its MCAP log: metadata, status, and the per-step record.

    The per-step arrays are a `deltasim.record.StepRecord` (`record`), one row per logged control
    step, aligned on `time_s`; every field of `deltasim.record.FIELDS` is also an attribute
    (``run.alpha_rad``). Arrays are read-only. A value that was non-finite when written (JSON
    null) reads back as NaN.

    `complete` is True only if the writer closed the log with complete=True and the file is
    whole; `reason` says why not otherwise.
    """

    path: str
    metadata: dict
    complete: bool
    reason: str
    end_time_s: float | None
    record: StepRecord
    channels: dict = field(default_factory=dict)  # topic -> (schema name, message count)

    def __getattr__(self, name: str) -> np.ndarray:
        # Called only for names that are not dataclass fields: the record's arrays.
        if name == "record":  # not yet set (e.g. during unpickling)
            raise AttributeError(name)
        return getattr(self.record, name)

    def __len__(self) -> int:
        return len(self.record)


def read_run(path: str | os.PathLike) -> RunLog:
    """Read a run log written by `RunLogWriter`, whole or cut short.

    Raises
    ------
    LogError
        If the file is not an MCAP file, is corrupted after its header, or lacks one of the
        `/reference`, `/state`, `/control` channels.
    """
    name = os.fspath(path)
    scan = _scan(path, topics=(*_REQUIRED_TOPICS, METADATA_TOPIC))  # /tf, /scene are counted, not kept
    by_topic = {ch.topic: cid for cid, ch in sorted(scan.channels.items(), reverse=True)}
    missing = [t for t in _REQUIRED_TOPICS if t not in by_topic]
    if missing:
        raise LogError(f"{name}: missing required channel{'s' if len(missing) > 1 else ''} "
                       f"{', '.join(missing)}")
    for topic in _REQUIRED_TOPICS:
        encoding = scan.channels[by_topic[topic]].message_encoding
        if encoding != "json":
            raise LogError(f"{name}: channel {topic} has message encoding {encoding!r}, expected 'json'")

    times: dict[str, np.ndarray] = {}
    payloads: dict[str, list[dict]] = {}
    for topic in _REQUIRED_TOPICS:
        msgs = scan.messages.get(by_topic[topic]) or _Messages()
        times[topic] = np.array(msgs.times, dtype=np.int64)
        payloads[topic] = _decode_payloads(name, topic, msgs.data)

    base = times[STATE_TOPIC]
    if all(np.array_equal(times[t], base) for t in _REQUIRED_TOPICS):
        rows: dict[str, slice | list[int]] = {t: slice(None) for t in _REQUIRED_TOPICS}
    else:
        # Steps are written as three consecutive messages so this only happens with a log
        # from another writer: keep the time stamps all three channels have.
        base = times[_REQUIRED_TOPICS[0]]
        for t in _REQUIRED_TOPICS[1:]:
            base = np.intersect1d(base, times[t])
        rows = {}
        for t in _REQUIRED_TOPICS:
            _, first = np.unique(times[t], return_index=True)
            lookup = dict(zip(times[t][first].tolist(), first.tolist()))
            rows[t] = [lookup[v] for v in base.tolist()]

    arrays: dict[str, np.ndarray] = {TIME_FIELD: _frozen(base.astype(float) / _NS_PER_S)}
    for f in FIELDS:
        topic = f.topic
        chosen = rows[topic]
        selected = payloads[topic] if isinstance(chosen, slice) else [payloads[topic][i] for i in chosen]
        if not f.required and selected and isinstance(selected[0], dict) and f.key not in selected[0]:
            arrays[f.name] = _frozen(np.full((len(selected), *f.shape), np.nan))  # a log from before the field
            continue
        try:
            values = [p[f.key] for p in selected]
        except (KeyError, TypeError):
            raise LogError(f"{name}: a {topic} message lacks the field {f.key!r}") from None
        try:
            arr = np.array(values, dtype=float).reshape((len(values), *f.shape))
        except (ValueError, TypeError):
            raise LogError(f"{name}: {topic}.{f.key} does not have shape {f.shape} in every message") from None
        arrays[f.name] = _frozen(arr)

    metadata: dict = {}
    if METADATA_NAME in scan.metadata:
        metadata = _decode_metadata_record(scan.metadata[METADATA_NAME])
    elif METADATA_TOPIC in by_topic and (described := scan.messages.get(by_topic[METADATA_TOPIC])) and described.data:
        metadata = _decode_payloads(name, METADATA_TOPIC, described.data[:1])[0]

    status = _decode_metadata_record(scan.metadata.get(STATUS_NAME, {}))
    end_time_s = status.get("end_time_s")
    if STATUS_NAME not in scan.metadata:
        complete = False
        reason = "no status record: the writer never closed the log (killed or crashed)"
    else:
        complete = bool(status.get("complete", False))
        reason = str(status.get("reason", ""))
    if scan.truncated_at is not None:
        complete = False
        cut = f"file truncated at byte {scan.truncated_at}"
        reason = f"{reason}; {cut}" if reason else cut

    channel_info = _channel_info(scan)
    return RunLog(
        path=name,
        metadata=metadata,
        complete=complete,
        reason=reason,
        end_time_s=None if end_time_s is None else float(end_time_s),
        record=StepRecord(arrays),
        channels=channel_info,
    )
