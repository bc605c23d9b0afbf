"""The Zenoh bus of a cell: sessions, sequenced publishers and accounting subscribers.

Every sample carries a 16-byte attachment: the topic's sequence number and the publisher's wall-clock
time (ns). The payload is the message's protobuf bytes, untouched from publisher to log: the recorder
writes what it receives and never re-encodes. Subscribers count what they receive per topic and the
gaps in the sequence numbers (messages lost in transport), and a payload that does not parse is counted
as malformed, never raised into the node.

Defaults: peer mode on loopback, multicast scouting off, explicit endpoints. A session's peers find each
other by connecting to one listening endpoint (gossip does the rest); ``connect`` to a router instead to
spread cells over machines. Every cell has its own key space ``twincell/<cell>/…``.

Across machines, ``BusConfig.zenoh_config`` names a Zenoh configuration file (a router, TLS, access
control: docs/bus-security.md). The file is the base and wins: twincell's own mode, endpoints and
scouting apply only to the keys the file leaves at Zenoh's default.
"""

from __future__ import annotations

import json
import queue
import re
import socket
import struct
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import zenoh

from capture.messages import Message, message_class, topic_key
from twincell.errors import ConfigError

__all__ = ["BusConfig", "Bus", "Publisher", "Subscription", "Sample", "free_port", "within", "pack_attachment",
           "unpack_attachment", "ATTACHMENT_SIZE", "zenoh_message"]

_ATTACHMENT = struct.Struct("<QQ")  # sequence, publish time (ns since the epoch)
ATTACHMENT_SIZE = _ATTACHMENT.size
_CELL_NAME = re.compile(r"^[A-Za-z0-9_\-]+$")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream)/.+")
_ZENOH_SOURCE = re.compile(r"\s+at /\S+\.rs:\d+\.?\s*$")   # the Rust source line zenoh appends to its errors


def pack_attachment(sequence: int, publish_ns: int) -> bytes:
    return _ATTACHMENT.pack(sequence, publish_ns)


def unpack_attachment(data: bytes | None) -> tuple[int, int] | None:
    """(sequence, publish ns), or None when the attachment is missing or not ours."""
    if data is None or len(data) != ATTACHMENT_SIZE:
        return None
    return _ATTACHMENT.unpack(data)


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass(frozen=True)
class BusConfig:
    """Where a node's Zenoh session listens and connects. ``mode``: peer (default), client (through a
    router at ``connect``) or router (a session's hub: it forwards between peers that have not linked
    up directly yet).

    ``zenoh_config``: a Zenoh configuration file (JSON5, JSON or YAML, as Zenoh reads them) that is the
    base of the session's configuration. Whatever it sets wins; twincell's ``mode``, ``listen``,
    ``connect`` and ``multicast_scouting`` fill only the keys it leaves at Zenoh's default (``mode``,
    ``listen/endpoints``, ``connect/endpoints``, ``scouting/multicast/enabled``): a file's router, TLS
    endpoints and access control are never overridden by twincell's loopback defaults. The path is made
    absolute here, so that node processes find it wherever they run."""

    cell: str = "cell0"
    mode: str = "peer"
    listen: tuple[str, ...] = ("tcp/127.0.0.1:0",)
    connect: tuple[str, ...] = ()
    multicast_scouting: bool = False
    zenoh_config: str | None = None

    def __post_init__(self) -> None:
        if not _CELL_NAME.match(self.cell):
            raise ConfigError(f"cell name {self.cell!r} must be letters, digits, '_' or '-' (it is a key chunk)")
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"bus mode must be 'peer', 'client' or 'router', got {self.mode!r}")
        for endpoint in (*self.listen, *self.connect):
            if not _ENDPOINT.match(endpoint):
                raise ConfigError(f"bad endpoint {endpoint!r}; endpoints look like tcp/127.0.0.1:7447")
        if self.zenoh_config is not None:
            path = Path(self.zenoh_config).expanduser()
            if not path.is_file():
                raise ConfigError(f"Zenoh configuration {self.zenoh_config}: no such file")
            object.__setattr__(self, "zenoh_config", str(path.resolve()))
        # Checked on the merged configuration: a file may be what gives a client its router.
        self.to_zenoh()

    def to_dict(self) -> dict:
        """The JSON form nodes get (``--bus``, the session's settings); ``zenoh_config`` only when set,
        so that the bus record of logs without one stays as it was."""
        data = {"cell": self.cell, "mode": self.mode, "listen": list(self.listen), "connect": list(self.connect),
                "multicast_scouting": self.multicast_scouting}
        if self.zenoh_config is not None:
            data["zenoh_config"] = self.zenoh_config
        return data

    @classmethod
    def from_dict(cls, data: dict) -> "BusConfig":
        return cls(cell=data.get("cell", "cell0"), mode=data.get("mode", "peer"),
                   listen=tuple(data.get("listen", ("tcp/127.0.0.1:0",))), connect=tuple(data.get("connect", ())),
                   multicast_scouting=bool(data.get("multicast_scouting", False)),
                   zenoh_config=data.get("zenoh_config"))

    def _base(self) -> zenoh.Config:
        """The file's configuration (Zenoh's defaults where it is silent), or Zenoh's defaults."""
        if self.zenoh_config is None:
            return zenoh.Config()
        try:
            return zenoh.Config.from_file(self.zenoh_config)
        except zenoh.ZError as exc:
            raise ConfigError(f"Zenoh configuration {self.zenoh_config}: Zenoh does not accept it: "
                              f"{zenoh_message(exc)}") from exc

    def to_zenoh(self) -> zenoh.Config:
        """The session's zenoh.Config: the file (if any), then twincell's settings on the keys it left unset."""
        conf, default = self._base(), zenoh.Config()

        def unset(key: str) -> bool:
            return conf.get_json(key) == default.get_json(key)

        def put(key: str, value: object) -> None:
            if unset(key):
                conf.insert_json5(key, json.dumps(value))

        put("mode", self.mode)
        mode = json.loads(conf.get_json("mode"))
        if mode != "client":
            put("listen/endpoints", list(self.listen))
        put("connect/endpoints", list(self.connect))
        put("scouting/multicast/enabled", self.multicast_scouting)
        if mode == "client":
            connect = json.loads(conf.get_json("connect/endpoints"))
            if not (connect.get("client") if isinstance(connect, dict) else connect):
                where = f", and {self.zenoh_config} names none" if self.zenoh_config else ""
                raise ConfigError(f"client mode needs a router to connect to (connect=tcp/HOST:PORT){where}")
        return conf


