"""Shared test fixtures. Headless MuJoCo rendering (EGL) is selected before anything imports mujoco."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

SHARED_DIR = Path(__file__).resolve().parents[1].parent / "shared"


@pytest.fixture
def shared_dir() -> Path:
    """The project's shared data folder (../shared next to the repository); skips the test when it is absent."""
    if not SHARED_DIR.is_dir():
        pytest.skip(f"shared data folder {SHARED_DIR} is absent (it holds the reference LEAP URDFs and other data)")
    return SHARED_DIR
