"""The left hand end to end: the shared right-hand video mirrored is a left hand, the shared keypoints mirrored (MANO
y flipped) are a left hand's; `retarget`, `retarget-keypoints` and `teleop` with --hand left follow it as they follow
the right hand on the originals (the left LEAP hand is the right one mirrored)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest
from test_teleop import KEYPOINTS_PKL, MODEL, VIDEO, need_shared, run_cli

from adaptac_collect.contract import schema
from adaptac_collect.contract.reader import Episode
from retarget.hand_model import LeapHandModel
from retarget.keypoints_io import load_keypoints

FRAMES = 40
LEFT = LeapHandModel("left")
MIRROR_MANO = np.array([1.0, -1.0, 1.0])  # a right hand's MANO keypoints mirrored: the left hand's, left convention
# The left LEAP hand is the right one mirrored in its base y axis: the side joints "0", "4", "8" and the thumb's "12",
# "13" turn the other way (checked on the models below). The URDFs differ by a few mm, and DexPilot matches fingertip
# vectors, which several joint solutions reach: the two sides are compared on the fingertips they command.
MIRROR_JOINTS = np.where(np.isin(np.arange(16), [0, 4, 8, 12, 13]), -1.0, 1.0)
RIGHT = LeapHandModel("right")
TIP_TOLERANCE_M = {"keypoints": 0.008, "video": 0.015}  # the video is re-encoded: the tracker sees nearly the same


def tip_shape_difference(q_left: np.ndarray, q_right: np.ndarray) -> float:
    """Median distance (m) between the commanded fingertips relative to the thumb tip, the left hand's mirrored."""
    def shape(model, q, mirror):
        tips = np.array([model.fingertip_positions(row) for row in q]) * mirror
        return tips - tips[:, :1]

    return float(np.median(np.linalg.norm(shape(LEFT, q_left, MIRROR_MANO) - shape(RIGHT, q_right, 1.0), axis=-1)))  # mirrored pixels are re-encoded (mp4v): the tracker sees nearly, not exactly, the same


@pytest.fixture(scope="module")
def mirrored_video(tmp_path_factory):
    need_shared(VIDEO, MODEL)
    folder = tmp_path_factory.mktemp("left")
    source = cv2.VideoCapture(str(VIDEO))
    fps = source.get(cv2.CAP_PROP_FPS)
    frames = []
    while len(frames) < FRAMES:
        ok, bgr = source.read()
        assert ok
        frames.append(bgr)
    source.release()
    paths = {}
    for name, images in (("original", frames), ("mirrored", [f[:, ::-1] for f in frames])):
        paths[name] = folder / f"{name}.mp4"
        writer = cv2.VideoWriter(str(paths[name]), cv2.VideoWriter_fourcc(*"mp4v"), fps,
                                 (frames[0].shape[1], frames[0].shape[0]))
        for image in images:
            writer.write(np.ascontiguousarray(image))
        writer.release()
    return paths


def within_left_limits(q: np.ndarray) -> bool:
    return bool(np.isfinite(q).all() and np.all(q >= LEFT.lower - 1e-9) and np.all(q <= LEFT.upper + 1e-9))


def joints(path):
    with Episode(path) as episode:
        hands = [m.message for m in episode.messages(schema.TOPIC_OPERATOR_HAND)]
        q = np.array([m.message.position for m in episode.messages(schema.TOPIC_HAND_COMMAND)])
        side = episode.info.hand_side
    return hands, q, side


@pytest.mark.slow
def test_retarget_follows_a_left_hand_as_it_follows_the_right(mirrored_video, tmp_path):
    left, right = tmp_path / "left.mcap", tmp_path / "right.mcap"
    run_cli("retarget", mirrored_video["mirrored"], "--hand", "left", "--output", left, "--model", MODEL, "--quiet")
    run_cli("retarget", mirrored_video["original"], "--hand", "right", "--output", right, "--model", MODEL,
            "--quiet")
    hands_left, q_left, side = joints(left)
    hands_right, q_right, _ = joints(right)
    assert side == "left" and {h.handedness for h in hands_left if h.tracked} == {"left"}
    assert sum(h.tracked for h in hands_left) >= FRAMES - 2
    assert within_left_limits(q_left) and np.ptp(q_left, axis=0).max() > 0.05
    # the mirrored hand makes the mirrored robot hand take the right one's joint angles
    assert tip_shape_difference(q_left, q_right) < TIP_TOLERANCE_M["video"]


def test_the_left_leap_hand_mirrors_the_right():
    for q in np.random.default_rng(3).uniform(0.5 * RIGHT.lower, 0.5 * RIGHT.upper, (5, 16)):
        tips_right = RIGHT.fingertip_positions(q)
        tips_left = LEFT.fingertip_positions(q * MIRROR_JOINTS) * MIRROR_MANO
        assert np.ptp(tips_left - tips_right, axis=0).max() < 0.003  # the same hand shape, up to the base offset


def test_retarget_keypoints_left_on_mirrored_keypoints(tmp_path):
    need_shared(KEYPOINTS_PKL)
    mirrored = tmp_path / "left_keypoints.npy"
    np.save(mirrored, load_keypoints(KEYPOINTS_PKL)[:120] * MIRROR_MANO)
    np.save(tmp_path / "right_keypoints.npy", load_keypoints(KEYPOINTS_PKL)[:120])
    for side, keypoints in (("left", mirrored), ("right", tmp_path / "right_keypoints.npy")):
        run_cli("retarget-keypoints", keypoints, "--hand", side, "--online", "--output", tmp_path / f"q_{side}.npy")
    q_left, q_right = np.load(tmp_path / "q_left.npy"), np.load(tmp_path / "q_right.npy")
    assert within_left_limits(q_left)
    assert tip_shape_difference(q_left, q_right) < TIP_TOLERANCE_M["keypoints"]
    assert np.ptp(q_left, axis=0).max() > 0.3  # the fingers really move


@pytest.mark.slow
def test_teleop_with_the_left_hand(mirrored_video, tmp_path):
    path = tmp_path / "teleop_left.mcap"
    result = run_cli("teleop", "--hand", "left", "--source", mirrored_video["mirrored"], "--output", path,
                     "--model", MODEL, "--keys", "off", "--quiet")
    followed = int(re.search(r"(\d+) followed", result.stdout).group(1))
    assert followed > 0 and "held_wrong_side" not in result.stdout
    hands, q, side = joints(path)
    with Episode(path) as episode:
        robot = episode.metadata[schema.METADATA_ROBOT]
        tcp = np.array([m.message.tcp_target for m in episode.messages(schema.TOPIC_ARM_COMMAND)])
    assert side == "left" and robot["hand"] == "leap_hand_left"
    assert {h.handedness for h in hands if h.tracked} == {"left"} and sum(h.tracked for h in hands) >= 0.9 * len(hands)
    assert within_left_limits(q) and len(tcp) > 0 and np.isfinite(tcp).all()
