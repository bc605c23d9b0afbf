"""What a log holds: channels, schemas, counts, duration, the session's metadata and each episode.

Two readers give the same answer. An intact log is read through its summary and indexes
(``capture.logfile.reader.IndexedLog``): counts from the statistics, metadata through its indexes, the
episodes from only the chunks that hold the episode topic, each channel's bytes from the message
indexes; a fleet's catalog then costs a few reads per log. A log without a usable summary (a killed
recorder's, a damaged one) is scanned record by record (``LogReader``), which reads around damage and
says where it is.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from capture.logfile import COUNTS_METADATA, LogMessage, LogReader
from capture.logfile.reader import IndexedLog, SummaryUnusable
from capture.messages import OUTCOME_NAMES, EpisodeEvent

__all__ = ["log_info", "indexed_info", "scan_info", "EPISODE_SUFFIX"]

EPISODE_SUFFIX = "/episode"


def log_info(path: str | Path, progress: bool = False, *, scan: bool = False, channel_bytes: bool = True) -> dict:
    """A summary of one log: from its MCAP summary and indexes when it has a usable one, else read
    tolerantly record by record (a damaged file reports what can be read and where it breaks); the
    result is the same. ``scan``: always read record by record, checking every chunk. ``progress``
    shows a bar over the file's bytes while scanning. ``channel_bytes=False`` saves reading the message
    indexes: each channel's ``bytes`` is then None when the summary was read."""
    if not scan:
        try:
            return indexed_info(path, channel_bytes)
        except SummaryUnusable:
            pass  # the scanner reads it, and names any damage
    return scan_info(path, progress)


def indexed_info(path: str | Path, channel_bytes: bool = True) -> dict:
    """``log_info`` from the log's summary and indexes; raises ``SummaryUnusable`` when it has none it
    can trust (then ``scan_info`` reads it)."""
    log = IndexedLog(path)
    channels = log.channels()
    sizes = log.channel_bytes() if channel_bytes else {}
    for topic, row in channels.items():
        row["bytes"] = sizes.get(topic) if channel_bytes else None
    episodes = _episodes(log.messages(t for t in channels if t.endswith(EPISODE_SUFFIX)))
    span = log.time_range
    meta = log.metadata()
    counts = {topic: json.loads(value) for topic, value in meta.get(COUNTS_METADATA, {}).items()}
    return _info(path, log.format_version, (span[1] - span[0]) if span else None, channels, meta, episodes,
                 counts, [])


def scan_info(path: str | Path, progress: bool = False) -> dict:
    """``log_info`` by reading every record (every chunk decompressed and its CRC checked)."""
    reader = LogReader(path, strict=False)
    channels: dict[str, dict] = {}
    first = last = None
    events = []
    for m in reader.messages(progress=progress):
        row = channels.setdefault(m.topic, {"schema": m.schema_name or None, "encoding": m.message_encoding,
                                            "messages": 0, "bytes": 0})
        row["messages"] += 1
        row["bytes"] += len(m.data)
        first = m.log_time if first is None else min(first, m.log_time)
        last = m.log_time if last is None else max(last, m.log_time)
        if m.topic.endswith(EPISODE_SUFFIX):
            events.append(m)
    damage = [{"offset": d.offset, "reason": d.reason} for d in reader.damage]
    return _info(path, reader.format_version, (last - first) if first is not None else None,
                 dict(sorted(channels.items())), reader.metadata(), _episodes(events), reader.counts(), damage)


def _episodes(messages: Iterable[LogMessage]) -> list[dict]:
    """Each episode's task, world and seed (its start event) and outcome, steps and seconds (its end)."""
    episodes: dict[int, dict] = {}
    for m in messages:
        try:
            event = EpisodeEvent.FromString(m.data)
        except Exception:  # a malformed event is counted as a message, not an episode
            continue
        ep = episodes.setdefault(event.header.episode, {"episode": event.header.episode})
        if event.start:
            world = json.loads(event.world_json or "{}")
            ep.update(task=event.task, obstacle=world.get("obstacle"), motion=world.get("motion"))
            if event.real_world:  # the real world has no seed: the episode says so instead
                ep["world"] = "real"
            else:
                ep["seed"] = event.seed
        else:
            ep.update(outcome=OUTCOME_NAMES.get(event.outcome, "unknown"), steps=event.steps,
                      seconds=round(event.duration, 3))
    return [episodes[k] for k in sorted(episodes)]


def _info(path, format_version, span_ns, channels, meta, episodes, counts, damage) -> dict:
    return {
        "file": str(path), "bytes": Path(path).stat().st_size, "format_version": format_version,
        "duration_s": round(span_ns / 1e9, 3) if span_ns is not None else 0.0,
        "messages": sum(c["messages"] for c in channels.values()), "channels": channels,
        "metadata": meta, "world": meta.get("session", {}).get("world", "simulated"),
        "episodes": episodes,
        "lost": sum(int(c.get("lost") or 0) for c in counts.values()),
        "malformed": sum(int(c.get("malformed") or 0) for c in counts.values()),
        "damage": damage,
    }
