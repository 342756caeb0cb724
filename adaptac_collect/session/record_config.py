"""Configuration of one `adaptac-collect record` run, and building the rig + controller it names."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from adaptac_collect.devices.replay import ReplayConfig
from adaptac_collect.devices.synthetic import SyntheticRigConfig
from adaptac_collect.session.recorder import RecorderConfig
from adaptac_collect.sim import SimRigConfig


@dataclass(frozen=True)
class RecordConfig:
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    synthetic: SyntheticRigConfig = field(default_factory=SyntheticRigConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    real: str | None = None  # path of a RIG.yaml for the real rig

    def with_hand(self, side: str) -> RecordConfig:
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, hand_side=side))


def build_recording_rig(name: str, config: RecordConfig, replay_source: str | None = None):
    """-> (Rig, Controller | None) for `adaptac-collect record --rig NAME`."""
    from adaptac_collect.session import rigs
    from adaptac_collect.session.controllers import ScriptedController

    if name == "sim":
        from adaptac_collect.sim import ScriptedOperator

        rig = rigs.build_sim_rig(config.sim)
        return rig, ScriptedController(ScriptedOperator(config.sim))
    if name == "synthetic":
        return rigs.build_synthetic_rig(config.synthetic), None
    if name == "replay":
        if not replay_source:
            raise ValueError("--rig replay needs --source EPISODE (the episode to play back)")
        return rigs.build_replay_rig(replay_source, config.replay), None
    if name == "real":
        return rigs.build_real_rig(config.real), None
    raise ValueError(f"unknown rig {name!r}: choose one of {rigs.RIG_NAMES}")
