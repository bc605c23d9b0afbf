from capture.messages.v1 import header_pb2 as _header_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Detection(_message.Message):
    __slots__ = ("label", "kind", "pose", "score", "pixel_count", "scores")
    class ScoresEntry(_message.Message):
        __slots__ = ("key", "value")
        KEY_FIELD_NUMBER: _ClassVar[int]
        VALUE_FIELD_NUMBER: _ClassVar[int]
        key: str
        value: float
        def __init__(self, key: _Optional[str] = ..., value: _Optional[float] = ...) -> None: ...
    LABEL_FIELD_NUMBER: _ClassVar[int]
    KIND_FIELD_NUMBER: _ClassVar[int]
    POSE_FIELD_NUMBER: _ClassVar[int]
    SCORE_FIELD_NUMBER: _ClassVar[int]
    PIXEL_COUNT_FIELD_NUMBER: _ClassVar[int]
    SCORES_FIELD_NUMBER: _ClassVar[int]
    label: str
    kind: str
    pose: _header_pb2.Matrix4
    score: float
    pixel_count: int
    scores: _containers.ScalarMap[str, float]
    def __init__(self, label: _Optional[str] = ..., kind: _Optional[str] = ..., pose: _Optional[_Union[_header_pb2.Matrix4, _Mapping]] = ..., score: _Optional[float] = ..., pixel_count: _Optional[int] = ..., scores: _Optional[_Mapping[str, float]] = ...) -> None: ...

class UnknownObject(_message.Message):
    __slots__ = ("centroid", "extent", "pixel_count", "best_label", "best_score")
    CENTROID_FIELD_NUMBER: _ClassVar[int]
    EXTENT_FIELD_NUMBER: _ClassVar[int]
    PIXEL_COUNT_FIELD_NUMBER: _ClassVar[int]
    BEST_LABEL_FIELD_NUMBER: _ClassVar[int]
    BEST_SCORE_FIELD_NUMBER: _ClassVar[int]
    centroid: _containers.RepeatedScalarFieldContainer[float]
    extent: _containers.RepeatedScalarFieldContainer[float]
    pixel_count: int
    best_label: str
    best_score: float
    def __init__(self, centroid: _Optional[_Iterable[float]] = ..., extent: _Optional[_Iterable[float]] = ..., pixel_count: _Optional[int] = ..., best_label: _Optional[str] = ..., best_score: _Optional[float] = ...) -> None: ...

class Detections(_message.Message):
    __slots__ = ("header", "camera_sequence", "detections", "unknown", "reason", "ground_truth", "halt", "halt_reason")
    HEADER_FIELD_NUMBER: _ClassVar[int]
    CAMERA_SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    DETECTIONS_FIELD_NUMBER: _ClassVar[int]
    UNKNOWN_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    GROUND_TRUTH_FIELD_NUMBER: _ClassVar[int]
    HALT_FIELD_NUMBER: _ClassVar[int]
    HALT_REASON_FIELD_NUMBER: _ClassVar[int]
    header: _header_pb2.Header
    camera_sequence: int
    detections: _containers.RepeatedCompositeFieldContainer[Detection]
    unknown: _containers.RepeatedCompositeFieldContainer[UnknownObject]
    reason: str
    ground_truth: bool
    halt: bool
    halt_reason: str
    def __init__(self, header: _Optional[_Union[_header_pb2.Header, _Mapping]] = ..., camera_sequence: _Optional[int] = ..., detections: _Optional[_Iterable[_Union[Detection, _Mapping]]] = ..., unknown: _Optional[_Iterable[_Union[UnknownObject, _Mapping]]] = ..., reason: _Optional[str] = ..., ground_truth: _Optional[bool] = ..., halt: _Optional[bool] = ..., halt_reason: _Optional[str] = ...) -> None: ...
