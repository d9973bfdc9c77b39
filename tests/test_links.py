"""Live links over real sockets, ptys and files; bad connection strings."""
from __future__ import annotations

import os
import socket
import threading

import pytest
from conftest import free_udp_port, team_chunks

from bridge.ingest import Ingest
from bridge.links import FileLink, LinkError, LinkSet, SerialLink, TcpLink, UdpLink, open_link
from bridge.synthetic import SimVehicle
from sitl_fake import FakeSitl, SitlConfig


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udpin_reads_datagrams_and_replies_to_each_systems_own_address():
    port = free_udp_port()
    with open_link(f"udpin:127.0.0.1:{port}") as link:
        assert isinstance(link, UdpLink) and link.name == f"udpin:127.0.0.1:{port}"
        senders = {sysid: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for sysid in (1, 2)}
        for sysid, s in senders.items():
            s.bind(("127.0.0.1", 0))
            s.sendto(SimVehicle(sysid).heartbeat(), ("127.0.0.1", port))
        got = []
        while len(got) < 2:
            got += link.read(1.0)
        assert {c.data[5] for c in got} == {1, 2} and all(c.recv_ns > 0 and not c.tx for c in got)
        assert link.send(b"to-one", sysid=1)
        senders[1].settimeout(2)
        assert senders[1].recv(100) == b"to-one"
        assert link.send(b"to-last")  # no sysid: the last peer, as mavutil does
        last = next(s for s in senders.values() if s.getsockname() == link.last_peer)
        last.settimeout(2)
        assert last.recv(100) == b"to-last"
        for s in senders.values():
            s.close()


def test_udpin_cannot_send_before_hearing_anyone_and_port_in_use_is_an_error():
    port = free_udp_port()
    with open_link(f"udpin:127.0.0.1:{port}") as link:
        assert not link.send(b"x") and link.send_failures == 1
        with pytest.raises(LinkError, match="in use"):
            open_link(f"udpin:127.0.0.1:{port}")


def test_udpout_talks_to_the_fake_sitl_which_answers_back():
    """udpout to a vehicle's bound API port: it streams to whoever spoke to it (the PX4 way)."""
    cfg = SitlConfig(vehicles=1, speedup=5.0, api_port=free_udp_port(), api_ports=1, gcs_port=None,
                     bind_api=0, bind_gcs=0)
    with FakeSitl(cfg) as sim:
        vport = sim.bound_ports[1]["api"]
        with open_link(f"udpout:127.0.0.1:{vport}") as link:
            assert link.send(SimVehicle(250, compid=190, mav_type=6, autopilot=8).heartbeat())
            ing = Ingest()
            for _ in range(50):
                for c in link.read(0.2):
                    ing.feed(c)
                if 1 in ing.robots:
                    break
            assert 1 in ing.robots


def test_tcp_client_reconnects_after_the_other_end_hangs_up():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        server.settimeout(5.0)
        port = server.getsockname()[1]
        with open_link(f"tcp:127.0.0.1:{port}") as client:
            assert isinstance(client, TcpLink)
            conn, _ = server.accept()
            conn.sendall(b"back")
            assert b"".join(c.data for c in client.read(2.0)) == b"back"
            assert client.send(b"hello")
            assert conn.recv(10) == b"hello"
            conn.close()  # the other end hangs up
            for _ in range(20):
                client.read(0.1)
                if client.drops:
                    break
            assert client.drops == 1 and not client.send(b"lost")
            for _ in range(30):  # it tries again after its reconnect pause (1 s)
                client.read(0.1)
                if client.sock is not None:
                    break
            conn, _ = server.accept()  # it came back
            assert client.send(b"again") and conn.recv(10) == b"again"
            conn.close()
    with pytest.raises(LinkError, match="refused"):
        open_link(f"tcp:127.0.0.1:{free_tcp_port()}")


def test_tcpin_serves_a_client():
    port = free_tcp_port()
    with open_link(f"tcpin:127.0.0.1:{port}") as server:
        with socket.create_connection(("127.0.0.1", port)) as client:
            client.sendall(b"hello")
            got = b""
            for _ in range(20):
                got += b"".join(c.data for c in server.read(0.2))
                if got == b"hello":
                    break
            assert got == b"hello"
            assert server.send(b"back") and client.recv(10) == b"back"


