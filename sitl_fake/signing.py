"""MAVLink2 signing: the shared secret key, signing outgoing frames and checking incoming ones.

Incoming frames are checked here rather than by pymavlink, whose check records a stream's
timestamp before comparing the signature: a forged frame with a late timestamp would then lock
out the genuine sender as a "replay".

Replay rule (the bridge's checker, bridge/signing.py, applies the same one). A stream is (link,
link id, sysid, compid), the link being the vehicle's socket ("gcs" or "api"). A correctly signed
frame is accepted when its stream was seen and its timestamp is newer than the stream's last (equal
is a replay), or its stream is new and its timestamp is at most NEW_STREAM_SLACK (60 s) behind the
newest timestamp accepted from any stream or the local clock, whichever is later. Rejected frames
move no timestamp.
"""
from __future__ import annotations

import hashlib
import struct
import time
from collections.abc import Callable

# Signing timestamps count 10 µs units since 2015-01-01 00:00 UTC.
SIGNING_EPOCH_UNIX = 1420070400
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)
NEW_STREAM_SLACK = 60 * 100_000  # a new stream's first timestamp may lag the reference by up to 1 minute
SIGNED, UNSIGNED, BAD = "signed", "unsigned", "bad"


def signing_now() -> int:
    """The current time in signing units (10 µs since 2015-01-01)."""
    return int((time.time() - SIGNING_EPOCH_UNIX) * 100_000)


def parse_key(text: str) -> bytes:
    """A 32-byte key from 64 hex digits, or else from a passphrase hashed with SHA-256 (as MAVProxy does)."""
    text = text.strip()
    if not text:
        raise ValueError("empty signing key")
    if len(text) == 64:
        try:
            return bytes.fromhex(text)
        except ValueError:
            pass  # 64 characters that are not hex: a passphrase like any other
    return hashlib.sha256(text.encode()).digest()


class Signer:
    """Appends signature blocks; timestamps follow the wall clock and never repeat (receivers reject replays)."""

    def __init__(self, key: bytes, link_id: int = 0):
        if len(key) != 32:
            raise ValueError(f"signing key must be 32 bytes, got {len(key)}")
        self.key = key
        self.link_id = link_id
        self._last = 0

    def _timestamp(self) -> int:
        self._last = max(signing_now(), self._last + 1)
        return self._last

    def sign(self, frame: bytes) -> bytes:
        """frame (header + payload + CRC, incompat flag 0x01 already set) with its signature block."""
        head = frame + struct.pack("<BQ", self.link_id, self._timestamp())[:7]
        return head + hashlib.sha256(self.key + head).digest()[:6]


class SignatureCheck:
    """Verifies incoming signed frames: right key, and the replay rule in the module docstring."""

    def __init__(self, key: bytes, clock: Callable[[], int] | None = signing_now):
        self.key = key
        self.clock = clock
        self._streams: dict[tuple[str, int, int, int], int] = {}  # (link, link id, sysid, compid) -> last
        self._newest = 0

    def check(self, frame: bytes, sysid: int, compid: int, link: str = "") -> str:
        """SIGNED, UNSIGNED (no signature block) or BAD (wrong signature, replayed or stale)."""
        if len(frame) < 12 + SIGNATURE_LEN or frame[0] != 0xFD or not frame[2] & 0x01:
            return UNSIGNED
        if hashlib.sha256(self.key + frame[:-6]).digest()[:6] != frame[-6:]:
            return BAD
        stamp = int.from_bytes(frame[-12:-6], "little")
        stream = (link, frame[-13], sysid, compid)
        last = self._streams.get(stream)
        if last is None:
            reference = max(self._newest, self.clock() if self.clock is not None else 0)
            if stamp < reference - NEW_STREAM_SLACK:
                return BAD
        elif stamp <= last:
            return BAD
        self._streams[stream] = stamp
        self._newest = max(self._newest, stamp)
        return SIGNED
