"""Writing a run log: `RunLogWriter`, called once per control step by the closed loop.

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
"""

from __future__ import annotations

import os
import struct
import zlib
from array import array
from collections.abc import Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version
from itertools import starmap
from typing import Any

import numpy as np
import orjson
from mcap.data_stream import RecordBuilder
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

from deltasim.errors import LogError, OutputError
from deltasim.logs.format import (
    CHANNEL_SCHEMAS,
    COMPRESSIONS,
    EVENTS_TOPIC,
    MESSAGE_FIXED_LEN,
    MESSAGE_OPCODE,
    METADATA_NAME,
    METADATA_TOPIC,
    NS_PER_S,
    RECORD_PREFIX,
    STATUS_NAME,
    dumps_json,
    encode_metadata_record,
    lz4_frame,
    zstandard,
)
from deltasim.outputs import (
    MCAP_MAGIC,  # the first bytes of an MCAP file
    partial_path,
    remove_quietly,
)
from deltasim.record import (
    FIELDS,
    FIELDS_BY_TOPIC,
    TIME_FIELD,
    Field,
)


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


def _is_empty(path: str | os.PathLike) -> bool:
    """True for an empty regular file (not through a link)."""
    import stat

    try:
        info = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISREG(info.st_mode) and info.st_size == 0


@lru_cache(maxsize=1)
def _library_identifier() -> str:
    try:
        return f"deltasim/{version('deltasim')} mcap-python/{version('mcap')}"
    except PackageNotFoundError:  # an uninstalled checkout
        return "deltasim"


def _open_for_writing(path: str):
    """The partial log opened for writing, truncated; never through a symbolic link, never a FIFO or
    device (`LogError` then, before the first byte)."""
    import errno
    import stat

    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise OutputError(f"{path} is a symbolic link; deltasim never writes a log through a link: remove it") from None
        raise  # as open() would: the caller names the file (`deltasim.errors.user_file`)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise OutputError(f"{path} exists and is not a regular file; remove it or use another --out")
        os.set_blocking(fd, True)
        os.ftruncate(fd, 0)
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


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
        if compression not in COMPRESSIONS:
            raise LogError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if compression == "zstd" and zstandard is None:
            raise LogError("compression 'zstd' needs the zstandard package; use 'lz4' or 'none'")
        if compression == "lz4" and lz4_frame is None:
            raise LogError("compression 'lz4' needs the lz4 package; use 'zstd' or 'none'")
        try:
            metadata_json = dumps_json(dict(metadata))
            metadata_record = encode_metadata_record(metadata)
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
        self._flush_period_ns = int(round(flush_period_s * NS_PER_S))
        self._deadline_ns = self._flush_period_ns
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

        opened = False
        try:
            self._stream = _open_for_writing(self.partial_path)
            opened = True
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
            if opened:
                try:
                    self._stream.close()
                except OSError:
                    pass
            # ours, or emptied by an open that Ctrl-C interrupted before `opened` was set
            if opened or _is_empty(self.partial_path):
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
                        data=dumps_json(dict(json_schema)))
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
        data = payload if isinstance(payload, (bytes, bytearray)) else dumps_json(payload)
        t = int(time_s * NS_PER_S + 0.5)
        chunk = self._chunk
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = array("Q")
        index.append(t)
        index.append(len(chunk))
        chunk += _MESSAGE_HEADER.pack(Opcode.MESSAGE, MESSAGE_FIXED_LEN + len(data),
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
            t = int(ts * NS_PER_S + 0.5)
            for (channel_id, index), messages in zip(channels, payloads):
                data = messages[i]
                index.append(t)
                index.append(len(chunk))
                chunk += pack(MESSAGE_OPCODE, MESSAGE_FIXED_LEN + len(data), channel_id, seq, t, t) + data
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
            self._add_metadata(STATUS_NAME, encode_metadata_record(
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
            index_bytes += RECORD_PREFIX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(entries))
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
