"""`adaptac-collect view`: a real sim episode goes to .rrd and Rerun's own reader finds every promised entity."""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest
from test_viewer_support import (
    TeleopLikeController,
    blueprint_origins,
    column_values,
    record,
    rrd_rows,
    run_cli,
    sim_controller,
)

from adaptac_collect.contract import codec
from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from retarget.tactile_layout import PAD_NAMES, TAXEL_COLS, TAXEL_ROWS, taxel_positions
from retarget.hand_model import JOINT_NAMES, LeapHandModel
from viewer import entities as E
from viewer.config import ViewConfig
from viewer.episode_log import prepare
from viewer.index import CurationIndex
from viewer.urdf_model import parse_urdf

CONFIG = ViewConfig()


@pytest.fixture(scope="module")
def sim_episode(tmp_path_factory):
    """A 3 s sim episode recorded by the real recorder, with the operator hand and policy attention a teleop or
    policy session adds, inside a dataset folder."""
    dataset = tmp_path_factory.mktemp("dataset")
    path = record(dataset / "pick_cube" / "teleop.mcap", "sim", 3.0, TeleopLikeController(sim_controller()))
    return path


@pytest.fixture(scope="module")
def saved(sim_episode, tmp_path_factory):
    out = tmp_path_factory.mktemp("rrd") / "episode.rrd"
    result = run_cli("view", sim_episode, "--save", out)
    assert f"wrote {out}" in result.stdout
    return out, rrd_rows(out)


