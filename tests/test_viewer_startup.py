"""`adaptac-collect COMMAND` imports only the module that owns COMMAND (start-up time of `view --save`), and the
table that says which module that is stays true to what the modules register."""

from __future__ import annotations

import argparse
import subprocess
import sys

from adaptac_collect.cli.main import EXTENSION_COMMANDS, HOOK_MODULES, _extension_commands, build_parser

BUILT_IN = {"record", "info", "repair"}


def _commands(parser: argparse.ArgumentParser) -> set[str]:
    return set(next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices)


def test_every_extension_command_is_in_the_table_under_its_own_module():
    assert _commands(build_parser()) - BUILT_IN == set(EXTENSION_COMMANDS)
    for module in set(EXTENSION_COMMANDS.values()):
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        for register in _extension_commands((module,)):
            register(sub)
        assert {c for c, m in EXTENSION_COMMANDS.items() if m == module} <= _commands(parser), module


def test_a_command_line_builds_the_parser_of_its_command_and_the_session_hooks_only():
    assert _commands(build_parser(["view", "--help"])) == BUILT_IN | {c for c, m in EXTENSION_COMMANDS.items()
                                                                        if m == "viewer.cli"}
    assert _commands(build_parser(["record", "--rig", "sim"])) == _commands(build_parser())
    assert _commands(build_parser(["--help"])) == _commands(build_parser())
    assert _commands(build_parser(["-h", "view"])) == _commands(build_parser())  # the top-level help lists them all


def test_commands_that_record_still_get_the_session_hooks():
    """The live view and the labeller plug into recording sessions through hooks: every command that can run one
    (record, teleop, run-policy, eval) loads them; view does not need them."""
    from adaptac_collect.cli.main import _extension_modules

    for command in ("record", "teleop", "retarget", "run-policy", "eval", "devices"):
        assert set(HOOK_MODULES) <= set(_extension_modules([command])), command
    assert not set(HOOK_MODULES) & set(_extension_modules(["view", "EP.mcap", "--save", "out.rrd"]))


def test_view_does_not_import_the_policy_stack():
    code = ("import sys; from adaptac_collect.cli.main import build_parser; build_parser(['view', 'x.mcap']); "
            "print(' '.join(m for m in ('torch', 'mediapipe', 'mujoco', 'policy.cli', 'scipy') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert loaded == []


# ---- the rotations the viewer needs, in numpy: the same values as scipy's ------------------------------------------
def test_numpy_rotations_match_scipy_on_random_and_half_turn_rotations():
    import numpy as np
    from scipy.spatial.transform import Rotation

    from retarget import rotations as R

    rng = np.random.default_rng(7)
    rpy = rng.uniform(-4.0, 4.0, (500, 3))
    np.testing.assert_allclose(R.rpy_to_matrix(rpy), Rotation.from_euler("xyz", rpy).as_matrix(), atol=1e-12)
    # half turns (w = 0: the sign rule) and the identity, besides random rotations of every branch of Shepperd's
    matrices = np.concatenate([Rotation.random(2000, random_state=3).as_matrix(),
                               np.stack([np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]),
                                         np.diag([-1.0, -1, 1])])])
    np.testing.assert_allclose(R.matrix_to_quat_xyzw(matrices), Rotation.from_matrix(matrices).as_quat(canonical=True),
                               atol=1e-12)
    quaternions = rng.normal(size=(500, 4))
    np.testing.assert_allclose(R.quat_wxyz_to_matrix(quaternions),
                               Rotation.from_quat(np.roll(quaternions, -1, axis=-1)).as_matrix(), atol=1e-12)
    assert R.matrix_to_quat_xyzw(np.eye(4)).shape == (4,) and R.rpy_to_matrix(rpy.reshape(5, 100, 3)).shape == (5, 100, 3, 3)
