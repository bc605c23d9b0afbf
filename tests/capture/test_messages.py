"""The message contract: generated code is current, every topic has a schema, headers carry provenance."""

from google.protobuf.descriptor_pb2 import FileDescriptorSet

from capture.messages import TOPICS, Header, RobotState, message_class, schema_of, split_key, topic_key
from capture.messages.generate import stale_files


def test_generated_code_is_not_stale():
    assert stale_files() == [], "run python -m capture.messages.generate and commit the result"


def test_every_topic_has_a_schema_with_its_dependencies():
    for suffix, cls in TOPICS.items():
        name, data = schema_of(cls)
        files = FileDescriptorSet.FromString(data).file
        assert name == cls.DESCRIPTOR.full_name
        assert files[-1].name == cls.DESCRIPTOR.file.name  # dependencies come first
        assert message_class(topic_key("cellA", suffix)) is cls


def test_keys_and_stats_topics():
    assert split_key("twincell/c1/robot/state") == ("c1", "robot/state")
    assert message_class("twincell/c1/stats/plant").DESCRIPTOR.full_name == "twincell.v1.NodeStats"
    assert message_class("twincell/c1/no/such") is None
    assert message_class("other/c1/robot/state") is None


def test_header_round_trip_keeps_inputs():
    msg = RobotState(header=Header(sequence=7, stamp=0.35, episode=2), step=7)
    msg.header.inputs.add(topic="twincell/c/robot/command", sequence=6)
    back = RobotState.FromString(msg.SerializeToString())
    assert back.header.inputs[0].topic.endswith("robot/command") and back.header.inputs[0].sequence == 6
    assert back == msg
