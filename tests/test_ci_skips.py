"""The CI skip hook (tests/ci_skips.py) on a real pytest run of a tiny test folder: with CI=true a skip for a missing
core/dev package fails naming the package and the install step; optional packages and absent ../shared stay skips."""

from __future__ import annotations

import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import ci_skips

TESTS_DIR = Path(__file__).resolve().parent
CI_FLAGS = ("-rs", "--continue-on-collection-errors")  # what .ci/run passes to pytest

CONFTEST = """
import ci_skips
from ci_skips import pytest_make_collect_report, pytest_report_header, pytest_runtest_makereport  # noqa: F401

ci_skips.SHARED_DIR = ci_skips.Path({shared!r})  # a ../shared that is absent
"""

TESTS = """
import pytest


def test_required_package_missing():
    pytest.importorskip("dynamixel_sdk", reason="dynamixel-sdk not installed (pip install 'adaptac[leap]')")


def test_required_package_missing_default_reason():
    pytest.importorskip("dynamixel_sdk")


def test_optional_package_missing():
    pytest.importorskip("spconv", reason="spconv is not installed (optional backend)")


def test_optional_gpu():
    pytest.skip("needs a CUDA GPU")


def test_required_package_present_skipped_for_another_reason():
    pytest.skip("numpy works, but this machine lacks CAP_SYS_NICE")


def test_shared_skip():
    pytest.skip("shared keypoint sequence is absent (needs ../shared next to the repo)")


def test_shared_file_opened_without_a_guard():
    open({shared_file!r}).read()


def test_a_real_failure():
    open({other_file!r}).read()


def test_passes():
    pass
"""

MODULE_LEVEL = """
import pytest

serial = pytest.importorskip("serial", reason="pyserial is needed for the serial probes")


def test_never_collected():
    pass
"""


def run_folder(tmp_path: Path, ci: str | None) -> tuple[int, dict[str, tuple[str, str]], str]:
    folder = tmp_path / f"run_{ci}"
    stubs = folder / "stubs"
    for package in ("dynamixel_sdk", "serial"):  # installed here: made unimportable for this run
        (stubs / package).mkdir(parents=True)
        (stubs / package / "__init__.py").write_text(
            f"raise ModuleNotFoundError(\"No module named {package!r} (a stub)\", name={package!r})\n")
    project = folder / "project"
    project.mkdir()
    shared = folder / "shared"  # never created
    (project / "conftest.py").write_text(CONFTEST.format(shared=str(shared)))
    (project / "test_tiny.py").write_text(TESTS.format(shared_file=str(shared / "data" / "x.pkl"),
                                                       other_file=str(folder / "not_shared.txt")))
    (project / "test_module_skip.py").write_text(MODULE_LEVEL)
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    if ci is not None:
        env["CI"] = ci
    env["PYTHONPATH"] = os.pathsep.join([str(stubs), str(TESTS_DIR)])
    junit = folder / "junit.xml"
    result = subprocess.run([sys.executable, "-m", "pytest", *CI_FLAGS, "-p", "no:cacheprovider",
                             f"--junitxml={junit}", str(project)], cwd=project, env=env, capture_output=True, text=True, timeout=120)
    outcomes = {}
    for case in ET.parse(junit).getroot().iter("testcase"):
        name = case.get("name") or case.get("classname")
        kids = [child for child in case if child.tag in ("failure", "error", "skipped")]
        outcomes[name] = (kids[0].tag, kids[0].get("message", "") + (kids[0].text or "")) if kids else ("passed", "")
    return result.returncode, outcomes, result.stdout + result.stderr


def test_in_ci_a_missing_dev_package_fails_and_optional_skips_stay(tmp_path):
    code, outcomes, output = run_folder(tmp_path, "true")
    assert code == 1, output
    for name in ("test_required_package_missing", "test_required_package_missing_default_reason"):
        kind, message = outcomes[name]
        assert kind == "failure", (name, outcomes[name])
        assert "'dynamixel-sdk'" in message and "pip install" in message and "'.[dev]'" in message
    assert outcomes["test_optional_package_missing"][0] == "skipped"
    assert outcomes["test_optional_gpu"][0] == "skipped"
    assert outcomes["test_required_package_present_skipped_for_another_reason"][0] == "skipped"
    assert outcomes["test_shared_skip"][0] == "skipped"
    kind, message = outcomes["test_shared_file_opened_without_a_guard"]
    assert kind == "skipped" and "shared data folder" in message and "is absent" in message
    assert outcomes["test_a_real_failure"][0] == "failure"  # a missing file elsewhere is still a failure
    assert outcomes["test_passes"][0] == "passed"
    # the module-level skip for pyserial is a collection error naming the package
    module = [v for k, v in outcomes.items() if "test_module_skip" in k]
    assert module and module[0][0] == "error" and "'pyserial'" in module[0][1], outcomes
    assert "SKIPPED" in output and "needs a CUDA GPU" in output  # -rs prints each skip's reason


def test_outside_ci_the_same_skips_stay_skips(tmp_path):
    code, outcomes, output = run_folder(tmp_path, None)
    assert code == 1, output  # only test_a_real_failure fails
    failed = sorted(k for k, (kind, _) in outcomes.items() if kind in ("failure", "error"))
    assert failed == ["test_a_real_failure"], outcomes
    assert outcomes["test_required_package_missing"][0] == "skipped"
    assert outcomes["test_shared_file_opened_without_a_guard"][0] == "skipped"


def test_the_required_packages_come_from_pyproject():
    required = ci_skips.required_distributions()
    for name in ("mujoco", "mediapipe", "rerun-sdk", "pytorch-kinematics", "pyserial", "dynamixel-sdk",
                 "pyrealsense2", "paxini-sdk", "hypothesis"):
        assert name in required
    for optional in ("flexivrdk", "dex-retargeting", "spconv"):
        assert optional not in required
    assert ci_skips.import_name("pyserial") == "serial" and ci_skips.import_name("paxini-sdk") == "paxini_sdk"
