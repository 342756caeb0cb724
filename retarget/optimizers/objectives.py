"""Retargeting costs: weighted Huber on robot-vs-human vectors plus a pull towards the previous solution.

All three modes reduce to the same objective over V vectors between robot links,

    C(q) = sum_i  c_i * huber(|| r_i(q) - ref_i ||, beta)  +  norm_delta * ||q - q_prev||^2,

with r_i = p(task_i) - p(origin_i) from forward kinematics and c_i = weight_i / V. The modes differ in the vectors,
the references and the weights:

- DexPilot: wrist->tip and tip<->tip vectors; pinching pairs (sets S1/S2, with hysteresis) get short projected
  references and weights 200 / 400 (Handa et al. 2020, dex-retargeting's implementation).
- Vector: wrist->tip vectors, scaled human vectors, unit weights.
- Position: link positions relative to the fixed base, i.e. vectors from the base link.

`huber(n, beta) = n^2 / (2 beta)` for n < beta else `n - beta / 2` (PyTorch's SmoothL1 with beta). The regulariser is
part of the returned value as well as the gradient (dex-retargeting only adds it to the gradient).
Every function accepts leading batch dimensions, so the online solver (one frame) and the offline batch solver (all
frames) evaluate exactly the same cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.config import DexPilotConfig, PositionConfig, RetargetConfig, VectorConfig
from retarget.optimizers.kinematics import KinematicChain

_TINY = 1e-12
_ONES3 = np.ones(3)


@dataclass(frozen=True)
class VectorLayout:
    """Which robot links and human keypoints define each of the V vectors."""

    links: tuple[str, ...]  # robot links whose positions are computed
    origin_link: np.ndarray  # (V,) index into links
    task_link: np.ndarray  # (V,)
    human_origin: np.ndarray  # (V,) MediaPipe keypoint indices
    human_task: np.ndarray  # (V,)

    @property
    def num_vectors(self) -> int:
        return len(self.origin_link)

    def incidence(self) -> np.ndarray:
        """(V, L) with +1 at the task link and -1 at the origin link: r = D @ positions."""
        d = np.zeros((self.num_vectors, len(self.links)))
        d[np.arange(self.num_vectors), self.task_link] += 1.0
        d[np.arange(self.num_vectors), self.origin_link] -= 1.0
        return d

    def human_incidence(self, num_keypoints: int = 21) -> np.ndarray:
        """(V, 21) with +1 at the task keypoint and -1 at the origin keypoint: v = H @ keypoints."""
        h = np.zeros((self.num_vectors, num_keypoints))
        h[np.arange(self.num_vectors), self.human_task] += 1.0
        h[np.arange(self.num_vectors), self.human_origin] -= 1.0
        return h

    def human_vectors(self, keypoints: np.ndarray) -> np.ndarray:
        """(..., 21, 3) -> (..., V, 3)."""
        return keypoints[..., self.human_task, :] - keypoints[..., self.human_origin, :]


def dexpilot_layout(cfg: DexPilotConfig) -> tuple[VectorLayout, int]:
    """DexPilot vectors: all fingertip pairs (origin = later finger, task = earlier) then wrist -> each tip.

    For 4 fingers (thumb first) this is 6 + 4 = 10 vectors; the first F-1 pairs are thumb <-> finger (S1 candidates).
    Returns the layout and the number of fingertip-pair vectors.
    """
    tips = tuple(cfg.fingertip_links)
    if len(tips) != len(cfg.human_fingertip_indices):
        raise ValueError("DexPilotConfig: fingertip_links and human_fingertip_indices must have the same length")
    if len(tips) < 2:
        raise ValueError("DexPilot needs at least two fingertips (the first one is the thumb)")
    links = (cfg.wrist_link,) + tips
    human = (cfg.human_wrist_index,) + tuple(cfg.human_fingertip_indices)
    origin, task = [], []
    num_fingers = len(tips)
    for i in range(1, num_fingers + 1):
        for j in range(i + 1, num_fingers + 1):
            origin.append(j)
            task.append(i)
    num_pairs = len(origin)
    for i in range(1, num_fingers + 1):
        origin.append(0)
        task.append(i)
    origin_a, task_a = np.array(origin), np.array(task)
    human_a = np.array(human)
    return VectorLayout(links, origin_a, task_a, human_a[origin_a], human_a[task_a]), num_pairs


def vector_layout(cfg: VectorConfig) -> VectorLayout:
    n = len(cfg.origin_links)
    if not (len(cfg.task_links) == len(cfg.human_origin_indices) == len(cfg.human_task_indices) == n):
        raise ValueError("VectorConfig: origin/task links and human indices must all have the same length")
    links = tuple(dict.fromkeys(cfg.origin_links + cfg.task_links))
    index = {name: i for i, name in enumerate(links)}
    return VectorLayout(
        links,
        np.array([index[name] for name in cfg.origin_links]),
        np.array([index[name] for name in cfg.task_links]),
        np.array(cfg.human_origin_indices),
        np.array(cfg.human_task_indices),
    )


def position_layout(cfg: PositionConfig, base_link: str, wrist_index: int = 0) -> VectorLayout:
    if len(cfg.links) != len(cfg.human_indices):
        raise ValueError("PositionConfig: links and human_indices must have the same length")
    links = (base_link,) + tuple(cfg.links)
    n = len(cfg.links)
    return VectorLayout(
        links,
        np.zeros(n, dtype=np.int64),
        np.arange(1, n + 1),
        np.full(n, wrist_index),
        np.array(cfg.human_indices),
    )


class VectorObjective:
    """Cost, gradient and Gauss-Newton terms of C(q) for a given layout (batched over leading dimensions)."""

    def __init__(self, chain: KinematicChain, layout: VectorLayout, huber_delta: float, norm_delta: float):
        # The base link sits at the origin with a zero Jacobian: the chain covers only the other links.
        moving = tuple(link for link in layout.links if link != chain.base_link)
        if tuple(chain.link_names) != moving:
            raise ValueError(f"kinematic chain links {chain.link_names} must be the layout's non-base links {moving}")
        self.chain = chain
        self.layout = layout
        self.huber_delta = float(huber_delta)
        self.norm_delta = float(norm_delta)
        keep = [i for i, link in enumerate(layout.links) if link != chain.base_link]
        self._incidence = np.ascontiguousarray(layout.incidence()[:, keep])  # (V, moving links)
        self._incidence_t = np.ascontiguousarray(self._incidence.T)
        self.num_vectors = layout.num_vectors

    @staticmethod
    def moving_links(layout: VectorLayout, base_link: str) -> tuple[str, ...]:
        """The links whose kinematics the objective needs (all but the base)."""
        return tuple(link for link in layout.links if link != base_link)

    def robot_vectors(self, q: np.ndarray) -> np.ndarray:
        return self._incidence @ self.chain.positions(q)

    def _huber_and_inverse(self, err: np.ndarray):
        """Per-vector huber(||err||) and the factor f with d huber / d err = f * err.

        With m = min(n, beta): huber = m (n - m / 2) / beta and f = 1 / max(n, beta), which equal
        n^2 / (2 beta), 1 / beta below beta and n - beta / 2, 1 / n above it, without branches.
        """
        beta = self.huber_delta
        norm = np.sqrt(np.add.reduce(err * err, axis=-1))
        clipped = np.minimum(norm, beta)
        return clipped * (norm - 0.5 * clipped) * (1.0 / beta), 1.0 / np.maximum(norm, beta)

    def cost(self, q, refs, weights, q_prev) -> np.ndarray:
        """Objective value(s), (...,)."""
        value, _ = self._huber_and_inverse(self.robot_vectors(q) - refs)
        dq = q - q_prev
        return np.add.reduce(weights * value, axis=-1) * (1.0 / self.num_vectors) + self.norm_delta * np.add.reduce(
            dq * dq, axis=-1
        )

    def cost_and_gradient(self, q, refs, weights, q_prev) -> tuple[np.ndarray, np.ndarray]:
        if q.ndim == 1:
            return self._cost_and_gradient_one(q, refs, weights, q_prev)
        positions, jac = self.chain.positions_and_jacobians(q)
        err = self._incidence @ positions - refs  # (..., V, 3)
        value, inv = self._huber_and_inverse(err)
        coeff = weights * (1.0 / self.num_vectors)
        grad_links = self._incidence_t @ ((coeff * inv)[..., None] * err)  # (..., L, 3)
        batch = q.shape[:-1]
        dq = q - q_prev
        grad = (grad_links.reshape(batch + (1, -1)) @ jac.reshape(batch + (-1, q.shape[-1])))[..., 0, :]
        grad += (2.0 * self.norm_delta) * dq
        cost = np.add.reduce(coeff * value, axis=-1) + self.norm_delta * np.add.reduce(dq * dq, axis=-1)
        return cost, grad

    def _cost_and_gradient_one(self, q, refs, weights, q_prev) -> tuple[float, np.ndarray]:
        """Single-frame `cost_and_gradient` with 1-D/2-D products only: the online solver's hot path."""
        positions, jac = self.chain.positions_and_jacobians(q)
        err = self._incidence @ positions - refs  # (V, 3)
        norm = np.sqrt((err * err) @ _ONES3)
        beta = self.huber_delta
        clipped = np.minimum(norm, beta)
        value = clipped * (norm - 0.5 * clipped)
        scaled = weights * (1.0 / self.num_vectors)
        grad_links = self._incidence_t @ ((scaled / np.maximum(norm, beta))[:, None] * err)
        dq = q - q_prev
        grad = grad_links.ravel() @ jac.reshape(-1, q.shape[0]) + (2.0 * self.norm_delta) * dq
        return float(scaled @ value) / beta + self.norm_delta * float(dq @ dq), grad

    def gauss_newton_terms(self, q, refs, weights, q_prev):
        """IRLS Gauss-Newton model at q: cost (...,), gradient (..., n), Hessian approximation (..., n, n).

        The Huber term c * huber(||e||) is modelled as (c * psi(n) / n) * ||e||^2 / 2, which has the same gradient.
        """
        positions, jac = self.chain.positions_and_jacobians(q)
        err = self._incidence @ positions - refs
        vec_jac = np.einsum("vl,...lin->...vin", self._incidence, jac)  # (..., V, 3, n)
        value, inv = self._huber_and_inverse(err)
        coeff = weights / self.num_vectors
        irls = coeff * inv  # (..., V)
        n = q.shape[-1]
        weighted_jac = np.sqrt(irls)[..., None, None] * vec_jac
        flat_jac = weighted_jac.reshape(weighted_jac.shape[:-3] + (-1, n))
        hessian = np.swapaxes(flat_jac, -1, -2) @ flat_jac + 2.0 * self.norm_delta * np.eye(n)
        dq = q - q_prev
        grad = np.einsum("...vi,...vin->...n", irls[..., None] * err, vec_jac) + 2.0 * self.norm_delta * dq
        cost = np.sum(coeff * value, axis=-1) + self.norm_delta * np.sum(dq * dq, axis=-1)
        return cost, grad, hessian


