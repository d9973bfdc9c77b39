"""MAVLink frame parser: bytes of one link in, checked frames out, bad bytes counted.

This is the bridge's fast path. pymavlink builds a full message object for every frame; the bridge
needs a dozen message types, so the parser reads the frame header itself, checks the CRC with
`fastcrc` (as pymavlink does), and unpacks only the wanted types with precompiled `struct`s into
named tuples. Every other frame whose CRC checks is still returned (its header feeds link health),
with `msg=None`, and counted as *skipped*. The CRC seeds (`crc_extra`) come from pymavlink's
ardupilotmega dialect, a superset of common, so ArduPilot and PX4 traffic is checked alike.

Bad input never raises. A frame that fails its CRC or carries incompatibility flags we do not know
costs one byte and the parser looks for the next start byte; bytes that are not part of any frame are
counted as garbage. A frame whose msgid no dialect knows cannot be CRC-checked: it is counted
*unknown* and skipped whole when the next byte starts a frame (or ends the chunk), else treated as
garbage. A partial frame at the end of a chunk waits for the link's next chunk; on a datagram link
(UDP carries whole frames) it is counted *truncated* instead.

With a signing key (a `bridge.signing.SignatureCheck`) the parser also checks MAVLink2 signatures:
a bad or replayed signature drops the frame (counted); an unsigned frame (MAVLink1 included) is kept
and counted as unsigned, or, with `require_signing`, dropped and counted as `unsigned_rejected`.
Dropped frames are never returned, so nothing downstream sees them.
"""
from __future__ import annotations

import re
import struct
from collections import namedtuple
from dataclasses import dataclass, fields

from fastcrc.crc16 import mcrf4xx
from pymavlink.dialects.v20 import ardupilotmega as dialect

from bridge.signing import REPLAYED, SIGNED, SignatureCheck

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
MAX_FRAME_LEN = 10 + 255 + 2 + SIGNATURE_LEN

# The messages the bridge reads (state, time, link bookkeeping, command replies, formation params).
WANTED = frozenset({
    "HEARTBEAT", "SYS_STATUS", "SYSTEM_TIME", "PARAM_VALUE", "GPS_RAW_INT", "ATTITUDE",
    "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "VFR_HUD", "COMMAND_ACK", "BATTERY_STATUS",
    "HOME_POSITION", "EXTENDED_SYS_STATE", "STATUSTEXT",
})

_START = re.compile(b"[\xfd\xfe]")


# ---------------------------------------------------------------- message layouts, from the dialect

@dataclass(frozen=True, slots=True)
class MessageSpec:
    """How to turn one message type's payload into a named tuple (fields in wire order)."""

    msgid: int
    name: str
    size: int  # full payload size, extensions included; MAVLink2 strips trailing zeros
    unpacker: struct.Struct
    tuple_type: type
    groups: tuple[tuple[int, int, bool], ...] | None  # (start, count, is_char) per field, if arrays

    def unpack(self, payload: bytes):
        n = len(payload)
        if n < self.size:
            payload = payload + bytes(self.size - n)
        elif n > self.size:  # a newer dialect's extension fields: not ours to read
            payload = payload[: self.size]
        values = self.unpacker.unpack(payload)
        if self.groups is None:
            return self.tuple_type._make(values)
        out = []
        for start, count, is_char in self.groups:
            if is_char:
                out.append(values[start].split(b"\0", 1)[0].decode("utf-8", "replace"))
            elif count:
                out.append(values[start : start + count])
            else:
                out.append(values[start])
        return self.tuple_type._make(out)


def _spec(cls) -> MessageSpec:
    groups, pos, plain = [], 0, True
    for name, count, ftype in zip(cls.ordered_fieldnames, cls.array_lengths,
                                  [cls.fieldtypes[cls.fieldnames.index(n)] for n in cls.ordered_fieldnames]):
        is_char = ftype == "char" and count > 0
        groups.append((pos, count, is_char))
        pos += 1 if (is_char or count == 0) else count
        plain = plain and count == 0
    return MessageSpec(cls.id, cls.msgname, cls.unpacker.size, cls.unpacker,
                       namedtuple(cls.msgname, cls.ordered_fieldnames), None if plain else tuple(groups))


