"""Lossless depth, raw 16UC1 or 16-bit PNG: the codec round-trips every value, the recorder writes either
(`--set recorder.depth_encoding=png`), and the reader, the policy dataset, our viewer and Rerun's own MCAP importer
read real sim episodes recorded both ways alike."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from test_viewer_support import column_values, rrd_rows, run_cli

from adaptac_collect.config_io import ConfigError
from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from adaptac_collect.contract.writer import EpisodeWriter
from adaptac_collect.session.record_config import load_record_config
from episode_factory import REPO
from viewer import entities as E
from viewer.config import ViewConfig

T0 = 1_700_000_000_000_000_000
DEPTH = schema.camera_depth_topic("main")
SECONDS = 1.5


def depth_images():
    shapes = st.tuples(st.integers(1, 48), st.integers(1, 48))
    return hnp.arrays(np.uint16, shapes, elements=st.integers(0, 65535))


@settings(max_examples=60, deadline=None)
@given(depth_images(), st.sampled_from(codec.DEPTH_ENCODINGS))
def test_every_depth_value_round_trips_in_both_encodings(depth, encoding):
    message = codec.encode_depth(depth, T0 + 5, "camera_main", encoding)
    expected = schema.CompressedImage if encoding == codec.DEPTH_PNG else schema.RawImage
    assert type(message).DESCRIPTOR.full_name == expected.DESCRIPTOR.full_name
    again = type(message).FromString(message.SerializeToString())
    np.testing.assert_array_equal(codec.decode_depth(again), depth)
    assert (again.timestamp.seconds, again.timestamp.nanos) == divmod(T0 + 5, 1_000_000_000)
    if encoding == codec.DEPTH_PNG:  # a plain 16-bit greyscale PNG, as any PNG reader sees it
        assert again.format == "png"
        np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(again.data, np.uint8), cv2.IMREAD_UNCHANGED), depth)


def test_depth_that_is_not_16_bit_single_channel_png_is_refused():
    def png(image):
        return schema.CompressedImage(data=cv2.imencode(".png", image)[1].tobytes(), format="png")

    with pytest.raises(codec.DecodeError, match="expected 16-bit single-channel"):
        codec.decode_depth(png(np.zeros((4, 4), np.uint8)))
    with pytest.raises(codec.DecodeError, match="expected 16-bit single-channel"):
        codec.decode_depth(png(np.zeros((4, 4, 3), np.uint16)))
    with pytest.raises(codec.DecodeError, match="does not decode"):
        codec.decode_depth(schema.CompressedImage(data=b"\x89PNG not really", format="png"))
    jpeg = schema.CompressedImage(data=cv2.imencode(".jpg", np.zeros((4, 4), np.uint8))[1].tobytes(), format="jpeg")
    with pytest.raises(codec.DecodeError, match="format 'jpeg', expected png"):
        codec.decode_depth(jpeg)
    with pytest.raises(ValueError, match="unknown depth encoding 'jpeg'"):
        codec.encode_depth(np.zeros((2, 2), np.uint16), T0, "camera_main", "jpeg")


def test_an_unknown_depth_encoding_in_the_record_config_names_the_key_and_the_choices():
    assert load_record_config(None, ["recorder.depth_encoding=png"]).recorder.depth_encoding == "png"
    with pytest.raises(ConfigError, match=r"recorder: unknown depth encoding 'jpeg': use one of raw, png"):
        load_record_config(None, ["recorder.depth_encoding=jpeg"])


def test_a_depth_topic_keeps_one_encoding_for_the_whole_episode(tmp_path):
    from test_episode_contract import make_info

    writer = EpisodeWriter(tmp_path / "mixed.mcap", make_info())
    depth = np.arange(12, dtype=np.uint16).reshape(3, 4)
    writer.write(DEPTH, codec.encode_depth(depth, T0, "camera_main", "png"), T0)
    with pytest.raises(TypeError, match="already carries foxglove.CompressedImage, not foxglove.RawImage"):
        writer.write(DEPTH, codec.encode_depth(depth, T0 + 1, "camera_main", "raw"), T0 + 1)
    with pytest.raises(TypeError, match="carries foxglove.CompressedImage, not foxglove.RawImage"):
        writer.write(schema.camera_color_topic("main"), codec.encode_depth(depth, T0, "camera_main", "raw"), T0)
    writer.close()
    with Episode(tmp_path / "mixed.mcap") as episode:
        assert episode.topics()[DEPTH].schema_name == "foxglove.CompressedImage"
        (sample,) = list(episode.messages(DEPTH))
        np.testing.assert_array_equal(codec.decode_depth(sample.message), depth)


# ---- real sim episodes recorded both ways ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """The same lockstep sim episode (deterministic: sim time is the clock) recorded with raw and with PNG depth."""
    out = tmp_path_factory.mktemp("depth_encodings")
    paths = {encoding: out / f"{encoding}.mcap" for encoding in codec.DEPTH_ENCODINGS}
    procs = [subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "record", "--rig", "sim", "--duration",
                               str(SECONDS), "--output", str(path), "--quiet", "--set",
                               f"recorder.depth_encoding={encoding}"], cwd=REPO, stdout=subprocess.PIPE,
                              stderr=subprocess.STDOUT) for encoding, path in paths.items()]
    for proc in procs:
        output, _ = proc.communicate(timeout=180)
        assert proc.returncode == 0, output.decode()
    return paths


def _png(row) -> np.ndarray:
    """One .rrd row of a blob column (a list holding the blob) -> the PNG's pixels."""
    return cv2.imdecode(np.frombuffer(bytes(row[0]), np.uint8), cv2.IMREAD_UNCHANGED)


