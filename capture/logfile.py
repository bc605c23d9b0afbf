"""twincell logs on disk: the MCAP writer the recorder uses, a reader, and recovery of damaged logs.

A log is an MCAP file with zstd chunks and full indexes. Its first record after the header is the
``twincell`` metadata record (log format version, recorder version, start time, part number); then the
caller's metadata records (session config, seeds, package versions, source revision, policy
checksum) and attachments (robot URDF, config JSON); then the chunks of messages, one channel per topic
(protobuf with the FileDescriptorSet of ``schema_of`` for a contract topic, no schema and
``application/octet-stream`` for any other); at close the ``twincell.counts`` metadata record (per
topic: received, recorded in this file, lost, malformed, published) and the summary.

Chunks are closed by size and at least every ``chunk_interval_s``, and the file is flushed after each
one, so a writer killed with SIGKILL leaves every complete chunk readable; ``recover`` rebuilds such a
file into a valid log. The reader checks every chunk's CRC and names the file and byte offset of any
damage::

    log = LogReader("session.mcap")
    log.metadata()["twincell"]["format_version"]     # '1.0'
    for m in log.messages(topics=["twincell/cell0/robot/state"]):
        m.topic, m.sequence, m.publish_time, m.data   # data: the bytes that were on the bus
    report = recover("broken.mcap", "fixed.mcap")     # RecoveryReport(messages=…, damage_offset=…)
"""

from __future__ import annotations

import io
import json
import mimetypes
import os
import queue
import struct
import threading
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, Message,
                          MessageIndex, Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)
from mcap.writer import CompressionType, IndexType, Writer

from capture.messages import LOG_FORMAT_VERSION, message_class, schema_of
from twincell import __version__ as TWINCELL_VERSION
from twincell.errors import ConfigError, TwincellError

__all__ = ["LogWriter", "LogReader", "LogMessage", "LogAttachment", "Damage", "LogDamaged", "LogFormatError",
           "RecoveryReport", "recover", "part_path", "read_counts", "PROFILE", "COUNTS_METADATA", "LOG_METADATA"]

PROFILE = "twincell"
LOG_METADATA = "twincell"                # first record: format version, recorder, start time, part
COUNTS_METADATA = "twincell.counts"      # at close: per-topic accounting, values are JSON objects
RECOVERED_METADATA = "twincell.recovered"
MAGIC = bytes((137, 77, 67, 65, 80, 48, 13, 10))
_HEAD = struct.Struct("<BQ")             # opcode, record length
_KNOWN_OPCODES = {int(op) for op in Opcode}
_OCTET_STREAM = "application/octet-stream"


# ---------------------------------------------------------------------------------------------- errors

class LogDamaged(TwincellError):
    """A log is truncated or corrupt; the message names the file, the byte offset and the way out."""

    def __init__(self, path: str | Path, offset: int, reason: str) -> None:
        self.path, self.offset, self.reason = str(path), int(offset), reason
        super().__init__(f"{self.path}: damaged log at byte {self.offset}: {reason}; "
                         f"`twincell recover {self.path} -o fixed.mcap` keeps every complete chunk before and after it")


class LogFormatError(TwincellError):
    """Not an MCAP file, or a twincell log of a format version this release cannot read."""


@dataclass(frozen=True)
class Damage:
    """Where a log is damaged and how: ``offset`` is the byte where the bad record starts."""

    offset: int
    reason: str
    fatal: bool          # nothing after it could be read (truncation, a broken record length)


# ---------------------------------------------------------------------------------------------- data

@dataclass(frozen=True)
class LogAttachment:
    """A file carried inside a log (the robot URDF, the session config)."""

    name: str
    data: bytes
    media_type: str = _OCTET_STREAM

    @classmethod
    def from_path(cls, path: str | Path, name: str | None = None, media_type: str | None = None) -> "LogAttachment":
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise ConfigError(f"cannot read attachment {path}: {exc.strerror}") from exc
        return cls(name or path.name, data, media_type or _media_type(path.name))


def _media_type(name: str) -> str:
    suffix = Path(name).suffix.lower()
    if suffix == ".urdf":
        return "application/xml"
    return {".json": "application/json", ".yaml": "application/yaml", ".txt": "text/plain"}.get(
        suffix, mimetypes.guess_type(name)[0] or _OCTET_STREAM)