def test_view_save_loads_neither_pandas_nor_scipy_nor_the_policy_stack(sim_episode, tmp_path):
    """Start-up is most of a one-shot `view --save` (issue 14): it imports Rerun and the viewer, not the rest."""
    code = ("import sys; from adaptac_collect.cli.main import main; "
            f"status = main(['view', {str(sim_episode)!r}, '--save', {str(tmp_path / 'out.rrd')!r}]); "
            "print('loaded:', *[m for m in ('pandas', 'scipy', 'torch', 'mediapipe', 'mujoco') if m in sys.modules]); "
            "sys.exit(status)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=180, check=True)
    assert result.stdout.splitlines()[-1] == "loaded:", result.stdout
    assert (tmp_path / "out.rrd").stat().st_size > 0


def _messages(path, trim=None) -> dict[str, list]:
    out: dict[str, list] = {}
    with Episode(path, trim_s=trim) as episode:
        for sample in episode.messages():
            out.setdefault(sample.topic, []).append(sample)
    return out


def test_every_promised_entity_is_in_the_rrd_with_the_right_counts(sim_episode, saved):
    _, (temporal, static, _) = saved
    messages = _messages(sim_episode)
    with Episode(sim_episode) as episode:
        plan = prepare(episode).plan
    assert len(plan.entities) >= 90  # 22 links x 2, 8 pads x 2, cameras, plots ...
    for spec in plan.entities.values():
        key = (spec.path, spec.column)
        if spec.static:
            assert static[key] >= 1, f"static {spec.path} ({spec.column}) missing"
            continue
        n = len(messages[spec.topic])
        if spec.path == E.pointcloud_entity("main"):  # 5 Hz from 30 Hz depth
            times = [s.log_time_ns for s in messages[spec.topic]]
            span_s = (times[-1] - times[0]) / 1e9
            assert math.floor(span_s * CONFIG.pointcloud_rate_hz) <= temporal[key] <= \
                math.ceil(span_s * CONFIG.pointcloud_rate_hz) + 1, spec.path
        elif spec.path == E.depth_entity("main"):
            assert temporal[key] == math.ceil(n / CONFIG.depth_image_every)
        else:
            assert temporal[key] == n, f"{spec.path} ({spec.column}): {temporal[key]} rows, {spec.topic} has {n}"
    # what the issue promises, by name
    for path in (E.color_entity("main"), E.depth_entity("main"), E.pointcloud_entity("main"), E.TCP, E.NET_FORCE,
                 E.OPERATOR_SKELETON, E.OPERATOR_IMAGE_KEYPOINTS, E.link_entity("thumb_fingertip"),
                 E.link_entity("thumb_fingertip", command=True), E.heatmap_entity("index_tip"),
                 E.pad_entity("fingertip", "index_tip"), E.plot_entity("tactile", "net_force"),
                 E.plot_entity("hand", "index", "state"), E.plot_entity("hand", "index", "command"),
                 E.plot_entity("action", "hand_joints"), E.plot_entity("recorder", "dropped"),
                 E.plot_entity("policy", "attention")):
        assert plan.has(path), path
    assert static[(E.camera_image_entity("main"), "Pinhole:image_from_camera")] == 1  # the frustum
    assert static[(E.TCP_TRAJECTORY, "LineStrips3D:strips")] == 1
    assert static[(E.link_entity("palm_lower"), "Boxes3D:half_sizes")] == 1  # hand geometry
    assert static[(E.link_entity("palm_lower", command=True), "Boxes3D:half_sizes")] == 1  # the ghost


def test_blueprint_shows_every_entity(saved, sim_episode):
    out, (temporal, static, _) = saved
    origins = blueprint_origins(out)
    with Episode(sim_episode) as episode:
        plan = prepare(episode).plan
    assert E.WORLD in origins and E.camera_image_entity("main") in origins and E.depth_entity("main") in origins
    for path in plan.entities:
        assert any(path == o or path.startswith(o.rstrip("/") + "/") for o in origins), f"no view shows {path}"
    logged = {entity for entity, _ in list(temporal) + list(static)}
    for origin in origins:
        assert any(e == origin or e.startswith(origin + "/") for e in logged), f"view {origin} would be empty"


def test_logged_values_follow_the_recorded_data(sim_episode, saved):
    _, (_, _, data) = saved
    messages = _messages(sim_episode)
    model = LeapHandModel("right")
    # the animated hand is the forward kinematics of /hand/state
    q = np.array([codec.joints_from_message(s.message, JOINT_NAMES) for s in messages[schema.TOPIC_HAND_STATE]])
    got = np.array([row[0] for row in column_values(data, E.link_entity("thumb_tip_head"), "Transform3D:translation")])
    np.testing.assert_allclose(got, model.forward_kinematics(q)["thumb_tip_head"][:, :3, 3], atol=1e-6)
    # the TCP follows /arm/state
    tcp = np.array([s.message.tcp_pose[:3] for s in messages[schema.TOPIC_ARM_STATE]])
    got = np.array([row[0] for row in column_values(data, E.TCP, "Transform3D:translation")])
    np.testing.assert_allclose(got, tcp, atol=1e-6)
    # taxel arrows: the force the object applies in the pad frame (fx, fy, -fz), scaled, ending at the taxel
    tactile = [codec.tactile_from_message(s.message) for s in messages[schema.TOPIC_TACTILE]]
    forces = np.stack([f for f, _ in tactile])
    k = int(np.argmax(forces[..., 2].sum(axis=(1, 2))))
    assert forces[k, ..., 2].max() > 0.1, "the scripted grasp touches the object"
    pad = int(np.argmax(forces[k, :, :, 2].sum(axis=1)))
    link = model.pad_mounts()[PAD_NAMES[pad]][0]
    vectors = column_values(data, E.pad_entity(link, PAD_NAMES[pad]), "Arrows3D:vectors")[k]
    expected = np.concatenate([forces[k, pad, :, :2], -forces[k, pad, :, 2:]], axis=1) * CONFIG.taxel_arrow_m_per_n
    np.testing.assert_allclose(np.array(vectors), expected, atol=1e-6)
    origins = column_values(data, E.pad_entity(link, PAD_NAMES[pad]), "Arrows3D:origins")[k]
    np.testing.assert_allclose(np.array(origins) + expected, taxel_positions(), atol=1e-6)
    # the heatmap: the strongest taxel is the brightest pixel, at (row from the top = 4 - taxel row, column)
    pixels = np.frombuffer(bytes(column_values(data, E.heatmap_entity(PAD_NAMES[pad]), "Image:buffer")[k][0]),
                           np.uint8).reshape(TAXEL_ROWS, TAXEL_COLS, 3).astype(int).sum(axis=2)
    strongest, weakest = int(np.argmax(forces[k, pad, :, 2])), int(np.argmin(forces[k, pad, :, 2]))
    assert pixels[TAXEL_ROWS - 1 - strongest // 3, strongest % 3] == pixels.max()  # ties: taxels past full scale
    assert pixels[TAXEL_ROWS - 1 - weakest // 3, weakest % 3] == pixels.min() < pixels.max()
    # the net force: every pad's summed force rotated into the hand base at the newest hand state
    hand_t = np.array([s.log_time_ns for s in messages[schema.TOPIC_HAND_STATE]])
    t = messages[schema.TOPIC_TACTILE][k].log_time_ns
    poses = model.forward_kinematics(q[np.searchsorted(hand_t, t, side="right") - 1])
    net = np.zeros(3)
    for p, name in enumerate(PAD_NAMES):
        link_name, mount = model.pad_mounts()[name]
        R = (poses[link_name] @ mount)[:3, :3]
        net += R @ np.array([forces[k, p, :, 0].sum(), forces[k, p, :, 1].sum(), -forces[k, p, :, 2].sum()])
    got = np.array(column_values(data, E.NET_FORCE, "Arrows3D:vectors")[k][0]) / CONFIG.net_force_arrow_m_per_n
    np.testing.assert_allclose(got, net, atol=1e-4)
    magnitude = column_values(data, E.plot_entity("tactile", "net_force"), "Scalars:scalars")[k][0]
    assert magnitude == pytest.approx(np.linalg.norm(net), abs=1e-4)
    # the operator skeleton: 21 keypoints when tracked, nothing when the tracker lost the hand
    rows = column_values(data, E.OPERATOR_SKELETON, "Points3D:positions")
    tracked = [s.message.tracked for s in messages[schema.TOPIC_OPERATOR_HAND]]
    assert [len(r) for r in rows] == [21 if ok else 0 for ok in tracked] and not all(tracked)


def test_trim_is_honoured_and_untrimmed_shows_everything(sim_episode, tmp_path):
    dataset = tmp_path / "dataset"
    episode = dataset / "pick_cube" / "trimmed.mcap"
    episode.parent.mkdir(parents=True)
    shutil.copy(sim_episode, episode)
    with CurationIndex(dataset) as index:
        index.trim(episode, 1.0, 2.0)
    run_cli("view", episode, "--save", tmp_path / "trimmed.rrd")
    run_cli("view", episode, "--save", tmp_path / "whole.rrd", "--untrimmed")
    trimmed, _, _ = rrd_rows(tmp_path / "trimmed.rrd")
    whole, _, _ = rrd_rows(tmp_path / "whole.rrd")
    inside = _messages(episode, trim=(1.0, 2.0))
    everything = _messages(episode)
    key = (E.link_entity("pip"), "Transform3D:translation")
    assert trimmed[key] == len(inside[schema.TOPIC_HAND_STATE]) < whole[key] == \
        len(everything[schema.TOPIC_HAND_STATE])
    assert trimmed[(E.color_entity("main"), "EncodedImage:blob")] == len(inside["/camera/main/color"])
    assert 90 <= len(inside[schema.TOPIC_TACTILE]) <= 110  # one second at 100 Hz


def test_episode_without_hand_model_falls_back_to_the_builtin_leap_hand(tmp_path):
    episode = record(tmp_path / "synthetic.mcap", "synthetic", 1.0)
    with Episode(episode) as opened:
        assert opened.hand_model_urdf is None
        states = opened.topics()[schema.TOPIC_HAND_STATE].count
    result = run_cli("view", episode, "--save", tmp_path / "synthetic.rrd")
    assert "no hand model attachment" in result.stdout and "LeapHandModel('right')" in result.stdout
    temporal, _, _ = rrd_rows(tmp_path / "synthetic.rrd")
    assert temporal[(E.link_entity("thumb_tip_head"), "Transform3D:translation")] == states


def test_a_real_teleop_episode_overlays_the_tracked_hand_on_the_operator_camera(shared_dir, tmp_path):
    """MediaPipe on the shared hand video drives the sim rig (`adaptac-collect teleop`); the viewer draws the
    keypoints on the operator camera's image, outside the robot scene."""
    model, video = shared_dir / "models/hand_landmarker.task", shared_dir / "data/human_hand/human_hand_video.mp4"
    if not model.is_file() or not video.is_file():
        pytest.skip(f"the MediaPipe model or the hand video is missing under {shared_dir}")
    episode = tmp_path / "teleop.mcap"
    subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "teleop", "--source", str(video), "--duration", "3",
                    "--output", str(episode), "--quiet"], check=True, capture_output=True, timeout=300,
                   env={**os.environ, "ADAPTAC_HAND_LANDMARKER": str(model)})
    run_cli("view", episode, "--save", tmp_path / "teleop.rrd")
    temporal, static, data = rrd_rows(tmp_path / "teleop.rrd")
    messages = _messages(episode)
    operator = messages[schema.TOPIC_OPERATOR_HAND]
    camera = operator[0].message.camera
    assert camera and schema.camera_color_topic(camera) in messages
    overlay = E.operator_overlay_entity(camera)
    assert temporal[(overlay, "Points2D:positions")] == len(operator)
    assert temporal[(E.color_entity(camera, operator=True), "EncodedImage:blob")] == \
        len(messages[schema.camera_color_topic(camera)])
    assert not any(e.startswith(E.camera_entity(camera)) for e, _ in list(temporal) + list(static))  # not in world
    rows = column_values(data, overlay, "Points2D:positions")
    tracked = [s.message for s in operator if s.message.tracked]
    assert sum(1 for r in rows if len(r) == 21) == len(tracked) > 0
    first = next(r for r in rows if r)
    np.testing.assert_allclose(np.array(first), np.asarray(tracked[0].keypoints_2d).reshape(21, 2), atol=1e-3)
    assert temporal[(E.plot_entity("retarget", "cost"), "Scalars:scalars")] == \
        len(messages[schema.TOPIC_RETARGET_DIAGNOSTICS])
    assert E.camera_image_entity(camera, operator=True) in blueprint_origins(tmp_path / "teleop.rrd")


def test_quaternions_match_scipy_including_half_turns():
    from scipy.spatial.transform import Rotation

    from viewer.episode_log import _quat_xyzw

    matrices = np.concatenate([Rotation.random(5000, random_state=2).as_matrix(),
                               np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                         np.diag([-1.0, -1, 1])])])
    got, expected = _quat_xyzw(matrices).astype(float), Rotation.from_matrix(matrices).as_quat()
    assert np.minimum(np.abs(got - expected).max(axis=1), np.abs(got + expected).max(axis=1)).max() < 1e-6


