"""Offline retargeting of a whole keypoint sequence at once, with the online path's cost and semantics.

The online path solves, frame after frame, q_t = argmin C_t(q) + norm_delta ||q - q_{t-1}||^2 warm-started at
q_{t-1}. Here the same objective is minimised by a vectorised, box-constrained Levenberg-Marquardt (IRLS for the
Huber terms, an active set for the joint limits) over many frames at once, in two phases:

1. wavefront: the sequence is cut into chunks (16 frames); frame s of every chunk is solved together, warm-started
   from and anchored to frame s - 1 of its chunk, so each chunk follows one continuous solution branch as the online
   warm start does, with chunk-length sequential steps instead of T;
2. Jacobi polish: every frame's regulariser is anchored to its predecessor's current value and LM steps continue
   until nothing moves. A fixed point satisfies exactly the online recursion (each frame optimal given its
   predecessor's final value); frames whose iterate and anchor stopped moving drop out of the work set.

Each LEAP finger has 4 joints for a 3-D tip, so the cost is flat along one direction per finger except for the weak
regulariser: batch and online solutions can differ along it at equal cost (measured on the shared 621-frame
sequence: median largest joint difference 0.014 rad, mean cost 1% lower than online).

Pinch hysteresis (DexPilot S1/S2), held frames (untracked, NaN, implausible size: the last safe solution repeats)
and the low-pass filter are applied sequentially, as online; only the solve is batched.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from retarget.config import RetargetConfig
from retarget.filters import low_pass_sequence
from retarget.optimizers.online import (
    STATUS_HELD_IMPLAUSIBLE,
    STATUS_HELD_NAN,
    STATUS_HELD_UNTRACKED,
    STATUS_MAX_ITERATIONS,
    STATUS_OK,
    RetargetProblem,
    validate_keypoints_shape,
)


@dataclass
class BatchDiagnostics:
    cost: np.ndarray  # (T,) objective at the raw solution, NaN on held frames
    iterations: np.ndarray  # (T,) LM iterations in which the frame was updated
    status: np.ndarray  # (T,) str: STATUS_* values
    held: np.ndarray  # (T,) bool
    raw_qpos: np.ndarray  # (T, n) solutions before the low-pass filter
    projected: np.ndarray | None  # (T, num_pairs) DexPilot S1+S2 masks, None in other modes
    sweeps: int  # LM iterations run over the sequence


def _frame_validity(problem: RetargetProblem, keypoints: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """(T,) status per frame: "" for usable frames, else the held status."""
    cfg = problem.config
    finite = np.all(np.isfinite(keypoints), axis=(1, 2))
    with np.errstate(invalid="ignore"):
        extent = np.max(np.linalg.norm(keypoints - keypoints[:, :1], axis=-1), axis=-1)
    plausible = (extent >= cfg.min_hand_extent) & (extent <= cfg.max_hand_extent)
    status = np.full(keypoints.shape[0], "", dtype=object)
    status[~plausible] = STATUS_HELD_IMPLAUSIBLE
    status[~finite] = STATUS_HELD_NAN
    status[~tracked] = STATUS_HELD_UNTRACKED
    return status


class _LevenbergMarquardt:
    """One damped, box-constrained Gauss-Newton (IRLS) step for many independent frames at once."""

    def __init__(self, problem: RetargetProblem):
        self.problem = problem
        self.cfg = problem.config.batch
        self.eye = np.eye(len(problem.lower))

    def step(self, q, refs, weights, anchor, damping):
        """Returns (q_new, cost_new, damping_new, converged) for each frame of the batch."""
        cfg, p = self.cfg, self.problem
        c, g, h = p.objective.gauss_newton_terms(q, refs, weights, anchor)
        # Active set of the box: a joint on a bound whose gradient pushes outwards is frozen for this step.
        fixed = ((q <= p.lower + cfg.bound_tolerance) & (g > 0)) | ((q >= p.upper - cfg.bound_tolerance) & (g < 0))
        free = (~fixed).astype(np.float64)
        h_free = h * free[:, :, None] * free[:, None, :] + self.eye * fixed[:, :, None]
        g_free = g * free
        diag = np.einsum("bii->bi", h_free)
        damped = h_free + self.eye * (damping[:, None] * (diag + np.mean(diag, axis=1, keepdims=True)))[:, :, None]
        step = -np.linalg.solve(damped, g_free[..., None])[..., 0]
        predicted = -(np.sum(g_free * step, axis=1) + 0.5 * np.einsum("bi,bij,bj->b", step, h_free, step))
        candidate = np.clip(q + step, p.lower, p.upper)
        c_new = p.objective.cost(candidate, refs, weights, anchor)
        accept = c_new <= c
        moved = np.where(accept, np.max(np.abs(candidate - q), axis=1), 0.0)
        damping = np.clip(
            np.where(accept, damping / cfg.damping_decrease, damping * cfg.damping_increase),
            cfg.min_damping,
            cfg.max_damping,
        )
        converged = (
            (accept & ((moved < cfg.step_tolerance) | (c - c_new < cfg.decrease_tolerance)))
            | (predicted < cfg.decrease_tolerance)
            | (~accept & (damping >= cfg.max_damping))
        )
        return np.where(accept[:, None], candidate, q), np.where(accept, c_new, c), damping, converged

    def solve(self, q0, refs, weights, anchor, max_iterations):
        """Independent frames with fixed anchors; converged frames leave the work set."""
        q = q0.copy()
        cost = np.full(len(q), np.nan)
        damping = np.full(len(q), self.cfg.initial_damping)
        iterations = np.zeros(len(q), dtype=np.int64)
        converged = np.zeros(len(q), dtype=bool)
        for _ in range(max_iterations):
            idx = np.flatnonzero(~converged)
            if idx.size == 0:
                break
            q[idx], cost[idx], damping[idx], converged[idx] = self.step(
                q[idx], refs[idx], weights[idx], anchor[idx], damping[idx]
            )
            iterations[idx] += 1
        return q, cost, iterations, converged


def _solve_sequence(problem: RetargetProblem, refs, weights):
    """Solve frames 0..m-1 (consecutive valid frames) as the online recursion would.

    Returns q (m, n), cost (m,), iterations (m,), converged (m,), number of LM sweeps of the polish.
    """
    cfg = problem.config.batch
    lm = _LevenbergMarquardt(problem)
    m = refs.shape[0]
    initial = problem.initial_q
    length = max(1, min(cfg.chunk_length, m))
    heads = np.arange(0, m, length)
    q = np.tile(initial, (m, 1))
    iterations = np.zeros(m, dtype=np.int64)

    # Wavefront: frame s of every chunk is solved together, warm-started from (and anchored to) frame s - 1 of its
    # chunk. Chunk heads start from the initial pose, as the online path's first frame does.
    prev = np.tile(initial, (len(heads), 1))
    for s in range(length):
        idx = heads + s
        keep = idx < m
        idx = idx[keep]
        budget = cfg.first_frame_iterations if s == 0 else cfg.warm_frame_iterations
        q[idx], _, it, _ = lm.solve(prev[keep], refs[idx], weights[idx], prev[keep], budget)
        iterations[idx] += it
        prev[keep] = q[idx]

    # Jacobi polish: every frame anchored to its predecessor's current value, until nothing moves.
    damping = np.full(m, cfg.initial_damping)
    converged = np.zeros(m, dtype=bool)
    work = np.ones(m, dtype=bool)
    sweeps = 0
    for _ in range(cfg.max_polish_sweeps):
        idx = np.flatnonzero(work)
        if idx.size == 0:
            break
        sweeps += 1
        anchor = np.where((idx > 0)[:, None], q[np.maximum(idx - 1, 0)], initial)
        before = q[idx]
        q[idx], _, damping[idx], converged[idx] = lm.step(before, refs[idx], weights[idx], anchor, damping[idx])
        iterations[idx] += 1
        moved = idx[np.max(np.abs(q[idx] - before), axis=1) >= cfg.step_tolerance]
        work[:] = ~converged
        successors = moved + 1
        work[successors[successors < m]] = True  # their anchor changed
    anchor = np.vstack([initial[None], q[:-1]])
    cost = problem.objective.cost(q, refs, weights, anchor)
    return q, cost, iterations, ~work, sweeps


def retarget_batch(
    keypoints,
    config: RetargetConfig | None = None,
    *,
    tracked=None,
    hand_model=None,
    problem: RetargetProblem | None = None,
    return_diagnostics: bool = False,
):
    """(T, 21, 3) keypoints (MANO wrist frame, m) -> (T, n) joint targets, as `SeqRetargeter` would give online.

    `tracked` (T,) bool marks untracked frames; those and NaN / implausible frames hold the last safe solution.
    With `return_diagnostics` returns `(qpos, BatchDiagnostics)`.
    """
    problem = problem or RetargetProblem.build(config, hand_model)
    keypoints = validate_keypoints_shape(keypoints, leading=(-1,))
    num_frames = keypoints.shape[0]
    tracked = np.ones(num_frames, dtype=bool) if tracked is None else np.asarray(tracked, dtype=bool)
    if tracked.shape != (num_frames,):
        raise ValueError(f"tracked must have shape ({num_frames},) like the keypoints, got {tracked.shape}")
    status = _frame_validity(problem, keypoints, tracked)
    valid = status == ""
    centred = keypoints - keypoints[:, :1]
    refs, weights, projected = problem.references.sequence(centred, valid)
    raw = np.tile(problem.initial_q, (num_frames, 1))
    cost = np.full(num_frames, np.nan)
    iterations = np.zeros(num_frames, dtype=np.int64)
    sweeps = 0
    idx = np.flatnonzero(valid)
    if idx.size:
        q, c, it, converged, sweeps = _solve_sequence(problem, refs[idx], weights[idx])
        raw[idx], cost[idx], iterations[idx] = q, c, it
        status[idx] = np.where(converged, STATUS_OK, STATUS_MAX_ITERATIONS)
        # Held frames repeat the last safe solution (forward fill); before the first valid one, the initial pose.
        last_valid = np.maximum.accumulate(np.where(valid, np.arange(num_frames), -1))
        raw = np.where((last_valid >= 0)[:, None], raw[np.maximum(last_valid, 0)], problem.initial_q)
    qpos = np.clip(low_pass_sequence(raw, problem.config.low_pass_alpha, update=valid), problem.lower, problem.upper)
    if not return_diagnostics:
        return qpos
    return qpos, BatchDiagnostics(cost, iterations, status.astype(str), ~valid, raw, projected, sweeps)
