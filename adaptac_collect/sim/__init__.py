"""The simulated rig (MuJoCo): LEAP hand on a 6-DoF end effector, table and objects, RGB-D camera, 8 tactile pads.

    from adaptac_collect.sim import SimRig, SimRigConfig, ScriptedOperator

The names load lazily: configuring a session (`adaptac_collect.sim.config`) never imports MuJoCo, so commands on the
real rig run where MuJoCo is absent or has no GL.
"""

import importlib
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; must precede the first `import mujoco`

_EXPORTS = {
    "DEFAULT_OBJECTS": "adaptac_collect.sim.config",
    "PALM_DOWN_QUAT": "adaptac_collect.sim.config",
    "ObjectSpec": "adaptac_collect.sim.config",
    "SimArmConfig": "adaptac_collect.sim.config",
    "SimHandConfig": "adaptac_collect.sim.config",
    "SimRigConfig": "adaptac_collect.sim.config",
    "initial_object_positions": "adaptac_collect.sim.config",
    "SimRig": "adaptac_collect.sim.rig",
    "ScriptedOperator": "adaptac_collect.sim.scripted_operator",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'adaptac_collect.sim' has no attribute {name!r}")
    return getattr(importlib.import_module(_EXPORTS[name]), name)
