"""Reading logs: ``LogReader`` (and ``read_counts``) on ``_scan``, a record-by-record walk of the file.

The reader checks every chunk's CRC and names the file and byte offset of any damage; ``strict=False``
reads around it instead. ``_scan`` does not trust the summary, so it also serves ``recover``.
"""

from __future__ import annotations

import io
import json
import os
import struct
import zlib
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema

from capture.logfile.format import (_HEAD, _KNOWN_OPCODES, COUNTS_METADATA, LOG_METADATA, MAGIC, Damage, LogAttachment,
                                    LogDamaged, LogFormatError, LogMessage)
from capture.messages import LOG_FORMAT_VERSION, message_class
from twincell.errors import TwincellError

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


def _chunk_data(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed and checked against its size and CRC; raises ValueError when it is
    damaged."""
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
    return data


def _chunk_records(chunk: Chunk) -> list[_Record]:
    """The schema, channel and message records of a chunk; raises ValueError when it is damaged."""
    data = _chunk_data(chunk)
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


def byte_progress(records: Iterator[tuple[int, _Record]], path: Path, desc: str, show: bool) -> Iterator[tuple[int, _Record]]:
    """``records`` as they come, with a bar over the file's bytes (a record's offset is how far the scan
    has got): for reads of large logs, which take a while."""
    if not show:
        yield from records
        return
    from tqdm import tqdm

    with tqdm(total=path.stat().st_size, desc=desc, unit="B", unit_scale=True, leave=False) as bar:
        for offset, record in records:
            if offset > bar.n:
                bar.update(offset - bar.n)
            yield offset, record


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

    def messages(self, topics: Iterable[str] | None = None, progress: bool = False) -> Iterator[LogMessage]:
        """Messages in file order (= receive order for a recorder's log), optionally of some topics;
        ``progress`` shows a bar over the file's bytes."""
        wanted = set(topics) if topics is not None else None
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        for _, record in byte_progress(self._records(chunks=True), self.path, self.path.name, progress):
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


# ---------------------------------------------------------------------------------------------- the summary

class SummaryUnusable(TwincellError):
    """A log whose summary is missing (a recorder killed before it closed the file) or does not agree with
    the file: read it record by record with ``LogReader`` instead, which names any damage."""


class IndexedLog:
    """An intact log read through its MCAP summary and indexes (mcap's own reader) instead of record by
    record: a fleet's catalog must not decompress every chunk of every log to say what each holds.

    Opening reads the footer, checks the summary's CRC and that it agrees with itself (the statistics'
    counts against the index records), and raises ``SummaryUnusable`` otherwise; a file that is not MCAP
    or of a newer twincell format is refused as ``LogReader`` refuses it. Then: the channels and their
    message counts from the statistics, the metadata records through their indexes, the messages of
    chosen topics from only the chunks whose message indexes name them (each of those chunks is
    decompressed and its CRC checked: damage there raises ``SummaryUnusable``), and each channel's
    payload bytes from the message indexes.

    What it cannot see: damage inside a chunk it does not read (``LogReader`` checks every chunk, and
    ``verify`` reads them all), and messages outside chunks (no twincell log has any).
    """

    def __init__(self, path: str | Path) -> None:
        from mcap.reader import make_reader

        self.path = Path(path)
        head = LogReader(self.path, strict=False)  # the format check and the version, as LogReader does them
        if head.damage:
            raise SummaryUnusable(f"{self.path}: {head.damage[0].reason}")
        self.format_version = head.format_version
        with open(self.path, "rb") as f:
            self.size = os.fstat(f.fileno()).st_size
            self._check_footer(f)
            f.seek(0)
            try:
                summary = make_reader(f, validate_crcs=True).get_summary()
            except Exception as exc:  # mcap's errors, struct errors, EndOfFile on a cut summary
                raise SummaryUnusable(f"{self.path}: the summary does not parse: {exc}") from None
        if summary is None or summary.statistics is None:
            raise SummaryUnusable(f"{self.path}: the file has no summary (or no statistics in it)")
        summary.chunk_indexes.sort(key=lambda c: c.chunk_start_offset)  # file order, whatever the writer's
        summary.metadata_indexes.sort(key=lambda m: m.offset)
        self.summary = summary
        self._check_summary()

    def _check_footer(self, f) -> None:
        tail = 9 + 20 + len(MAGIC)
        if self.size < len(MAGIC) + tail:
            raise SummaryUnusable(f"{self.path}: too short to hold a footer")
        f.seek(self.size - tail)
        raw = f.read(tail)
        opcode, length = _HEAD.unpack_from(raw)
        if raw[-len(MAGIC):] != MAGIC or opcode != Opcode.FOOTER or length != 20:
            raise SummaryUnusable(f"{self.path}: no footer at the end (the file was not closed)")
        summary_start, _, crc = struct.unpack_from("<QQI", raw, 9)
        if summary_start == 0 or summary_start >= self.size - tail:
            raise SummaryUnusable(f"{self.path}: the footer points to no summary")
        if crc:
            f.seek(summary_start)
            covered = f.read(self.size - len(MAGIC) - 4 - summary_start)  # through the footer's offsets
            if zlib.crc32(covered) != crc:
                raise SummaryUnusable(f"{self.path}: the summary's CRC does not match")

    def _check_summary(self) -> None:
        s, stats = self.summary, self.summary.statistics
        problems = []
        if stats.chunk_count != len(s.chunk_indexes):
            problems.append(f"{stats.chunk_count} chunks counted, {len(s.chunk_indexes)} indexed")
        if stats.metadata_count != len(s.metadata_indexes):
            problems.append(f"{stats.metadata_count} metadata records counted, {len(s.metadata_indexes)} indexed")
        if stats.message_count != sum(stats.channel_message_counts.values()):
            problems.append("the per-channel message counts do not add up")
        unknown = [c for c in stats.channel_message_counts if c not in s.channels]
        if unknown:
            problems.append(f"messages counted on channels {unknown[:3]} it does not describe")
        topics = [s.channels[c].topic for c, n in stats.channel_message_counts.items() if n and c in s.channels]
        if len(topics) != len(set(topics)):
            problems.append("two channels share a topic")
        end = 8
        for c in s.chunk_indexes:
            if c.chunk_start_offset < end or c.chunk_start_offset + c.chunk_length > self.size:
                problems.append(f"the chunk index at byte {c.chunk_start_offset} overlaps another or the file's end")
                break
            end = c.chunk_start_offset + c.chunk_length
        if problems:
            raise SummaryUnusable(f"{self.path}: the summary does not agree with itself: {'; '.join(problems)}")

    # -- what the summary says
    def channels(self) -> dict[str, dict]:
        """Topic -> schema name (None without one), message encoding and message count, for every channel
        with messages, sorted by topic."""
        s = self.summary
        out = {}
        for cid, n in s.statistics.channel_message_counts.items():
            if n:
                channel = s.channels[cid]
                schema = s.schemas.get(channel.schema_id)
                out[channel.topic] = {"schema": (schema.name if schema else "") or None,
                                      "encoding": channel.message_encoding, "messages": int(n)}
        return dict(sorted(out.items()))

    @property
    def time_range(self) -> tuple[int, int] | None:
        """(first, last) receive time in ns of the log's messages; None when it has none."""
        stats = self.summary.statistics
        return (stats.message_start_time, stats.message_end_time) if stats.message_count else None

    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a name written twice keeps the last), read through their indexes."""
        out: dict[str, dict[str, str]] = {}
        with open(self.path, "rb") as f:
            for index in self.summary.metadata_indexes:
                record = self._record_at(f, index.offset, Opcode.METADATA)
                if record.name != index.name:
                    raise SummaryUnusable(f"{self.path}: the metadata index at byte {index.offset} names "
                                          f"{index.name!r}, the record there is {record.name!r}")
                out[record.name] = dict(record.metadata)
        return out

    def counts(self) -> dict[str, dict[str, int]]:
        """The recorder's per-topic counts, as ``LogReader.counts``."""
        return {topic: json.loads(value) for topic, value in self.metadata().get(COUNTS_METADATA, {}).items()}

    def _record_at(self, f, offset: int, opcode: int) -> _Record:
        f.seek(offset)
        head = f.read(9)
        if len(head) < 9 or _HEAD.unpack(head)[0] != opcode:
            raise SummaryUnusable(f"{self.path}: no {Opcode(opcode).name.lower()} record at byte {offset}, "
                                  "where the summary says one is")
        try:
            return _parse(opcode, f.read(_HEAD.unpack(head)[1]))
        except Exception as exc:
            raise SummaryUnusable(f"{self.path}: the record at byte {offset} does not parse: {exc}") from None

    # -- what the chunks hold
    def _chunk(self, f, index) -> bytes:
        f.seek(index.chunk_start_offset + 9)
        try:
            return _chunk_data(Chunk.read(ReadDataStream(io.BytesIO(f.read(index.chunk_length - 9)))))
        except Exception as exc:
            raise SummaryUnusable(f"{self.path}: the chunk at byte {index.chunk_start_offset} is damaged: {exc}") from None

    def _message_index(self, f, index, channels: set[int] | None = None) -> dict[int, list[int]]:
        """A chunk's message offsets (into its decompressed records) per channel (``channels``: of these
        only), in file order."""
        ids = [c for c in index.message_index_offsets if channels is None or c in channels]
        if not ids:
            return {}
        out = {}
        try:
            if channels is None:  # all of them: one read of the block after the chunk
                f.seek(min(index.message_index_offsets.values()))
                raw, base = f.read(index.message_index_length), min(index.message_index_offsets.values())
            for cid in ids:
                at = index.message_index_offsets[cid]
                if channels is not None:
                    f.seek(at)
                    raw, base = f.read(15), at
                    raw += f.read(struct.unpack_from("<I", raw, 11)[0])
                pos = at - base
                opcode, _, channel_id, n = struct.unpack_from("<BQHI", raw, pos)
                if opcode != Opcode.MESSAGE_INDEX or channel_id != cid or pos + 15 + n > len(raw):
                    raise ValueError(f"no message index of channel {cid} at byte {at}")
                out[cid] = sorted(o for _, o in struct.iter_unpack("<QQ", raw[pos + 15:pos + 15 + n]))
        except (ValueError, struct.error) as exc:
            raise SummaryUnusable(f"{self.path}: the message indexes after the chunk at byte "
                                  f"{index.chunk_start_offset} do not parse: {exc}") from None
        return out

    def messages(self, topics: Iterable[str]) -> Iterator[LogMessage]:
        """The messages of ``topics`` in file order, from only the chunks that hold them (a chunk without
        message indexes is read whole)."""
        s, topics = self.summary, set(topics)
        wanted = {cid for cid, c in s.channels.items() if c.topic in topics}
        with open(self.path, "rb") as f:
            for index in s.chunk_indexes:
                ids = set(index.message_index_offsets)
                if ids and not ids & wanted:
                    continue
                data = self._chunk(f, index)
                if ids:
                    offsets = sorted(o for found in self._message_index(f, index, wanted).values() for o in found)
                    records = [self._message_at(data, o, index) for o in offsets]
                else:
                    records = [r for r in _chunk_records_of(data) if isinstance(r, Message) and r.channel_id in wanted]
                for record in records:
                    channel = s.channels[record.channel_id]
                    schema = s.schemas.get(channel.schema_id)
                    yield LogMessage(channel.topic, record.sequence, record.publish_time, record.log_time, record.data,
                                     schema.name if schema else "", channel.message_encoding)

    def _message_length(self, data: bytes, offset: int, index) -> int:
        """The length of the message record at ``offset`` of a chunk's records (what follows its opcode)."""
        opcode, length = _HEAD.unpack_from(data, offset) if offset + 31 <= len(data) else (None, 0)
        if opcode != Opcode.MESSAGE or length < 22 or offset + 9 + length > len(data):
            raise SummaryUnusable(f"{self.path}: a message index points to no message in the chunk at byte "
                                  f"{index.chunk_start_offset}")
        return length

    def _message_at(self, data: bytes, offset: int, index) -> Message:
        length = self._message_length(data, offset, index)
        channel_id, sequence, log_time, publish_time = struct.unpack_from("<HIQQ", data, offset + 9)
        return Message(channel_id=channel_id, log_time=log_time, publish_time=publish_time, sequence=sequence,
                       data=data[offset + 31:offset + 9 + length])

    def channel_bytes(self) -> dict[str, int]:
        """Topic -> payload bytes of its messages, from the message indexes: a message's record runs to the
        next message's offset. Schema and channel records also lie between messages, in the chunks where a
        channel's first message is (a writer registers a channel just before its first message): those
        chunks, and any that do not start with a message, are decompressed and their record lengths read.
        If they do not hold every schema and channel of the summary, every chunk is."""
        s = self.summary
        with open(self.path, "rb") as f:
            indexes = [(index, self._message_index(f, index)) for index in s.chunk_indexes]
            seen: set[int] = set()
            first_of = []
            for _, offsets in indexes:
                first_of.append(bool(set(offsets) - seen))
                seen |= set(offsets)
            sizes, records = self._sizes(f, indexes, first_of)
            if records != len(s.schemas) + len(s.channels):
                sizes, _ = self._sizes(f, indexes, [True] * len(indexes))
        counted = {cid: len(v) for cid, v in sizes.items()}
        expected = {cid: n for cid, n in s.statistics.channel_message_counts.items() if n}
        if counted != expected:
            raise SummaryUnusable(f"{self.path}: the message indexes do not hold the messages the statistics count")
        return dict(sorted((s.channels[cid].topic, sum(v)) for cid, v in sizes.items()))

    def _sizes(self, f, indexes, inspect: list[bool]) -> tuple[dict[int, list[int]], int]:
        """Payload sizes per channel, and the schema and channel records found in the chunks inspected."""
        sizes: dict[int, list[int]] = {}
        records = 0
        for (index, offsets), look in zip(indexes, inspect):
            ordered = sorted((o, cid) for cid, found in offsets.items() for o in found)
            if not ordered:
                continue
            if look or ordered[0][0] != 0:
                data = self._chunk(f, index)
                pos = 0
                for o, cid in ordered:
                    records += self._records_between(data, pos, o, index)
                    length = self._message_length(data, o, index)
                    sizes.setdefault(cid, []).append(length - 22)
                    pos = o + 9 + length
                records += self._records_between(data, pos, len(data), index)
            else:
                ends = [o for o, _ in ordered[1:]] + [index.uncompressed_size]
                for (o, cid), end in zip(ordered, ends):
                    if end - o < 31:
                        raise SummaryUnusable(f"{self.path}: the message indexes of the chunk at byte "
                                              f"{index.chunk_start_offset} overlap")
                    sizes.setdefault(cid, []).append(end - o - 31)
        return sizes, records

    def _records_between(self, data: bytes, start: int, end: int, index) -> int:
        """Schema and channel records in data[start:end] (the records between two messages of a chunk)."""
        found, pos = 0, start
        while pos < end:
            opcode, length = _HEAD.unpack_from(data, pos) if pos + 9 <= end else (None, 0)
            if opcode is None or pos + 9 + length > end:
                raise SummaryUnusable(f"{self.path}: the records of the chunk at byte {index.chunk_start_offset} "
                                      "do not line up with its message indexes")
            found += opcode in (Opcode.SCHEMA, Opcode.CHANNEL)
            pos += 9 + length
        return found


def _chunk_records_of(data: bytes) -> list[_Record]:
    return _chunk_records(Chunk(compression="", data=data, message_start_time=0, message_end_time=0,
                                uncompressed_crc=0, uncompressed_size=len(data)))
