"""The real-rig config: examples/RIG.yaml loads and documents every field; bad values get clear errors."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from adaptac_collect.config_io import ConfigError
from adaptac_collect.devices.real_config import RigConfig, load_rig_config

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "RIG.yaml"


def test_example_loads_and_mentions_every_field():
    rig = load_rig_config(EXAMPLE)
    assert rig.name == "lab-rig-1" and [c.name for c in rig.cameras] == ["front", "wrist"]
    assert rig.cameras[0].serial == "123622270136" and rig.tactile.gen1.ports[1].finger_group_ee == "middle"
    assert rig.hand.side == "right" and rig.arm.robot_sn == "Rizon4-123456"
    data = yaml.safe_load(EXAMPLE.read_text())
    sections = {
        "": (RigConfig, data),
        "cameras[0]": (type(rig.cameras[0]), data["cameras"][0]),
        "tactile": (type(rig.tactile), data["tactile"]),
        "tactile.gen1": (type(rig.tactile.gen1), data["tactile"]["gen1"]),
        "tactile.gen1.ports[0]": (type(rig.tactile.gen1.ports[0]), data["tactile"]["gen1"]["ports"][0]),
        "tactile.gen3": (type(rig.tactile.gen3), data["tactile"]["gen3"]),
        "hand": (type(rig.hand), data["hand"]),
        "arm": (type(rig.arm), data["arm"]),
        "safety": (type(rig.safety), data["safety"]),
    }
    for where, (cls, mapping) in sections.items():
        missing = [f.name for f in dataclasses.fields(cls) if f.name not in mapping]
        assert not missing, f"examples/RIG.yaml {where or 'top level'} does not show {missing}"


def test_defaults_and_overrides():
    rig = load_rig_config(None)
    assert rig.hand is None and rig.arm is None and rig.tactile is None and rig.cameras == ()
    rig = load_rig_config(None, ["hand.kp=500", "safety.command_timeout_s=0.25"])
    assert rig.hand.kp == 500 and rig.safety.command_timeout_s == 0.25  # an override creates its section
    rig = load_rig_config(EXAMPLE, ["hand.kp=500", "arm.command_rate_hz=10"])
    assert rig.hand.kp == 500 and rig.arm.command_rate_hz == 10.0


@pytest.mark.parametrize(
    "override, message",
    [
        ("hand.side=middle", "hand.side"),
        ("arm.command_rate_hz=100", "5..30"),
        ("hand.motor_ids=[1,2]", "16 ids"),
        ("tactile.backend=gen9", "tactile.backend"),
        ("arm.robot_sn='Rizon4 123'", "without spaces"),
        ("hand.kp=fast", "hand.kp"),
        ("hand.colour=red", "unknown key"),
    ],
)
def test_bad_values_name_the_problem(override, message):
    with pytest.raises(ConfigError, match=message):
        load_rig_config(EXAMPLE, [override])


def test_duplicate_fingers_and_cameras_are_rejected(tmp_path):
    path = tmp_path / "rig.yaml"
    path.write_text(
        "tactile:\n  gen1:\n    ports:\n      - {path: /dev/a, finger_group_ee: thumb, finger_group_ff: index}\n"
        "      - {path: /dev/b, finger_group_ee: thumb, finger_group_ff: ring}\n"
    )
    with pytest.raises(ConfigError, match="thumb"):
        load_rig_config(path)
    path.write_text("cameras:\n  - {name: a}\n  - {name: a}\n")
    with pytest.raises(ConfigError, match="distinct"):
        load_rig_config(path)


def test_build_real_rig_from_yaml_with_fake_devices(tmp_path, monkeypatch):
    pytest.importorskip(
        "pyrealsense2",
        reason="pyrealsense2 cannot be imported: pip install 'adaptac[realsense]' (and apt-get install libusb-1.0-0)",
        exc_type=ImportError,
    )
    from fakes import flexivrdk_fake
    from fakes.dynamixel_bus import FakeDynamixelBus
    from fakes.paxini_board import FakePaxiniGen1Board
    from fakes.realsense_recording import record_synthetic_rgbd

    from adaptac_collect.devices.flexiv import FlexivArm
    from adaptac_collect.devices.leap_dynamixel import LeapDynamixelHand
    from adaptac_collect.devices.paxini import PaxiniGen1Tactile
    from adaptac_collect.devices.realsense import RealSenseCamera
    from adaptac_collect.session.rigs import build_real_rig

    recording = tmp_path / "cam.db3"
    record_synthetic_rgbd(recording, range(5))
    board, bus = FakePaxiniGen1Board(), FakeDynamixelBus()
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)
    flexivrdk_fake.FakeRobotWorld.create("Rizon4-424242")
    rig_yaml = tmp_path / "rig.yaml"
    rig_yaml.write_text(
        "name: bench\n"
        f"cameras:\n  - {{name: front, width: 64, height: 48, playback_file: {recording}}}\n"
        f"tactile:\n  gen1:\n    ports:\n      - {{path: {board.path}}}\n"
        f"hand:\n  port: {bus.path}\n"
        "arm:\n  robot_sn: Rizon4-424242\n"
    )
    rig = build_real_rig(rig_yaml)
    try:
        assert rig.name == "bench" and rig.hand_side == "right" and "<robot" in rig.hand_model_urdf
        assert isinstance(rig.devices.cameras["front"], RealSenseCamera)
        assert isinstance(rig.devices.tactile, PaxiniGen1Tactile)
        assert isinstance(rig.devices.hand, LeapDynamixelHand) and isinstance(rig.devices.arm, FlexivArm)
        assert rig.calibration["camera/front"]["fx"] == 50.0
        for device in rig.devices.all():
            device.start()
        assert rig.devices.hand.read_state(1.0).position.shape == (16,)
        assert rig.devices.arm.read_state(1.0).tcp_pose.shape == (7,)
    finally:
        rig.close()
        board.close()
        bus.close()
