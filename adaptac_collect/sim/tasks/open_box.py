"""Open Box (the paper's task i): open a box's hinged lid by its front tab and leave it open. The lid falls shut
unless it is held firmly all the way past the vertical; there it rests open on its stop. Success: the lid open at
least open_angle_deg (95) with the hand off it for hold_s ("the upper part stays in place after opening").

Scene: a box fixed to the table, hinged on the side nearer the robot (the lid swings open towards it), at a uniform
position in the workspace, yaw 180 +- 15 deg (the tab faces away from the robot).
Expert: pinch the tab between thumb and middle finger, carry the grasp round the hinge axis (the hand turns with the
lid) to past the vertical, let go, back away along the lid's normal, return; if the lid fell shut, try again."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from adaptac_collect.sim.config import HingedBoxSpec, SimRigConfig
from adaptac_collect.sim.tasks.base import Expert, Segment, Task, axis_quat, quat_rotate, rotate_pose_about, smooth
from adaptac_collect.sim.tasks.grasps import HOVER_M, hand_postures, pinch_pose

DEFAULT_BOX = HingedBoxSpec(name="box", base_size=(0.06, 0.08, 0.04), lid_thickness=0.006, lid_mass=0.08,
                            tab_size=(0.006, 0.015, 0.02), rgba=(0.45, 0.3, 0.18, 1.0),
                            lid_rgba=(0.7, 0.5, 0.3, 1.0))
YAW_SPREAD_RAD = math.radians(15.0)
CARRY_ANGLE_RAD = math.radians(112.0)  # past the vertical, short of the stop
BACK_OFF_M = 0.08  # along the open lid's outward normal after letting go
CLEAR_M = 0.10  # then towards the robot, out from under the lid
MAX_ATTEMPTS = 3
# the hand swings towards the robot's base while it carries the lid: the stand-in arm may reach nearer to it
OPEN_BOX_WORKSPACE_MIN = (0.0, -0.50, 0.0)


class OpenBox(Task):
    name = "open_box"

    @property
    def object_name(self) -> str:
        return (self.config.box or DEFAULT_BOX).name

    def scene(self, sim: SimRigConfig, rng: np.random.Generator) -> SimRigConfig:
        box = self.config.box or DEFAULT_BOX
        xy = self.place_xy(rng, box.footprint_radius)
        yaw = math.pi + rng.uniform(-YAW_SPREAD_RAD, YAW_SPREAD_RAD)
        box = dataclasses.replace(box, position=(float(xy[0]), float(xy[1]), 0.0), yaw_rad=float(yaw))
        arm = dataclasses.replace(sim.arm, workspace_min=OPEN_BOX_WORKSPACE_MIN)
        return dataclasses.replace(sim, objects=(), hinged_boxes=(box,), arm=arm)

    def spec(self, sim) -> HingedBoxSpec:
        return next(b for b in sim.config.hinged_boxes if b.name == self.object_name)

    def object_state(self, sim) -> np.ndarray:
        return np.array([sim.hinge_angle(self.object_name)])

    def goal(self, sim, start_state: np.ndarray) -> tuple[bool, str]:
        angle = math.degrees(sim.hinge_angle(self.object_name))
        return angle >= self.config.open_angle_deg, f"lid open {angle:.0f} deg (goal >= {self.config.open_angle_deg:g})"

    def hinge(self, sim) -> tuple[np.ndarray, np.ndarray]:
        """(a point on the hinge axis, the axis) in the world; a positive turn about it opens the lid."""
        spec = self.spec(sim)
        yaw_q = axis_quat([0, 0, 1], spec.yaw_rad)
        point = np.array([spec.position[0], spec.position[1], 0.0]) + quat_rotate(
            yaw_q, [spec.base_size[0], 0.0, 2 * spec.base_size[2]])
        return point, quat_rotate(yaw_q, [0.0, 1.0, 0.0])

    def tab_centre(self, sim) -> np.ndarray:
        """The closed lid's tab centre in the world."""
        spec = self.spec(sim)
        bx, _, bz = spec.base_size
        yaw_q = axis_quat([0, 0, 1], spec.yaw_rad)
        local = [-bx + spec.tab_size[0], 0.0, 2 * bz + 2 * spec.lid_thickness + spec.tab_size[2]]
        return np.array([spec.position[0], spec.position[1], 0.0]) + quat_rotate(yaw_q, local)

    def expert(self, sim, seed: int) -> Expert:
        return _OpenBoxExpert(sim, self, seed)


class _OpenBoxExpert(Expert):
    def script(self):
        task, sim, rng = self.task, self.sim, self.rng
        spec = task.spec(sim)
        open_q, closed_q = hand_postures(sim.config.hand_side, rng)
        pivot, axis = task.hinge(sim)
        hand_yaw = spec.yaw_rad - math.pi  # fingers point across the tab, away from the robot
        for attempt in range(MAX_ATTEMPTS):
            if attempt > 0 and math.degrees(sim.hinge_angle(task.object_name)) >= task.config.open_angle_deg:
                break
            self.attempts = attempt + 1
            # the tab sits on the lid's edge: the middle finger closes on its outer face, the thumb on its inner one
            offset = (rng.uniform(-0.003, 0.003), rng.uniform(-0.005, 0.005), rng.uniform(-0.004, 0.004))
            grasp = self.grasp_for_attempt(pinch_pose(task.tab_centre(sim), hand_yaw, offset), attempt)
            above = grasp + np.r_[0, 0, HOVER_M + rng.uniform(-0.01, 0.02), 0, 0, 0, 0]
            yield self.move("reach", above, open_q, 2.0 if attempt == 0 else 1.2)
            yield self.move("descend", grasp, open_q, 1.0)
            yield self.move("close", grasp, closed_q, 0.8)
            carry = CARRY_ANGLE_RAD + rng.uniform(-0.05, 0.05)
            yield self._carry(grasp, closed_q, pivot, axis, carry)
            yield self.move("release", self.pose, open_q, 0.6)
            # away from the lid along its outward normal, then up and home
            normal = quat_rotate(axis_quat(axis, carry), quat_rotate(axis_quat([0, 0, 1], spec.yaw_rad), [0, 0, 1]))
            back = self.pose + np.r_[BACK_OFF_M * normal, 0, 0, 0, 0]
            yield self.move("back_off", back, open_q, 0.8)
            # the open lid leans over the hand: clear it towards the robot before going up
            towards_robot = quat_rotate(axis_quat([0, 0, 1], spec.yaw_rad), [1.0, 0.0, 0.0])
            clear = back + np.r_[CLEAR_M * towards_robot + [0, 0, 0.03], 0, 0, 0, 0]
            yield self.move("clear", clear, open_q, 0.8)
        yield self.move("return", self.home, open_q, 2.0)

    def _carry(self, start: np.ndarray, closed_q: np.ndarray, pivot, axis, angle: float) -> Segment:
        def target(s: float):
            return rotate_pose_about(start, pivot, axis_quat(axis, angle * smooth(s))), closed_q

        return Segment("carry", self.seconds(max(angle / 0.6, 1.0)), target)