def zenoh_message(exc: Exception) -> str:
    """Zenoh's error text on one line (the CLI prints an error as one), without the Rust source location
    it ends with and the gutter lines of a parse error's picture."""
    lines = [line.strip() for line in _ZENOH_SOURCE.sub("", str(exc)).splitlines()]
    return " ".join(line for line in lines if not re.fullmatch(r"\|?[\s^-]*", line))


class Sample(NamedTuple):
    """One received message: its key, payload bytes, sequence, publisher's and our wall-clock times (ns)."""

    key: str
    payload: bytes
    sequence: int
    publish_ns: int
    receive_ns: int


@dataclass
class TopicCounts:
    published: int = 0
    received: int = 0
    malformed: int = 0
    lost: int = 0


class Publisher:
    """A topic's publisher: numbers its messages from 1 and stamps the publish time.

    ``key`` instead of ``suffix``: publish on that full key, whatever cell it names (playback keeps a
    log's own keys)."""

    def __init__(self, bus: "Bus", suffix: str | None = None, *, key: str | None = None) -> None:
        if (suffix is None) == (key is None):
            raise ConfigError("a publisher takes a topic suffix or a full key, one of the two")
        self.key = topic_key(bus.config.cell, suffix) if key is None else key
        self._bus = bus
        self._pub = bus.session.declare_publisher(self.key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                  reliability=zenoh.Reliability.RELIABLE)
        self.sequence = 0

    def put(self, message: Message | bytes, sequence: int | None = None) -> int:
        """Publish a message (or its bytes, as they are); returns the sequence number it went with."""
        payload = message if isinstance(message, (bytes, bytearray)) else message.SerializeToString(deterministic=True)
        self.sequence = self.sequence + 1 if sequence is None else int(sequence)
        self._pub.put(bytes(payload), attachment=pack_attachment(self.sequence, time.time_ns()))
        self._bus.counts[self.key].published += 1
        return self.sequence

    def next_sequence(self) -> int:
        """The sequence number the next ``put`` will use (cores write it into their headers)."""
        return self.sequence + 1

    def matched(self) -> bool:
        """Whether a subscriber to this key is known now (what is put before that goes to nobody)."""
        return bool(self._pub.matching_status.matching)


class Subscription:
    """Everything published on a key expression, in arrival order, in an unbounded queue (nothing is
    dropped on our side; Zenoh's reliable transport blocks the publisher instead).

    A ``queue.Queue``, not a ``SimpleQueue``: CPython 3.11's ``SimpleQueue.get(timeout=...)`` blocks for
    ever when a signal interrupts its wait while another thread holds the GIL and the deadline passes
    meanwhile (it then waits with a negative timeout, which means no timeout). A recorder waiting on an
    idle bus lost its SIGTERM that way one time in three."""

    def __init__(self, bus: "Bus", key_exprs: list[str]) -> None:
        self._bus = bus
        self._queue: queue.Queue[Sample] = queue.Queue()
        self._last: dict[str, int] = {}
        self._subs = [bus.session.declare_subscriber(k, self._on_sample) for k in key_exprs]

    def _on_sample(self, sample: zenoh.Sample) -> None:
        now = time.time_ns()
        key = str(sample.key_expr)
        meta = unpack_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        sequence, publish_ns = meta if meta is not None else (0, 0)
        counts = self._bus.counts[key]
        counts.received += 1
        last = self._last.get(key)
        if meta is not None and last is not None and sequence > last + 1:
            counts.lost += sequence - last - 1
        if meta is not None:
            self._last[key] = sequence
        self._queue.put(Sample(key, sample.payload.to_bytes(), sequence, publish_ns, now))

    def get(self, timeout: float | None = None) -> Sample | None:
        """The next sample, waiting up to ``timeout`` seconds (None: forever); None on timeout."""
        try:
            return self._queue.get(timeout=timeout) if timeout is None or timeout > 0 else self._queue.get_nowait()
        except queue.Empty:
            return None

    def drain(self) -> list[Sample]:
        out = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def close(self, timeout: float = 5.0) -> bool:
        """Undeclare; False when Zenoh did not return within ``timeout`` s (the caller goes on)."""
        return within(timeout, lambda: [sub.undeclare() for sub in self._subs])


