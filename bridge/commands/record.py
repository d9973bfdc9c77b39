"""`trust-monitor record [--connect URL ...] [--duration S] [--out FILE]`: MAVLink to an MCAP file.

The bridge alone, no trust: every frame received is recorded exactly as it arrived (/mavlink/rx,
one channel per link), and the robots' state and position (/uav{N}/state, /uav{N}/location, a few
times a second each) as the bridge's ingest sees them, so Foxglove shows the team on a map.

Without --connect it starts the bundled fake SITL (`python -m sitl_fake.cli`) on free loopback ports
and records its API streams (signed with --signing-key, if given). With a signing key the last
signing timestamp of each stream is kept in `signing-state.json` in the output's folder (loaded at
start, saved every 5 s and at the end), so frames captured before a restart are replays after it. Ctrl-C (or SIGTERM, or the end of --duration) stops the recording and
finishes the file; a recorder killed harder loses at most the last half second
(`trust-monitor recover` rebuilds the file; replay and inspect read it as it is). At the end it
prints what `trust-monitor inspect` says of the finished file.
"""
from __future__ import annotations

import argparse
import ctypes
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from bridge.commands import UsageError, add_signing_arguments, command, inspect, signing_options
from bridge.ingest import Ingest, IngestConfig
from bridge.links import Link, LinkError, LinkSet, open_link
from bridge.mcap_log import Recorder, default_log_path
from bridge.signing import STATE_FILE, keep_timestamps

_STATUS_EVERY_S = 5.0
_PORT_TRIES = 20
_SITL_PORT_SLOTS = 10  # the fake SITL's vehicles above 9 share the 10th API port (as PX4's do)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--connect", action="append", metavar="URL", default=[],
                        help="a mavutil connection string (udpin:0.0.0.0:14540, tcp:HOST:PORT, a serial "
                             "device, a .tlog/.mcap file); repeat for several links. Default: the fake SITL")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.add_argument("--out", type=Path, metavar="FILE", help="MCAP file to write (default: logs/run-<time>.mcap)")
    add_signing_arguments(parser)
    sitl = parser.add_argument_group("bundled fake SITL (only without --connect)")
    sitl.add_argument("--vehicles", type=int, default=6, help="vehicles to simulate (default %(default)s)")
    sitl.add_argument("--speedup", type=float, default=1.0, help="simulation speed, x real time (default %(default)s)")
    sitl.add_argument("--seed", type=int, default=0, help="scenario seed (default %(default)s)")


@dataclass
class RecordSummary:
    chunks: int = 0
    seconds: float = 0.0
    stopped_by: str = "end"  # "end" (recordings read) | "stop" (the event) | "duration" | "interrupt" | "a write error"


def record_links(links: LinkSet, ingest: Ingest, recorder: Recorder, *, duration_s: float | None = None,
                 stop: StopFlag | threading.Event | None = None, status=None) -> RecordSummary:
    """The live loop: every chunk from the links is recorded, then fed to the ingest (whose listeners,
    the recorder among them, see the states). Ends at `duration_s`, when `stop` is set (checked at
    least every 0.1 s), when every link is an exhausted recording, or on KeyboardInterrupt."""
    summary = RecordSummary()
    t0 = time.monotonic()
    next_status = t0 + _STATUS_EVERY_S
    try:
        while True:
            if stop is not None and stop.is_set():
                summary.stopped_by = "stop"
                break
            now = time.monotonic()
            if duration_s is not None and now - t0 >= duration_s:
                summary.stopped_by = "duration"
                break
            if links.exhausted:
                break
            if recorder.error is not None:
                summary.stopped_by = "a write error"
                break
            chunks = links.read(0.1)
            for chunk in chunks:
                recorder.write_raw(chunk)
                ingest.feed(chunk)
            summary.chunks += len(chunks)
            if not chunks:
                ingest.tick(time.time_ns())  # silent links still go stale
            if status is not None and now >= next_status:
                next_status = now + _STATUS_EVERY_S
                status(now - t0, summary, ingest)
    except KeyboardInterrupt:
        summary.stopped_by = "interrupt"
    summary.seconds = time.monotonic() - t0
    return summary


def open_port_block(n: int, host: str = "127.0.0.1") -> tuple[int, list[Link]]:
    """Listen on n consecutive free UDP ports; returns (first port, links). Binding them is the test
    of freedom, so no other process can take one between the choice and the use."""
    for _ in range(_PORT_TRIES):
        probe = open_link(f"udpin:{host}:0")
        base = probe.local_port
        probe.close()
        links: list[Link] = []
        try:
            for i in range(n):
                links.append(open_link(f"udpin:{host}:{base + i}"))
            return base, links
        except LinkError:
            for link in links:
                link.close()
    raise LinkError(f"no block of {n} free UDP ports found on {host}")


class StopFlag:
    """Why the recording should stop. Lock-free, so a signal handler may set it: a threading.Event
    takes a lock, and a second signal arriving inside the handler then deadlocks the process."""

    def __init__(self) -> None:
        self.reasons: list[str] = []

    def set(self, reason: str) -> None:
        self.reasons.append(reason)

    def is_set(self) -> bool:
        return bool(self.reasons)


