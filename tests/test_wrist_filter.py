"""The wrist pose filter that steadies the arm target: One Euro smoothing, outlier rejection, restart after a gap."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from retarget.config import WristFilterConfig
from retarget.rotations import rotvec_to_matrix
from retarget.trackers.wrist_filter import WristPoseFilter

FRAME_NS = 33_333_333


def pose(position, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = rotvec_to_matrix(np.asarray(rotvec, float))
    out[:3, 3] = position
    return out


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), noise_mm=st.floats(2.0, 20.0))
def test_a_still_hand_is_steadied_most_on_a_monocular_depth(seed, noise_mm):
    rng = np.random.default_rng(seed)
    centre = np.array([0.05, -0.02, 0.6])
    noisy = centre + rng.normal(0, noise_mm / 1000, (150, 3))
    noisy[0] = centre  # the filter starts on the hand (its transient is not what this measures)
    depth_std = {}
    for source in ("depth", "pnp"):
        wrist = WristPoseFilter()
        out = np.array([wrist(pose(p, rng.normal(0, 0.02, 3)), k * FRAME_NS, source)[:3, 3]
                        for k, p in enumerate(noisy)])[30:]
        raw = noisy[30:].std(axis=0)
        assert np.all(out.std(axis=0)[:2] < raw[:2] / 1.5)
        depth_std[source] = out.std(axis=0)[2] / raw[2]
        assert wrist.rejected == 0
    assert depth_std["depth"] < 1 / 1.5 and depth_std["pnp"] < depth_std["depth"] / 2  # a monocular depth: harder


def test_a_fast_move_is_followed_and_a_jump_no_hand_makes_is_rejected():
    wrist = WristPoseFilter()
    t = 0
    for k in range(60):  # 0.5 m/s sideways
        t = k * FRAME_NS
        out = wrist(pose([0.5 * k / 30, 0.0, 0.6]), t, "depth")
    assert abs(out[0, 3] - 0.5 * 59 / 30) < 0.05  # little lag at speed (One Euro's beta)
    held = [wrist(pose([out[0, 3], 0.0, 1.6]), t + j * FRAME_NS, "depth") for j in range(1, 7)]
    limit = WristFilterConfig().max_rejected_frames
    assert all(h is None for h in held[:limit]) and wrist.rejected == limit + 1
    np.testing.assert_allclose(held[limit][:3, 3], [out[0, 3], 0.0, 1.6])  # it stayed there: accepted, restarted


def test_after_a_gap_the_filter_restarts_at_the_new_pose():
    wrist = WristPoseFilter()
    for k in range(10):
        wrist(pose([0.0, 0.0, 0.6]), k * FRAME_NS, "depth")
    back = pose([0.1, -0.1, 0.5], (0.0, 0.3, 0.0))
    np.testing.assert_allclose(wrist(back, 30 * FRAME_NS, "depth"), back)  # no glide from where the hand was
    disabled = WristPoseFilter(WristFilterConfig(enabled=False))
    np.testing.assert_array_equal(disabled(back, 0), back)
