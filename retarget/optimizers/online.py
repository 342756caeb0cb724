"""Online retargeting, frame by frame, exactly as teleoperation runs it.

`SeqRetargeter.retarget(keypoints)` -> (16,) joint targets in the hand model's joint-name order:
1. bad input (untracked, NaN/inf, implausible hand size) -> hold the last safe output, mark the frame;
2. references from the human keypoints (DexPilot advances its pinch hysteresis here);
3. nlopt LD_SLSQP with the analytic gradient, within the joint limits, warm-started from the previous raw solution,
   the previous solution also being the regulariser's anchor;
4. low-pass filter (output stays within the limits: it is a convex combination of in-limit solutions).
`reset()` at each episode start clears the warm start, the filter and the DexPilot projection state.
"""

from __future__ import annotations

from dataclasses import dataclass

import nlopt
import numpy as np

from retarget.config import NUM_KEYPOINTS, RetargetConfig
from retarget.filters import LowPassFilter
from retarget.optimizers.kinematics import KinematicChain
from retarget.optimizers.objectives import ReferenceBuilder, VectorObjective

# Frame status values (FrameDiagnostics.status).
STATUS_OK = "ok"
STATUS_MAX_EVALUATIONS = "max_evaluations"
STATUS_MAX_ITERATIONS = "max_iterations"  # batch solver: the frame had not converged when the iterations ran out
STATUS_SOLVER_ERROR = "solver_error"
STATUS_HELD_UNTRACKED = "held_untracked"
STATUS_HELD_NAN = "held_nan"
STATUS_HELD_IMPLAUSIBLE = "held_implausible"
HELD_STATUSES = (STATUS_HELD_UNTRACKED, STATUS_HELD_NAN, STATUS_HELD_IMPLAUSIBLE)
_ONES3 = np.ones(3)


@dataclass(frozen=True)
class FrameDiagnostics:
    cost: float  # objective at the solution (NaN for held frames)
    iterations: int  # objective evaluations (SLSQP) or LM iterations (batch)
    status: str  # one of the STATUS_* values
    solver_code: int  # nlopt result code (0 when the solver did not run)
    projected: tuple[bool, ...] | None = None  # DexPilot S1+S2 mask, None in other modes

    @property
    def held(self) -> bool:
        return self.status in HELD_STATUSES


@dataclass
class RetargetProblem:
    """Everything both solvers need, built once from the hand model and the config."""

    config: RetargetConfig
    joint_names: tuple[str, ...]
    lower: np.ndarray
    upper: np.ndarray
    references: ReferenceBuilder
    objective: VectorObjective
    initial_q: np.ndarray

    @classmethod
    def build(cls, config: RetargetConfig | None = None, hand_model=None) -> RetargetProblem:
        config = config or RetargetConfig()
        if hand_model is None:
            from retarget.hand_model import LeapHandModel

            hand_model = LeapHandModel(config.side)
        references = ReferenceBuilder(config, hand_model.base_link)
        chain = KinematicChain(
            hand_model.urdf_xml(),
            hand_model.base_link,
            VectorObjective.moving_links(references.layout, hand_model.base_link),
            hand_model.joint_names,
        )
        objective = VectorObjective(chain, references.layout, references.huber_delta, references.norm_delta)
        lower = np.asarray(hand_model.lower, dtype=np.float64).copy()
        upper = np.asarray(hand_model.upper, dtype=np.float64).copy()
        if config.initial_pose == "midpoint":
            initial = 0.5 * (lower + upper)
        else:
            initial = np.clip(np.zeros_like(lower), lower, upper)
        return cls(config, tuple(hand_model.joint_names), lower, upper, references, objective, initial)

    def check_keypoints(self, keypoints: np.ndarray, tracked: bool = True) -> str | None:
        """None when the (21, 3) frame is usable, else the held status that explains why not."""
        if not tracked:
            return STATUS_HELD_UNTRACKED
        if not np.isfinite(keypoints).all():
            return STATUS_HELD_NAN
        centred = keypoints - keypoints[0]
        extent_sq = ((centred * centred) @ _ONES3).max()
        cfg = self.config
        if not cfg.min_hand_extent**2 <= extent_sq <= cfg.max_hand_extent**2:
            return STATUS_HELD_IMPLAUSIBLE
        return None


def validate_keypoints_shape(keypoints, leading: tuple[int, ...] = ()) -> np.ndarray:
    arr = np.asarray(keypoints, dtype=np.float64)
    expected = leading + (NUM_KEYPOINTS, 3)
    if arr.ndim != len(expected) or arr.shape[-2:] != (NUM_KEYPOINTS, 3):
        shape_text = "(T, 21, 3)" if leading else "(21, 3)"
        raise ValueError(
            f"expected hand keypoints of shape {shape_text} (MediaPipe order, metres, MANO wrist frame), "
            f"got {arr.shape}"
        )
    return arr


