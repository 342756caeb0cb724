"""Measure the simulated rig's speed: real-time factor (threaded and lockstep) and render cost per frame.

    python -m adaptac_collect.sim.benchmark [--seconds 5] [--width 640 --height 480]
"""

from __future__ import annotations

import argparse
import json
import time

from adaptac_collect.devices.base import DeviceTimeout
from adaptac_collect.sim.config import SimRigConfig
from adaptac_collect.sim.rig import SimRig


def _drain_all(rig: SimRig) -> None:
    for read in (rig.camera.read, rig.tactile.read, rig.hand.read_state, rig.arm.read_state):
        try:
            while True:
                read(0.0)
        except DeviceTimeout:
            pass


def threaded(config: SimRigConfig, seconds: float) -> dict:
    """Run the physics thread for `seconds` of wall time while a consumer drains every device."""
    with SimRig(config) as rig:
        rig.start()
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            time.sleep(0.02)
            _drain_all(rig)
        return rig.stats()


def lockstep(config: SimRigConfig, seconds: float) -> dict:
    with SimRig(config) as rig:
        rig.advance(seconds)
        return rig.stats()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=5.0, help="duration of each run (default 5)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    args = parser.parse_args(argv)
    camera = SimRigConfig(image_width=args.width, image_height=args.height)
    results = {
        "threaded_realtime_camera": threaded(camera, args.seconds),
        "threaded_free_running_camera": threaded(SimRigConfig(image_width=args.width, image_height=args.height,
                                                              realtime=False), args.seconds),
        "lockstep_camera": lockstep(camera, args.seconds),
        "lockstep_physics_only": lockstep(SimRigConfig(camera_enabled=False), args.seconds),
    }
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
