"""`adaptac-collect devices` probes against the fake devices; every probe reports instead of raising."""

from __future__ import annotations

import sys

import pytest
from fakes import flexivrdk_fake
from fakes.dynamixel_bus import FakeDynamixelBus
from fakes.paxini_board import FakePaxiniGen1Board, FakePaxiniGen3Board, Gen1StreamPlan

from adaptac_collect.devices.discovery import DiscoveryReport, discover, list_realsense, probe_flexiv
from adaptac_collect.devices.real_config import FlexivConfig, RigConfig

pytest.importorskip("serial", reason="pyserial is needed for the serial probes")


def test_serial_probes_tell_the_devices_apart(monkeypatch):
    pytest.importorskip("dynamixel_sdk")
    pytest.importorskip("paxini_sdk")
    paxini = FakePaxiniGen1Board()
    paxini.start(
        Gen1StreamPlan(
            cycles=150, rate_hz=100.0, truncate_probability=0.0, unplug_after=False, truncate_final_frame=False
        )
    )
    bus = FakeDynamixelBus(motor_ids=range(4))
    gen3 = FakePaxiniGen3Board({6: 52}, {})
    missing = "/dev/does-not-exist-adaptac"
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)
    flexivrdk_fake.FakeRobotWorld.create("Rizon4-777777")
    try:
        rig = RigConfig(arm=FlexivConfig(robot_sn="Rizon4-777777"))
        report = discover(rig, ports=[paxini.path, bus.path, gen3.path, missing])
    finally:
        paxini.close()
        bus.close()
        gen3.close()
    by_kind = {d.kind: d for d in report.devices}
    assert by_kind["paxini_gen1"].address == paxini.path and by_kind["paxini_gen1"].details["frames"] > 0
    assert by_kind["dynamixel"].address == bus.path and by_kind["dynamixel"].details["ids"] == [0, 1, 2, 3]
    assert by_kind["paxini_gen3"].address == gen3.path and "Index-Tip" in by_kind["paxini_gen3"].details["modules"]
    assert by_kind["flexiv"].address == "Rizon4-777777" and by_kind["flexiv"].details["connected"] is True
    assert len(report.devices) == 4
    assert any(missing in note for note in report.notes)  # the broken port is a note, not an exception
    assert "paxini_gen1" in report.format()


def test_missing_packages_become_notes(monkeypatch):
    monkeypatch.setitem(sys.modules, "flexivrdk", None)
    report = DiscoveryReport()
    probe_flexiv(report, ["Rizon4-1"])
    assert report.devices == [] and "adaptac[flexiv]" in report.notes[0]
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    list_realsense(report)
    assert "adaptac[realsense]" in report.notes[-1]


def test_unreachable_flexiv_is_a_note(monkeypatch):
    flexivrdk_fake.reset()
    flexivrdk_fake.install(monkeypatch)
    report = DiscoveryReport()
    probe_flexiv(report, ["Rizon4-000001"])
    assert report.devices == [] and "Rizon4-000001" in report.notes[0]
