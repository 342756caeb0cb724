"""Build a rig (its devices, its calibration, its hand model) by name: sim, synthetic, replay, real."""

from __future__ import annotations

import uuid
from pathlib import Path

from adaptac_collect import __version__, clock
from adaptac_collect.contract import schema
from adaptac_collect.errors import UsageError
from adaptac_collect.devices.rig import Rig, RigDevices, camera_calibration, finish_rig

__all__ = ["RIG_NAMES", "Rig", "RigDevices", "camera_calibration", "episode_path_for", "new_episode_info"]

RIG_NAMES = ("sim", "synthetic", "replay", "real")


def build_sim_rig(config=None) -> Rig:
    from retarget.hand_model import LeapHandModel

    from adaptac_collect.sim import SimRig, SimRigConfig

    config = config or SimRigConfig()
    sim = SimRig(config)
    model = LeapHandModel(config.hand_side)
    rig = Rig(
        name="sim",
        devices=RigDevices(cameras={sim.camera.name: sim.camera}, tactile=sim.tactile, hand=sim.hand, arm=sim.arm),
        hand_side=config.hand_side,
        hand_model_urdf=model.urdf_xml(),
        robot={"hand": f"leap_hand_{config.hand_side}", "hand_model_sha256": model.model_hash(),
               "arm": "sim 6-DoF end effector (stands in for Flexiv Rizon 4)"},
        handle=sim,
    )
    return finish_rig(rig)


def build_synthetic_rig(config=None) -> Rig:
    from adaptac_collect.devices import synthetic

    config = config or synthetic.SyntheticRigConfig()
    rig = Rig(
        name="synthetic",
        devices=RigDevices(
            cameras={"main": synthetic.SyntheticCamera(config)},
            tactile=synthetic.SyntheticTactile(config),
            hand=synthetic.SyntheticHand(config),
            arm=synthetic.SyntheticArm(config),
        ),
        robot={"hand": "synthetic", "arm": "synthetic"},
    )
    return finish_rig(rig)


def new_episode_info(task: str, operator: str, rig: Rig) -> schema.EpisodeInfo:
    return schema.EpisodeInfo(
        episode_id=str(uuid.uuid4()),
        task=task,
        operator=operator,
        rig=rig.name,
        hand_side=rig.hand_side,
        start_time_ns=clock.now_ns(),
        software_version=__version__,
    )


def episode_path_for(out_dir: str | Path, task: str, info: schema.EpisodeInfo) -> Path:
    """`<out>/<task>/<task>_<UTC time>_<id8>.mcap`: unique, sortable, never an existing file."""
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(info.start_time_ns / 1e9, tz=dt.timezone.utc).strftime("%Y%m%dT%H%M%S")
    safe_task = "".join(c if c.isalnum() or c in "-_" else "_" for c in task) or "task"
    return Path(out_dir) / safe_task / f"{safe_task}_{stamp}_{info.episode_id[:8]}.mcap"


def build_replay_rig(episode_path, config=None) -> Rig:
    from adaptac_collect.devices.replay import ReplayConfig, ReplayRig

    replay = ReplayRig(episode_path, config or ReplayConfig())
    info = replay.episode.info
    rig = Rig(
        name="replay",
        devices=RigDevices(cameras=dict(replay.cameras), tactile=replay.tactile, hand=replay.hand, arm=replay.arm,
                           operator=replay.operator),
        hand_side=info.hand_side,
        hand_model_urdf=replay.episode.hand_model_urdf,
        robot={**replay.episode.metadata.get(schema.METADATA_ROBOT, {}), "replayed_from": str(episode_path)},
        handle=replay,
    )
    return finish_rig(rig)


def build_real_rig(rig_yaml, overrides: list[str] | None = None) -> Rig:
    """The real rig from a RIG.yaml (drivers are optional extras), with `--set key=value` overrides of its keys."""
    if not rig_yaml:
        raise UsageError("--rig real needs --config RIG.yaml, the rig file (see examples/RIG.yaml)")
    try:
        from adaptac_collect.devices.real_config import build_real_devices
    except ModuleNotFoundError as exc:
        raise UsageError(f"the real-rig drivers are not available in this installation ({exc})") from exc
    return finish_rig(build_real_devices(rig_yaml, overrides))
