"""Links: open a connection string, read RawChunks from it, send bytes to it.

Connection strings are pymavlink `mavutil` URLs, so what works with MAVProxy works here:

    udpin:HOST:PORT   (also udp:)  listen; replies go to the peer that sent (per system id, see below)
    udpout:HOST:PORT               send to HOST:PORT from an ephemeral port, read the replies
    tcp:HOST:PORT                  connect (reconnects after a drop, at most once a second)
    tcpin:HOST:PORT                listen for one client at a time
    DEVICE[,BAUD] or DEVICE:BAUD   serial port (default 57600 baud), e.g. /dev/ttyUSB0,921600
    PATH.tlog / PATH.mcap          a recording, read through bridge.tlog / bridge.mcap_log

A UDP link remembers which address each system id last spoke from, so a command for robot 3 on a
port that carries the whole team (14550) goes to robot 3, not to whoever spoke last; without a system
id it goes to the last peer, as mavutil does. A chunk is one datagram (UDP) or one read (stream).

Failures are `LinkError`s with a one-line message (bad string, port in use, refused connection,
missing file); a link that drops while running is counted and, for TCP, retried.
"""
from __future__ import annotations

import logging
import os
import select
import socket
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path

from bridge.frames import RawChunk

log = logging.getLogger(__name__)

_MAX_DATAGRAMS = 512  # per read call, so one busy link cannot starve the others
_READ_SIZE = 65536
_FILE_BATCH = 256
# SO_TIMESTAMPNS (Linux; Python does not name it): the kernel's receive time of each datagram, as a
# struct timespec in the ancillary data of recvmsg
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)
_TIMESPEC = struct.Struct("@ll")
_STAMP_SPACE = socket.CMSG_SPACE(_TIMESPEC.size)


class LinkError(Exception):
    """A link could not be opened or used; the message is meant for the user, one line."""


def _host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise LinkError(f"bad connection string {url!r}: expected HOST:PORT after the scheme")
    return host or "0.0.0.0", int(port)


def _sysid_of(data: bytes) -> int | None:
    """System id in the header of the first frame of a datagram."""
    if len(data) >= 6 and data[0] == 0xFD:
        return data[5]
    if len(data) >= 4 and data[0] == 0xFE:
        return data[3]
    return None


class Link:
    """Base of every link: a name, `read`, `send`, `close`, and counts."""

    name: str

    def __init__(self, name: str):
        self.name = name
        self.chunks_in = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.send_failures = 0
        self.drops = 0  # times the link broke while running

    def fileno(self) -> int | None:
        """A descriptor to wait on, or None if the link has data without waiting (files)."""
        return None

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        raise NotImplementedError

    def send(self, data: bytes, sysid: int | None = None) -> bool:
        """Send bytes; True if they left. `sysid` picks the peer on a shared UDP port."""
        raise NotImplementedError

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _transmit(self, write, data: bytes) -> bool:
        """Run write(data), counting what left and what failed."""
        try:
            write(data)
        except OSError:
            self.send_failures += 1
            return False
        self.bytes_out += len(data)
        return True

    def _chunk(self, data: bytes, recv_ns: int | None = None) -> RawChunk:
        self.chunks_in += 1
        self.bytes_in += len(data)
        return RawChunk(self.name, time.time_ns() if recv_ns is None else recv_ns, data)

    def _wait(self, timeout: float) -> bool:
        fd = self.fileno()
        if fd is None:
            return True
        try:
            return bool(select.select([fd], [], [], max(0.0, timeout))[0])
        except (OSError, ValueError):
            return False


# ---------------------------------------------------------------- UDP

class UdpLink(Link):
    """`kernel_time=True` (Linux): a chunk's recv_ns is the kernel's receive time of the datagram
    (SO_TIMESTAMPNS) instead of the moment `read` got it; benchmarks measure latency from there."""

    def __init__(self, name: str, host: str, port: int, listen: bool, *, kernel_time: bool = False):
        super().__init__(name)
        self.listen = listen
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.kernel_time = kernel_time and _SO_TIMESTAMPNS is not None
        if self.kernel_time:
            self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        self.peers: dict[int, tuple[str, int]] = {}  # sysid -> address it last sent from
        self.last_peer: tuple[str, int] | None = None
        try:
            if listen:
                self.sock.bind((host, port))
            else:
                self.last_peer = (socket.gethostbyname(host), port)
                self.sock.bind(("0.0.0.0", 0))
        except OSError as e:
            self.sock.close()
            raise LinkError(f"cannot open {name}: {e.strerror or e}") from None
        self.sock.setblocking(False)

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int | None:
        return self.sock.fileno()

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        out: list[RawChunk] = []
        if not self._wait(timeout):
            return out
        for _ in range(_MAX_DATAGRAMS):
            try:
                if self.kernel_time:
                    data, ancillary, _, addr = self.sock.recvmsg(_READ_SIZE, _STAMP_SPACE)
                else:
                    data, addr = self.sock.recvfrom(_READ_SIZE)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on the next read
                self.drops += 1
                break
            self.last_peer = addr
            sysid = _sysid_of(data)
            if sysid is not None:
                self.peers[sysid] = addr
            out.append(self._chunk(data, _kernel_ns(ancillary) if self.kernel_time else None))
        return out

    def send(self, data: bytes, sysid: int | None = None) -> bool:
        addr = self.peers.get(sysid, self.last_peer) if sysid is not None else self.last_peer
        if addr is None:
            self.send_failures += 1
            return False
        return self._transmit(lambda d: self.sock.sendto(d, addr), data)

    def close(self) -> None:
        self.sock.close()


