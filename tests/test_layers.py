"""The package layering, checked on the source: every import statement of every .py file of the four packages —
top-level, inside functions (lazy), under `if TYPE_CHECKING:`, and `importlib.import_module("literal")` calls — parsed
with `ast`, never imported.

    retarget                      robot description; imports none of the others
    adaptac_collect               contract <- devices, sim <- session <- cli; may import retarget
    viewer, policy                on top; read episodes through adaptac_collect.contract.reader; never each other

Each rule is shown to fail on a fake tree in tmp_path fed to the same checker. A second test checks that the real rig's
commands load no MuJoCo.
"""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("retarget", "adaptac_collect", "viewer", "policy")

# Inside adaptac_collect: a sub-package may import only sub-packages of its rank or lower (devices and sim are
# siblings). Its top-level modules (clock, errors, config_io, __init__) are the floor every sub-package stands on.
COLLECT_RANK = {"contract": 0, "devices": 1, "sim": 1, "session": 2, "cli": 3}

# package -> packages it must not import
FORBIDDEN = {
    "retarget": {"adaptac_collect", "viewer", "policy"},
    "adaptac_collect": {"viewer", "policy"},
    "viewer": {"policy"},
    "policy": {"viewer"},
}


@dataclass(frozen=True)
class ImportEdge:
    file: str  # relative to the scanned root
    line: int
    importer: str  # dotted module name of the file
    imported: str  # dotted module name imported (resolved, absolute)

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.importer} imports {self.imported}"


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _source_files(root: Path, packages=PACKAGES) -> list[Path]:
    files = []
    for package in packages:
        base = root / package
        if not base.is_dir():
            continue
        for dirpath, dirnames, filenames in os.walk(base):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "__pycache__")))
            files += [Path(dirpath) / f for f in sorted(filenames) if f.endswith(".py")]
    return files


def _resolve_relative(importer: str, is_package: bool, module: str | None, level: int) -> str:
    base = importer.split(".") if is_package else importer.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([module] if module else []))


def collect_imports(root: Path, packages=PACKAGES) -> list[ImportEdge]:
    """Every import of the packages' modules under `root`, with file and line, as absolute dotted names. For
    `from X import Y`, the import is of `X.Y` when that is a module of the scanned tree (`from adaptac_collect import
    session` imports the session package), else of `X`."""
    files = _source_files(root, packages)
    known = {_module_name(root, f) for f in files}
    edges = []
    for path in files:
        importer = _module_name(root, path)
        is_package = path.name == "__init__.py"
        rel = path.relative_to(root).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = (_resolve_relative(importer, is_package, node.module, node.level) if node.level
                        else node.module or "")
                for alias in node.names:
                    candidate = f"{base}.{alias.name}"
                    targets.append(candidate if candidate in known else base)
            elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant) \
                    and isinstance(node.args[0].value, str):
                func = node.func
                name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
                if name in ("import_module", "__import__"):
                    targets = [node.args[0].value]
            edges += [ImportEdge(rel, node.lineno, importer, t) for t in dict.fromkeys(targets) if t]
    return edges


def _package(module: str) -> str | None:
    top = module.split(".")[0]
    return top if top in PACKAGES else None


