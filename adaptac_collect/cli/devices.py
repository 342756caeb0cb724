"""`adaptac-collect devices` and `adaptac-collect tactile-zero`: the real-rig sub-commands."""

from __future__ import annotations

import sys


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


def cmd_tactile_zero(args) -> int:
    from adaptac_collect.devices.base import DeviceError
    from adaptac_collect.devices.paxini import tactile_zero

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
    zero.add_argument("--frames", type=int, default=100, help="frames to average (default 100)")
    zero.add_argument("--out", help="output .npz (default: the config's zero_offset_file or tactile_zero.npz)")
    zero.set_defaults(func=cmd_tactile_zero)