@dataclass(frozen=True)
class LogMessage:
    """One logged message: its topic, the bus sequence, publish and receive (log) times in ns, and
    the payload bytes exactly as they travelled on the bus."""

    topic: str
    sequence: int
    publish_time: int
    log_time: int
    data: bytes
    schema_name: str
    message_encoding: str


def part_path(output: str | Path, index: int) -> Path:
    """Name of part ``index`` of a split log: out.mcap → out_000.mcap, out_001.mcap, …"""
    output = Path(output)
    return output.with_name(f"{output.stem}_{index:03d}{output.suffix or '.mcap'}")


def _check_metadata(metadata: Mapping[str, Mapping[str, str]]) -> dict[str, dict[str, str]]:
    out = {}
    for name, data in metadata.items():
        if not isinstance(name, str) or not isinstance(data, Mapping):
            raise ConfigError(f"log metadata must map record names to dict[str, str]; got {name!r}: {type(data).__name__}")
        if name in (LOG_METADATA, COUNTS_METADATA):
            raise ConfigError(f"metadata name {name!r} is the recorder's own; pick another name")
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise ConfigError(f"metadata record {name!r}: keys and values must be strings; not {bad[:3]} "
                              "(encode numbers and lists as text or JSON)")
        out[name] = dict(data)
    return out


# ---------------------------------------------------------------------------------------------- MCAP file

def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


