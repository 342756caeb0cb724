"""The simulated rig (MuJoCo): LEAP hand on a 6-DoF end effector, table and objects, RGB-D camera, 8 tactile pads.

    from adaptac_collect.sim import SimRig, SimRigConfig, ScriptedOperator
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first `import mujoco`

from adaptac_collect.sim.config import (  # noqa: E402
    DEFAULT_OBJECTS,
    PALM_DOWN_QUAT,
    ObjectSpec,
    SimArmConfig,
    SimHandConfig,
    SimRigConfig,
    initial_object_positions,
)
from adaptac_collect.sim.rig import SimRig  # noqa: E402
from adaptac_collect.sim.scripted_operator import ScriptedOperator  # noqa: E402

__all__ = [
    "DEFAULT_OBJECTS",
    "PALM_DOWN_QUAT",
    "ObjectSpec",
    "ScriptedOperator",
    "SimArmConfig",
    "SimHandConfig",
    "SimRig",
    "SimRigConfig",
    "initial_object_positions",
]