def within(timeout: float, fn: Callable[[], object]) -> bool:
    """Run ``fn`` in a daemon thread and wait at most ``timeout`` s for it: Zenoh's undeclare and close
    have been seen to hang at shutdown (once in a CI run), and what must be finished after them (a log's
    footer, a node's last words) must not wait forever. True when ``fn`` returned in time."""
    done = threading.Event()

    def run() -> None:
        try:
            fn()
        finally:
            done.set()

    threading.Thread(target=run, name="zenoh-close", daemon=True).start()
    if not done.wait(timeout):
        print(f"bus: a Zenoh close did not return within {timeout:.0f} s; going on without it", file=sys.stderr,
              flush=True)
        return False
    return True


class Bus:
    """One Zenoh session of one node of a cell."""

    def __init__(self, config: BusConfig, node: str = "node") -> None:
        self.config = config
        self.node = node
        try:
            self.session = zenoh.open(config.to_zenoh())
        except zenoh.ZError as exc:
            if config.zenoh_config is None:
                raise ConfigError(f"cannot open a Zenoh session with {config.to_dict()}: {zenoh_message(exc)}") from exc
            ours = {k: v for k, v in config.to_dict().items() if k != "zenoh_config"}
            raise ConfigError(
                f"cannot open a Zenoh session with {config.zenoh_config} (twincell's {ours} where it is silent): "
                f"{zenoh_message(exc)}; check that the router is up at the file's connect endpoint, that its "
                f"certificate names that host, and that this node's certificate and key files are there and "
                f"signed by the CA the router trusts (docs/bus-security.md)") from exc
        self.counts: dict[str, TopicCounts] = defaultdict(TopicCounts)
        self._token = None

    def announce(self) -> None:
        """Declare this node alive (call it once its subscriptions are in place: a session starts the
        plant only when every node it waits for is alive, so that nothing is published to nobody)."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(topic_key(self.config.cell, f"node/{self.node}"))

    def key(self, suffix: str) -> str:
        return topic_key(self.config.cell, suffix)

    def publisher(self, suffix: str) -> Publisher:
        return Publisher(self, suffix)

    def subscribe(self, *suffix_patterns: str) -> Subscription:
        """Subscribe to ``twincell/<cell>/<pattern>`` for each pattern (Zenoh wildcards allowed: ``**``),
        all into one queue in arrival order."""
        if not suffix_patterns:
            raise ConfigError("subscribe needs at least one topic pattern")
        return Subscription(self, [self.key(p) for p in suffix_patterns])

    def decode(self, sample: Sample, expected: type[Message] | None = None) -> Message | None:
        """The sample's message, or None (counted as malformed) when its bytes do not parse."""
        cls = expected or message_class(sample.key)
        if cls is None:
            self.counts[sample.key].malformed += 1
            return None
        message = cls()
        try:
            message.ParseFromString(sample.payload)
        except Exception:  # protobuf's DecodeError and friends: a bad payload must never stop the node
            self.counts[sample.key].malformed += 1
            return None
        return message

    def nodes_alive(self, timeout: float = 1.0) -> set[str]:
        """Names of the nodes of this cell whose liveliness tokens are visible now."""
        prefix = topic_key(self.config.cell, "node/")
        names = set()
        for reply in self.session.liveliness().get(prefix + "*", timeout=timeout):
            if reply.ok is not None:
                names.add(str(reply.ok.key_expr)[len(prefix):])
        return names

    def wait_for_nodes(self, names: set[str], timeout: float, stop=None) -> set[str]:
        """Wait until every named node is alive; returns those still missing at the timeout (or when
        ``stop``, an Event, is set)."""
        deadline = time.monotonic() + timeout
        missing = set(names)
        while missing and time.monotonic() < deadline and not (stop is not None and stop.is_set()):
            missing = set(names) - self.nodes_alive(timeout=0.5)
            if missing:
                time.sleep(0.05)
        return missing

    def close(self, timeout: float = 5.0) -> bool:
        """Close the session; False when Zenoh did not return within ``timeout`` s."""

        def close() -> None:
            try:
                if self._token is not None:
                    self._token.undeclare()
            finally:
                self.session.close()

        return within(timeout, close)