def _kernel_ns(ancillary: list[tuple[int, int, bytes]]) -> int | None:
    """The SO_TIMESTAMPNS receive time in recvmsg's ancillary data, ns since the epoch (None: absent)."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec
    return None


# ---------------------------------------------------------------- TCP

class TcpLink(Link):
    """tcp: connects out and reconnects after a drop; tcpin: serves one client at a time."""

    reconnect_s = 1.0  # pause between reconnection attempts

    def __init__(self, name: str, host: str, port: int, listen: bool):
        super().__init__(name)
        self.addr = (host, port)
        self.listen = listen
        self.sock: socket.socket | None = None
        self.server: socket.socket | None = None
        self._next_try = 0.0
        if listen:
            self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                self.server.bind(self.addr)
                self.server.listen(1)
            except OSError as e:
                self.server.close()
                raise LinkError(f"cannot open {name}: {e.strerror or e}") from None
            self.server.setblocking(False)
        elif not self._connect():
            raise LinkError(f"cannot open {name}: connection refused or unreachable")

    def _connect(self) -> bool:
        try:
            self.sock = socket.create_connection(self.addr, timeout=2.0)
        except OSError:
            self.sock = None
            return False
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return True

    def fileno(self) -> int | None:
        if self.sock is not None:
            return self.sock.fileno()
        if self.server is not None:
            return self.server.fileno()
        return -1  # waiting to reconnect: nothing to wait on

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        if self.sock is None:
            if self.server is not None:
                if not self._wait(timeout):
                    return []
                try:
                    self.sock, _ = self.server.accept()
                    self.sock.setblocking(False)
                except OSError:
                    return []
            else:
                if time.monotonic() < self._next_try:
                    time.sleep(min(timeout, max(0.0, self._next_try - time.monotonic())))
                    return []
                self._next_try = time.monotonic() + self.reconnect_s
                if not self._connect():
                    return []
                log.info("%s: reconnected", self.name)
        if not self._wait(timeout):
            return []
        try:
            data = self.sock.recv(_READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            data = b""
        if not data:
            self._drop()
            return []
        return [self._chunk(data)]

    def _drop(self) -> None:
        self.drops += 1
        log.warning("%s: connection closed by the other end", self.name)
        if self.sock is not None:
            self.sock.close()
        self.sock = None
        self._next_try = time.monotonic() + self.reconnect_s

    def send(self, data: bytes, sysid: int | None = None) -> bool:
        if self.sock is None:
            self.send_failures += 1
            return False
        if self._transmit(self.sock.sendall, data):
            return True
        self._drop()
        return False

    def close(self) -> None:
        for s in (self.sock, self.server):
            if s is not None:
                s.close()
        self.sock = self.server = None


# ---------------------------------------------------------------- serial

class SerialLink(Link):
    """A serial port in raw mode (POSIX termios; no pyserial needed)."""

    def __init__(self, name: str, device: str, baud: int):
        super().__init__(name)
        import termios

        speed = getattr(termios, f"B{baud}", None)
        if speed is None:
            raise LinkError(f"cannot open {name}: unsupported baud rate {baud}")
        try:
            self.fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as e:
            raise LinkError(f"cannot open {name}: {e.strerror or e}") from None
        try:
            attrs = termios.tcgetattr(self.fd)
            attrs[0] = 0  # iflag: no translation
            attrs[1] = 0  # oflag
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL
            attrs[3] = 0  # lflag: raw
            attrs[4] = attrs[5] = speed
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        except termios.error:
            pass  # not a tty (a pipe or a pty in tests): raw bytes all the same

    def fileno(self) -> int | None:
        return self.fd

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        if not self._wait(timeout):
            return []
        try:
            data = os.read(self.fd, _READ_SIZE)
        except (BlockingIOError, InterruptedError):
            return []
        except OSError:
            self.drops += 1
            return []
        return [self._chunk(data)] if data else []

    def send(self, data: bytes, sysid: int | None = None) -> bool:
        return self._transmit(lambda d: os.write(self.fd, d), data)

    def close(self) -> None:
        try:
            os.close(self.fd)
        except OSError:
            pass


# ---------------------------------------------------------------- recordings

class FileLink(Link):
    """A .tlog or .mcap recording as a source: its chunks in file order, as fast as they are read."""

    def __init__(self, name: str, path: Path):
        super().__init__(name)
        if not path.is_file():
            raise LinkError(f"cannot open {name}: no such file")
        if path.suffix.lower() == ".tlog":
            from bridge.tlog import read_chunks
        else:
            from bridge.mcap_log import read_chunks
        chunks = iter(read_chunks(path))
        try:  # a file that is not what its name says fails here, not later in a read
            self._first = [next(chunks)]
        except StopIteration:
            self._first = []
        except (ValueError, OSError) as e:
            raise LinkError(f"cannot open {name}: {str(e).splitlines()[0]}") from None
        self._chunks: Iterator[RawChunk] | None = chunks

    @property
    def exhausted(self) -> bool:
        return self._chunks is None

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        out, self._first = self._first, []
        if self._chunks is None:
            time.sleep(timeout)
            return out
        try:
            while len(out) < _FILE_BATCH:
                out.append(next(self._chunks))
        except StopIteration:
            self._chunks = None
        except Exception as e:  # a malformed file: what was read is kept, the rest is reported
            self._chunks = None
            self.drops += 1
            log.error("%s: %s", self.name, str(e).splitlines()[0] if str(e) else type(e).__name__)
        self.chunks_in += len(out)
        return out

    def send(self, data: bytes, sysid: int | None = None) -> bool:
        self.send_failures += 1  # a recording cannot be commanded
        return False

    def close(self) -> None:
        if self._chunks is not None:  # a reader stopped before the end: its file is still open
            self._chunks.close()
            self._chunks = None


# ---------------------------------------------------------------- opening and grouping

def open_link(url: str) -> Link:
    """Open a connection string (see the module docstring); LinkError with a one-line reason if not."""
    url = url.strip()
    for scheme, cls, listen in (("udpin:", UdpLink, True), ("udp:", UdpLink, True),
                                ("udpout:", UdpLink, False), ("tcpin:", TcpLink, True),
                                ("tcp:", TcpLink, False)):
        if url.startswith(scheme):
            host, port = _host_port(url[len(scheme):], url)
            return cls(url, host, port, listen)
    path = Path(url)
    if path.suffix.lower() in (".tlog", ".mcap"):
        return FileLink(url, path)
    if url.startswith("/dev/") or url.upper().startswith("COM"):
        device, sep, baud = url.replace(":", ",").partition(",")
        if sep and not baud.isdigit():
            raise LinkError(f"bad connection string {url!r}: the baud rate must be a number")
        return SerialLink(url, device, int(baud) if baud else 57600)
    raise LinkError(f"bad connection string {url!r}: expected udpin:/udpout:/tcp:/tcpin:HOST:PORT, "
                    "a serial device, or a .tlog/.mcap file")


class LinkSet:
    """Several links read as one: `read` waits on all of them at once."""

    def __init__(self, links: list[Link] | None = None):
        self.links: dict[str, Link] = {}
        for link in links or []:
            self.add(link)

    def add(self, link: Link) -> Link:
        self.links[link.name] = link
        return link

    def read(self, timeout: float = 0.0) -> list[RawChunk]:
        """Chunks from every link that has data, waiting at most `timeout` for the first."""
        out: list[RawChunk] = []
        waiting: dict[int, Link] = {}
        for lk in self.links.values():
            fd = lk.fileno()
            if fd is None:
                out.extend(lk.read(0.0))  # a recording: always ready
            elif fd >= 0:
                waiting[fd] = lk
            else:
                out.extend(lk.read(0.0))  # a dropped TCP client: let it try to reconnect
        if waiting:
            try:
                ready, _, _ = select.select(list(waiting), [], [], 0.0 if out else timeout)
            except (OSError, ValueError):
                ready = []
            for fd in ready:
                out.extend(waiting[fd].read(0.0))
        elif not out and timeout:
            time.sleep(timeout)
        return out

    def send(self, link_name: str, data: bytes, sysid: int | None = None) -> bool:
        link = self.links.get(link_name)
        return link.send(data, sysid) if link is not None else False

    @property
    def exhausted(self) -> bool:
        """Every link is a recording that has been read to its end."""
        return bool(self.links) and all(getattr(lk, "exhausted", False) for lk in self.links.values())

    def close(self) -> None:
        for link in self.links.values():
            link.close()

    def __enter__(self) -> LinkSet:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
