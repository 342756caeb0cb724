"""Taxel forces from simulated contacts.

Each contact on a pad geom contributes its contact force (mj_contactForce, rotated to world, then into the pad frame),
spread over the pad's 15 taxels with normalised Gaussian weights around the contact point, so a pad's taxels sum to
exactly the contact force on it. Output convention per `tactile_layout`: (fx, fy) the shear the object applies along
pad x/y, fz >= 0 the normal force pressing into the pad.
"""

from __future__ import annotations

import mujoco
import numpy as np

from retarget.tactile_layout import FORCE_AXES, NUM_PADS, TAXELS_PER_PAD, taxel_positions


class PadForceSensor:
    def __init__(self, model: mujoco.MjModel, pad_geoms: np.ndarray, pad_in_body: list[np.ndarray],
                 sigma_m: float):
        """pad_geoms: (8,) geom ids; pad_in_body: 8 (4, 4) pad frames in their geom's body frame."""
        if sigma_m <= 0:
            raise ValueError(f"taxel_sigma_m must be positive, got {sigma_m}")
        self._model = model
        self._pad_of_geom = np.full(model.ngeom, -1, dtype=int)
        self._pad_of_geom[pad_geoms] = np.arange(NUM_PADS)
        self._pad_body = model.geom_bodyid[pad_geoms].copy()
        self._pad_rot = np.stack([T[:3, :3] for T in pad_in_body])
        self._pad_pos = np.stack([T[:3, 3] for T in pad_in_body])
        self._taxels_xy = taxel_positions()[:, :2]
        self._inv_two_sigma2 = 1.0 / (2.0 * sigma_m * sigma_m)
        self._f6 = np.zeros(6)

    def pad_frames_world(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
        """(8, 3, 3) rotations and (8, 3) origins of the pad frames in the world."""
        R_body = data.xmat[self._pad_body].reshape(NUM_PADS, 3, 3)
        R = R_body @ self._pad_rot
        p = data.xpos[self._pad_body] + np.einsum("nij,nj->ni", R_body, self._pad_pos)
        return R, p

    def pad_contacts(self, data: mujoco.MjData):
        """Yield (pad index, world force on the pad (3,), world contact point (3,)) for every sensed pad contact.

        Sensed: active, and pressing into the sensing surface (force along the pad's inward normal >= 0); a contact
        on the back of the pad body (inside the finger) is not something the sensor can feel."""
        ncon = data.ncon
        if ncon == 0:
            return
        R_world, _ = self.pad_frames_world(data)
        contacts = data.contact
        g1 = self._pad_of_geom[contacts.geom1[:ncon]]
        g2 = self._pad_of_geom[contacts.geom2[:ncon]]
        active = contacts.efc_address[:ncon] >= 0
        for i in np.flatnonzero(((g1 >= 0) | (g2 >= 0)) & active):
            mujoco.mj_contactForce(self._model, data, int(i), self._f6)
            frame = contacts.frame[i].reshape(3, 3)  # rows: normal (geom1 -> geom2), tangent 1, tangent 2
            force_on_geom2 = frame.T @ self._f6[:3]
            for pad, force in ((g2[i], force_on_geom2), (g1[i], -force_on_geom2)):
                if pad >= 0 and force @ R_world[pad][:, 2] <= 0.0:
                    yield int(pad), force, contacts.pos[i].copy()

    def total_force_world(self, data: mujoco.MjData) -> np.ndarray:
        """(8, 3) total world-frame force on each pad."""
        totals = np.zeros((NUM_PADS, 3))
        for pad, force, _ in self.pad_contacts(data):
            totals[pad] += force
        return totals

    def measure(self, data: mujoco.MjData) -> np.ndarray:
        """(8, 15, 3) float32 taxel forces in the pad frames (N)."""
        out = np.zeros((NUM_PADS, TAXELS_PER_PAD, FORCE_AXES))
        R, p = None, None
        for pad, force, point in self.pad_contacts(data):
            if R is None:
                R, p = self.pad_frames_world(data)
            local_point = R[pad].T @ (point - p[pad])
            local_force = R[pad].T @ force
            d2 = ((self._taxels_xy - local_point[:2]) ** 2).sum(axis=1)
            weights = np.exp(-(d2 - d2.min()) * self._inv_two_sigma2)  # shift keeps far contacts finite
            weights /= weights.sum()
            out[pad] += weights[:, None] * np.array([local_force[0], local_force[1], -local_force[2]])
        return out.astype(np.float32)
