"""Flip (the paper's task iii): stand a dish sponge (a thin, soft-looking box lying flat) upright by 90 degrees,
under heavy occlusion: from the rig's camera the expert's pinching hand hides 76 % of the sponge at contact, and 19 %
while the index finger tips it over (5 seeds, against the same views rendered without the hand:
benchmarks/sim_experts.py; an over-the-shoulder camera was tried before any policy was trained and dropped).
Success: the sponge's thin axis within 90 +- upright_tolerance_deg (15) of the vertical (it stands on a long edge),
with the hand off it for hold_s.

Scene: one sponge at a uniform position in the workspace, yaw U(-90, 90) deg.
Expert, as the paper's operator does it ("reach the sponge, lift one side, and flip it using the index finger", with
the thumb, index and middle fingers): pinch the sponge by its short ends off-centre, thumb against the index and
middle fingers; lift the pinched side while the far long edge (on the index side) stays on the table, so the sponge
hinges on it; then the thumb and middle let go while the hand keeps turning about that edge, and the curled index
finger alone pushes the sponge past its balance point (atan(width / thickness), 67 deg for the default sponge)
until it stands on its long side; back the finger off, open, raise. If it fell back flat (or over), do it again
from where it lies."""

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
# pinch this far from the sponge's centre line, away from the index side: the thumb then closes against the index and
# middle fingers (the ring finger lies beyond the sponge's edge), and the far edge the sponge hinges on is under the
# index finger's side
PINCH_SIDE_OFFSET_M = 0.025
LIFT_SIDE_DEG = 50.0  # the pinched side is lifted this far (+- LIFT_SIDE_JITTER_DEG), held, below the balance point
LIFT_SIDE_JITTER_DEG = 5.0
TIP_OVER_DEG = 95.0  # the hand keeps turning about the hinge to here, past balance, pushing with the index finger
THUMB_CLEAR_RAD = 0.5  # the thumb's two distal joints open this much beyond the open hand, off the sponge's end
LET_GO_BY = 0.5  # the thumb and middle finger are off the sponge by this share of the tip-over (the index pushes on)
BACK_OFF_M = 0.02  # the index finger leaves the standing sponge this way (and 1 cm up) before it opens
THUMB_DISTAL_JOINTS = slice(14, 16)
INDEX_JOINTS = slice(0, 4)
RAISE_M = 0.12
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
        let_go_q = open_q.copy()  # the hand open, the thumb clear of the sponge's end
        let_go_q[THUMB_DISTAL_JOINTS] -= THUMB_CLEAR_RAD
        push_q = let_go_q.copy()  # ... with the index finger still curled: it alone pushes the sponge over
        push_q[INDEX_JOINTS] = closed_q[INDEX_JOINTS]
        # the index side of the hand's yaw frame: +y for a right hand, -y for a left one
        index_side = 1.0 if sim.config.hand_side == "right" else -1.0
        for attempt in range(MAX_ATTEMPTS):
            pose = sim.object_pose(task.object_name)
            if attempt > 0 and task.goal(sim, np.zeros(4))[0]:
                break
            self.attempts = attempt + 1
            # fingers along the sponge's long axis (either way round: the nearer to straight ahead)
            hand_yaw = wrap_angle(yaw_of(pose[3:]))
            if abs(hand_yaw) > math.pi / 2:
                hand_yaw = wrap_angle(hand_yaw + math.pi)
            yaw_q = axis_quat([0, 0, 1], hand_yaw)
            side = -index_side * (PINCH_SIDE_OFFSET_M + rng.uniform(-0.004, 0.004))
            pinch_point = pose[:3] + quat_rotate(yaw_q, [rng.uniform(-0.004, 0.004), side, 0.0])
            pinch_point[2] = spec.half_height + rng.uniform(-0.002, 0.004)
            grasp = self.grasp_for_attempt(pinch_pose(pinch_point, hand_yaw), attempt)
            above = grasp + np.r_[0, 0, HOVER_M + rng.uniform(-0.01, 0.02), 0, 0, 0, 0]
            yield self.move("reach", above, open_q, 2.0 if attempt == 0 else 1.2)
            yield self.move("descend", grasp, open_q, 1.0)
            yield self.move("close", grasp, closed_q, 0.8)
            # the hinge: the sponge's long bottom edge on the index side, on the table
            hinge = pose[:3] + quat_rotate(yaw_q, [0.0, index_side * spec.size[1], 0.0])
            hinge[2] = pose[2] - spec.half_height
            axis = quat_rotate(yaw_q, [-index_side, 0.0, 0.0])  # turning about it lifts the pinched side
            lifted = math.radians(LIFT_SIDE_DEG + rng.uniform(-LIFT_SIDE_JITTER_DEG, LIFT_SIDE_JITTER_DEG))
            grasped = self.pose.copy()
            yield self._turn("lift_side", grasped, hinge, axis, 0.0, lifted, closed_q, closed_q, 1.2)
            yield self._turn("tip_over", grasped, hinge, axis, lifted, math.radians(TIP_OVER_DEG), closed_q, push_q,
                             1.0, hand_done_at=LET_GO_BY)
            away = quat_rotate(yaw_q, [0.0, -index_side * BACK_OFF_M, 0.01])
            yield self.move("back_off", self.pose + np.r_[away, 0, 0, 0, 0], None, 0.6)
            yield self.move("release", self.pose, let_go_q, 0.5)
            yield self.move("raise", self.pose + np.r_[0, 0, RAISE_M, 0, 0, 0, 0], let_go_q, 1.0)
        yield self.move("return", self.home, open_q, 2.0)

    def _turn(self, name: str, start: np.ndarray, hinge, axis, from_rad: float, to_rad: float, q_from: np.ndarray,
              q_to: np.ndarray, nominal_s: float, hand_done_at: float = 1.0) -> Segment:
        """The grasp pose `start` turned about the hinge line from `from_rad` to `to_rad`; the hand goes from
        `q_from` to `q_to` over the first `hand_done_at` of the segment."""
        def target(s: float):
            k = smooth(s)
            turned = rotate_pose_about(start, hinge, axis_quat(axis, from_rad + (to_rad - from_rad) * k))
            k_hand = min(1.0, k / hand_done_at)
            return turned, (1 - k_hand) * q_from + k_hand * q_to

        return Segment(name, self.seconds(nominal_s), target)
