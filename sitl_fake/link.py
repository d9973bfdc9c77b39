"""The wire: a vehicle's UDP sockets (GCS and API links, PX4 layout) and the parser of what arrives.

Each vehicle binds two non-blocking sockets. Its stream goes to the link's configured destination
and, like PX4, also to every address that has sent it valid MAVLink in the last PEER_TIMEOUT_S
(so `udpout:` clients such as MAVProxy get the stream too). Replies go to the sender's address.
"""
from __future__ import annotations

import socket
import time

from pymavlink.dialects.v20 import common as mavlink

from sitl_fake.counters import Counters
from sitl_fake.signing import UNSIGNED, SignatureCheck

Address = tuple[str, int]
PEER_TIMEOUT_S = 10.0  # wall seconds without hearing from a peer before its stream stops
_EMPTY_PARSER_LENGTH = mavlink.HEADER_LEN_V1 + 2  # pymavlink's initial expected_length


def open_udp(host: str, port: int) -> socket.socket:
    """A non-blocking UDP socket bound to host:port (port 0: the kernel picks one). OSError if taken."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.bind((host, port))
    except OSError as exc:
        sock.close()
        raise OSError(exc.errno, f"cannot bind UDP {host}:{port}: {exc.strerror}") from None
    sock.setblocking(False)
    return sock


class Endpoint:
    """One socket of one vehicle: where its stream goes and who is listening."""

    def __init__(self, name: str, sock: socket.socket, dest: Address | None):
        self.name = name  # "gcs" or "api"
        self.sock = sock
        self.dest = dest
        self.peers: dict[Address, float] = {}  # address -> wall time last heard

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def heard(self, addr: Address) -> None:
        self.peers[addr] = time.monotonic()

    def targets(self) -> list[Address]:
        now = time.monotonic()
        out = [self.dest] if self.dest else []
        for addr, seen in list(self.peers.items()):
            if now - seen > PEER_TIMEOUT_S:
                del self.peers[addr]
            elif addr != self.dest:
                out.append(addr)
        return out

    def send(self, data: bytes, addr: Address, counters: Counters) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            counters.send_errors += 1
            return
        counters.datagrams_sent += 1
        counters.bytes_sent += len(data)

    def close(self) -> None:
        self.sock.close()


class Inbox:
    """Parses the datagrams one vehicle receives and says how each message was signed.

    Every datagram is parsed on its own (UDP has no stream): a frame cut short at its end is
    counted and dropped, so it cannot glue itself to the next datagram. pymavlink parses without
    the key (it then passes signed frames through untouched); SignatureCheck judges them.
    """

    def __init__(self, sysid: int, key: bytes | None):
        self.parser = mavlink.MAVLink(None, sysid, 1)
        self.parser.robust_parsing = True
        self.signatures = SignatureCheck(key) if key is not None else None

    def parse(self, data: bytes, counters: Counters, link: str = "") -> list[tuple[object, str]]:
        """The valid messages in one datagram (received on socket `link`), each with SIGNED, UNSIGNED
        or BAD."""
        counters.datagrams_in += 1
        parser = self.parser
        messages = parser.parse_buffer(data) or []
        if parser.buf_len() > 0:
            counters.truncated_frames += 1
            parser.buf, parser.buf_index, parser.expected_length = bytearray(), 0, _EMPTY_PARSER_LENGTH
        good = []
        for msg in messages:
            if msg.get_type() == "BAD_DATA":
                counters.bad_frames += 1
            elif isinstance(msg, mavlink.MAVLink_unknown):
                counters.unknown_messages += 1
            else:
                counters.messages_in += 1
                auth = UNSIGNED
                if self.signatures is not None:
                    auth = self.signatures.check(bytes(msg.get_msgbuf()), msg.get_srcSystem(),
                                                 msg.get_srcComponent(), link)
                good.append((msg, auth))
        return good
