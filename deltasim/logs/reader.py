"""Reading a run log: `read_run`, `read_metadata`, `read_channel`, `list_channels`.

Reading streams the file and never holds more of it than one record: the 8 magic bytes first,
then the summary and the chunk index when the file has them (footer -> summary offset), else
record by record, keeping everything before a cut. Every length is checked against the file's
size (and chunks against `MAX_RECORD_BYTES`) before anything is allocated.
"""

from __future__ import annotations

import os
import stat
import struct
import zlib
from array import array
from collections.abc import Iterable
from dataclasses import dataclass, field
from io import BytesIO

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from deltasim.errors import LogError
from deltasim.logs.format import (
    KNOWN_OPCODES,
    MESSAGE_FIXED_LEN,
    MESSAGE_OPCODE,
    METADATA_NAME,
    METADATA_TOPIC,
    NS_PER_S,
    RECORD_PREFIX,
    REQUIRED_TOPICS,
    STATUS_NAME,
    decode_metadata_record,
    lz4_frame,
    zstandard,
)
from deltasim.outputs import MCAP_MAGIC  # the first bytes of an MCAP file
from deltasim.record import (
    FIELDS,
    STATE_TOPIC,
    TIME_FIELD,
    Field,
    StepRecord,
)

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
            # O_NONBLOCK: a FIFO without a writer must not block the open (it is refused below)
            fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
        except OSError as exc:
            raise LogError(f"{self.name}: cannot read: {exc.strerror or exc}") from None
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                raise LogError(f"{self.name}: not a regular file (a FIFO, device or folder); a run log is a file of known size")
            os.set_blocking(fd, True)
            self.file = open(fd, "rb")
        except BaseException:
            os.close(fd)
            raise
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

    def __init__(self, topics: frozenset[str] | None, consumer: _Consumer | None = None):
        self.topics = topics  # None: every channel's messages
        self.consumer = consumer  # takes (and clears) the messages kept after every chunk: memory stays one chunk's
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
        self.drain()

    def drain(self) -> None:
        """Hand the messages kept so far to the consumer, if there is one (they are then cleared)."""
        if self.consumer is not None:
            self.consumer.take(self)

    def records(self, name: str, offset: int, data: bytes) -> None:
        """The Message, Channel and Schema records inside a decompressed chunk."""
        pos, end, counts = 0, len(data), self.counts
        unpack_prefix, unpack_message = RECORD_PREFIX.unpack_from, _MESSAGE_FIELDS.unpack_from
        try:
            while pos < end:
                opcode, length = unpack_prefix(data, pos)
                stop = pos + 9 + length
                if stop > end:
                    raise ValueError(f"a record of {length} bytes runs past the end of the chunk")
                if opcode == MESSAGE_OPCODE:
                    channel_id, _, log_time, _ = unpack_message(data, pos + 9)
                    counts[channel_id] = counts.get(channel_id, 0) + 1
                    sink = self.sink(channel_id)
                    if sink is not None:
                        sink.times.append(log_time)
                        sink.data.append(data[pos + 9 + MESSAGE_FIXED_LEN:stop])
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
            opcode, length = RECORD_PREFIX.unpack_from(data, pos)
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
    found, body_length = RECORD_PREFIX.unpack_from(record, 0)
    if found != opcode or body_length != length - 9:
        raise _corrupted(log.name, f"{what} index (no {what} record where it points)", offset)
    return record[9:]


def _scan_indexed(log: _LogFile, summary: _Summary, topics: frozenset[str] | None, metadata_only: str | None,
                  consumer: _Consumer | None = None) -> _Scan | None:
    """Read through the summary: metadata by its index, only the chunks holding the channels asked for.

    None if the summary cannot account for every message (no statistics, or messages outside the
    indexed chunks): then the caller scans the file record by record.
    """
    if summary.statistics is None:
        return None
    collect = _Collector(topics, consumer)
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
        if collect.counts.get(cid, 0) != expected.get(cid, 0):
            return None
    # Counts of the channels not read come from the statistics (the chunks read counted theirs).
    collect.counts = {cid: expected.get(cid, 0) for cid in summary.channels}
    return collect.result(None, True)