class _McapFile:
    """A chunked MCAP file writer on mcap's record classes, for the recorder's needs: the zstd level is
    chosen (mcap's Writer fixes level 3, ~100 MB/s on noisy images; level 1 is ~4x faster), a chunk
    is compressed by one worker thread and written by another while the next one fills (zstd and file
    writes release the GIL), and the file is flushed after every chunk. All file writes go through the
    workers, in order; their queues hold at most two chunks each, so a slow disk slows the recorder
    instead of growing memory."""

    def __init__(self, f, *, compression: str, level: int, profile: str, library: str) -> None:
        self._f = f
        self._compression = compression
        self._level = level
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._stats = Statistics(attachment_count=0, channel_count=0, channel_message_counts=defaultdict(int),
                                 chunk_count=0, message_count=0, metadata_count=0, message_start_time=0,
                                 message_end_time=0, schema_count=0)
        self._reset_chunk()
        self._error: BaseException | None = None
        self._jobs: queue.Queue = queue.Queue(maxsize=2)
        self._writes: queue.Queue = queue.Queue(maxsize=2)
        self._worker = threading.Thread(target=self._work, name="mcap-compress", daemon=True)
        self._file_worker = threading.Thread(target=self._write_loop, name="mcap-write", daemon=True)
        self._worker.start()
        self._file_worker.start()
        self._put(("raw", MAGIC + _record(Header(profile=profile, library=library)), None))

    # -- the workers: one compresses, one owns the file (both release the GIL for the heavy part)
    def _work(self) -> None:
        compressor = None
        if self._compression == "zstd":
            import zstandard

            compressor = zstandard.ZstdCompressor(level=self._level)
        while True:
            job = self._jobs.get()
            kind = job[0]
            if kind == "chunk" and self._error is None:
                try:
                    job = ("compressed", *self._compress(job[1], compressor), job[2])
                except BaseException as exc:  # surfaced to the caller on its next call
                    self._error = exc
            self._writes.put(job)
            if kind == "stop":
                return

    def _compress(self, pieces: list, compressor) -> tuple:
        data = b"".join(pieces)
        crc = zlib.crc32(data)
        if self._compression == "zstd":
            return compressor.compress(data), "zstd", crc
        if self._compression == "lz4":
            import lz4.frame

            return lz4.frame.compress(data), "lz4", crc
        return data, "", crc

    def _write_loop(self) -> None:
        while True:
            job = self._writes.get()
            kind = job[0]
            if kind == "stop":
                return
            if self._error is not None or kind == "chunk":
                continue
            try:
                if kind == "raw":
                    _, payload, extra = job
                    offset = self._f.tell()
                    self._f.write(payload)
                    if extra is not None:
                        extra(offset, len(payload))
                    self._f.flush()
                else:
                    _, compressed, name, crc, meta = job
                    self._write_chunk(compressed, name, crc, meta)
            except BaseException as exc:  # surfaced to the caller on its next call
                self._error = exc

    def _write_chunk(self, compressed: bytes, name: str, crc: int, meta: tuple) -> None:
        size, indexes, start, end = meta
        enc = name.encode()
        body = struct.pack("<QQQI", start, end, size, crc) + struct.pack("<I", len(enc)) + enc \
            + struct.pack("<Q", len(compressed))
        offset = self._f.tell()
        length = len(body) + len(compressed)
        self._f.write(_HEAD.pack(Opcode.CHUNK, length))
        self._f.write(body)
        self._f.write(compressed)
        index_start = offset + 9 + length
        index_bytes, offsets = bytearray(), {}
        for channel_id, records in indexes.items():
            offsets[channel_id] = index_start + len(index_bytes)
            index_bytes += _record(MessageIndex(channel_id, records))
        self._f.write(index_bytes)
        self._f.flush()
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=offset, chunk_length=9 + length,
            message_index_offsets=offsets, message_index_length=len(index_bytes), compression=name,
            compressed_size=len(compressed), uncompressed_size=size))

    def _put(self, job) -> None:
        if self._error is not None:
            raise self._error
        self._jobs.put(job)

    # -- records
    def _reset_chunk(self) -> None:
        self._pieces: list = []
        self._size = 0
        self._indexes: dict[int, list] = {}
        self._start = self._end = 0
        self._count = 0

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._stats.metadata_count += 1
        self._put(("raw", _record(Metadata(name=name, metadata=data)),
                   lambda off, n: self._metadata_indexes.append(MetadataIndex(offset=off, length=n, name=name))))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        self._stats.attachment_count += 1
        self._put(("raw", _record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                             media_type=media_type, data=data)),
                   lambda off, n: self._attachment_indexes.append(AttachmentIndex(
                       offset=off, length=n, create_time=create_time, log_time=log_time, data_size=len(data),
                       name=name, media_type=media_type))))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._stats.schema_count += 1
        self._add_to_chunk(_record(schema))
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._stats.channel_count += 1
        self._add_to_chunk(_record(channel))
        return channel.id

    def _add_to_chunk(self, data: bytes) -> None:
        self._pieces.append(data)
        self._size += len(data)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        stats = self._stats
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        stats.message_end_time = max(stats.message_end_time, log_time)
        stats.message_count += 1
        stats.channel_message_counts[channel_id] += 1
        if self._count == 0 or log_time < self._start:
            self._start = log_time
        self._end = max(self._end, log_time)
        self._count += 1
        self._indexes.setdefault(channel_id, []).append((log_time, self._size))
        self._pieces.append(_MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time,
                                               publish_time))
        self._pieces.append(data)
        self._size += 31 + len(data)

    @property
    def chunk_bytes(self) -> int:
        return self._size

    def flush(self) -> None:
        """Hand the open chunk (if it has messages) to the worker; it is written and flushed next."""
        if self._count:
            self._stats.chunk_count += 1
            self._put(("chunk", self._pieces, (self._size, self._indexes, self._start, self._end)))
            self._reset_chunk()

    def wait(self) -> None:
        """Block until everything handed over is on the file."""
        done = threading.Event()
        self._put(("raw", b"", lambda off, n: done.set()))
        while not done.wait(0.05):
            if self._error is not None:
                raise self._error

    def tell(self) -> int:
        """Bytes on the file so far (chunks still in the worker not included)."""
        return self._f.tell()

    def finish(self) -> None:
        self.flush()
        self.wait()
        f = self._f
        f.write(_record(DataEnd(0)))
        summary_start = f.tell()
        b = RecordBuilder()
        offsets = []

        def group(opcode, records):
            start = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [self._stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for o in offsets:
            o.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        f.write(summary)
        f.write(_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                               summary_crc=crc)))
        f.write(MAGIC)
        f.flush()
        self._put(("stop", None, None))
        self._worker.join()
        self._file_worker.join()


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")


