"""Reorientation (the paper's task ii): turn a cup on a low-friction table to a target direction without pushing it
out of the workspace. Success: the cup's yaw (its handle's direction) within +-yaw_tolerance_deg (10) of
target_yaw_deg, upright, inside the workspace, with the hand off it for hold_s.

Scene: one cup (a cylinder with a box handle) at a uniform position in the workspace, its yaw target +-
U(turn_min_deg, turn_max_deg); the table's friction lowered to table_friction (0.15; MuJoCo takes the larger of two
geoms' friction, so the cup's own friction is low too and the fingers' high).
Expert: pinch the cup across its body with the handle to the side, turn the hand about the cup's axis by the yaw
error (the cup slides round on the table), release, look, and turn again while the error exceeds a few degrees."""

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

DEFAULT_CUP = ObjectSpec("cup", "cylinder", (0.03, 0.045), (0.5, 0.0, 0.045), mass=0.12,
                         rgba=(0.85, 0.85, 0.8, 1.0), friction=0.15, handle_size=(0.01, 0.005, 0.018))
MAX_TILT_DEG = 20.0  # a cup leaning more than this has been knocked over
GOOD_ENOUGH_DEG = 4.0  # the expert stops turning within this
TURN_RATE_RADPS = 0.5
FUMBLED_TURN_FRACTION = 0.4  # a fumbled first turn stops at this share of the needed yaw (30-90 deg -> 18-54 deg left)
MAX_ATTEMPTS = 4


class Reorient(Task):
    name = "reorient"

    @property
    def object_name(self) -> str:
        return (self.config.object or DEFAULT_CUP).name

    def scene(self, sim: SimRigConfig, rng: np.random.Generator) -> SimRigConfig:
        cup = self.config.object or DEFAULT_CUP
        xy = self.place_xy(rng, cup.footprint_radius)
        turn = math.radians(rng.uniform(self.config.turn_min_deg, self.config.turn_max_deg)) * rng.choice([-1, 1])
        yaw = math.radians(self.config.target_yaw_deg) + turn
        cup = dataclasses.replace(cup, position=(float(xy[0]), float(xy[1]), cup.half_height), yaw_rad=float(yaw))
        f = self.config.table_friction
        return dataclasses.replace(sim, objects=(cup,), table_friction=(f, 0.005, 0.0001))

    def yaw_error(self, sim) -> float:
        return wrap_angle(math.radians(self.config.target_yaw_deg) - yaw_of(sim.object_pose(self.object_name)[3:]))

    def object_state(self, sim) -> np.ndarray:
        pose = sim.object_pose(self.object_name)
        return np.array([yaw_of(pose[3:]), pose[0], pose[1]])

    def goal(self, sim, start_state: np.ndarray) -> tuple[bool, str]:
        pose = sim.object_pose(self.object_name)
        error = math.degrees(self.yaw_error(sim))
        tilt = math.degrees(math.acos(np.clip(quat_rotate(pose[3:], [0, 0, 1])[2], -1, 1)))
        inside = self.in_workspace(pose[:2])
        ok = abs(error) <= self.config.yaw_tolerance_deg and inside and tilt <= MAX_TILT_DEG
        return ok, (f"yaw error {error:+.1f} deg (tolerance {self.config.yaw_tolerance_deg:g}), tilt {tilt:.0f} deg, "
                    f"{'inside' if inside else 'outside'} the workspace")

    def expert(self, sim, seed: int) -> Expert:
        return _ReorientExpert(sim, self, seed)


class _ReorientExpert(Expert):
    def script(self):
        task, sim, rng = self.task, self.sim, self.rng
        open_q, closed_q = hand_postures(sim.config.hand_side, rng)
        for attempt in range(MAX_ATTEMPTS):
            error = task.yaw_error(sim)
            if attempt > 0 and abs(math.degrees(error)) < GOOD_ENOUGH_DEG:
                break
            self.attempts = attempt + 1
            pose = sim.object_pose(task.object_name)
            centre, cup_yaw = pose[:3], yaw_of(pose[3:])
            # the handle to the side of the pinch; of the two sides, the one that keeps the wrist nearest neutral
            hand_yaw = min((cup_yaw + side * math.pi / 2 for side in (-1, 1)),
                           key=lambda y: max(abs(wrap_angle(y)), abs(wrap_angle(y + error))))
            hand_yaw = wrap_angle(hand_yaw)
            offset = (rng.uniform(-0.004, 0.004), rng.uniform(-0.004, 0.004), rng.uniform(-0.003, 0.006))
            grasp = pinch_pose(centre, hand_yaw, offset)
            above = grasp + np.r_[0, 0, HOVER_M + rng.uniform(-0.01, 0.02), 0, 0, 0, 0]
            yield self.move("reach", above, open_q, 2.0 if attempt == 0 else 1.2)
            yield self.move("descend", grasp, open_q, 1.0)
            yield self.move("close", grasp, closed_q, 0.8)
            if rng.random() < 0.3:
                yield self.hold("settle", 0.3)  # a person checks the grip now and then
            # a fumble stops the turn well short (a person who let go too soon): the next attempt turns the rest
            yield self._turn(grasp, closed_q, centre, error * (FUMBLED_TURN_FRACTION if self.fumbles(attempt) else 1.0))
            yield self.hold("settle", 0.3)
            yield self.move("release", self.pose, open_q, 0.6)
            yield self.move("lift", self.pose + np.r_[0, 0, HOVER_M, 0, 0, 0, 0], open_q, 0.8)
        yield self.move("return", self.home, open_q, 1.5)

    def _turn(self, grasp: np.ndarray, closed_q: np.ndarray, centre: np.ndarray, angle: float) -> Segment:
        duration = self.seconds(max(abs(angle) / TURN_RATE_RADPS, 0.4))

        def target(s: float):
            return rotate_pose_about(grasp, centre, axis_quat([0, 0, 1], angle * smooth(s))), closed_q

        return Segment("turn", duration, target)