_BODY_NEEDED = {int(op) for op in (Opcode.HEADER, Opcode.CHUNK, Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA, Opcode.METADATA)}


def _scan_stream(log: _LogFile, topics: frozenset[str] | None, metadata_only: str | None,
                 consumer: _Consumer | None = None) -> _Scan:
    """Parse the file record by record, stopping quietly at a cut and loudly at corruption.

    A record whose declared length runs past the end of the file is a cut (a killed writer):
    everything before it is kept, and nothing of its declared size is allocated. A record that is
    whole but does not parse (bad CRC, bad compressed data, unknown opcode in the reserved range)
    is corruption: LogError. With `metadata_only`, stops at the metadata record of that name.
    """
    name, size, f = log.name, log.size, log.file
    collect = _Collector(topics, consumer)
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
        opcode, length = RECORD_PREFIX.unpack(prefix)
        end = pos + 9 + length
        if end > size:
            truncated_at = pos
            break
        if not seen_header and opcode != Opcode.HEADER:
            raise LogError(f"{name}: corrupted: first record is opcode {opcode:#x}, not a header")
        if opcode < 0x80 and opcode not in KNOWN_OPCODES:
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
                    sink.data.append(body[MESSAGE_FIXED_LEN:])
                    if len(sink.times) >= _DRAIN_MESSAGES:  # messages outside chunks (another writer): in batches too
                        collect.drain()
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
    collect.drain()
    return collect.result(truncated_at, has_footer)


def _scan(path: str | os.PathLike, topics: Iterable[str] | None = None, metadata_only: str | None = None,
          consumer: _Consumer | None = None) -> _Scan:
    """Read a log: channels, message counts, metadata, and the messages of `topics` (None: all; empty: none).

    Uses the summary and the chunk index when the file has them, else (a cut log) scans it
    record by record. With a `consumer`, the messages kept are handed to it after every chunk
    (and cleared), so memory holds one chunk's messages whatever the log's length.
    """
    wanted = None if topics is None else frozenset(topics)
    with _LogFile(path) as log:
        summary = _read_summary(log)
        if summary is not None:
            scan = _scan_indexed(log, summary, wanted, metadata_only, consumer)
            if scan is not None:
                return scan
            if consumer is not None:  # the index did not account for every message: read it all again
                consumer.restart()
        return _scan_stream(log, wanted, metadata_only, consumer)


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
        return decode_metadata_record(scan.metadata[METADATA_NAME])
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
    times = np.frombuffer(msgs.times, dtype=np.int64) / NS_PER_S if len(msgs.times) else np.zeros(0)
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
    scan = _scan(path, topics=(*REQUIRED_TOPICS, METADATA_TOPIC))  # /tf, /scene are counted, not kept
    by_topic = {ch.topic: cid for cid, ch in sorted(scan.channels.items(), reverse=True)}
    missing = [t for t in REQUIRED_TOPICS if t not in by_topic]
    if missing:
        raise LogError(f"{name}: missing required channel{'s' if len(missing) > 1 else ''} "
                       f"{', '.join(missing)}")
    for topic in REQUIRED_TOPICS:
        encoding = scan.channels[by_topic[topic]].message_encoding
        if encoding != "json":
            raise LogError(f"{name}: channel {topic} has message encoding {encoding!r}, expected 'json'")

    times: dict[str, np.ndarray] = {}
    payloads: dict[str, list[dict]] = {}
    for topic in REQUIRED_TOPICS:
        msgs = scan.messages.get(by_topic[topic]) or _Messages()
        times[topic] = np.array(msgs.times, dtype=np.int64)
        payloads[topic] = _decode_payloads(name, topic, msgs.data)

    base = times[STATE_TOPIC]
    if all(np.array_equal(times[t], base) for t in REQUIRED_TOPICS):
        rows: dict[str, slice | list[int]] = {t: slice(None) for t in REQUIRED_TOPICS}
    else:
        # Steps are written as three consecutive messages so this only happens with a log
        # from another writer: keep the time stamps all three channels have.
        base = times[REQUIRED_TOPICS[0]]
        for t in REQUIRED_TOPICS[1:]:
            base = np.intersect1d(base, times[t])
        rows = {}
        for t in REQUIRED_TOPICS:
            _, first = np.unique(times[t], return_index=True)
            lookup = dict(zip(times[t][first].tolist(), first.tolist()))
            rows[t] = [lookup[v] for v in base.tolist()]

    arrays: dict[str, np.ndarray] = {TIME_FIELD: _frozen(base.astype(float) / NS_PER_S)}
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
        metadata = decode_metadata_record(scan.metadata[METADATA_NAME])
    elif METADATA_TOPIC in by_topic and (described := scan.messages.get(by_topic[METADATA_TOPIC])) and described.data:
        metadata = _decode_payloads(name, METADATA_TOPIC, described.data[:1])[0]

    complete, reason, end_time_s = _status_of(scan)
    channel_info = _channel_info(scan)
    return RunLog(
        path=name,
        metadata=metadata,
        complete=complete,
        reason=reason,
        end_time_s=end_time_s,
        record=StepRecord(arrays),
        channels=channel_info,
    )


