"""Skips that must not hide in CI, and ../shared that may be absent anywhere.

With the environment variable CI=true, a test (or a whole module) skipped because a package that the project's core
dependencies or its `dev` extra install cannot be imported here FAILS, with a message naming the package and the
install step: in CI that skip means the install is broken, not that the machine lacks optional hardware support.
Skips for truly optional things (spconv, HaMeR, a GPU, flexivrdk, dex-retargeting, ...) stay skips, and so do skips for
an absent ../shared data folder; run pytest with `-rs` to have every skip's reason printed.

Whether a skip is "for a required package": its reason names the package (import name, e.g. `serial`, or distribution
name, e.g. `pyserial`), and that package cannot actually be imported here (a reason that names an importable package
skipped for another cause). The required packages are read from pyproject.toml, so a new dependency is covered at once.

Separately, when ../shared is absent, a test that fails only because it opened a file under it is reported as a skip
naming the folder, so no test needs its own guard to skip cleanly.
"""

from __future__ import annotations

import functools
import importlib
import os
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DIR = REPO.parent / "shared"
INSTALL_STEP = "python3 -m venv .venv && .venv/bin/pip install torch==2.13.0 -e '.[dev]' (the README's test command)"

# distribution name -> import name, where they differ
IMPORT_NAMES = {
    "pyyaml": "yaml",
    "protobuf": "google.protobuf",
    "mcap-protobuf-support": "mcap_protobuf",
    "foxglove-schemas-protobuf": "foxglove_schemas_protobuf",
    "opencv-python-headless": "cv2",
    "rerun-sdk": "rerun",
    "pytorch-kinematics": "pytorch_kinematics",
    "pyserial": "serial",
    "dynamixel-sdk": "dynamixel_sdk",
    "paxini-sdk": "paxini_sdk",
    "pytest-timeout": "pytest_timeout",
}
# A package that also brings a command-line tool the tests run: missing tool = missing package.
EXECUTABLES = {"rerun-sdk": "rerun"}
# Extra names a skip reason may use for a package (besides its import and distribution names).
ALIASES = {"rerun-sdk": ("rerun CLI", "rerun cli"), "pyrealsense2": ("realsense",), "mediapipe": ("MediaPipe",)}


def _requirement_name(requirement: str) -> str:
    return re.split(r"[\s<>=!~;\[(]", requirement.strip(), maxsplit=1)[0].lower()


@functools.lru_cache(maxsize=1)
def required_distributions(pyproject: Path = REPO / "pyproject.toml") -> tuple[str, ...]:
    """The core dependencies and the `dev` extra of the project, as distribution names."""
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib  # type: ignore[no-redef]
    project = tomllib.loads(pyproject.read_text())["project"]
    requirements = list(project.get("dependencies", [])) + list(project.get("optional-dependencies", {}).get("dev", []))
    return tuple(dict.fromkeys(_requirement_name(r) for r in requirements))


def import_name(distribution: str) -> str:
    return IMPORT_NAMES.get(distribution, distribution.replace("-", "_"))


@functools.lru_cache(maxsize=None)
def unavailable(distribution: str) -> str | None:
    """Why the package cannot be used here, or None when it can."""
    module = import_name(distribution)
    try:
        importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001 - ImportError, or a broken native library (OSError, ...)
        return f"`import {module}` fails ({type(exc).__name__}: {exc})"
    tool = EXECUTABLES.get(distribution)
    if tool and not Path(sys.executable).with_name(tool).exists():
        return f"its `{tool}` command is not next to {sys.executable}"
    return None


def _names(distribution: str) -> tuple[str, ...]:
    return (distribution, import_name(distribution), *ALIASES.get(distribution, ()))


def missing_required_package(reason: str) -> tuple[str, str] | None:
    """(distribution, why) of a required package the skip reason names and that is unusable here."""
    for distribution in required_distributions():
        for name in _names(distribution):
            if re.search(rf"(?<![\w.-]){re.escape(name)}(?![\w-])", reason, flags=re.IGNORECASE):
                why = unavailable(distribution)
                if why is not None:
                    return distribution, why
                break
    return None


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() == "true"


def _skip_reason(report) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:
        return str(longrepr[2])
    return str(longrepr)


def ci_failure_message(reason: str) -> str | None:
    found = missing_required_package(reason)
    if found is None:
        return None
    distribution, why = found
    return (f"CI=true: skipped because the required package {distribution!r} is unusable here ({why}); it is a core "
            f"dependency or in the `dev` extra of pyproject.toml, so the install is broken. Install it: {INSTALL_STEP}"
            f". Skip reason was: {reason}")


def _fail_skip_in_ci(report) -> None:
    if not (in_ci() and report.skipped) or hasattr(report, "wasxfail"):
        return
    message = ci_failure_message(_skip_reason(report))
    if message is not None:
        report.outcome = "failed"
        report.longrepr = message


def _shared_absent_failure_to_skip(item, call, report) -> None:
    """A failure that is only an absent ../shared file becomes a skip naming the folder."""
    if not report.failed or call.excinfo is None or SHARED_DIR.is_dir():
        return
    error = call.excinfo.value
    if isinstance(error, OSError) and str(SHARED_DIR) in f"{error.filename} {error}":
        path, lineno, _ = item.reportinfo()
        report.outcome = "skipped"
        report.longrepr = (str(path), (lineno or 0) + 1,
                           f"Skipped: the shared data folder {SHARED_DIR} is absent (needs ../shared next to the "
                           f"repository): {error}")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    _shared_absent_failure_to_skip(item, call, report)
    _fail_skip_in_ci(report)


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    _fail_skip_in_ci(outcome.get_result())  # a module-level skip or importorskip


def pytest_report_header(config):
    shared = f"present at {SHARED_DIR}" if SHARED_DIR.is_dir() else f"ABSENT ({SHARED_DIR}): tests that need it skip"
    ci = ("CI=true: a skip for a missing core/dev package fails" if in_ci()
          else "CI is not 'true': skips for missing packages stay skips")
    return [f"adaptac shared data: {shared}", f"adaptac {ci}"]