class DexPilotProjection:
    """S1/S2 pinch sets with hysteresis; the state is per episode (call `reset()` at each episode start)."""

    def __init__(self, cfg: DexPilotConfig, num_pairs: int, num_fingers: int):
        self.cfg = cfg
        self.num_s1 = num_fingers - 1
        self.num_pairs = num_pairs
        # S2 pair (i, j) of non-thumb fingers -> the S1 entries (thumb, i) and (thumb, j).
        s2_a, s2_b = [], []
        for i in range(1, num_fingers):
            for j in range(i + 1, num_fingers):
                s2_a.append(i - 1)
                s2_b.append(j - 1)
        self._s2_a, self._s2_b = np.array(s2_a, dtype=np.int64), np.array(s2_b, dtype=np.int64)
        self.projected = np.zeros(num_pairs, dtype=bool)

    def reset(self) -> None:
        self.projected = np.zeros(self.num_pairs, dtype=bool)

    def update(self, pair_distances: np.ndarray) -> np.ndarray:
        """Advance the hysteresis with this frame's human fingertip-pair distances; returns the (num_pairs,) mask."""
        cfg, s1 = self.cfg, self.num_s1
        d1 = pair_distances[:s1]
        prev = self.projected[:s1]
        new_s1 = np.where(prev, d1 <= cfg.escape_dist, d1 < cfg.project_dist)
        new_s2 = new_s1[self._s2_a] & new_s1[self._s2_b] & (pair_distances[s1:] <= cfg.s2_project_dist)
        self.projected = np.concatenate([new_s1, new_s2])
        return self.projected.copy()


