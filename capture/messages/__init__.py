"""The message contract: which protobuf type travels on which topic, and how a log describes it.

One Zenoh key space per cell, ``twincell/<cell>/<suffix>``; an MCAP channel's topic is the key. Foxglove
schemas where one fits (images, calibration, transforms, poses, scene), project schemas
(``capture/messages/v1/*.proto``) for the rest. Regenerate the Python code after editing a .proto with
``python -m capture.messages.generate`` (a test fails when the checked-in code is stale).
"""

from __future__ import annotations

from functools import cache

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import Message

from capture.messages.v1.events_pb2 import EpisodeEvent, EpisodeOutcome, NodeStats, SafetyEvent, TopicCount
from capture.messages.v1.header_pb2 import Header, InputRef, Matrix4
from capture.messages.v1.perception_pb2 import Detection, Detections, UnknownObject
from capture.messages.v1.planner_pb2 import PlannerDecision, PlannerMode
from capture.messages.v1.robot_pb2 import RobotCommand, RobotState
from capture.messages.v1.twin_pb2 import TwinState
from twincell.errors import ConfigError

__all__ = ["LOG_FORMAT_VERSION", "KEY_ROOT", "TOPICS", "topic_key", "split_key", "message_class", "schema_of",
           "Header", "InputRef", "Matrix4", "RobotState", "RobotCommand", "TwinState", "PlannerDecision",
           "PlannerMode", "Detections", "Detection", "UnknownObject", "EpisodeEvent", "EpisodeOutcome",
           "SafetyEvent", "NodeStats", "TopicCount", "RawImage", "CameraCalibration", "FrameTransforms",
           "PosesInFrame", "SceneUpdate", "Message", "OUTCOME_NAMES"]

# How the log, the CLI and reports name an episode's outcome.
OUTCOME_NAMES = {EpisodeOutcome.EPISODE_OUTCOME_SUCCESS: "success", EpisodeOutcome.EPISODE_OUTCOME_COLLISION: "collision",
                 EpisodeOutcome.EPISODE_OUTCOME_OVERTIME: "overtime", EpisodeOutcome.EPISODE_OUTCOME_ABORTED: "aborted"}

# Version of the log layout (topics, schemas, metadata names). Written into every log's first record;
# readers refuse a log whose major version they do not know.
LOG_FORMAT_VERSION = "1.0"
KEY_ROOT = "twincell"

# topic suffix -> message type. ``stats/<node>`` is matched by its prefix.
TOPICS: dict[str, type[Message]] = {
    "camera/color": RawImage,
    "camera/depth": RawImage,
    "camera/calibration": CameraCalibration,
    "tf": FrameTransforms,
    "robot/state": RobotState,
    "robot/command": RobotCommand,
    "plant/truth": Detections,
    "perception/detections": Detections,
    "perception/obstacle": Detections,
    "perception/poses": PosesInFrame,
    "safety": SafetyEvent,
    "twin/state": TwinState,
    "twin/scene": SceneUpdate,
    "planner/decision": PlannerDecision,
    "episode": EpisodeEvent,
    "stats": NodeStats,
}


def topic_key(cell: str, suffix: str) -> str:
    """The key expression of a topic of a cell: ``twincell/<cell>/<suffix>``."""
    return f"{KEY_ROOT}/{cell}/{suffix}"


def split_key(key: str) -> tuple[str, str]:
    """(cell, suffix) of a twincell key; a key outside the key space is an error."""
    parts = str(key).split("/", 2)
    if len(parts) < 3 or parts[0] != KEY_ROOT or not parts[1] or not parts[2]:
        raise ConfigError(f"{key!r} is not a twincell topic; topics look like {KEY_ROOT}/<cell>/<name>")
    return parts[1], parts[2]


def message_class(key: str) -> type[Message] | None:
    """The message type of a key, or None for a topic outside the contract."""
    try:
        _, suffix = split_key(key)
    except ConfigError:
        return None
    if suffix in TOPICS:
        return TOPICS[suffix]
    head = suffix.split("/", 1)[0]
    return TOPICS.get(head) if head == "stats" else None


@cache
def schema_of(cls: type[Message]) -> tuple[str, bytes]:
    """(full name, serialized FileDescriptorSet) of a message type: what an MCAP protobuf schema holds."""
    from mcap_protobuf.schema import build_file_descriptor_set

    return cls.DESCRIPTOR.full_name, build_file_descriptor_set(cls).SerializeToString()
