"""Messages built directly in their protobuf wire form, for payloads too large to copy with the interpreter lock held.

A raw 720p depth image is 1.84 MB. Built as a protobuf message it is copied three times with the GIL held
(`ndarray.tobytes`, the message's own copy of its bytes field, `SerializeToString` in the writer thread); a copy that
lands on fresh pages faults them in under the lock too. While the lock is held, every device loop that wakes waits,
and its stamp is late (measured with `benchmarks/recorder.py`, 5 runs each way: p99 skew 2.4-3.0 -> 2.0-2.3 ms, samples
over 5 ms outside the machine's own stalls 16 -> 7, recorder 0.72-0.85 -> 0.67-0.79 cores).
`raw_depth_message` writes the wire form once, with numpy's copy, which releases the GIL: the fixed fields are
serialized by protobuf as usual, and the `data` field (a length-delimited field, wire type 2) is appended after them,
which protobuf's encoding allows in any order.

A `WireMessage` stands in for the message wherever the recorder passes messages on: it has the message type's
`DESCRIPTOR` and a `SerializeToString` that returns the wire form without copying it; `decode()` gives the message.
"""

from __future__ import annotations

import numpy as np

from adaptac_collect.contract import schema

_LENGTH_DELIMITED = 2  # protobuf wire type of bytes, strings and embedded messages


class WireMessage:
    """A message of `message_type` in wire form (`data`: bytes or a read-only buffer)."""

    __slots__ = ("message_type", "data")

    def __init__(self, message_type: type, data):
        self.message_type = message_type
        self.data = data

    @property
    def DESCRIPTOR(self):  # noqa: N802 - the protobuf attribute's name
        return self.message_type.DESCRIPTOR

    def SerializeToString(self):  # noqa: N802 - the protobuf method's name, so that writers need not tell the two apart
        return self.data

    def decode(self):
        return self.message_type.FromString(bytes(self.data))


def _varint(value: int) -> bytes:
    out = bytearray()
    while True:
        low = value & 0x7F
        value >>= 7
        if value:
            out.append(low | 0x80)
        else:
            out.append(low)
            return bytes(out)


_RAW_DATA_TAG = _varint((schema.RawImage.DESCRIPTOR.fields_by_name["data"].number << 3) | _LENGTH_DELIMITED)


def raw_depth_message(depth: np.ndarray, time_ns: int, frame_id: str) -> WireMessage:
    """A foxglove.RawImage 16UC1 of `depth` (contiguous uint16, (height, width)), its pixels copied once, GIL released."""
    if depth.dtype != np.uint16 or depth.ndim != 2 or not depth.flags.c_contiguous:
        raise ValueError(f"raw depth is contiguous uint16 (height, width), got {depth.dtype} {depth.shape}")
    height, width = depth.shape
    fixed = schema.RawImage(frame_id=frame_id, width=width, height=height, encoding=schema.DEPTH_ENCODING,
                            step=width * 2)
    schema.stamp(fixed, time_ns)
    prefix = fixed.SerializeToString() + _RAW_DATA_TAG + _varint(depth.nbytes)
    encoded = np.empty(len(prefix) + depth.nbytes, np.uint8)
    encoded[: len(prefix)] = np.frombuffer(prefix, np.uint8)
    encoded[len(prefix):] = depth.reshape(-1).view(np.uint8)  # numpy releases the GIL for a copy this large
    return WireMessage(schema.RawImage, memoryview(encoded).toreadonly())
