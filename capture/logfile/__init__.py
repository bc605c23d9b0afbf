"""twincell logs on disk: the MCAP writer the recorder uses, a reader, and recovery of damaged logs.

- ``format``: the layout (record names, MCAP constants), errors, ``Damage``, ``LogAttachment``,
  ``LogMessage``, ``part_path``;
- ``writer``: ``LogWriter`` and ``_McapFile``, its chunked, crash-safe MCAP writer;
- ``reader``: ``LogReader``, ``read_counts`` and ``_scan``, which checks every chunk and names any damage;
- ``recovery``: ``recover``, ``RecoveryReport`` (not ``recover.py``: a submodule named like the
  function would shadow it as an attribute of this package).

Import from here::

    log = LogReader("session.mcap")
    log.metadata()["twincell"]["format_version"]     # '1.0'
    for m in log.messages(topics=["twincell/cell0/robot/state"]):
        m.topic, m.sequence, m.publish_time, m.data   # data: the bytes that were on the bus
    report = recover("broken.mcap", "fixed.mcap")     # RecoveryReport(messages=…, damage_offset=…)
"""

from capture.logfile.format import (COUNTS_METADATA, LOG_METADATA, PROFILE, Damage, LogAttachment, LogDamaged,
                                    LogFormatError, LogMessage, part_path)
from capture.logfile.reader import LogReader, read_counts
from capture.logfile.recovery import RecoveryReport, recover
from capture.logfile.writer import LogWriter

__all__ = ["LogWriter", "LogReader", "LogMessage", "LogAttachment", "Damage", "LogDamaged", "LogFormatError",
           "RecoveryReport", "recover", "part_path", "read_counts", "PROFILE", "COUNTS_METADATA", "LOG_METADATA"]