# -- streaming: a log of any length in the memory of one chunk ---------------------------------------
_DRAIN_MESSAGES = 30_000
"""Messages written outside chunks are handed on in batches of this many."""


class _Consumer:
    """Takes the kept messages after every chunk (`_Collector.drain`); `restart` forgets all it took."""

    def take(self, collect: _Collector) -> None:
        raise NotImplementedError

    def restart(self) -> None:
        raise NotImplementedError


@dataclass(frozen=True)
class LogSummary:
    """What a log says about itself without its steps: for ``replay --info``.

    `steps` counts the /state messages (one per logged control step); `first_time_s` and
    `last_time_s` are the first and last of their times (None for a log without a step).
    """

    path: str
    metadata: dict
    complete: bool
    reason: str
    end_time_s: float | None
    channels: dict
    steps: int
    first_time_s: float | None
    last_time_s: float | None

    def __len__(self) -> int:
        return self.steps


def _status_of(scan: _Scan) -> tuple[bool, str, float | None]:
    """(complete, reason, end time) from the status record and how the scan ended."""
    status = decode_metadata_record(scan.metadata.get(STATUS_NAME, {}))
    end_time_s = status.get("end_time_s")
    if STATUS_NAME not in scan.metadata:
        complete = False
        reason = "no status record: the writer never closed the log (killed, crashed, or its disk filled up)"
    else:
        complete = bool(status.get("complete", False))
        reason = str(status.get("reason", ""))
    if scan.truncated_at is not None:
        complete = False
        cut = f"file truncated at byte {scan.truncated_at}"
        reason = f"{reason}; {cut}" if reason else cut
    return complete, reason, None if end_time_s is None else float(end_time_s)


def _metadata_of(name: str, scan: _Scan, first_description: bytes | None) -> dict:
    if METADATA_NAME in scan.metadata:
        return decode_metadata_record(scan.metadata[METADATA_NAME])
    if first_description is not None:
        return _decode_payloads(name, METADATA_TOPIC, [first_description])[0]
    return {}


