from capture.messages.v1 import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class PlannerMode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    PLANNER_MODE_UNSPECIFIED: _ClassVar[PlannerMode]
    PLANNER_MODE_GEOMETRY: _ClassVar[PlannerMode]
    PLANNER_MODE_RL: _ClassVar[PlannerMode]
    PLANNER_MODE_HALT: _ClassVar[PlannerMode]
PLANNER_MODE_UNSPECIFIED: PlannerMode
PLANNER_MODE_GEOMETRY: PlannerMode
PLANNER_MODE_RL: PlannerMode
PLANNER_MODE_HALT: PlannerMode

class PlannerDecision(_message.Message):
    __slots__ = ("header", "step", "mode", "stage", "d_ro", "d_t", "observation", "action", "phase", "tcp_goal", "reachable", "reward", "halt_reason", "task_zone")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    MODE_FIELD_NUMBER: _ClassVar[int]
    STAGE_FIELD_NUMBER: _ClassVar[int]
    D_RO_FIELD_NUMBER: _ClassVar[int]
    D_T_FIELD_NUMBER: _ClassVar[int]
    OBSERVATION_FIELD_NUMBER: _ClassVar[int]
    ACTION_FIELD_NUMBER: _ClassVar[int]
    PHASE_FIELD_NUMBER: _ClassVar[int]
    TCP_GOAL_FIELD_NUMBER: _ClassVar[int]
    REACHABLE_FIELD_NUMBER: _ClassVar[int]
    REWARD_FIELD_NUMBER: _ClassVar[int]
    HALT_REASON_FIELD_NUMBER: _ClassVar[int]
    TASK_ZONE_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    step: int
    mode: PlannerMode
    stage: int
    d_ro: float
    d_t: float
    observation: _containers.RepeatedScalarFieldContainer[float]
    action: _containers.RepeatedScalarFieldContainer[float]
    phase: str
    tcp_goal: _header_pb2.Matrix4
    reachable: bool
    reward: float
    halt_reason: str
    task_zone: bool
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., step: _Optional[int] = ..., mode: _Optional[_Union[PlannerMode, str]] = ..., stage: _Optional[int] = ..., d_ro: _Optional[float] = ..., d_t: _Optional[float] = ..., observation: _Optional[_Iterable[float]] = ..., action: _Optional[_Iterable[float]] = ..., phase: _Optional[str] = ..., tcp_goal: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., reachable: _Optional[bool] = ..., reward: _Optional[float] = ..., halt_reason: _Optional[str] = ..., task_zone: _Optional[bool] = ...) -> None: ...