@dataclass
class SitlChild:
    """The bundled fake SITL as a child process; its stderr is kept in `log`, shown only if it fails."""

    proc: subprocess.Popen
    log: BinaryIO

    def watch(self, stop: "StopFlag") -> None:
        """Set `stop` if the simulator exits by itself: there is nothing left to record."""

        def wait() -> None:
            self.proc.wait()
            if not stop.is_set():
                stop.set("the fake SITL exiting")

        threading.Thread(target=wait, name="sitl-watch", daemon=True).start()

    def stop(self) -> bool:
        """Stop it; if it had failed by itself, show the last line it wrote and return True."""
        died = self.proc.poll()
        if died is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        elif died != 0:
            self.log.seek(0)
            lines = self.log.read().decode(errors="replace").strip().splitlines()
            print(f"error: the fake SITL exited with status {died}" + (f": {lines[-1]}" if lines else ""),
                  file=sys.stderr)
        self.log.close()
        return bool(died)


def start_fake_sitl(vehicles: int, speedup: float, seed: int, api_port: int,
                    signing_key: str | None = None) -> SitlChild:
    """Start the fake SITL, sending vehicle i's API stream to api_port + i; it dies with us
    (Linux: PR_SET_PDEATHSIG), so a recorder killed hard leaves no simulator behind."""
    cmd = [sys.executable, "-m", "sitl_fake.cli", "--vehicles", str(vehicles), "--speedup", str(speedup),
           "--seed", str(seed), "--host", "127.0.0.1", "--api-port", str(api_port), "--no-gcs-stream",
           "--bind-api", "0", "--bind-gcs", "0", "--no-truth", "--log-level", "WARNING"]
    if signing_key:
        cmd += ["--signing-key", signing_key]
    log = tempfile.TemporaryFile()
    return SitlChild(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stderr=log, preexec_fn=_die_with_parent), log)


def _die_with_parent() -> None:
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass  # not Linux: the child is stopped in `finally` instead


def _status(elapsed: float, summary: RecordSummary, ingest: Ingest) -> None:
    robots = ingest.robots
    stale = sum(1 for r in robots.values() if r.link.stale)
    print(f"  {elapsed:6.0f} s  {summary.chunks} chunks  {len(robots)} robots ({stale} stale)  "
          f"{ingest.stats.bad_frames} bad frames", file=sys.stderr)


@command
def run(args: argparse.Namespace) -> int:
    if args.duration is not None and not args.duration > 0:  # NaN is not
        raise UsageError("--duration must be positive")
    if not args.connect and (args.vehicles < 1 or not 0 < args.speedup < math.inf):
        raise UsageError("--vehicles must be at least 1 and --speedup positive")
    out = args.out or default_log_path()
    if args.out is not None and args.out.exists():
        raise UsageError(f"{args.out} exists; choose another --out")
    signing = signing_options(args, live=True)
    # SIGINT and SIGTERM set a flag that the loop checks, rather than raising in the middle of a
    # write; SIGINT explicitly, since a shell's background job starts with it ignored
    stop = StopFlag()

    def on_signal(signum, frame) -> None:
        stop.set(signal.Signals(signum).name)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    child = None
    sitl_failed = False
    links = LinkSet()
    try:
        if args.connect:
            for url in args.connect:
                links.add(open_link(url))
        else:
            base, opened = open_port_block(min(args.vehicles, _SITL_PORT_SLOTS))
            for link in opened:
                links.add(link)
            child = start_fake_sitl(args.vehicles, args.speedup, args.seed, base, args.signing_key)
            child.watch(stop)
        ingest = Ingest(IngestConfig(**signing))
        meta = {"links": " ".join(links.links), "command": " ".join(sys.argv),
                "source": "fake SITL" if child else "connect"}
        out.parent.mkdir(parents=True, exist_ok=True)
        print(f"recording {', '.join(links.links)} to {out} (Ctrl-C to stop)", file=sys.stderr)
        with keep_timestamps(ingest.signatures, out.parent / STATE_FILE), \
                Recorder(out, metadata=meta) as recorder:
            ingest.listeners.append(recorder)
            summary = record_links(links, ingest, recorder, duration_s=args.duration, stop=stop, status=_status)
            why = stop.reasons[0] if stop.is_set() else summary.stopped_by
            counts = recorder.message_counts()
    except LinkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        stop.set("end")  # from here on the simulator's exit is ours, not news
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if child is not None:
            sitl_failed = child.stop()
        links.close()
    robots = ", ".join(f"uav{s}" for s in sorted(ingest.robots)) or "no robots"
    print(f"{out}: {counts.get('/mavlink/rx', 0)} chunks in {summary.seconds:.1f} s ({robots}; "
          f"{ingest.stats.bad_frames} bad frames); stopped by {why}",
          file=sys.stderr)
    if recorder.error is not None:
        print(f"error: {out}: {recorder.error.strerror or recorder.error}; {recorder.dropped} messages "
              "not written", file=sys.stderr)
    if sitl_failed or recorder.error is not None:
        return 1
    # what a replay of the finished file holds: proof that it reads back, and the per-robot summary
    print(inspect.render(inspect.summarise(out, IngestConfig(**{**signing, "signing_clock": False}))))
    return 0
