"""Flip (the paper's task iii): stand a dish sponge (a thin, soft-looking box lying flat) upright by 90 degrees,
under heavy occlusion: from the rig's camera the hand hides about a third of the sponge while its fingers close on it
and about half while it turns it (32 % and 55 % over 5 seeds, against the same views rendered without the hand:
benchmarks/sim_experts.py; an over-the-shoulder camera hid less, 24 % and 34 %, and was dropped before any policy
was trained).
Success: the sponge's thin axis within 90 +- upright_tolerance_deg (15) of the vertical (it stands on a long edge),
with the hand off it for hold_s.

Scene: one sponge at a uniform position in the workspace, yaw U(-90, 90) deg.
Expert: pinch the sponge by its two short ends off-centre (towards the index side, so that once turned most of it
hangs below the fingers), lift it, roll the hand 90 degrees about the fingers' direction, set it down on its long
edge, let go and back off; if it fell flat again, do it again."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from adaptac_collect.sim.config import ObjectSpec, SimRigConfig
from adaptac_collect.sim.tasks.base import (
    Expert,
    Segment,
    Task,
    axis_quat,
    quat_rotate,
    rotate_pose_about,
    smooth,
    wrap_angle,
    yaw_of,
)
from adaptac_collect.sim.tasks.grasps import HOVER_M, hand_postures, pinch_pose

DEFAULT_SPONGE = ObjectSpec("sponge", "box", (0.05, 0.035, 0.015), (0.5, 0.0, 0.015), mass=0.03,
                            rgba=(0.95, 0.8, 0.15, 1.0), friction=1.2)
PINCH_SIDE_OFFSET_M = 0.02  # pinch this far towards the index side of the sponge's centre line
LIFT_M = 0.09
SET_DOWN_CLEARANCE_M = 0.004
MAX_ATTEMPTS = 3


def tilt_deg(quat) -> float:
    """Angle (deg) between the object's local z and the world's vertical."""
    return math.degrees(math.acos(float(np.clip(quat_rotate(quat, [0, 0, 1])[2], -1.0, 1.0))))


class Flip(Task):
    name = "flip"

    @property
    def object_name(self) -> str:
        return (self.config.object or DEFAULT_SPONGE).name
    manipulate_threshold = 0.15  # rad of tilt, or m

    def scene(self, sim: SimRigConfig, rng: np.random.Generator) -> SimRigConfig:
        sponge = self.config.object or DEFAULT_SPONGE
        xy = self.place_xy(rng, sponge.footprint_radius)
        yaw = rng.uniform(-math.pi / 2, math.pi / 2)
        sponge = dataclasses.replace(sponge, position=(float(xy[0]), float(xy[1]), sponge.half_height),
                                     yaw_rad=float(yaw))
        return dataclasses.replace(sim, objects=(sponge,))

    def object_state(self, sim) -> np.ndarray:
        pose = sim.object_pose(self.object_name)
        return np.array([math.radians(tilt_deg(pose[3:])), pose[0], pose[1], pose[2]])

    def goal(self, sim, start_state: np.ndarray) -> tuple[bool, str]:
        tilt = tilt_deg(sim.object_pose(self.object_name)[3:])
        ok = abs(tilt - 90.0) <= self.config.upright_tolerance_deg
        return ok, f"sponge turned {tilt:.0f} deg from flat (goal 90 +- {self.config.upright_tolerance_deg:g})"

    def expert(self, sim, seed: int) -> Expert:
        return _FlipExpert(sim, self, seed)


class _FlipExpert(Expert):
    def script(self):
        task, sim, rng = self.task, self.sim, self.rng
        spec = next(o for o in sim.config.objects if o.name == task.object_name)
        open_q, closed_q = hand_postures(sim.config.hand_side, rng)
        for attempt in range(MAX_ATTEMPTS):
            pose = sim.object_pose(task.object_name)
            if attempt > 0 and task.goal(sim, np.zeros(4))[0]:
                break
            self.attempts = attempt + 1
            # fingers along the sponge's long axis (either way round: the nearer to straight ahead)
            hand_yaw = wrap_angle(yaw_of(pose[3:]))
            if abs(hand_yaw) > math.pi / 2:
                hand_yaw = wrap_angle(hand_yaw + math.pi)
            side = PINCH_SIDE_OFFSET_M + rng.uniform(-0.004, 0.004)
            yaw_q = axis_quat([0, 0, 1], hand_yaw)
            pinch_point = pose[:3] + quat_rotate(yaw_q, [rng.uniform(-0.004, 0.004), side, 0.0])
            pinch_point[2] = spec.half_height + rng.uniform(-0.002, 0.004)
            grasp = self.grasp_for_attempt(pinch_pose(pinch_point, hand_yaw), attempt)
            above = grasp + np.r_[0, 0, HOVER_M + rng.uniform(-0.01, 0.02), 0, 0, 0, 0]
            yield self.move("reach", above, open_q, 2.0 if attempt == 0 else 1.2)
            yield self.move("descend", grasp, open_q, 1.0)
            yield self.move("close", grasp, closed_q, 0.8)
            lifted = grasp + np.r_[0, 0, LIFT_M, 0, 0, 0, 0]
            yield self.move("lift", lifted, closed_q, 0.9)
            pivot = pinch_point + [0, 0, LIFT_M]
            axis = quat_rotate(yaw_q, [1.0, 0.0, 0.0])  # the fingers' direction: the index side turns up
            yield self._roll(lifted, closed_q, pivot, axis, math.pi / 2)
            # set it down: the sponge's far half (below the fingers after the roll) just above the table
            below = 2 * spec.size[1] - (spec.size[1] + side)
            drop = pivot[2] - (below + SET_DOWN_CLEARANCE_M)
            placed = self.pose - np.r_[0, 0, drop, 0, 0, 0, 0]
            yield self.move("set_down", placed, closed_q, 1.0)
            yield self.move("release", placed, open_q, 0.6)
            back = placed + np.r_[quat_rotate(yaw_q, [0.0, -0.06, 0.0]), 0, 0, 0, 0]  # palm away from the sponge
            yield self.move("back_off", back, open_q, 0.8)
            yield self.move("raise", back + np.r_[0, 0, 0.12, 0, 0, 0, 0], open_q, 0.8)
        yield self.move("return", self.home, open_q, 2.0)

    def _roll(self, start: np.ndarray, closed_q: np.ndarray, pivot, axis, angle: float) -> Segment:
        def target(s: float):
            return rotate_pose_about(start, pivot, axis_quat(axis, angle * smooth(s))), closed_q

        return Segment("roll", self.seconds(1.6), target)
