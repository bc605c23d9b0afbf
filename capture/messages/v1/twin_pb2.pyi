from capture.messages.v1 import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class TwinState(_message.Message):
    __slots__ = ("header", "step", "tcp_pose", "target_pose", "grasp_pose", "goal_position", "has_obstacle", "obstacle_pose", "d_ro", "d_gt", "d_gp", "stage", "target_seen", "obstacle_seen", "perception_age", "task_done", "halt", "halt_reason")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TCP_POSE_FIELD_NUMBER: _ClassVar[int]
    TARGET_POSE_FIELD_NUMBER: _ClassVar[int]
    GRASP_POSE_FIELD_NUMBER: _ClassVar[int]
    GOAL_POSITION_FIELD_NUMBER: _ClassVar[int]
    HAS_OBSTACLE_FIELD_NUMBER: _ClassVar[int]
    OBSTACLE_POSE_FIELD_NUMBER: _ClassVar[int]
    D_RO_FIELD_NUMBER: _ClassVar[int]
    D_GT_FIELD_NUMBER: _ClassVar[int]
    D_GP_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    TARGET_SEEN_FIELD_NUMBER: _ClassVar[int]
    OBSTACLE_SEEN_FIELD_NUMBER: _ClassVar[int]
    PERCEPTION_AGE_FIELD_NUMBER: _ClassVar[int]
    TASK_DONE_FIELD_NUMBER: _ClassVar[int]
    HALT_FIELD_NUMBER: _ClassVar[int]
    HALT_REASON_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    step: int
    tcp_pose: _header_pb2.Matrix4
    target_pose: _header_pb2.Matrix4
    grasp_pose: _header_pb2.Matrix4
    goal_position: _containers.RepeatedScalarFieldContainer[float]
    has_obstacle: bool
    obstacle_pose: _header_pb2.Matrix4
    d_ro: float
    d_gt: float
    d_gp: float
    stage: int
    target_seen: bool
    obstacle_seen: bool
    perception_age: float
    task_done: bool
    halt: bool
    halt_reason: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., step: _Optional[int] = ..., tcp_pose: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., target_pose: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., grasp_pose: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., goal_position: _Optional[_Iterable[float]] = ..., has_obstacle: _Optional[bool] = ..., obstacle_pose: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., d_ro: _Optional[float] = ..., d_gt: _Optional[float] = ..., d_gp: _Optional[float] = ..., stage: _Optional[int] = ..., target_seen: _Optional[bool] = ..., obstacle_seen: _Optional[bool] = ..., perception_age: _Optional[float] = ..., task_done: _Optional[bool] = ..., halt: _Optional[bool] = ..., halt_reason: _Optional[str] = ...) -> None: ...