class _Span(_Consumer):
    """Keeps the first /metadata message and the first and last /state times, nothing else."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        self.first: int | None = None
        self.last: int | None = None
        self.description: bytes | None = None

    def note(self, collect: _Collector) -> None:
        """Read the span from the messages kept (without clearing them)."""
        for cid, messages in collect.messages.items():
            channel = collect.channels.get(cid)
            if channel is not None and messages.times:
                if channel.topic == STATE_TOPIC:
                    self.first = messages.times[0] if self.first is None else self.first
                    self.last = messages.times[-1]
                elif channel.topic == METADATA_TOPIC and self.description is None:
                    self.description = bytes(messages.data[0])

    def take(self, collect: _Collector) -> None:
        self.note(collect)
        for messages in collect.messages.values():
            del messages.times[:]
            messages.data.clear()

    def summary(self, name: str, scan: _Scan, steps: int) -> LogSummary:
        complete, reason, end_time_s = _status_of(scan)
        return LogSummary(path=name, metadata=_metadata_of(name, scan, self.description), complete=complete, reason=reason,
                          end_time_s=end_time_s, channels=_channel_info(scan), steps=steps,
                          first_time_s=None if self.first is None else self.first / NS_PER_S,
                          last_time_s=None if self.last is None else self.last / NS_PER_S)


def _message_index_times(log: _LogFile, offset: int) -> array | None:
    """The log times of a MessageIndex record at `offset` (None if there is none there)."""
    prefix = log.read_at(offset, 9)
    if prefix is None:
        return None
    opcode, length = RECORD_PREFIX.unpack(prefix)
    if opcode != Opcode.MESSAGE_INDEX or length < 6:
        return None
    body = log.read_at(offset + 9, length)
    if body is None:
        return None
    _, size = struct.unpack_from("<HI", body, 0)
    entries = array("Q")
    entries.frombytes(bytes(body[6:6 + size]))
    return entries[0::2]


def _indexed_summary(log: _LogFile, summary: _Summary) -> LogSummary | None:
    """A whole log's `LogSummary` from its summary section, metadata records and two message
    indexes (the first and last chunk of /state): no chunk is decompressed. None if the summary
    cannot say (then the log is scanned)."""
    if summary.statistics is None:
        return None
    state = [cid for cid, ch in summary.channels.items() if ch.topic == STATE_TOPIC]
    metadata: dict[str, dict[str, str]] = {}
    for entry in summary.metadata_indexes:
        body = _read_record(log, entry.offset, entry.length, Opcode.METADATA, "metadata")
        try:
            record = Metadata.read(_stream(body))
        except Exception as exc:
            raise _corrupted(log.name, "metadata record", entry.offset, exc) from None
        metadata[record.name] = record.metadata
    if METADATA_NAME not in metadata or STATUS_NAME not in metadata:
        return None
    counts = dict(summary.statistics.channel_message_counts)
    steps = sum(counts.get(cid, 0) for cid in state)
    first = last = None
    if steps:
        holding = [i for i in summary.chunk_indexes if set(state) & set(i.message_index_offsets)]
        if not holding:
            return None
        earliest = min(holding, key=lambda i: i.message_start_time)
        latest = max(holding, key=lambda i: i.message_end_time)
        times_first = [_message_index_times(log, earliest.message_index_offsets[c]) for c in state if c in earliest.message_index_offsets]
        times_last = [_message_index_times(log, latest.message_index_offsets[c]) for c in state if c in latest.message_index_offsets]
        if any(t is None or not len(t) for t in (*times_first, *times_last)):
            return None
        first = min(int(min(t)) for t in times_first if t is not None)
        last = max(int(max(t)) for t in times_last if t is not None)
    scan = _Scan(channels=summary.channels, schemas=summary.schemas, messages={}, counts={c: counts.get(c, 0) for c in summary.channels},
                 metadata=metadata, truncated_at=None, has_footer=True)
    complete, reason, end_time_s = _status_of(scan)
    return LogSummary(path=log.name, metadata=decode_metadata_record(metadata[METADATA_NAME]), complete=complete, reason=reason,
                      end_time_s=end_time_s, channels=_channel_info(scan), steps=steps,
                      first_time_s=None if first is None else first / NS_PER_S, last_time_s=None if last is None else last / NS_PER_S)


def read_log_summary(path: str | os.PathLike) -> LogSummary:
    """What `replay --info` shows of a log, reading only its summary, metadata and index when it is
    whole; a cut log is scanned once, chunk by chunk, in the memory of one chunk.

    Raises
    ------
    LogError
        If the file is not an MCAP file or is corrupted after its header.
    """
    name = os.fspath(path)
    with _LogFile(path) as log:
        summary = _read_summary(log)
        if summary is not None:
            found = _indexed_summary(log, summary)
            if found is not None:
                _check_step_channels(name, summary.channels)
                return found
    span = _Span()
    scan = _scan(path, topics=(STATE_TOPIC, METADATA_TOPIC), consumer=span)
    _check_step_channels(name, scan.channels)
    steps = sum(n for cid, n in scan.counts.items() if cid in scan.channels and scan.channels[cid].topic == STATE_TOPIC)
    return span.summary(name, scan, steps)


def _check_step_channels(name: str, channels: dict[int, Channel]) -> None:
    """`LogError` (as `read_run`'s) unless the log has the per-step channels, in JSON."""
    by_topic = {ch.topic: ch for ch in channels.values()}
    missing = [t for t in REQUIRED_TOPICS if t not in by_topic]
    if missing:
        raise LogError(f"{name}: missing required channel{'s' if len(missing) > 1 else ''} {', '.join(missing)}")
    for topic in REQUIRED_TOPICS:
        if by_topic[topic].message_encoding != "json":
            raise LogError(f"{name}: channel {topic} has message encoding {by_topic[topic].message_encoding!r}, expected 'json'")


class _Steps(_Span):
    """Turns the messages of the per-step channels into blocks of aligned steps for `fold`.

    Steps are the time stamps all three per-step channels have (as `read_run` keeps them); a
    channel's messages wait until the others have caught up. `fold` gets ``{"time_s": (m,),
    field name: (m, *shape)}`` for the `fields` asked for.
    """

    def __init__(self, name: str, fields: tuple[Field, ...], fold) -> None:
        self.name, self.fields, self.fold = name, fields, fold
        self.topics = tuple(REQUIRED_TOPICS)
        self.steps = 0
        self.restart()

    def restart(self) -> None:
        if self.steps:  # the scan starts over: so does the fold
            self.fold(None)
        super().restart()
        self.pending: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
        self.steps = 0

    def take(self, collect: _Collector) -> None:
        self.note(collect)
        decoded: dict[str, tuple[np.ndarray, dict[str, np.ndarray]]] = {}
        for cid, messages in collect.messages.items():
            channel = collect.channels.get(cid)
            if channel is None or channel.topic not in self.topics or not messages.times:
                continue
            if channel.message_encoding != "json":
                raise LogError(f"{self.name}: channel {channel.topic} has message encoding {channel.message_encoding!r}, expected 'json'")
            times = np.array(messages.times, dtype=np.int64)
            payloads = _decode_payloads(self.name, channel.topic, messages.data)
            del messages.times[:]
            messages.data.clear()
            decoded[channel.topic] = (times, self._columns(channel.topic, payloads))
        for topic, (times, columns) in decoded.items():
            if topic in self.pending:
                old_times, old_columns = self.pending[topic]
                times = np.concatenate([old_times, times])
                columns = {k: np.concatenate([old_columns[k], v]) for k, v in columns.items()}
            self.pending[topic] = (times, columns)
        self._emit()

    def _columns(self, topic: str, payloads: list) -> dict[str, np.ndarray]:
        columns = {}
        for f in self.fields:
            if f.topic != topic:
                continue
            if not f.required and payloads and isinstance(payloads[0], dict) and f.key not in payloads[0]:
                columns[f.name] = np.full((len(payloads), *f.shape), np.nan)  # a log from before the field
                continue
            try:
                values = [p[f.key] for p in payloads]
            except (KeyError, TypeError):
                raise LogError(f"{self.name}: a {topic} message lacks the field {f.key!r}") from None
            try:
                columns[f.name] = np.array(values, dtype=float).reshape((len(values), *f.shape))
            except (ValueError, TypeError):
                raise LogError(f"{self.name}: {topic}.{f.key} does not have shape {f.shape} in every message") from None
        return columns

    def _emit(self) -> None:
        if any(t not in self.pending for t in self.topics):
            return
        heads = [self.pending[t][0] for t in self.topics]
        n = min(len(h) for h in heads)
        if all(np.array_equal(h[:n], heads[0][:n]) for h in heads):  # deltasim's logs: the three channels in step
            take = {t: np.arange(n) for t in self.topics}
            kept = {t: n for t in self.topics}
        else:  # another writer: the time stamps all three have, up to the last all have reached
            horizon = min(int(h[-1]) for h in heads)
            common = heads[0][heads[0] <= horizon]
            for h in heads[1:]:
                common = np.intersect1d(common, h[h <= horizon])
            take = {}
            kept = {}
            for t, h in zip(self.topics, heads):
                _, first = np.unique(h, return_index=True)
                lookup = dict(zip(h[first].tolist(), first.tolist()))
                take[t] = np.array([lookup[v] for v in common.tolist()], dtype=int)
                kept[t] = int(np.searchsorted(h, horizon, side="right"))
        if not len(take[self.topics[0]]):
            return
        block: dict[str, np.ndarray] = {TIME_FIELD: heads[0][take[self.topics[0]]].astype(float) / NS_PER_S}
        for t in self.topics:
            for key, column in self.pending[t][1].items():
                block[key] = column[take[t]]
        for t in self.topics:
            times, columns = self.pending[t]
            self.pending[t] = (times[kept[t]:], {k: v[kept[t]:] for k, v in columns.items()})
        self.steps += len(block[TIME_FIELD])
        self.fold(block)


class _InTimeOrder(_Consumer):
    """Hands each chunk's messages of `topics` to `handle`, sorted by log time (ties in `topics`' order)."""

    def __init__(self, name: str, topics: tuple[str, ...], handle) -> None:
        self.name, self.rank, self.handle = name, {topic: i for i, topic in enumerate(topics)}, handle
        self.started = False

    def restart(self) -> None:
        if self.started:  # the index did not account for every message, after some were handed on
            raise LogError(f"{self.name}: its index does not account for every message; cannot stream it in time order")

    def take(self, collect: _Collector) -> None:
        batch = []
        for cid, messages in collect.messages.items():
            channel = collect.channels.get(cid)
            if channel is not None and channel.topic in self.rank and messages.times:
                rank = self.rank[channel.topic]
                batch += [(t, rank, channel.topic, data) for t, data in zip(messages.times, messages.data)]
            del messages.times[:]
            messages.data.clear()
        batch.sort(key=lambda m: (m[0], m[1]))
        self.started = self.started or bool(batch)
        for t, _, topic, data in batch:
            self.handle(topic, t, data)


def for_each_message(path: str | os.PathLike, topics: Iterable[str], handle) -> None:
    """Call ``handle(topic, log_time_ns, payload)`` for the messages of `topics`, a chunk at a time
    (memory independent of the log's length), each chunk's in log-time order; a log cut short (never
    closed: killed, its disk full) gives the messages it holds.

    Raises
    ------
    LogError
        As `read_run`.
    """
    wanted = tuple(topics)
    _scan(path, topics=wanted, consumer=_InTimeOrder(os.fspath(path), wanted, handle))


def has_summary(path: str | os.PathLike) -> bool:
    """True when the log ends in a summary section (it was closed; a cut log has none)."""
    with _LogFile(path) as log:
        return _read_summary(log) is not None


def fold_steps(path: str | os.PathLike, fold, fields: Iterable[str] | None = None) -> LogSummary:
    """Call ``fold(block)`` for the steps of a log in order, a block (about a chunk's steps) at a
    time, in memory independent of the log's length; returns the log's `LogSummary`.

    ``block`` maps ``"time_s"`` (m,), always, and each field name asked for (`deltasim.record.FIELDS`;
    default all) to its values, (m, *shape); a value that was non-finite when written reads as
    NaN, as does an optional field absent from an older log. `fold` may be called again from the
    first step if the log's index turns out not to account for every message (it then sees the
    steps once more, after a call of ``fold(None)``: start over).

    Raises
    ------
    LogError
        As `read_run`.
    """
    name = os.fspath(path)
    wanted = tuple(FIELDS) if fields is None else tuple(f for f in FIELDS if f.name in set(fields))
    unknown = set(fields or ()) - {f.name for f in FIELDS} - {"time_s"}  # the time is in every block
    if unknown:
        raise ValueError(f"fold_steps: unknown field(s) {sorted(unknown)}")

    steps = _Steps(name, wanted, fold)
    scan = _scan(path, topics=(*REQUIRED_TOPICS, METADATA_TOPIC), consumer=steps)
    _check_step_channels(name, scan.channels)
    return steps.summary(name, scan, steps.steps)