def _depth_frames(path) -> tuple[str, list[int], list[np.ndarray]]:
    with Episode(path) as episode:
        samples = list(episode.messages(DEPTH))
        return (episode.topics()[DEPTH].schema_name, [s.log_time_ns for s in samples],
                [codec.decode_depth(s.message) for s in samples])


def test_the_reader_returns_the_same_depth_from_both_recordings(recorded):
    raw_schema, raw_times, raw = _depth_frames(recorded["raw"])
    png_schema, png_times, png = _depth_frames(recorded["png"])
    assert (raw_schema, png_schema) == ("foxglove.RawImage", "foxglove.CompressedImage")
    assert np.array_equal(np.diff(raw_times), np.diff(png_times)) and len(raw) == round(SECONDS * 30)
    for a, b in zip(raw, png):
        assert b.dtype == np.uint16 and (a > 0).any()
        np.testing.assert_array_equal(a, b)
    with Episode(recorded["png"]) as episode:
        assert episode.info.schema_version == schema.SCHEMA_VERSION == "1.1"


def test_the_policy_dataset_extracts_the_same_arrays_from_both(recorded):
    from policy.data import extract
    from policy.data_config import DataConfig

    config = DataConfig().with_workspace("sim")
    raw, _ = extract.extract_episode(recorded["raw"], config)
    png, _ = extract.extract_episode(recorded["png"], config)
    assert raw.keys() == png.keys() and raw["obs_valid"].any()
    for key in raw:  # the two recordings started at different wall-clock instants: times compare relative
        offset = raw[key][0] - png[key][0] if key.endswith("time_ns") else 0
        np.testing.assert_array_equal(raw[key], png[key] + offset, err_msg=key)


