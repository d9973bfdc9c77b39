"""RawChunk: bytes exactly as they crossed a link, the unit that is recorded and replayed."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RawChunk:
    """Bytes as received on (or sent to) one link.

    For UDP a chunk is one datagram; for a stream link (TCP, serial) it is one read and may hold
    several frames or part of one. Feeding a link's chunks in order to a parser reproduces the live
    byte stream, which is what makes a replay lossless.
    """

    link: str  # name of the link: its connection string, or the source file for a replay
    recv_ns: int  # receive wall-clock, ns since the Unix epoch (MCAP log_time)
    data: bytes
    tx: bool = False  # True for bytes the bridge sent
    peer: tuple[str, int] | None = None  # the sender's address on a UDP link (not recorded)
