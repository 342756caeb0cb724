"""What devices deliver, as the contract knows it: the sample types the codec turns into episode messages. The
device interfaces (`adaptac_collect.devices.base`) produce them and re-export them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.tactile_layout import FORCE_AXES, NUM_PADS, TAXELS_PER_PAD


@dataclass
class RGBDFrame:
    color: np.ndarray  # (H, W, 3) uint8, RGB
    depth: np.ndarray | None  # (H, W) uint16, units of intrinsics.depth_scale_m; None for colour-only cameras
    host_time_ns: int
    device_time_ns: int
    frame_index: int


@dataclass
class TactileFrame:
    forces: np.ndarray  # (8, 15, 3) float32 newtons in each pad's frame (see tactile_layout)
    valid: np.ndarray  # (8,) bool: pad delivered a fresh, well-formed reading
    host_time_ns: int
    device_time_ns: int

    def __post_init__(self):
        if self.forces.shape != (NUM_PADS, TAXELS_PER_PAD, FORCE_AXES):
            raise ValueError(f"tactile forces must have shape (8, 15, 3), got {self.forces.shape}")


@dataclass
class HandState:
    position: np.ndarray  # (16,) rad, joint-name order "0".."15" of the hand model
    velocity: np.ndarray  # (16,) rad/s
    effort: np.ndarray  # (16,) motor current (A) on the real hand, joint torque (N m) in sim
    host_time_ns: int
    device_time_ns: int


@dataclass
class ArmState:
    tcp_pose: np.ndarray  # (7,) x, y, z (m), qw, qx, qy, qz in the robot base frame
    joint_positions: np.ndarray  # (n,) rad
    external_wrench: np.ndarray  # (6,) fx, fy, fz (N), tx, ty, tz (N m) in the base frame
    host_time_ns: int
    device_time_ns: int