def _collect_sub(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if parts[0] == "adaptac_collect" and len(parts) > 1 and parts[1] in COLLECT_RANK else None


def layer_violations(edges: list[ImportEdge]) -> list[str]:
    out = []
    for e in edges:
        src, dst = _package(e.importer), _package(e.imported)
        if src is None or dst is None:
            continue
        if dst in FORBIDDEN.get(src, ()):
            out.append(f"{e} ({src} must not import {dst})")
        if src == dst == "adaptac_collect":
            a, b = _collect_sub(e.importer), _collect_sub(e.imported)
            if a is not None and b is not None and COLLECT_RANK[b] > COLLECT_RANK[a]:
                out.append(f"{e} (adaptac_collect.{a} must not import adaptac_collect.{b})")
    return out


def _find_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected component with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                cycles.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return cycles


def cycle_violations(edges: list[ImportEdge]) -> list[str]:
    """Import cycles between the four packages, and between adaptac_collect's sub-packages (devices <-> sim
    included), each with the imports that close it."""
    def unit(module: str, fine: bool) -> str | None:
        package = _package(module)
        if fine and package == "adaptac_collect":
            sub = _collect_sub(module)
            return f"adaptac_collect.{sub}" if sub else None
        return None if fine else package

    out = []
    for fine in (False, True):
        graph: dict[str, set[str]] = {}
        witnesses: dict[tuple[str, str], ImportEdge] = {}
        for e in edges:
            a, b = unit(e.importer, fine), unit(e.imported, fine)
            if a and b and a != b:
                graph.setdefault(a, set()).add(b)
                witnesses.setdefault((a, b), e)
        for cycle in _find_cycles(graph):
            members = set(cycle)
            closing = [str(witnesses[(a, b)]) for (a, b) in sorted(witnesses) if a in members and b in members]
            out.append(f"import cycle between {', '.join(cycle)}: " + "; ".join(closing))
    return out


def check_layers(root: Path) -> list[str]:
    edges = collect_imports(root)
    return layer_violations(edges) + cycle_violations(edges)


# ---------------------------------------------------------------------------------------------------- the repository
# Violations known when this test was written, as (file, imported module): tolerated so that the suite stays green
# while their owners move them, and strict: an entry that no longer occurs fails the test, so it must be deleted here.
KNOWN_VIOLATIONS: set[tuple[str, str]] = set()  # (file, imported module) pairs tolerated while being fixed


def test_the_repository_keeps_its_layers():
    edges = collect_imports(REPO)
    assert len({e.file for e in edges}) > 50, "the scan found too few files: is REPO the repository root?"
    present = {(e.file, e.imported) for e in edges}
    fixed = sorted(KNOWN_VIOLATIONS - present)
    assert not fixed, f"known violations no longer present, delete them from KNOWN_VIOLATIONS: {fixed}"
    edges = [e for e in edges if (e.file, e.imported) not in KNOWN_VIOLATIONS]
    problems = layer_violations(edges) + cycle_violations(edges)
    assert not problems, "layering violations:\n" + "\n".join(problems)


def test_the_known_violations_are_still_violations():
    """Each tolerated entry is caught by the checker when not tolerated (so tolerating it is a choice, not a gap)."""
    edges = collect_imports(REPO)
    problems = check_layers(REPO)
    for file, imported in KNOWN_VIOLATIONS:
        lines = [str(e) for e in edges if (e.file, e.imported) == (file, imported)]
        assert lines and all(any(p.startswith(line) for p in problems) for line in lines), (file, imported)


def test_the_real_rig_commands_load_no_mujoco():
    code = ("import adaptac_collect.session.rigs, adaptac_collect.devices.real_config, "
            "adaptac_collect.session.record_config; import sys; assert 'mujoco' not in sys.modules, "
            "sorted(m for m in sys.modules if m.startswith(('mujoco', 'adaptac_collect.sim')))")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_mujoco_probe_can_fail():
    """The same probe reports MuJoCo for a module that does load it (so the test above can fail)."""
    code = "import adaptac_collect.sim.rig; import sys; assert 'mujoco' not in sys.modules"
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "AssertionError" in result.stderr


# --------------------------------------------------------------------------------------- each rule fails on a fake tree
def _tree(root: Path, files: dict[str, str]) -> Path:
    for package in PACKAGES:
        for sub in ([""] + [f"/{s}" for s in COLLECT_RANK] if package == "adaptac_collect" else [""]):
            folder = root / f"{package}{sub}"
            folder.mkdir(parents=True, exist_ok=True)
            (folder / "__init__.py").touch()
    for rel, text in files.items():
        (root / rel).write_text(textwrap.dedent(text))
    return root


def test_a_clean_fake_tree_passes(tmp_path):
    root = _tree(tmp_path, {
        "retarget/camera.py": "import numpy\n",
        "adaptac_collect/contract/reader.py": "from retarget import camera\nfrom adaptac_collect.errors import X\n",
        "adaptac_collect/devices/base.py": "from adaptac_collect.contract import reader\nfrom ..contract import x\n",
        "adaptac_collect/sim/rig.py": "import adaptac_collect.devices.base\n",
        "adaptac_collect/session/recorder.py": "from adaptac_collect.sim import rig\n",
        "adaptac_collect/cli/main.py": "def f():\n    from adaptac_collect.session import recorder\n",
        "viewer/app.py": "from adaptac_collect.contract.reader import Episode\n",
        "policy/train.py": "from adaptac_collect.contract import reader\nimport retarget.camera\n",
    })
    assert check_layers(root) == []


@pytest.mark.parametrize(("rel", "text", "expected"), [
    # retarget imports nothing of the others: top-level, lazy, relative-free `from pkg import sub`, importlib
    ("retarget/trackers.py", "from adaptac_collect.clock import now_ns\n",
     "retarget/trackers.py:1: retarget.trackers imports adaptac_collect.clock "
     "(retarget must not import adaptac_collect)"),
    ("retarget/lazy.py", "import os\n\ndef f():\n    import viewer.index\n",
     "retarget/lazy.py:4: retarget.lazy imports viewer.index (retarget must not import viewer)"),
    ("retarget/dyn.py", "import importlib\nM = importlib.import_module('policy.data')\n",
     "retarget/dyn.py:2: retarget.dyn imports policy.data (retarget must not import policy)"),
    # viewer and policy never import each other
    ("viewer/app.py", "class A:\n    def m(self):\n        from policy.data import dataset\n",
     "viewer/app.py:3: viewer.app imports policy.data (viewer must not import policy)"),
    ("policy/dataset.py", "from viewer.index import curated_episodes\n",
     "policy/dataset.py:1: policy.dataset imports viewer.index (policy must not import viewer)"),
    # adaptac_collect imports neither viewer nor policy
    ("adaptac_collect/cli/main.py", "def register():\n    import policy.cli\n",
     "adaptac_collect/cli/main.py:2: adaptac_collect.cli.main imports policy.cli "
     "(adaptac_collect must not import policy)"),
    ("adaptac_collect/session/runner.py", "from viewer import app\n",
     "adaptac_collect/session/runner.py:1: adaptac_collect.session.runner imports viewer "
     "(adaptac_collect must not import viewer)"),
    # inside adaptac_collect: contract < devices, sim < session < cli (absolute, relative, from-package forms)
    ("adaptac_collect/contract/codec.py", "from adaptac_collect.devices.base import X\n",
     "adaptac_collect/contract/codec.py:1: adaptac_collect.contract.codec imports adaptac_collect.devices.base "
     "(adaptac_collect.contract must not import adaptac_collect.devices)"),
    ("adaptac_collect/contract/writer.py", "from ..sim import rig\n",
     "adaptac_collect/contract/writer.py:1: adaptac_collect.contract.writer imports adaptac_collect.sim "
     "(adaptac_collect.contract must not import adaptac_collect.sim)"),
    ("adaptac_collect/contract/__init__.py", "from adaptac_collect import session\n",
     "adaptac_collect/contract/__init__.py:1: adaptac_collect.contract imports adaptac_collect.session "
     "(adaptac_collect.contract must not import adaptac_collect.session)"),
    ("adaptac_collect/contract/reader.py", "def f():\n    import adaptac_collect.cli.main\n",
     "adaptac_collect/contract/reader.py:2: adaptac_collect.contract.reader imports adaptac_collect.cli.main "
     "(adaptac_collect.contract must not import adaptac_collect.cli)"),
    ("adaptac_collect/devices/rig.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
     "    from adaptac_collect.session.recorder import Recorder\n",
     "adaptac_collect/devices/rig.py:3: adaptac_collect.devices.rig imports adaptac_collect.session.recorder "
     "(adaptac_collect.devices must not import adaptac_collect.session)"),
    ("adaptac_collect/devices/x.py", "from .. import cli\n",
     "adaptac_collect/devices/x.py:1: adaptac_collect.devices.x imports adaptac_collect.cli "
     "(adaptac_collect.devices must not import adaptac_collect.cli)"),
    ("adaptac_collect/sim/rig.py", "def f():\n    from adaptac_collect.session import rigs\n",
     "adaptac_collect/sim/rig.py:2: adaptac_collect.sim.rig imports adaptac_collect.session "
     "(adaptac_collect.sim must not import adaptac_collect.session)"),
    ("adaptac_collect/sim/y.py", "import adaptac_collect.cli.common as c\n",
     "adaptac_collect/sim/y.py:1: adaptac_collect.sim.y imports adaptac_collect.cli.common "
     "(adaptac_collect.sim must not import adaptac_collect.cli)"),
    ("adaptac_collect/session/teleop.py", "def f():\n    from ..cli.common import fail\n",
     "adaptac_collect/session/teleop.py:2: adaptac_collect.session.teleop imports adaptac_collect.cli.common "
     "(adaptac_collect.session must not import adaptac_collect.cli)"),
])
def test_each_rule_fails_on_a_fake_module(tmp_path, rel, text, expected):
    root = _tree(tmp_path, {rel: text})
    assert expected in check_layers(root)


def test_an_import_cycle_between_packages_fails(tmp_path):
    # Both edges are also forbidden; the cycle report names the imports that close it.
    root = _tree(tmp_path, {"viewer/a.py": "import policy.b\n", "policy/b.py": "def f():\n    import viewer.a\n"})
    cycles = cycle_violations(collect_imports(root))
    assert cycles == ["import cycle between policy, viewer: policy/b.py:2: policy.b imports viewer.a; "
                      "viewer/a.py:1: viewer.a imports policy.b"]


def test_an_import_cycle_between_collect_sub_packages_fails(tmp_path):
    # devices and sim may import each other one way (same rank), not both ways.
    root = _tree(tmp_path, {"adaptac_collect/devices/d.py": "from adaptac_collect.sim import s\n",
                            "adaptac_collect/sim/s.py": "def f():\n    from adaptac_collect.devices import d\n"})
    assert layer_violations(collect_imports(root)) == []
    assert check_layers(root) == [
        "import cycle between adaptac_collect.devices, adaptac_collect.sim: adaptac_collect/devices/d.py:1: "
        "adaptac_collect.devices.d imports adaptac_collect.sim.s; adaptac_collect/sim/s.py:2: "
        "adaptac_collect.sim.s imports adaptac_collect.devices.d"]


# ---------------------------------------------------------------------------------- what the layering moved, at runtime
def test_importing_all_of_retarget_loads_nothing_of_the_packages_above():
    modules = sorted(_module_name(REPO, f) for f in _source_files(REPO, ("retarget",)))
    code = ("import importlib, sys\n"
            f"for name in {modules!r}:\n"
            "    importlib.import_module(name)\n"
            "above = sorted(m for m in sys.modules if m.split('.')[0] in ('adaptac_collect', 'viewer', 'policy'))\n"
            "assert not above, above\n")
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr


def test_the_devices_layer_re_exports_the_moved_types():
    from adaptac_collect.devices import base
    from retarget.camera import CameraIntrinsics
    from retarget.trackers.types import OperatorHandFrame

    assert base.CameraIntrinsics is CameraIntrinsics and base.OperatorHandFrame is OperatorHandFrame


def test_trackers_stamp_with_the_clock_they_are_given():
    import time

    import numpy as np

    from retarget.config import TrackerConfig
    from retarget.trackers import DEFAULT_CLOCK_NS
    from retarget.trackers.base import nan_frame, tracked_frame

    assert DEFAULT_CLOCK_NS is time.time_ns
    assert nan_frame(7, clock_ns=lambda: 42).host_time_ns == 42
    before = time.time_ns()
    frame = nan_frame(7)
    assert frame.device_time_ns == 7 and before <= frame.host_time_ns <= time.time_ns()
    image = np.zeros((48, 64, 3), np.uint8)
    nan_points = np.full((21, 3), np.nan)  # untracked input still goes through the given clock
    out = tracked_frame(nan_points, np.zeros((21, 2)), "right", 0.9, 7, image, TrackerConfig(), None, None,
                        clock_ns=lambda: 43)
    assert not out.tracked and out.host_time_ns == 43


def test_the_collection_package_hands_its_process_clock_to_trackers_and_video(monkeypatch):
    from adaptac_collect import clock
    from adaptac_collect.cli import retarget as cli_retarget
    import retarget.trackers as trackers

    seen = {}
    monkeypatch.setattr(trackers, "make_tracker", lambda config, clock_ns=None: seen.setdefault("tracker", clock_ns))
    monkeypatch.setattr(trackers, "VideoSource", lambda source, clock_ns=None: seen.setdefault("video", clock_ns))

    class Config:
        tracker = None

    cli_retarget._make_tracker(Config())
    cli_retarget._open_video("clip.mp4")
    assert seen == {"tracker": clock.now_ns, "video": clock.now_ns}