MSG_NAMES: dict[int, str] = {mid: cls.msgname for mid, cls in dialect.mavlink_map.items()}
MSG_IDS: dict[str, int] = {name: mid for mid, name in MSG_NAMES.items()}
_CRC_SEED: dict[int, bytes] = {mid: bytes((cls.crc_extra,)) for mid, cls in dialect.mavlink_map.items()}
SPECS: dict[int, MessageSpec] = {cls.id: _spec(cls) for cls in dialect.mavlink_map.values()
                                 if cls.msgname in WANTED}


# ---------------------------------------------------------------- frames and counts

class Frame:
    """One frame whose CRC checked. `msg` is the decoded named tuple for a wanted type, else None."""

    __slots__ = ("sysid", "compid", "seq", "msgid", "mavlink2", "signed", "msg", "raw")

    def __init__(self, sysid, compid, seq, msgid, mavlink2, signed, msg, raw):
        self.sysid = sysid
        self.compid = compid
        self.seq = seq
        self.msgid = msgid
        self.mavlink2 = mavlink2
        self.signed = signed
        self.msg = msg
        self.raw = raw  # bytes of the whole frame, exactly as on the wire

    @property
    def name(self) -> str:
        return MSG_NAMES.get(self.msgid, f"UNKNOWN_{self.msgid}")

    def __repr__(self) -> str:
        return f"Frame({self.name} sys={self.sysid} comp={self.compid} seq={self.seq})"


@dataclass(slots=True)
class ParseCounts:
    """What the parser saw on one link (or summed over links)."""

    frames: int = 0  # CRC-checked frames, decoded or skipped
    decoded: int = 0  # frames of a wanted type, unpacked
    skipped: int = 0  # known types the bridge does not read
    bytes: int = 0
    garbage_bytes: int = 0  # bytes that belong to no frame
    crc_errors: int = 0
    truncated: int = 0  # frames cut short (end of a datagram, or of the input)
    unknown_msgid: int = 0
    bad_flags: int = 0  # MAVLink2 incompatibility flags we do not understand
    signature_errors: int = 0  # wrong signatures (only checked with a key), dropped
    replayed: int = 0  # right signature, timestamp not newer than its stream's (or a stale new stream), dropped
    unsigned: int = 0  # frames without a signature, kept (only counted with a key)
    unsigned_rejected: int = 0  # frames without a signature, dropped (require_signing)

    def add(self, other: ParseCounts) -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    @property
    def bad_frames(self) -> int:
        return (self.crc_errors + self.truncated + self.bad_flags + self.signature_errors + self.replayed
                + self.unsigned_rejected)


# ---------------------------------------------------------------- the parser