def test_our_viewer_passes_png_depth_through_and_builds_the_same_point_cloud(recorded, tmp_path):
    config = ViewConfig()
    rrds = {}
    for encoding, path in recorded.items():
        rrds[encoding] = tmp_path / f"{encoding}.rrd"
        run_cli("view", path, "--save", rrds[encoding])
    raw_rows, raw_static, raw_data = rrd_rows(rrds["raw"])
    png_rows, png_static, png_data = rrd_rows(rrds["png"])
    _, _, frames = _depth_frames(recorded["png"])
    depth = E.depth_entity("main")
    assert png_static[(depth, "EncodedDepthImage:media_type")] == 1 and (depth, "DepthImage:buffer") not in png_rows
    blobs = column_values(png_data, depth, "EncodedDepthImage:blob")
    assert len(blobs) == png_rows[(depth, "EncodedDepthImage:blob")] == math.ceil(len(frames) / config.depth_image_every)
    for k, blob in enumerate(blobs):  # every n-th recorded frame, untouched, full resolution
        np.testing.assert_array_equal(_png(blob), frames[k * config.depth_image_every])
    assert raw_rows[(depth, "DepthImage:buffer")] == len(blobs)
    cloud = (E.pointcloud_entity("main"), "Points3D:positions")
    assert png_rows[cloud] == raw_rows[cloud] > 0
    assert column_values(png_data, *cloud) == column_values(raw_data, *cloud)
    others = {k: v for k, v in raw_rows.items() if k[0] != depth}
    assert others == {k: v for k, v in png_rows.items() if k[0] != depth}


def test_rerun_mcap_convert_opens_the_png_depth_episode(recorded, tmp_path):
    out = tmp_path / "convert.rrd"
    result = subprocess.run([str(Path(sys.executable).with_name("rerun")), "mcap", "convert", str(recorded["png"]), "-o", str(out)], capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    _, _, data = rrd_rows(out)
    _, _, frames = _depth_frames(recorded["png"])
    blobs = column_values(data, DEPTH.lstrip("/"), "EncodedImage:blob")
    assert len(blobs) == len(frames)
    for blob, frame in zip(blobs, frames):
        np.testing.assert_array_equal(_png(blob), frame)


def test_the_depth_encoding_benchmark_prints_every_row(recorded, capsys):
    sys.path.insert(0, str(REPO / "benchmarks"))
    try:
        import depth_encoding
    finally:
        sys.path.remove(str(REPO / "benchmarks"))
    depth_encoding.main(["--episode", str(recorded["raw"]), "--frames", "4"])
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith(("sim ", "synthetic "))]
    assert len(rows) == 2 * len(depth_encoding.VARIANTS)
    assert all(float(row.split()[-1]) >= 0 for row in rows)  # every encoding read back exactly (else it raises)


def test_a_depth_frame_that_does_not_decode_is_left_out_and_named(recorded, tmp_path):
    """One damaged PNG inside an intact file: the viewer shows the rest and says what it left out."""
    damaged = tmp_path / "damaged.mcap"
    cloud_every = round(30 / ViewConfig().pointcloud_rate_hz)  # the point cloud's frames: 0, 6, 12, ...
    with Episode(recorded["png"]) as source:
        writer = EpisodeWriter(damaged, source.info, source.calibration, hand_model_urdf=source.hand_model_urdf)
        index = 0
        for sample in source.messages():
            if sample.topic == DEPTH:
                if index == cloud_every:
                    sample.message.data = b"\x89PNG but not really"
                index += 1
            writer.write(sample.topic, sample.message, sample.log_time_ns, sample.publish_time_ns)
        writer.close()
    result = run_cli("view", damaged, "--save", tmp_path / "damaged.rrd")
    assert "1 depth frame(s) do not decode and are not shown (first: depth PNG (19 bytes) does not decode)" \
        in result.stdout
    run_cli("view", recorded["png"], "--save", tmp_path / "intact.rrd")
    damaged_rows, _, _ = rrd_rows(tmp_path / "damaged.rrd")
    intact_rows, _, _ = rrd_rows(tmp_path / "intact.rrd")
    cloud = (E.pointcloud_entity("main"), "Points3D:positions")
    assert damaged_rows[cloud] == intact_rows[cloud] - 1
    assert damaged_rows[(E.TCP, "Transform3D:translation")] == intact_rows[(E.TCP, "Transform3D:translation")]
