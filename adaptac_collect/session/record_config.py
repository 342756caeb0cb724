"""Configuration of one `adaptac-collect record` session, and building the rig + controller it names."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from adaptac_collect import config_io
from adaptac_collect.devices.replay import ReplayConfig
from adaptac_collect.devices.synthetic import SyntheticRigConfig
from adaptac_collect.errors import UsageError
from adaptac_collect.session.recorder import RecorderConfig
from adaptac_collect.sim.config import SimRigConfig

RECORD_SECTIONS = ("sim", "synthetic", "replay", "recorder")


@dataclass(frozen=True)
class RecordConfig:
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    synthetic: SyntheticRigConfig = field(default_factory=SyntheticRigConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)

    def with_hand(self, side: str) -> RecordConfig:
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, hand_side=side))

    def for_episode(self, index: int) -> RecordConfig:
        """Episode `index` of a session: the sim scene re-seeded (seed + index draws the object placement)."""
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, seed=self.sim.seed + index))


def load_record_config(path: str | None, overrides: list[str] | None) -> RecordConfig:
    """The sim/synthetic/replay/recorder sections of a YAML/TOML file, with `--set section.key=value` overrides."""
    data = config_io.load_file(path) if path else {}
    return config_io.from_dict(RecordConfig, config_io.apply_overrides(data, overrides or []))


def build_recording_rig(name: str, config: RecordConfig, replay_source: str | None = None,
                        real_rig_file: str | None = None, real_overrides: list[str] | None = None):
    """-> (Rig, Controller | None) for `adaptac-collect record --rig NAME`."""
    from adaptac_collect.session import rigs
    from adaptac_collect.session.controllers import ScriptedController

    if name == "sim":
        from adaptac_collect.sim.scripted_operator import ScriptedOperator

        rig = rigs.build_sim_rig(config.sim)
        return rig, ScriptedController(ScriptedOperator(config.sim))
    if name == "synthetic":
        return rigs.build_synthetic_rig(config.synthetic), None
    if name == "replay":
        if not replay_source:
            raise UsageError("--rig replay needs --source EPISODE (the episode to play back)")
        return rigs.build_replay_rig(replay_source, config.replay), None
    if name == "real":
        return rigs.build_real_rig(real_rig_file, real_overrides), None
    raise UsageError(f"unknown rig {name!r}: choose one of {rigs.RIG_NAMES}")
