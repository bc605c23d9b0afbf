"""The on-disk layout of a twincell log, shared by the writer, the reader and recovery.

A log is an MCAP file with zstd chunks and full indexes. Its first record after the header is the
``twincell`` metadata record (log format version, recorder version, start time, part number); then the
caller's metadata records (session config, seeds, package versions, source revision, policy
checksum) and attachments (robot URDF, config JSON); then the chunks of messages, one channel per topic
(protobuf with the FileDescriptorSet of ``schema_of`` for a contract topic, no schema and
``application/octet-stream`` for any other); at close the ``twincell.counts`` metadata record (per
topic: received, recorded in this file, lost, malformed, published) and the summary.

Here: the record names and MCAP constants, the errors and ``Damage`` a damaged log is reported with,
the ``LogAttachment``/``LogMessage`` values callers see, part names and the metadata check.
"""

from __future__ import annotations

import mimetypes
import struct
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode

from twincell.errors import ConfigError, TwincellError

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


# ---------------------------------------------------------------------------------------------- records

def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
