"""`adaptac-collect devices` and `adaptac-collect tactile-zero`: the real-rig sub-commands."""

from __future__ import annotations

import sys
from pathlib import Path

DEFAULT_ZERO_FRAMES = 100
DEFAULT_ZERO_FILE = "tactile_zero.npz"


def cmd_devices(args) -> int:
    from adaptac_collect.devices.discovery import discover
    from adaptac_collect.devices.real_config import load_rig_config

    try:
        rig = load_rig_config(args.config) if args.config else None
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(discover(rig, ports=args.port or None).format())
    return 0


def tactile_zero(
    rig_config_path: str | Path | None,
    frames: int = DEFAULT_ZERO_FRAMES,
    output: str | Path | None = None,
    overrides: list[str] | None = None,
) -> Path:
    """Measure the rest offset of every connected pad and save it; returns the file written.

    The output defaults to the backend's `zero_offset_file`, or tactile_zero.npz when that is empty. Point the rig
    config's `zero_offset_file` at the result to have the drivers subtract it.
    """
    from adaptac_collect.devices.base import DeviceError
    from adaptac_collect.devices.paxini import make_tactile_sensor, measure_zero_offset, save_zero_offset
    from adaptac_collect.devices.real_config import load_rig_config

    rig = load_rig_config(rig_config_path, overrides)
    if rig.tactile is None:
        raise DeviceError("tactile-zero: the rig config has no `tactile` section")
    backend = rig.tactile.gen1 if rig.tactile.backend == "paxini_gen1" else rig.tactile.gen3
    target = Path(output or backend.zero_offset_file or DEFAULT_ZERO_FILE)
    sensor = make_tactile_sensor(rig.tactile, apply_zero=False)  # the offset is measured on raw readings
    with sensor:
        # GEN3 learns which pads stream distributed force from the board, so ask once it is started
        offset = measure_zero_offset(sensor, frames, pads=sensor.connected_pads())
    return save_zero_offset(target, offset, frames)


def cmd_tactile_zero(args) -> int:
    from adaptac_collect.devices.base import DeviceError

    try:
        path = tactile_zero(args.config, args.frames, args.out)
    except (DeviceError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(f"zero offsets of the tactile pads written to {path}; point `tactile.*.zero_offset_file` of the rig config "
          f"at it to subtract them")
    return 0


def register(sub) -> None:
    devices = sub.add_parser("devices", help="list connected cameras, PaXini/Dynamixel serial ports and a Flexiv arm")
    devices.add_argument("--config", help="RIG.yaml (to probe its Flexiv arm and ports)")
    devices.add_argument("--port", action="append", help="serial port to probe (default: all USB serial ports)")
    devices.set_defaults(func=cmd_devices)

    zero = sub.add_parser("tactile-zero", help="measure the tactile pads' rest offsets (hands off the pads!)")
    zero.add_argument("--config", required=True, help="RIG.yaml with a tactile section")
    zero.add_argument("--frames", type=int, default=DEFAULT_ZERO_FRAMES,
                      help=f"frames to average (default {DEFAULT_ZERO_FRAMES})")
    zero.add_argument("--output", dest="out", metavar="FILE.npz", help=f"output .npz (default: the config's zero_offset_file or {DEFAULT_ZERO_FILE})")
    zero.set_defaults(func=cmd_tactile_zero)
