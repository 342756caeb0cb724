"""Shared test fixtures. Headless MuJoCo rendering (EGL) is selected before anything imports mujoco.

The hooks of `ci_skips` are registered here: with CI=true a skip for a missing core or `dev` package fails (naming the
package and the install step), and an absent ../shared folder always gives a skip with a clear reason. Run pytest
with `-rs` to see every skip's reason.
"""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

from ci_skips import (  # noqa: E402,F401 - hooks, registered by being in this module
    SHARED_DIR,
    pytest_make_collect_report,
    pytest_report_header,
    pytest_runtest_makereport,
)


def require_shared(*relative: str) -> Path:
    """The path under ../shared, or skip the test naming what is missing (the folder, or a file in it)."""
    if not SHARED_DIR.is_dir():
        pytest.skip(f"the shared data folder {SHARED_DIR} is absent (needs ../shared next to the repository; it "
                    f"holds the reference LEAP URDFs, the hand video and keypoints, the MediaPipe model)")
    path = SHARED_DIR.joinpath(*relative)
    if relative and not path.exists():
        pytest.skip(f"{path} is absent from the shared data folder {SHARED_DIR}")
    return path


@pytest.fixture
def shared_dir() -> Path:
    """The project's shared data folder (../shared next to the repository); skips the test when it is absent."""
    return require_shared()
