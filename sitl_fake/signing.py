"""MAVLink2 signing: the shared secret key, and the signature block of outgoing frames."""
from __future__ import annotations

import hashlib
import struct
import time

# Signing timestamps count 10 µs units since 2015-01-01 00:00 UTC.
SIGNING_EPOCH_UNIX = 1420070400
SIGNATURE_LEN = 13  # link id (1) + timestamp (6) + signature (6)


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
        now = int((time.time() - SIGNING_EPOCH_UNIX) * 100_000)
        self._last = max(now, self._last + 1)
        return self._last

    def sign(self, frame: bytes) -> bytes:
        """frame (header + payload + CRC, incompat flag 0x01 already set) with its signature block."""
        head = frame + struct.pack("<BQ", self.link_id, self._timestamp())[:7]
        return head + hashlib.sha256(self.key + head).digest()[:6]