class SlsqpSolver:
    """One nlopt LD_SLSQP problem reused across frames (only references, weights and anchor change)."""

    def __init__(self, problem: RetargetProblem):
        self.problem = problem
        cfg = problem.config.solver
        n = len(problem.lower)
        self._opt = nlopt.opt(nlopt.LD_SLSQP, n)
        self._opt.set_lower_bounds(problem.lower)
        self._opt.set_upper_bounds(problem.upper)
        self._opt.set_ftol_abs(cfg.ftol_abs)
        self._opt.set_maxeval(cfg.max_evaluations)
        self._opt.set_min_objective(self._evaluate)
        if hasattr(self._opt, "set_exceptions_enabled"):
            self._opt.set_exceptions_enabled(False)
        self._objective = problem.objective
        self._refs = self._weights = self._anchor = None
        self._best_x = None
        self._best_cost = np.inf

    def _evaluate(self, x, grad):
        if grad.size > 0:
            cost, g = self._objective.cost_and_gradient(x, self._refs, self._weights, self._anchor)
            grad[:] = g
        else:
            cost = self._objective.cost(x, self._refs, self._weights, self._anchor)
        cost = float(cost)
        if cost < self._best_cost:
            self._best_cost, self._best_x = cost, x.copy()
        return cost

    def solve(self, refs, weights, q_start, q_anchor) -> tuple[np.ndarray, float, int, int, str]:
        """Returns (q, cost, evaluations, nlopt code, status); q is the best point seen, clamped to the limits."""
        p = self.problem
        self._refs, self._weights, self._anchor = refs, weights, q_anchor
        self._best_x, self._best_cost = None, np.inf
        x0 = np.minimum(np.maximum(q_start, p.lower), p.upper)
        status = STATUS_OK
        try:
            self._opt.optimize(x0)
            code = int(self._opt.last_optimize_result())
        except (RuntimeError, ValueError, nlopt.RoundoffLimited):  # nlopt builds that cannot disable exceptions
            code = int(nlopt.FAILURE)
        if code == nlopt.MAXEVAL_REACHED:
            status = STATUS_MAX_EVALUATIONS
        elif code < 0 and code != nlopt.ROUNDOFF_LIMITED:
            status = STATUS_SOLVER_ERROR
        evaluations = int(self._opt.get_numevals())
        if self._best_x is None:  # nothing evaluated: keep the start
            return x0, float(self._objective.cost(x0, refs, weights, q_anchor)), evaluations, code, STATUS_SOLVER_ERROR
        return np.minimum(np.maximum(self._best_x, p.lower), p.upper), self._best_cost, evaluations, code, status


class SeqRetargeter:
    """Frame-by-frame retargeting with warm start, pinch hysteresis, low-pass filter and safe holding."""

    def __init__(self, config: RetargetConfig | None = None, hand_model=None):
        self.problem = RetargetProblem.build(config, hand_model)
        self.config = self.problem.config
        self._solver = SlsqpSolver(self.problem)
        self._filter = LowPassFilter(self.config.low_pass_alpha)
        self.reset()

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.problem.joint_names

    @property
    def lower(self) -> np.ndarray:
        return self.problem.lower.copy()

    @property
    def upper(self) -> np.ndarray:
        return self.problem.upper.copy()

    @property
    def diagnostics(self) -> FrameDiagnostics | None:
        """Diagnostics of the last frame (None before the first)."""
        return self._diagnostics

    @property
    def last_raw_qpos(self) -> np.ndarray:
        """Unfiltered solution of the last solved frame (the warm start of the next one)."""
        return self._raw.copy()

    def reset(self) -> None:
        """Start of an episode: warm start, regulariser anchor, filter and DexPilot projection state all reset."""
        self._raw = self.problem.initial_q.copy()
        self._output = self.problem.initial_q.copy()
        self._filter.reset()
        self.problem.references.reset()
        self._diagnostics = None

    def retarget(self, keypoints, tracked: bool = True) -> np.ndarray:
        """(21, 3) keypoints in the MANO wrist frame (m) -> (16,) joint targets (rad), always within the limits."""
        keypoints = validate_keypoints_shape(keypoints)
        held = self.problem.check_keypoints(keypoints, tracked)
        if held is not None:
            projected = None
            if self.problem.references.projection is not None:
                projected = tuple(self.problem.references.projection.projected.tolist())
            self._diagnostics = FrameDiagnostics(float("nan"), 0, held, 0, projected)
            return self._output.copy()
        refs, weights, mask = self.problem.references.step(keypoints)
        q, cost, evaluations, code, status = self._solver.solve(refs, weights, self._raw, self._raw)
        self._raw = q
        # np.minimum/np.maximum: np.clip costs several microseconds on 16 values
        self._output = np.minimum(np.maximum(self._filter(q), self.problem.lower), self.problem.upper)
        self._diagnostics = FrameDiagnostics(
            cost, evaluations, status, code, None if mask is None else tuple(mask.tolist())
        )
        return self._output.copy()

    def retarget_frame(self, frame) -> np.ndarray:
        """Retarget an `adaptac_collect.devices.base.OperatorHandFrame` (holds when it is not tracked)."""
        return self.retarget(frame.keypoints_3d, tracked=bool(frame.tracked))