# ---------------------------------------------------------------------------------------------- writing

class LogWriter:
    """Writes a log (one file, or parts when splitting) from received messages, without re-encoding.

    ``write`` takes the payload bytes as they came; ``tick`` closes a chunk that has been open for
    ``chunk_interval_s`` (call it when idle); ``close`` writes the counts record and the summary.
    ``counts`` (a callable returning topic → dict of ints) is asked at the end of every part.
    """

    def __init__(self, output: str | Path, *, metadata: Mapping[str, Mapping[str, str]] | None = None,
                 attachments: Iterable[LogAttachment] = (), info: Mapping[str, str] | None = None,
                 chunk_size_mb: float = 4.0, chunk_interval_s: float = 0.5, split_size_mb: float | None = None,
                 split_duration_s: float | None = None, compression: str = "zstd", zstd_level: int = 1,
                 counts: Callable[[], Mapping[str, Mapping[str, int]]] | None = None) -> None:
        if chunk_size_mb <= 0 or chunk_interval_s <= 0:
            raise ConfigError(f"chunk size and interval must be positive, got {chunk_size_mb} MB and {chunk_interval_s} s")
        if split_size_mb is not None and split_size_mb <= 0:
            raise ConfigError(f"--split-size must be a positive number of MB, got {split_size_mb}")
        if split_duration_s is not None and split_duration_s <= 0:
            raise ConfigError(f"--split-duration must be a positive number of seconds, got {split_duration_s}")
        if compression not in ("zstd", "lz4", "none"):
            raise ConfigError(f"compression must be zstd, lz4 or none, got {compression!r}")
        self.output = Path(output)
        self.metadata = _check_metadata(metadata or {})
        self.attachments = tuple(attachments)
        self.info = {str(k): str(v) for k, v in (info or {}).items()}
        self.chunk_bytes = int(chunk_size_mb * 1e6)
        self.chunk_interval_s = float(chunk_interval_s)
        self.split_bytes = int(split_size_mb * 1e6) if split_size_mb else None
        self.split_duration_s = split_duration_s
        self.split = bool(split_size_mb or split_duration_s)
        if self.split_bytes:
            self.chunk_bytes = max(1, min(self.chunk_bytes, self.split_bytes // 4))
        self._compression = compression
        self._zstd_level = int(zstd_level)
        self._counts = counts
        self.parts: list[Path] = []
        self.messages = 0
        self.bytes = 0
        self._writer: _McapFile | None = None
        self._closed = False
        self._open_part()

    # -- parts
    def _open_part(self) -> None:
        path = part_path(self.output, len(self.parts)) if self.split else self.output
        path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(path, "wb")
        self.parts.append(path)
        self._writer = _McapFile(self._file, compression=self._compression, level=self._zstd_level,
                                 profile=PROFILE, library=f"twincell-recorder/{TWINCELL_VERSION}")
        now = time.time_ns()
        self._part_start = time.monotonic()
        head = {"format_version": LOG_FORMAT_VERSION, "recorder": "twincell.capture.recorder",
                "recorder_version": TWINCELL_VERSION, "start_time_ns": str(now),
                "start_time": datetime.fromtimestamp(now / 1e9, timezone.utc).isoformat(),
                "part": str(len(self.parts) - 1), "split": "yes" if self.split else "no", **self.info}
        self._writer.add_metadata(LOG_METADATA, head)
        for name, data in self.metadata.items():
            self._writer.add_metadata(name, data)
        for att in self.attachments:
            self._writer.add_attachment(create_time=now, log_time=now, name=att.name, media_type=att.media_type,
                                        data=att.data)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._in_part: dict[str, int] = defaultdict(int)
        self._chunk_fill = 0
        self._chunk_start = 0.0

    def _finish_part(self) -> None:
        counts = dict(self._counts()) if self._counts else {}
        record = {}
        for topic in sorted(set(counts) | set(self._in_part)):
            row = {k: int(v) for k, v in counts.get(topic, {}).items() if v is not None}
            row["in_file"] = self._in_part.get(topic, 0)
            record[topic] = json.dumps(row, sort_keys=True)
        self._writer.flush()
        self._writer.add_metadata(COUNTS_METADATA, record)
        self._writer.finish()
        os.fsync(self._file.fileno())
        self._file.close()

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            cls = message_class(topic)
            if cls is None:
                channel = self._writer.register_channel(topic, _OCTET_STREAM, 0)
            else:
                name, fds = schema_of(cls)
                schema = self._schemas.get(name)
                if schema is None:
                    schema = self._schemas[name] = self._writer.register_schema(name, "protobuf", fds)
                channel = self._writer.register_channel(topic, "protobuf", schema)
            self._channels[topic] = channel
        return channel

    # -- messages
    def write(self, topic: str, data: bytes, *, sequence: int, publish_ns: int, log_ns: int) -> None:
        """Add one message, its bytes as received. Closes the chunk by size or age, and starts the next
        part when the split size or duration is reached."""
        if self._closed:
            raise ConfigError(f"{self.output}: the log writer is closed")
        if self.split_duration_s and time.monotonic() - self._part_start >= self.split_duration_s and self._in_part:
            self._roll()
        channel = self._channel(topic)
        if self._chunk_fill == 0:
            self._chunk_start = time.monotonic()
        self._writer.add_message(channel, log_time=int(log_ns), data=data, publish_time=int(publish_ns),
                                 sequence=int(sequence) & 0xFFFFFFFF)
        self._in_part[topic] += 1
        self.messages += 1
        self.bytes += len(data)
        self._chunk_fill += len(data) + 31
        if self._chunk_fill >= self.chunk_bytes or time.monotonic() - self._chunk_start >= self.chunk_interval_s:
            self._close_chunk()

    def _close_chunk(self) -> None:
        if self._chunk_fill:
            self._writer.flush()          # the worker compresses it, writes it and its indexes, flushes the file
            self._chunk_fill = 0
            # the file lags the chunks still being compressed by at most two: parts overshoot a little
            if self.split_bytes and self._writer.tell() >= self.split_bytes:
                self._roll()

    def _roll(self) -> None:
        self._writer.flush()
        self._chunk_fill = 0
        self._finish_part()
        self._open_part()

    def tick(self) -> None:
        """Close a chunk that has been open too long, and roll a part that has lasted long enough;
        call this when no message came for a while."""
        if self._closed:
            return
        if self._chunk_fill and time.monotonic() - self._chunk_start >= self.chunk_interval_s:
            self._close_chunk()
        if self.split_duration_s and time.monotonic() - self._part_start >= self.split_duration_s and self._in_part:
            self._roll()

    def close(self) -> list[Path]:
        """Write the counts record and the summary of the last part; returns the files written."""
        if not self._closed:
            self._writer.flush()
            self._finish_part()
            self._closed = True
        return list(self.parts)

    def __enter__(self) -> "LogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------- scanning

_Record = Any


def _parse(opcode: int, content: bytes) -> _Record | None:
    stream = ReadDataStream(io.BytesIO(content))
    if opcode == Opcode.HEADER:
        return Header.read(stream)
    if opcode == Opcode.SCHEMA:
        return Schema.read(stream)
    if opcode == Opcode.CHANNEL:
        return Channel.read(stream)
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(content))
    if opcode == Opcode.METADATA:
        return Metadata.read(stream)
    if opcode == Opcode.ATTACHMENT:
        return Attachment.read(stream)
    if opcode == Opcode.FOOTER:
        return Footer.read(stream)
    return None


def _chunk_records(chunk: Chunk) -> list[_Record]:
    """The schema, channel and message records of a chunk; raises ValueError when it is damaged."""
    try:
        if chunk.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    except ValueError:
        raise
    except Exception as exc:  # zstd/lz4 errors on corrupt input
        raise ValueError(f"chunk does not decompress ({chunk.compression}): {exc}") from exc
    if len(data) != chunk.uncompressed_size:
        raise ValueError(f"chunk decompresses to {len(data)} bytes, its header says {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise ValueError(f"chunk CRC mismatch (expected {chunk.uncompressed_crc:#010x}, got {zlib.crc32(data):#010x})")
    out, pos, view = [], 0, memoryview(data)
    while pos < len(data):
        if pos + 9 > len(data):
            raise ValueError("chunk ends inside a record header")
        opcode, length = _HEAD.unpack_from(data, pos)
        if pos + 9 + length > len(data):
            raise ValueError(f"a record inside the chunk runs past its end ({length} bytes at {pos})")
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            if opcode == Opcode.MESSAGE:
                channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", data, pos + 9)
                out.append(Message(channel_id=channel_id, log_time=log_time, publish_time=publish_time,
                                   sequence=sequence, data=bytes(view[pos + 31:pos + 9 + length])))
            else:
                out.append(_parse(opcode, bytes(view[pos + 9:pos + 9 + length])))
        pos += 9 + length
    return out


def _scan(path: Path, *, chunks: bool, on_damage: Callable[[Damage], None] | None) -> Iterator[tuple[int, _Record]]:
    """Yield (offset, record) in file order: header, metadata, attachments, schemas, channels, messages
    (a chunk's records carry the chunk's offset), footer. ``chunks=False`` skips chunk contents.

    Damage goes to ``on_damage`` (a bad chunk is skipped and scanning goes on; a truncation or a broken
    record length ends it), or raises LogDamaged when ``on_damage`` is None."""

    def damaged(offset: int, reason: str, fatal: bool) -> None:
        if on_damage is None:
            raise LogDamaged(path, offset, reason)
        on_damage(Damage(offset, reason, fatal))

    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LogFormatError(f"cannot open log {path}: {exc.strerror}") from exc
    with f:
        size = os.fstat(f.fileno()).st_size
        if f.read(8) != MAGIC:
            raise LogFormatError(f"{path} is not an MCAP file (its first 8 bytes are not the MCAP magic)")
        pos = 8
        while True:
            if pos + 9 > size:
                damaged(pos, f"the file is truncated: it ends {size - pos} bytes into a record header, "
                             "with no footer", True)
                return
            f.seek(pos)
            opcode, length = _HEAD.unpack(f.read(9))
            if opcode not in _KNOWN_OPCODES and opcode < 0x80:
                damaged(pos, f"unknown record opcode {opcode:#04x} (corrupt bytes)", True)
                return
            end = pos + 9 + length
            if end > size:
                name = Opcode(opcode).name.lower() if opcode in _KNOWN_OPCODES else f"opcode {opcode:#x}"
                damaged(pos, f"the file is truncated: a {name} record of {length} bytes runs past its end "
                             f"(file size {size})", True)
                return
            if opcode == Opcode.CHUNK:
                if chunks:
                    try:
                        chunk = Chunk.read(ReadDataStream(io.BytesIO(f.read(length))))
                        records = _chunk_records(chunk)
                    except Exception as exc:  # struct errors, EndOfFile, ValueError from our checks
                        damaged(pos, f"chunk of {length} bytes is corrupt: {exc}", False)
                    else:
                        for record in records:
                            yield pos, record
            elif opcode in (Opcode.HEADER, Opcode.METADATA, Opcode.ATTACHMENT, Opcode.FOOTER,
                            Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
                content = f.read(length)
                try:
                    record = _parse(opcode, content)
                except Exception as exc:
                    damaged(pos, f"{Opcode(opcode).name.lower()} record does not parse: {exc}", False)
                else:
                    crc = struct.unpack_from("<I", content, len(content) - 4)[0] if opcode == Opcode.ATTACHMENT else 0
                    if crc and zlib.crc32(content[:-4]) != crc:
                        damaged(pos, f"attachment {record.name!r} CRC mismatch", False)
                    else:
                        yield pos, record
                    if isinstance(record, Footer):
                        f.seek(end)
                        if f.read(8) != MAGIC:
                            damaged(end, "the closing MCAP magic after the footer is missing", True)
                        return
            pos = end


# ---------------------------------------------------------------------------------------------- reading

class LogReader:
    """Reads a twincell log (or any chunked MCAP file) record by record, checking every chunk's CRC.

    ``strict`` (default): damage raises LogDamaged naming the file and byte offset. ``strict=False``:
    damaged chunks are skipped, reading stops at a truncation, and ``damage`` lists what was found —
    the way to read what a killed recorder left. A twincell log whose format major version is newer
    than this release's is refused with LogFormatError.
    """

    def __init__(self, path: str | Path, strict: bool = True) -> None:
        self.path = Path(path)
        self.strict = strict
        self.damage: list[Damage] = []
        self.header: Header | None = None
        self.format_version: str | None = None
        for _, record in self._records(chunks=False):
            if isinstance(record, Header):
                self.header = record
                continue
            if isinstance(record, Metadata) and record.name == LOG_METADATA:
                self.format_version = record.metadata.get("format_version")
            break
        if self.format_version is not None:
            major = self.format_version.split(".")[0]
            if major != LOG_FORMAT_VERSION.split(".")[0]:
                raise LogFormatError(f"{self.path} is a twincell log of format {self.format_version}; this release "
                                     f"reads format {LOG_FORMAT_VERSION.split('.')[0]}.x; upgrade twincell to read it")

    def _records(self, chunks: bool) -> Iterator[tuple[int, _Record]]:
        if self.strict:
            return _scan(self.path, chunks=chunks, on_damage=None)
        return _scan(self.path, chunks=chunks, on_damage=self._note_damage)

    def _note_damage(self, damage: Damage) -> None:
        """Damage found by any read so far, each place once (a metadata read does not open the chunks:
        it must not forget what a message read found)."""
        if all((d.offset, d.reason) != (damage.offset, damage.reason) for d in self.damage):
            self.damage.append(damage)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Messages in file order (= receive order for a recorder's log), optionally of some topics."""
        wanted = set(topics) if topics is not None else None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for _, record in self._records(chunks=True):
            if isinstance(record, Message):
                channel = channels.get(record.channel_id)
                if channel is None or (wanted is not None and channel.topic not in wanted):
                    continue
                schema = schemas.get(channel.schema_id)
                yield LogMessage(channel.topic, record.sequence, record.publish_time, record.log_time, record.data,
                                 schema.name if schema else "", channel.message_encoding)
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Schema):
                schemas[record.id] = record

    def decoded(self, topics: Iterable[str] | None = None) -> Iterator[tuple[LogMessage, Any]]:
        """(message, decoded protobuf or None) pairs: the contract's classes for twincell topics,
        the log's own schema otherwise; None when a payload does not parse or has no schema."""
        from mcap_protobuf.decoder import DecoderFactory

        factory, decoders = DecoderFactory(), {}
        schemas: dict[str, Schema] = {}
        for m in self.messages(topics):
            cls = message_class(m.topic)
            try:
                if cls is not None and cls.DESCRIPTOR.full_name == m.schema_name:
                    message = cls()
                    message.ParseFromString(m.data)
                elif m.message_encoding == "protobuf" and m.schema_name:
                    if m.topic not in decoders:
                        schema = schemas.get(m.schema_name) or self._schema(m.schema_name)
                        decoders[m.topic] = factory.decoder_for("protobuf", schema) if schema else None
                    message = decoders[m.topic](m.data) if decoders[m.topic] else None
                else:
                    message = None
            except Exception:  # a malformed payload is data, not a reader failure
                message = None
            yield m, message

    def _schema(self, name: str) -> Schema | None:
        for _, record in self._records(chunks=True):
            if isinstance(record, Schema) and record.name == name:
                return record
        return None

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a name written twice keeps the last)."""
        return {r.name: dict(r.metadata) for _, r in self._records(chunks=False) if isinstance(r, Metadata)}

    def attachments(self) -> list[LogAttachment]:
        return [LogAttachment(r.name, r.data, r.media_type) for _, r in self._records(chunks=False)
                if isinstance(r, Attachment)]

    def counts(self) -> dict[str, dict[str, int]]:
        """The recorder's per-topic counts (received, in_file, lost, malformed, published); empty when
        the log was not closed by its recorder (killed) or is not a twincell log."""
        record = self.metadata().get(COUNTS_METADATA, {})
        return {topic: json.loads(value) for topic, value in record.items()}


def read_counts(path: str | Path) -> dict[str, dict[str, int]]:
    return LogReader(path).counts()


# ---------------------------------------------------------------------------------------------- recovery

@dataclass
class RecoveryReport:
    """What ``recover`` kept: messages, chunks read and dropped, and where the damage begins."""

    source: str
    output: str
    messages: int = 0
    chunks: int = 0
    damaged_chunks: int = 0
    orphan_messages: int = 0          # messages whose channel record was lost with a damaged chunk
    damage_offset: int | None = None  # first damaged byte; None when the file was intact
    damage: list[str] = field(default_factory=list)
    metadata: list[str] = field(default_factory=list)
    attachments: list[str] = field(default_factory=list)
    topics: dict[str, int] = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {"source": self.source, "output": self.output, "messages": self.messages, "chunks": self.chunks,
                "damaged_chunks": self.damaged_chunks, "orphan_messages": self.orphan_messages,
                "damage_offset": self.damage_offset, "damage": self.damage, "metadata": self.metadata,
                "attachments": self.attachments, "topics": self.topics}


def recover(broken: str | Path, fixed: str | Path, compression: str = "zstd") -> RecoveryReport:
    """Rebuild a damaged or truncated log into a valid MCAP file at ``fixed``: every message of every
    complete, CRC-valid chunk, with the schemas, channels, metadata and attachments that survived, in
    their order, and a ``twincell.recovered`` metadata record saying what happened."""
    broken, fixed = Path(broken), Path(fixed)
    if broken.resolve() == fixed.resolve():
        raise ConfigError(f"recover writes a new file; give an output other than {broken}")
    report = RecoveryReport(str(broken), str(fixed))
    damage: list[Damage] = []
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    topics: dict[int, str] = {}
    counts: dict[str, int] = defaultdict(int)
    last_chunk = -1
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    fixed.parent.mkdir(parents=True, exist_ok=True)
    tmp = fixed.with_name(fixed.name + ".partial")
    records = _scan(broken, chunks=True, on_damage=damage.append)
    with open(tmp, "wb") as out:
        writer = Writer(out, chunk_size=4_000_000, compression=comp, index_types=IndexType.ALL)
        started = False
        for offset, record in records:
            if isinstance(record, Header):
                writer.start(profile=record.profile, library=record.library)
                started = True
                continue
            if not started:
                writer.start(profile=PROFILE, library=f"twincell-recover/{TWINCELL_VERSION}")
                started = True
            if isinstance(record, Metadata):
                writer.add_metadata(record.name, dict(record.metadata))
                report.metadata.append(record.name)
            elif isinstance(record, Attachment):
                writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
                report.attachments.append(record.name)
            elif isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    schema = schema_ids.get(record.schema_id, 0) if record.schema_id else 0
                    channel_ids[record.id] = writer.register_channel(record.topic, record.message_encoding, schema,
                                                                     dict(record.metadata))
                    topics[record.id] = record.topic
            elif isinstance(record, Message):
                if offset != last_chunk:
                    report.chunks += 1
                    last_chunk = offset
                channel = channel_ids.get(record.channel_id)
                if channel is None:
                    report.orphan_messages += 1
                    continue
                writer.add_message(channel, log_time=record.log_time, data=record.data,
                                   publish_time=record.publish_time, sequence=record.sequence)
                report.messages += 1
                counts[topics[record.channel_id]] += 1
        if not started:
            writer.start(profile=PROFILE, library=f"twincell-recover/{TWINCELL_VERSION}")
        report.damaged_chunks = sum(1 for d in damage if not d.fatal)
        report.damage = [f"byte {d.offset}: {d.reason}" for d in damage]
        report.damage_offset = damage[0].offset if damage else None
        report.topics = dict(counts)
        writer.add_metadata(RECOVERED_METADATA, {
            "source": str(broken), "recovered_by": f"twincell {TWINCELL_VERSION}",
            "time": datetime.now(timezone.utc).isoformat(), "messages": str(report.messages),
            "chunks": str(report.chunks), "damaged_chunks": str(report.damaged_chunks),
            "orphan_messages": str(report.orphan_messages),
            "damage_offset": "" if report.damage_offset is None else str(report.damage_offset),
            "damage": json.dumps(report.damage)})
        writer.finish()
        out.flush()
        os.fsync(out.fileno())
    os.replace(tmp, fixed)
    return report