class ReferenceBuilder:
    """Human keypoints (MANO wrist frame) -> per-vector references and weights for one mode."""

    def __init__(self, config: RetargetConfig, base_link: str):
        self.mode = config.mode
        if self.mode == "dexpilot":
            cfg = config.dexpilot
            self.layout, num_pairs = dexpilot_layout(cfg)
            self.scaling = cfg.scaling
            self.huber_delta, self.norm_delta = cfg.huber_delta, cfg.norm_delta
            num_fingers = len(cfg.fingertip_links)
            self.projection = DexPilotProjection(cfg, num_pairs, num_fingers)
            self.num_pairs = num_pairs
            s1 = num_fingers - 1
            self._projected_length = np.array([cfg.eta1] * s1 + [cfg.eta2] * (num_pairs - s1))
            self._projected_weight = np.array([cfg.weight_s1] * s1 + [cfg.weight_s2] * (num_pairs - s1))
            self._pair_normal_weight = np.full(num_pairs, cfg.weight_normal)
            self._wrist_weight = np.full(self.layout.num_vectors - num_pairs, cfg.weight_wrist)
            self._weights_normal = np.concatenate([self._pair_normal_weight, self._wrist_weight])
        else:
            if self.mode == "vector":
                cfg = config.vector
                self.layout = vector_layout(cfg)
            else:
                cfg = config.position
                self.layout = position_layout(cfg, base_link)
            self.scaling = cfg.scaling
            self.huber_delta, self.norm_delta = cfg.huber_delta, cfg.norm_delta
            self.projection = None
            self.num_pairs = 0
            self._unit_weights = np.ones(self.layout.num_vectors)

        self._human_incidence = self.layout.human_incidence()

    def reset(self) -> None:
        if self.projection is not None:
            self.projection.reset()

    def _from_mask(self, human: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """References and weights given the human vectors (..., V, 3) and projection masks (..., num_pairs)."""
        refs = human * self.scaling
        p = self.num_pairs
        pair = human[..., :p, :]
        length = np.sqrt(np.sum(pair * pair, axis=-1, keepdims=True))
        projected_ref = pair / np.maximum(length, _TINY) * self._projected_length[:, None]
        refs[..., :p, :] = np.where(mask[..., None], projected_ref, refs[..., :p, :])
        pair_weights = np.where(mask, self._projected_weight, self._pair_normal_weight)
        weights = np.concatenate(
            [pair_weights, np.broadcast_to(self._wrist_weight, mask.shape[:-1] + self._wrist_weight.shape)], axis=-1
        )
        return refs, weights

    def step(self, keypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """One online frame: advances the DexPilot hysteresis. Returns refs (V, 3), weights (V,), mask or None."""
        human = self._human_incidence @ keypoints
        if self.projection is None:
            return human * self.scaling, self._unit_weights, None
        p = self.num_pairs
        pair = human[:p]
        length = np.sqrt((pair * pair) @ _ONES3)
        mask = self.projection.update(length)
        refs = human * self.scaling
        if mask.any():
            projected = pair * (self._projected_length / np.maximum(length, _TINY))[:, None]
            refs[:p][mask] = projected[mask]
            weights = self._weights_normal.copy()
            weights[:p][mask] = self._projected_weight[mask]
        else:
            weights = self._weights_normal
        return refs, weights, mask

    def sequence(self, keypoints: np.ndarray, valid: np.ndarray):
        """All frames (T, 21, 3) at once: (refs (T, V, 3), weights (T, V), DexPilot masks (T, pairs) or None).

        The hysteresis advances on valid frames only, from a reset state (this builder's own state is untouched).
        """
        human = self.layout.human_vectors(keypoints)
        num_frames = keypoints.shape[0]
        if self.projection is None:
            weights = np.broadcast_to(self._unit_weights, (num_frames, self.layout.num_vectors))
            return human * self.scaling, weights, None
        distances = np.sqrt(np.sum(human[:, : self.num_pairs] ** 2, axis=-1))
        projection = DexPilotProjection(self.projection.cfg, self.num_pairs, self.projection.num_s1 + 1)
        masks = np.zeros((num_frames, self.num_pairs), dtype=bool)
        for t in range(num_frames):
            masks[t] = projection.update(distances[t]) if valid[t] else projection.projected
        refs, weights = self._from_mask(human, masks)
        return refs, weights, masks
