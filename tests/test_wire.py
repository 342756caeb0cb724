"""Raw depth in wire form (`adaptac_collect.contract.wire`) is the same RawImage protobuf would write, and the recorder's
writer takes it wherever it takes a message."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from adaptac_collect.contract import codec, schema, wire
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.writer import EpisodeWriter

T0 = 1_700_000_000_000_000_000


@settings(max_examples=80, deadline=None)
@given(hnp.arrays(np.uint16, st.tuples(st.integers(1, 40), st.integers(1, 40)), elements=st.integers(0, 65535)),
       st.integers(0, 2**62), st.text(max_size=20))
def test_the_wire_form_parses_to_the_message_protobuf_builds(depth, time_ns, frame_id):
    message = wire.raw_depth_message(depth, time_ns, frame_id)
    expected = codec.encode_depth(depth, time_ns, frame_id, codec.DEPTH_RAW)
    parsed = schema.RawImage.FromString(bytes(message.SerializeToString()))
    assert parsed == expected
    assert message.decode() == expected
    np.testing.assert_array_equal(codec.decode_depth(parsed), depth)
    assert message.DESCRIPTOR.full_name == schema.RawImage.DESCRIPTOR.full_name


def test_the_wire_form_is_read_only_and_refuses_what_is_not_contiguous_uint16():
    message = wire.raw_depth_message(np.zeros((2, 3), np.uint16), T0, "camera_main")
    with pytest.raises(TypeError):
        message.data[0] = 1
    for bad in (np.zeros((2, 3), np.float32), np.zeros((2, 3, 1), np.uint16), np.zeros((4, 6), np.uint16)[:, ::2]):
        with pytest.raises(ValueError, match="contiguous uint16"):
            wire.raw_depth_message(bad, T0, "camera_main")


def test_an_episode_written_from_wire_form_reads_back_as_raw_depth(tmp_path):
    depth = np.arange(48 * 64, dtype=np.uint16).reshape(48, 64)
    topic = schema.camera_depth_topic("main")
    info = schema.EpisodeInfo(episode_id="wire", task="t", operator="o", rig="r", hand_side="right", start_time_ns=T0,
                              software_version="test")
    writer = EpisodeWriter(tmp_path / "wire.mcap", info)
    for i in range(3):
        message = codec.encode_depth_for_writing(depth + i, T0 + i, "camera_main", codec.DEPTH_RAW)
        assert isinstance(message, wire.WireMessage)
        writer.write(topic, message, T0 + i)
    with pytest.raises(TypeError, match="carries"):  # a wire-form RawImage is still not a colour image
        writer.write(schema.camera_color_topic("main"), message, T0 + 3)
    path = writer.close()
    with Episode(path) as episode:
        samples = list(episode.messages([topic]))
    assert [s.log_time_ns - T0 for s in samples] == [0, 1, 2]
    for i, sample in enumerate(samples):
        np.testing.assert_array_equal(codec.decode_depth(sample.message), depth + i)