def test_urdf_parser_matches_the_hand_model_kinematics():
    for side in ("right", "left"):
        model = LeapHandModel(side)
        parsed = parse_urdf(model.urdf_xml())
        q = np.random.default_rng(1).uniform(model.lower, model.upper, (20, 16))
        expected, got = model.forward_kinematics(q), parsed.forward_kinematics(JOINT_NAMES, q)
        assert set(expected) == set(got)
        for link in expected:
            np.testing.assert_allclose(got[link], expected[link], atol=1e-12)
        assert sum(len(v) for v in parsed.visuals.values()) > 50


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_web_mode_serves_the_viewer_until_interrupted(sim_episode):
    port, grpc_port = _free_port(), _free_port()
    process = subprocess.Popen([sys.executable, "-m", "adaptac_collect.cli", "view", str(sim_episode), "--web",
                                "--no-browser", "--port", str(port), "--grpc-port", str(grpc_port)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                               env={**os.environ, "RUST_LOG": "warn"})
    try:
        deadline, lines = time.monotonic() + 90, []
        while time.monotonic() < deadline:
            line = process.stdout.readline()
            lines.append(line)
            if line.startswith("web viewer:") or not line:
                break
        assert lines[-1].startswith("web viewer:"), "".join(lines)
        page = lines[-1].split()[2]
        assert f"localhost:{port}" in page and "rerun%2Bhttp" in page
        with urllib.request.urlopen(f"http://localhost:{port}/", timeout=30) as response:
            assert response.status == 200 and b"<html" in response.read().lower()
        with socket.create_connection(("127.0.0.1", grpc_port), timeout=10):
            pass  # the gRPC server the page connects to holds the episode
        time.sleep(0.5)
        assert process.poll() is None, "the viewer must keep serving until interrupted"
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
    assert process.returncode == 0


def test_view_errors_name_the_file(tmp_path):
    bogus = tmp_path / "bogus.mcap"
    bogus.write_text("not an episode")
    result = run_cli("view", bogus, "--save", tmp_path / "x.rrd", check=False)
    assert result.returncode == 1 and str(bogus) in result.stderr and "not an MCAP file" in result.stderr
    result = run_cli("view", bogus, bogus, "--save", tmp_path / "x.rrd", check=False)
    assert result.returncode == 1 and "pass a folder to --save" in result.stderr


def test_spawning_without_a_display_says_what_to_do_instead(sim_episode):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")}
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", "view", str(sim_episode), "--grpc-port",
                             str(_free_port())], capture_output=True, text=True, env=env, timeout=60, check=False)
    assert result.returncode == 1 and "no display" in result.stderr and "--web" in result.stderr