def test_serial_link_on_a_pty():
    master, slave = os.openpty()
    try:
        link = open_link(f"{os.ttyname(slave)},115200")
        assert isinstance(link, SerialLink)
        frame = SimVehicle(1).heartbeat()
        os.write(master, frame)
        got = b""
        for _ in range(10):
            got += b"".join(c.data for c in link.read(0.2))
            if len(got) >= len(frame):
                break
        assert got == frame
        assert link.send(b"cmd") and os.read(master, 10) == b"cmd"
        link.close()
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("suffix", [".tlog", ".mcap"])
def test_a_file_that_is_not_what_its_name_says(tmp_path, suffix):
    bad = tmp_path / f"noise{suffix}"
    bad.write_bytes(bytes(range(256)) * 10)
    with pytest.raises(LinkError, match="not a"):
        open_link(str(bad))


def test_recording_as_a_source(team_tlog):
    link = open_link(str(team_tlog))
    assert isinstance(link, FileLink) and link.fileno() is None and not link.send(b"x")
    ing = Ingest()
    with LinkSet([link]) as links:
        while not links.exhausted:
            for c in links.read(0.0):
                ing.feed(c)
    assert ing.stats.frames == len(team_chunks()) and sorted(ing.robots) == [1, 2, 3]


@pytest.mark.parametrize("suffix", [".tlog", ".mcap"])
def test_closing_a_recording_read_in_part_closes_its_file(tmp_path, suffix):
    from bridge.synthetic import team_stream
    from bridge.mcap_log import Recorder
    from bridge.tlog import write_chunks

    path, chunks = tmp_path / f"team{suffix}", list(team_stream(2, 60.0))
    if suffix == ".tlog":
        write_chunks(chunks, path)
    else:
        with Recorder(path) as rec:
            for c in chunks:
                rec.write_raw(c)

    def open_files() -> int:
        return sum(os.path.realpath(f"/proc/self/fd/{fd}") == str(path) for fd in os.listdir("/proc/self/fd"))

    link = open_link(str(path))
    assert len(link.read()) > 0 and not link.exhausted and open_files() > 0
    link.close()
    assert open_files() == 0 and link.exhausted and link.read() == []


@pytest.mark.parametrize("url, why", [
    ("udpin:localhost", "HOST:PORT"),
    ("udpin:127.0.0.1:99999", "HOST:PORT"),
    ("carrier-pigeon", "expected udpin"),
    ("missing.tlog", "no such file"),
    ("/dev/does-not-exist,57600", "No such file"),
    ("/dev/ttyS0,fast", "baud rate must be a number"),
    ("/dev/ttyS0,12345", "unsupported baud"),
])
def test_bad_connection_strings_say_why_in_one_line(url, why):
    with pytest.raises(LinkError, match=why) as e:
        open_link(url)
    assert "\n" not in str(e.value)


def test_linkset_reads_several_links_at_once():
    ports = [free_udp_port() for _ in range(3)]
    links = LinkSet([open_link(f"udpin:127.0.0.1:{p}") for p in ports])
    with links, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for i, p in enumerate(ports):
            s.sendto(SimVehicle(i + 1).heartbeat(), ("127.0.0.1", p))
        got = []
        for _ in range(20):
            got += links.read(0.2)
            if len(got) == 3:
                break
        assert sorted(c.link for c in got) == sorted(f"udpin:127.0.0.1:{p}" for p in ports)
        assert links.send(f"udpin:127.0.0.1:{ports[0]}", b"x", sysid=1)
        assert not links.send("udpin:nowhere:1", b"x")
        assert links.read(0.05) == []  # nothing more: returns after the timeout


def test_read_from_another_thread_while_sending():
    """One thread reads the link while another sends on it: both directions arrive whole."""
    port = free_udp_port()
    vehicle = SimVehicle(1)
    with open_link(f"udpin:127.0.0.1:{port}") as link, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as peer:
        peer.settimeout(5.0)
        peer.bind(("127.0.0.1", 0))
        stop = threading.Event()
        got = []

        def reader():
            while not stop.is_set():
                got.extend(link.read(0.01))

        t = threading.Thread(target=reader)
        t.start()
        try:
            peer.sendto(vehicle.heartbeat(), ("127.0.0.1", port))  # the link learns its peer
            for _ in range(100):
                if got:
                    break
                stop.wait(0.01)
            sent = [b"command %03d" % k for k in range(200)]
            for data in sent:  # the link sends while the reader thread reads it
                assert link.send(data, sysid=1)
                peer.sendto(vehicle.heartbeat(), ("127.0.0.1", port))
            received = [peer.recv(100) for _ in sent]
            for _ in range(100):
                if len(got) == 201:
                    break
                stop.wait(0.02)
        finally:
            stop.set()
            t.join()
    assert received == sent
    assert len(got) == 201 and all(c.data[0] == 0xFD for c in got)