class FrameParser:
    """Parses the byte stream of one link. `parse(data)` returns the frames completed by `data`."""

    def __init__(self, datagram: bool = False, signing_key: bytes | None = None,
                 wanted: dict[int, MessageSpec] = SPECS, *, require_signing: bool = False,
                 signatures: SignatureCheck | None = None, link: str = ""):
        """`signatures` (shared by the parsers of one ingest) or `signing_key` (a check of its own)
        turn signature checks on; `link` names this parser's link in the replay streams."""
        if signatures is None and signing_key is not None:
            signatures = SignatureCheck(signing_key)
        if require_signing and signatures is None:
            raise ValueError("require_signing needs a signing key")
        self.datagram = datagram
        self.counts = ParseCounts()
        self.bad_sysids: dict[int, int] = {}  # header sysid of CRC-failed frames (best effort), count
        self._wanted = wanted
        self._tail = b""
        self._signatures = signatures
        self._require = require_signing
        self._link = link

    def parse(self, data: bytes) -> list[Frame]:
        c = self.counts
        c.bytes += len(data)
        buf = self._tail + data if self._tail else bytes(data)
        self._tail = b""
        out: list[Frame] = []
        n = len(buf)
        i = 0
        wanted = self._wanted
        while i < n:
            magic = buf[i]
            if magic != MAGIC_V2 and magic != MAGIC_V1:
                m = _START.search(buf, i)
                j = m.start() if m else n
                c.garbage_bytes += j - i
                i = j
                continue
            if magic == MAGIC_V2:
                if i + 10 > n:
                    break
                plen = buf[i + 1]
                flags = buf[i + 2]
                hlen = 10
                end = i + 12 + plen + (SIGNATURE_LEN if flags & IFLAG_SIGNED else 0)
                if end > n:
                    break
                if flags & ~IFLAG_SIGNED:
                    c.bad_flags += 1
                    c.garbage_bytes += 1
                    i += 1
                    continue
                seq, sysid, compid = buf[i + 4], buf[i + 5], buf[i + 6]
                msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
            else:
                if i + 6 > n:
                    break
                plen = buf[i + 1]
                flags = 0
                hlen = 6
                end = i + 8 + plen
                if end > n:
                    break
                seq, sysid, compid, msgid = buf[i + 2], buf[i + 3], buf[i + 4], buf[i + 5]
            seed = _CRC_SEED.get(msgid)
            if seed is None:
                if self._plausible_unknown(buf, i, end):
                    c.unknown_msgid += 1
                    i = end
                else:
                    c.garbage_bytes += 1
                    i += 1
                continue
            pend = i + hlen + plen
            crc = mcrf4xx(seed, mcrf4xx(buf[i + 1 : pend]))
            if crc != (buf[pend] | buf[pend + 1] << 8):
                c.crc_errors += 1
                self.bad_sysids[sysid] = self.bad_sysids.get(sysid, 0) + 1
                c.garbage_bytes += 1
                i += 1
                continue
            signed = bool(flags & IFLAG_SIGNED)
            if self._signatures is not None and not self._signature_ok(buf, i, end, signed, sysid, compid):
                i = end
                continue
            c.frames += 1
            spec = wanted.get(msgid)
            if spec is not None:
                c.decoded += 1
                msg = spec.unpack(buf[i + hlen : pend])
            else:
                c.skipped += 1
                msg = None
            out.append(Frame(sysid, compid, seq, msgid, magic == MAGIC_V2, signed, msg, buf[i:end]))
            i = end
        if i < n:
            if self.datagram:
                c.truncated += 1
            else:
                self._tail = buf[i:]
        return out

    def flush(self) -> None:
        """End of input: a partial frame still waiting will never complete."""
        if self._tail:
            self.counts.truncated += 1
            self._tail = b""

    @staticmethod
    def _plausible_unknown(buf: bytes, i: int, end: int) -> bool:
        """Whether an uncheckable frame at buf[i:end] is real: it must be followed by a start byte
        (or the end of the data) and must not hide a frame that checks, which a damaged header would."""
        if end < len(buf) and buf[end] != MAGIC_V2 and buf[end] != MAGIC_V1:
            return False
        for m in _START.finditer(buf, i + 1, end):
            if _checks_at(buf, m.start()):
                return False
        return True

    def _signature_ok(self, buf: bytes, i: int, end: int, signed: bool, sysid: int, compid: int) -> bool:
        if not signed:
            if self._require:
                self.counts.unsigned_rejected += 1
                return False
            self.counts.unsigned += 1
            return True
        verdict = self._signatures.check(self._link, buf[i:end], sysid, compid)
        if verdict == SIGNED:
            return True
        if verdict == REPLAYED:
            self.counts.replayed += 1
        else:
            self.counts.signature_errors += 1
        return False


def _checks_at(buf: bytes, i: int) -> bool:
    """Whether a complete frame of a known type whose CRC checks starts at buf[i]."""
    n = len(buf)
    if buf[i] == MAGIC_V2:
        if i + 10 > n:
            return False
        plen, hlen = buf[i + 1], 10
        msgid = buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
    else:
        if i + 6 > n:
            return False
        plen, hlen, msgid = buf[i + 1], 6, buf[i + 5]
    seed = _CRC_SEED.get(msgid)
    pend = i + hlen + plen
    if seed is None or pend + 2 > n:
        return False
    return mcrf4xx(seed, mcrf4xx(buf[i + 1 : pend])) == (buf[pend] | buf[pend + 1] << 8)
