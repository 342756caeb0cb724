"""Build a rig (its devices, its calibration, its hand model) by name: sim, synthetic, replay, real."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adaptac_collect import __version__, clock
from adaptac_collect.contract import schema
from adaptac_collect.session.recorder import RigDevices

RIG_NAMES = ("sim", "synthetic", "replay", "real")


@dataclass
class Rig:
    name: str
    devices: RigDevices
    hand_side: str = "right"
    hand_model_urdf: str | None = None
    robot: dict[str, str] = field(default_factory=dict)
    calibration: dict = field(default_factory=dict)
    static_transforms: list[tuple[str, str, np.ndarray]] = field(default_factory=list)
    handle: object = None  # the object owning the devices (SimRig, ReplayRig, ...)

    def close(self) -> None:
        for device in self.devices.all():
            try:
                device.close()
            except Exception:  # noqa: BLE001
                pass
        close = getattr(self.handle, "close", None)
        if close is not None:
            close()


def camera_calibration(name: str, camera) -> dict:
    k = camera.intrinsics
    return {
        "camera": name,
        "width": k.width, "height": k.height, "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
        "distortion_model": k.distortion_model, "distortion": list(k.distortion), "depth_scale_m": k.depth_scale_m,
        "base_from_camera": np.asarray(camera.extrinsics_base_from_camera).tolist(),
    }


def _finish(rig: Rig) -> Rig:
    for name, camera in rig.devices.cameras.items():
        rig.calibration[f"camera/{name}"] = camera_calibration(name, camera)
        rig.static_transforms.append(
            (schema.FRAME_BASE, schema.camera_frame(name), np.asarray(camera.extrinsics_base_from_camera))
        )
    return rig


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
    return _finish(rig)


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
    return _finish(rig)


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
    return _finish(rig)


def build_real_rig(rig_yaml) -> Rig:
    """The real rig from a RIG.yaml (drivers are optional extras)."""
    if not rig_yaml:
        raise ValueError("--rig real needs --config RIG.yaml with a `real:` entry naming the rig file "
                         "(see examples/RIG.yaml)")
    try:
        from adaptac_collect.devices.real_config import build_real_devices
    except ModuleNotFoundError as exc:
        raise ValueError(f"the real-rig drivers are not available in this installation ({exc})") from exc
    return _finish(build_real_devices(rig_yaml))
