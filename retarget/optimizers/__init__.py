"""Retargeting optimizers: DexPilot, Vector and Position costs; online SLSQP and offline batched solvers."""

from retarget.optimizers.batch import BatchDiagnostics, retarget_batch
from retarget.optimizers.kinematics import KinematicChain
from retarget.optimizers.objectives import (
    DexPilotProjection,
    ReferenceBuilder,
    VectorLayout,
    VectorObjective,
    dexpilot_layout,
)
from retarget.optimizers.online import (
    HELD_STATUSES,
    STATUS_HELD_IMPLAUSIBLE,
    STATUS_HELD_NAN,
    STATUS_HELD_UNTRACKED,
    STATUS_MAX_EVALUATIONS,
    STATUS_OK,
    STATUS_SOLVER_ERROR,
    FrameDiagnostics,
    RetargetProblem,
    SeqRetargeter,
)

__all__ = [
    "BatchDiagnostics",
    "DexPilotProjection",
    "FrameDiagnostics",
    "HELD_STATUSES",
    "KinematicChain",
    "ReferenceBuilder",
    "RetargetProblem",
    "STATUS_HELD_IMPLAUSIBLE",
    "STATUS_HELD_NAN",
    "STATUS_HELD_UNTRACKED",
    "STATUS_MAX_EVALUATIONS",
    "STATUS_OK",
    "STATUS_SOLVER_ERROR",
    "SeqRetargeter",
    "VectorLayout",
    "VectorObjective",
    "dexpilot_layout",
    "retarget_batch",
]
