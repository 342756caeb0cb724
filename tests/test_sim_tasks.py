"""The sim rig's tasks on real MuJoCo: each paper task's scripted expert succeeds and doing nothing / an open hand
fails, the placement comes from the seed inside the 35 x 35 cm workspace, bad task names and object configs are
named, the L515 depth noise behaves like the camera's, and `record --task` writes episodes that `index` labels from
their task check."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from adaptac_collect.config_io import ConfigError
from adaptac_collect.contract.reader import Episode
from adaptac_collect.session.record_config import load_record_config
from adaptac_collect.sim import SimRig, SimRigConfig
from adaptac_collect.sim.config import DepthNoiseConfig, ObjectSpec
from adaptac_collect.sim.depth_noise import apply_depth_noise
from adaptac_collect.sim.tasks import PAPER_TASKS, TaskConfig, TaskError, make_task
from adaptac_collect.sim.tasks.base import _stable_hash
from adaptac_collect.sim.tasks.rollout import TICK_S, drive, scripted_rollout



def rollout(name: str, seed: int, mode: str = "expert", max_steps: int = 300):
    outcome, monitor, _ = scripted_rollout(TaskConfig(name=name, max_steps=max_steps), seed, mode)
    return outcome, monitor


@pytest.mark.parametrize("name", (*PAPER_TASKS, "pick_cube"))
def test_the_expert_succeeds_and_doing_nothing_or_an_open_hand_fails(name):
    outcome, monitor = rollout(name, seed=7)
    assert outcome.success and outcome.task == name, outcome
    assert 10 < outcome.steps < 300 and outcome.detail.startswith("success")
    assert [s for s, _ in monitor.stages] == ["reach", "contact", "manipulate"]
    assert [ns for _, ns in monitor.stages] == sorted(ns for _, ns in monitor.stages)
    idle, idle_monitor = rollout(name, seed=7, mode="nothing", max_steps=60)
    assert not idle.success and idle.steps == 60 and idle.detail.startswith("failure")
    assert [s for s, _ in idle_monitor.stages] == ["reach"]  # never touched
    open_hand, _ = rollout(name, seed=7, mode="open_hand", max_steps=100)
    assert not open_hand.success, open_hand


def test_placement_comes_from_the_seed_inside_the_workspace():
    task = make_task("reorient")
    centres, yaws = [], []
    for seed in range(12):
        config = task.rig_config(SimRigConfig(camera_enabled=False), seed)
        (cup,) = config.objects
        assert config == task.rig_config(SimRigConfig(camera_enabled=False), seed)  # deterministic
        assert task.in_workspace(cup.position) and config.depth_noise.enabled
        assert 30 <= abs(np.degrees(cup.yaw_rad)) <= 90  # target 0 +- U(30, 90)
        centres.append(cup.position[:2])
        yaws.append(cup.yaw_rad)
    spread = np.ptp(np.array(centres), axis=0)
    assert np.all(spread > 0.1) and np.all(spread <= 0.35)  # the 35 cm square, well covered
    box = make_task("open_box").rig_config(SimRigConfig(), 3).hinged_boxes[0]
    assert make_task("open_box").in_workspace(box.position)
    assert not make_task(TaskConfig(name="flip", depth_noise=False)).rig_config(SimRigConfig(), 0).depth_noise.enabled


def test_bad_task_names_and_object_configs_are_named():
    with pytest.raises(TaskError, match="unknown sim task 'open_door': choose one of pick_cube, open_box"):
        make_task("open_door")
    with pytest.raises(ConfigError, match=r"task.object: object 'mug': a cylinder needs 2 positive half-size"):
        load_record_config(None, ["task.object={name: mug, shape: cylinder, size: [0.03], position: [0.5, 0, 0]}"])
    with pytest.raises(ConfigError, match=r"shape must be one of \('box', 'cylinder', 'sphere'\), got 'cone'"):
        load_record_config(None, ["task.object={name: x, shape: cone, size: [0.1], position: [0.5, 0, 0]}"])
    with pytest.raises(ValueError, match="rgba needs 4 values in"):
        ObjectSpec("sponge", "box", (0.05, 0.03, 0.01), (0.5, 0, 0.01), rgba=(1.0, 0.5, 0.0))
    with pytest.raises(ValueError, match="friction must be positive"):
        ObjectSpec("sponge", "box", (0.05, 0.03, 0.01), (0.5, 0, 0.01), friction=0.0)
    with pytest.raises(ConfigError, match="task.box: hinged box 'box': open_stop_rad must lie past the vertical"):
        load_record_config(None, ["task.box={open_stop_rad: 1.2}"])
    with pytest.raises(TaskError, match=r"expert_fumble_probability must be in \[0, 1\], got 1.5"):
        TaskConfig(name="flip", expert_fumble_probability=1.5)
    big = ObjectSpec("slab", "box", (0.3, 0.3, 0.01), (0.5, 0, 0.01))
    with pytest.raises(TaskError, match="does not fit the 35 cm workspace"):
        make_task(TaskConfig(name="flip", object=big)).rig_config(SimRigConfig(), 0)


def test_an_unseen_object_by_config_is_used_and_judged():
    eraser = ObjectSpec("eraser", "box", (0.06, 0.025, 0.012), (0.5, 0, 0.012), mass=0.04, rgba=(0.2, 0.3, 0.8, 1),
                        friction=1.0)
    task = make_task(TaskConfig(name="flip", object=eraser))
    config = task.rig_config(SimRigConfig(camera_enabled=False), 2)
    assert [o.name for o in config.objects] == ["eraser"] and config.objects[0].mass == 0.04
    with SimRig(config) as rig:
        assert task.goal(rig, task.object_state(rig)) == (False, "sponge turned 0 deg from flat (goal 90 +- 15)")


def test_l515_depth_noise_grows_with_depth_drops_dark_and_shiny_pixels_and_is_repeatable():
    config = DepthNoiseConfig(enabled=True, edge_hole_probability=1.0, dark_hole_probability=1.0,
                              shiny_hole_probability=1.0)
    depth = np.full((64, 128), 500, np.uint16)
    depth[:, 64:] = 2000  # a near and a far half: an edge between them
    colour = np.full((64, 128, 3), 128, np.uint8)
    colour[:8, :8] = 10  # dark
    colour[-8:, :8] = 255  # specular
    noisy = apply_depth_noise(depth, colour, config, seed=3, frame_index=5)
    assert np.array_equal(noisy, apply_depth_noise(depth, colour, config, seed=3, frame_index=5))
    assert not np.array_equal(noisy, apply_depth_noise(depth, colour, config, seed=3, frame_index=6))
    assert np.all(noisy[:8, :8] == 0) and np.all(noisy[-8:, :8] == 0)
    assert np.all(noisy[:, 63:65] == 0)  # both sides of the depth edge
    near = noisy[10:-10, 4:60].astype(float) - 500
    far = noisy[10:-10, 68:124].astype(float) - 2000
    assert 0.8 * (1.0 + 2.5 * 0.25) < near.std() < 1.2 * (1.0 + 2.5 * 0.25)
    assert 0.9 * (1.0 + 2.5 * 4.0) < far.std() < 1.1 * (1.0 + 2.5 * 4.0)
    assert np.array_equal(apply_depth_noise(depth, colour, DepthNoiseConfig(), 3, 5), depth)  # off: untouched


def _cli(*args) -> subprocess.CompletedProcess:
    result = subprocess.run([sys.executable, "-m", "adaptac_collect.cli", *args], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, f"{args}: {result.stdout[-1500:]}\n{result.stderr[-1500:]}"
    return result


SMALL = ("--set", "sim.image_width=96", "--set", "sim.image_height=72", "--set", "sim.camera_hz=10", "--quiet")


@pytest.mark.slow
def test_recorded_expert_episodes_are_labelled_by_index_from_their_task_check(tmp_path):
    # a demonstration whose first attempt fumbles (the expert recovers): the end record says so
    _cli("record", "--rig", "sim", "--task", "reorient", "--out", str(tmp_path),
         "--set", "task.expert_fumble_probability=1", *SMALL)
    # a step limit the expert cannot make: a failure, judged and ended by the check
    _cli("record", "--rig", "sim", "--task", "reorient", "--out", str(tmp_path), "--set", "task.max_steps=5",
         "--set", "sim.seed=1", *SMALL)
    outcomes = {}
    for path in sorted((tmp_path / "reorient").glob("*.mcap")):
        with Episode(path) as episode:
            outcome = json.loads(episode.end_record["task_outcome"])
            stages = json.loads(episode.end_record["task_stages"])
            assert set(outcome) == {"task", "success", "detail", "steps"} and outcome["task"] == "reorient"
            assert stages[0][0] == "reach" and stages[0][1] >= episode.info.start_time_ns
            if not outcome["success"]:
                assert outcome["steps"] == 5 and episode.duration_s < 1.5  # the check ended the episode
                assert episode.end_record["expert_fumbled"] == "false"
            else:
                assert episode.end_record["expert_fumbled"] == "true"
                assert int(episode.end_record["expert_attempts"]) >= 2
            outcomes[path.relative_to(tmp_path).as_posix()] = outcome["success"]
    assert sorted(outcomes.values()) == [False, True]
    _cli("index", str(tmp_path))
    listing = _cli("ls", str(tmp_path)).stdout
    for rel, success in outcomes.items():
        line = next(row for row in listing.splitlines() if row.startswith(rel))
        assert ("success" if success else "failure") in line.split()
    # a person's label wins over the check's
    failed = next(rel for rel, success in outcomes.items() if not success)
    _cli("label", str(tmp_path / failed), "--discard")
    _cli("index", str(tmp_path), "--rebuild")
    assert "discard" in next(row for row in _cli("ls", str(tmp_path)).stdout.splitlines() if row.startswith(failed))


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_a_fumbled_first_attempt_is_seen_and_recovered(name):
    fumbled, _, fumbled_attempts = scripted_rollout(TaskConfig(name=name, expert_fumble_probability=1.0), seed=7)
    plain, _, plain_attempts = scripted_rollout(TaskConfig(name=name), seed=7)
    assert fumbled.success and plain.success, (fumbled, plain)
    assert plain_attempts == 1 and fumbled_attempts >= 2  # the script's check saw the miss and went round again
    assert fumbled.steps > plain.steps


def test_the_fumble_draw_leaves_every_other_choice_of_a_demonstration_alone():
    """The fumble is drawn from a stream of its own: the stream behind speeds, offsets and postures is where it was
    before fumbles existed (only the pace drawn at construction), so demonstrations recorded with the default 0 are
    the paper tables' ones. And reorient fumbles only its turn: until then both demonstrations' targets agree."""
    targets = []
    for probability in (0.0, 1.0):
        task = make_task(TaskConfig(name="reorient", expert_fumble_probability=probability))
        rig = SimRig(task.rig_config(SimRigConfig(camera_enabled=False), 3))
        try:
            expert = task.expert(rig, 3)
            main_stream = np.random.default_rng([_stable_hash("reorient") + 1, 3])
            main_stream.uniform(0.8, 1.25)  # the pace, the one draw an expert makes before its script runs
            assert expert.rng.bit_generator.state == main_stream.bit_generator.state
            targets.append([np.concatenate(expert.act(t)) for t in np.arange(0.0, 3.0, TICK_S)
                            if expert.stage_name != "turn"])
            assert expert.fumble_first_grasp == bool(probability)
        finally:
            rig.close()
    assert len(targets[0]) > 20
    np.testing.assert_array_equal(np.array(targets[0][:20]), np.array(targets[1][:20]))


def test_a_goal_counts_only_once_the_hand_has_let_go():
    """Open Box: the lid passes the open angle while the expert still carries it; with a hold shorter than the carry
    the check must still wait for the release."""
    task = make_task(TaskConfig(name="open_box", hold_s=0.2))
    with SimRig(task.rig_config(SimRigConfig(camera_enabled=False), 7)) as rig:
        rig.use_lockstep()
        monitor, expert = task.monitor(rig), task.expert(rig, 7)
        held_open = []

        def count_held_open():
            held_open.append(task.goal(rig, monitor.start_state)[0] and rig.hand_touches("box"))

        t = drive(rig, expert, monitor, 0.0, lambda: expert.stage_name == "back_off", on_tick=count_held_open)
        assert sum(held_open) * TICK_S > 0.2 and not monitor.succeeded  # open long enough, but in the hand
        drive(rig, expert, monitor, t, lambda: monitor.done)
        assert monitor.succeeded and not rig.hand_touches("box")


def test_the_flip_expert_lifts_one_side_and_tips_it_over_with_the_index_finger():
    """The paper's Flip: lift one side of the sponge and flip it with the index finger, not carry it through the air.
    Whenever the sponge is tilted 5-45 degrees its lowest corner is on the table (it hinges on its far edge); past
    the balance point (67 degrees) only the index finger touches it, and it does."""
    import mujoco

    from adaptac_collect.sim.tasks.base import quat_rotate
    from adaptac_collect.sim.tasks.flip import tilt_deg

    task = make_task(TaskConfig(name="flip"))
    with SimRig(task.rig_config(SimRigConfig(camera_enabled=False), 7)) as rig:
        rig.use_lockstep()
        monitor, expert = task.monitor(rig), task.expert(rig, 7)
        half = np.asarray(rig.config.objects[0].size)
        corners = half * np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
        sponge = mujoco.mj_name2id(rig.model, mujoco.mjtObj.mjOBJ_BODY, "sponge")
        lifting = []  # lowest corner height (m) while the sponge is part-way up
        pushing = []  # the hand bodies touching it past balance, on the way up

        def touching() -> set[str]:
            bodies = set()
            for contact in rig.data.contact[:rig.data.ncon]:
                pair = {int(rig.model.geom_bodyid[contact.geom1]), int(rig.model.geom_bodyid[contact.geom2])}
                if sponge in pair:
                    other = (pair - {sponge}).pop() if len(pair) > 1 else sponge
                    bodies.add(mujoco.mj_id2name(rig.model, mujoco.mjtObj.mjOBJ_BODY, other))
            return {name for name in bodies if name and name.startswith("hand_")}

        def watch():
            pose = rig.object_pose("sponge")
            tilt = tilt_deg(pose[3:])
            if 5.0 < tilt < 45.0:
                lifting.append(min(float(pose[2] + quat_rotate(pose[3:], c)[2]) for c in corners))
            if 70.0 < tilt < 88.0 and expert.stage_name == "tip_over":
                pushing.append(touching())

        drive(rig, expert, monitor, 0.0, lambda: monitor.done, on_tick=watch)
    assert monitor.outcome().success
    assert len(lifting) >= 3  # seen on its way up
    assert max(abs(lowest) for lowest in lifting) < 0.004, lifting  # hinged on the table, not carried
    assert pushing and all(bodies <= {"hand_fingertip", "hand_dip"} for bodies in pushing), pushing  # the index
    assert any("hand_fingertip" in bodies for bodies in pushing), pushing
