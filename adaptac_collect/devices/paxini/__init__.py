"""PaXini tactile pads on the LEAP hand: the first-generation 3x5 serial boards, and GEN3 sensors via `paxini-sdk`.

One module per job:
- `gen1_wire`: the GEN1 50-byte frame (tags, status, int8/uint8 forces, pulp reorder) and its streaming parser;
- `gen1`: `PaxiniGen1Tactile`, the driver for the GEN1 serial boards (extra `paxini`, pyserial);
- `gen3`: `PaxiniGen3Tactile`, GEN3 modules binned onto the 3x5 grid through paxini-sdk (extra `paxini-gen3`);
- `frame_assembler`: newest reading per pad -> TactileFrames in a SampleBuffer, shared by both drivers;
- `zero_offset`: the rest offsets (`adaptac-collect tactile-zero` lives in adaptac_collect/cli/devices.py).

The names below are importable from `adaptac_collect.devices.paxini` directly.
"""

from adaptac_collect.devices.base import TactileSensor
from adaptac_collect.devices.paxini.frame_assembler import TactileFrameAssembler
from adaptac_collect.devices.paxini.gen1 import PAXINI_EXTRA_HINT, PaxiniGen1Tactile, _import_pyserial
from adaptac_collect.devices.paxini.gen1_wire import (
    FORCE_NEWTONS_PER_COUNT,
    FRAME_LENGTH,
    GROUP_EE,
    GROUP_FF,
    PAYLOAD_LENGTH,
    PAYLOAD_OFFSET,
    PULP_TAXEL_ORDER,
    SEGMENT_BY_TAG,
    STATUS_OFFSET,
    STATUS_OK,
    TAG_PULP,
    TAG_TIP,
    VENDOR_TO_LAYOUT,
    Gen1Frame,
    Gen1StreamParser,
    ParserStats,
    decode_gen1_payload,
    encode_gen1_frame,
)
from adaptac_collect.devices.paxini.gen3 import (
    PAXINI_GEN3_EXTRA_HINT,
    PaxiniGen3Tactile,
    _import_paxini_sdk,
    bin_points_to_grid,
)
from adaptac_collect.devices.paxini.zero_offset import (
    ZERO_OFFSET_SHAPE,
    apply_zero_offset,
    load_zero_offset,
    measure_zero_offset,
    save_zero_offset,
)
from adaptac_collect.devices.real_config import TactileConfig


def make_tactile_sensor(config: TactileConfig, apply_zero: bool = True) -> TactileSensor:
    """The driver for the rig config's tactile backend (not started)."""
    if config.backend == "paxini_gen1":
        return PaxiniGen1Tactile(config.gen1, apply_zero=apply_zero)
    return PaxiniGen3Tactile(config.gen3, apply_zero=apply_zero)


__all__ = [
    "FORCE_NEWTONS_PER_COUNT", "FRAME_LENGTH", "GROUP_EE", "GROUP_FF", "PAYLOAD_LENGTH", "PAYLOAD_OFFSET",
    "PAXINI_EXTRA_HINT", "PAXINI_GEN3_EXTRA_HINT", "PULP_TAXEL_ORDER", "SEGMENT_BY_TAG", "STATUS_OFFSET", "STATUS_OK",
    "TAG_PULP", "TAG_TIP", "VENDOR_TO_LAYOUT", "ZERO_OFFSET_SHAPE", "Gen1Frame", "Gen1StreamParser", "ParserStats",
    "PaxiniGen1Tactile", "PaxiniGen3Tactile", "TactileFrameAssembler", "apply_zero_offset", "bin_points_to_grid",
    "decode_gen1_payload", "encode_gen1_frame", "load_zero_offset", "make_tactile_sensor", "measure_zero_offset",
    "save_zero_offset", "_import_paxini_sdk", "_import_pyserial",
]
