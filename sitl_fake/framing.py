"""Outgoing MAVLink frames, packed straight from field values with `struct` (no pymavlink objects).

pymavlink's `MAVLink_message.pack` costs ~20 µs a message, and the simulator packs thousands a
second at high speed-ups. The wire layouts (field order, struct format, CRC extra) are read from
pymavlink's generated dialect classes, so they cannot drift from the standard; the tests compare
these frames byte for byte with pymavlink's own.

Values are given in declaration order, exactly like the positional arguments of the pymavlink
message class (`mavlink.MAVLink_heartbeat_message(*values)`), extension fields last.
"""
from __future__ import annotations

import functools
import struct
from dataclasses import dataclass

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2

from sitl_fake.signing import Signer

MAGIC_V1, MAGIC_V2 = 0xFE, 0xFD
IFLAG_SIGNED = 0x01
_HEADER_V1 = struct.Struct("<BBBBBB")
_HEADER_V2 = struct.Struct("<BBBBBBBHB")


@dataclass(frozen=True)
class Layout:
    """How one message type's fields sit in its payload."""

    msgid: int
    crc_extra: int
    packer: struct.Struct
    n_fields: int  # declaration-order values this layout takes (MAVLink1 drops the extensions)
    wire: tuple[tuple[int, bool], ...]  # per payload field: (declaration index, is a numeric array)
    in_order: bool  # wire order == declaration order and no numeric arrays: pack the values as they are

    @classmethod
    def of(cls, msgclass: type) -> "Layout":
        orders = msgclass.orders  # declaration index i sits at wire position orders[i]
        by_wire = sorted(range(len(orders)), key=lambda i: orders[i])
        # array_lengths is indexed by wire position, fieldtypes by declaration; char arrays pack as bytes
        wire = tuple(
            (i, msgclass.array_lengths[k] > 0 and msgclass.fieldtypes[i] != "char") for k, i in enumerate(by_wire)
        )
        return cls(
            msgid=msgclass.id,
            crc_extra=msgclass.crc_extra,
            packer=msgclass.unpacker,
            n_fields=len(msgclass.fieldnames),
            wire=wire,
            in_order=all(i == k and not is_array for k, (i, is_array) in enumerate(wire)),
        )

    def payload(self, values: tuple) -> bytes:
        if self.in_order:
            return self.packer.pack(*values[: self.n_fields])
        flat: list = []
        for i, is_array in self.wire:
            if is_array:
                flat.extend(values[i])
            else:
                flat.append(values[i])
        return self.packer.pack(*flat)


@functools.cache
def layout(name: str, version: int = 2) -> Layout | None:
    """The layout of message `name` (e.g. "HEARTBEAT") in MAVLink `version`; None if it has none there."""
    module = mavlink2 if version == 2 else mavlink1
    msgclass = getattr(module, f"MAVLink_{name.lower()}_message", None)
    if msgclass is None or (version == 1 and msgclass.id > 255):
        return None
    return Layout.of(msgclass)


class Framer:
    """Frames the messages of one component: its ids, its sequence counter, its protocol version, its signature."""

    def __init__(self, sysid: int, compid: int, mavlink1: bool = False, signer: Signer | None = None):
        self.sysid = sysid
        self.compid = compid
        self.version = 1 if mavlink1 else 2
        self.signer = None if mavlink1 else signer
        self.seq = 0

    def frame(self, name: str, values: tuple) -> bytes | None:
        """One frame of message `name`; None if the message cannot travel in this MAVLink version."""
        lay = layout(name, self.version)
        if lay is None:
            return None
        payload = lay.payload(values)
        seq = self.seq
        self.seq = (seq + 1) & 0xFF
        if self.version == 1:
            head = _HEADER_V1.pack(MAGIC_V1, len(payload), seq, self.sysid, self.compid, lay.msgid)
        else:
            payload = payload.rstrip(b"\x00") or payload[:1]  # MAVLink2 drops trailing zeros, keeps one byte
            flags = IFLAG_SIGNED if self.signer else 0
            head = _HEADER_V2.pack(
                MAGIC_V2, len(payload), flags, 0, seq, self.sysid, self.compid, lay.msgid & 0xFFFF, lay.msgid >> 16
            )
        body = head + payload
        crc = mcrf4xx(body[1:] + bytes((lay.crc_extra,)))
        frame = body + crc.to_bytes(2, "little")
        return self.signer.sign(frame) if self.signer else frame
