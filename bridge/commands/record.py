"""`trust-monitor record [--connect URL ...] [--duration S] [--out FILE]`: MAVLink to an MCAP file.

The bridge alone, no trust: every frame received is recorded exactly as it arrived (/mavlink/rx,
one channel per link), and the robots' state and position (/uav{N}/state, /uav{N}/location, a few
times a second each) as the bridge's ingest sees them, so Foxglove shows the team on a map. Like a
ground station, it asks each robot that appears for its formation slot parameters (FORM_SLOT_N/E/D;
the requests are in /mavlink/tx), so a replay of the file has the slots the live monitor had.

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
from bridge.guidance import Guidance, Sender
from bridge.ingest import Ingest, IngestConfig
from bridge.links import Link, LinkError, LinkSet, UdpLink, open_link
from bridge.mcap_log import Recorder, default_log_path
from bridge.signing import STATE_FILE, keep_timestamps

_STATUS_EVERY_S = 5.0
_PORT_TRIES = 20
_SITL_PORT_SLOTS = 10  # the fake SITL's vehicles above 9 share the 10th API port (as PX4's do)


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    add_run_arguments(parser)


def add_run_arguments(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """What `record` and `live` take alike: --connect, --duration, --out, signing, and the bundled fake
    SITL's --vehicles, --speedup, --seed (the group is returned, for more of its options)."""
    parser.add_argument("--connect", action="append", metavar="URL", default=[],
                        help="a mavutil connection string (udpin:0.0.0.0:14540, tcp:HOST:PORT, a serial "
                             "device, a .tlog/.mcap file); repeat for several links. Default: the fake SITL")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds (default: until Ctrl-C)")
    parser.add_argument("--out", type=Path, metavar="FILE", help="MCAP file to write (default: logs/run-<time>.mcap)")
    add_signing_arguments(parser)
    sitl = parser.add_argument_group("bundled fake SITL (only without --connect)")
    sitl.add_argument("--vehicles", type=int, default=6, help="vehicles to simulate (default %(default)s)")
    sitl.add_argument("--speedup", type=float, default=1.0, help="simulation speed, x real time (default %(default)s)")
    sitl.add_argument("--seed", type=int, default=0, help="scenario seed (default %(default)s)")
    return sitl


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


def open_port_block(n: int, host: str = "127.0.0.1", kernel_time: bool = False) -> tuple[int, list[Link]]:
    """Listen on n consecutive free UDP ports; returns (first port, links). Binding them is the test
    of freedom, so no other process can take one between the choice and the use. `kernel_time`: the
    links stamp chunks with the kernel's receive time (UdpLink; latency benchmarks)."""
    for _ in range(_PORT_TRIES):
        probe = open_link(f"udpin:{host}:0")
        base = probe.local_port
        probe.close()
        links: list[Link] = []
        try:
            for i in range(n):
                port = base + i
                links.append(UdpLink(f"udpin:{host}:{port}", host, port, True, kernel_time=kernel_time)
                             if kernel_time else open_link(f"udpin:{host}:{port}"))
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
                    extra_args: tuple[str, ...] = (), signing_key: str | None = None) -> SitlChild:
    """Start the fake SITL, sending vehicle i's API stream to api_port + i; it dies with us
    (Linux: PR_SET_PDEATHSIG), so a recorder killed hard leaves no simulator behind. `extra_args`
    (faults, a truth file...) are passed on; without a `--truth` in them none is written."""
    truth = [] if "--truth" in extra_args else ["--no-truth"]
    cmd = [sys.executable, "-m", "sitl_fake.cli", "--vehicles", str(vehicles), "--speedup", str(speedup),
           "--seed", str(seed), "--host", "127.0.0.1", "--api-port", str(api_port), "--no-gcs-stream",
           "--bind-api", "0", "--bind-gcs", "0", *truth, "--log-level", "WARNING", *extra_args]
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


class RecordingSession:
    """What `record` and `live` share: the links (or the bundled fake SITL on free loopback ports), an
    Ingest, the Recorder, Guidance (which asks new robots for their slots and sends commands), and
    SIGINT/SIGTERM turned into a stop flag the loop checks. Use it as a context manager; `run` is the
    live loop. `extra_sitl_args` go to the simulator's command line (e.g. faults). With a signing key
    (in `config`, from `signing_options`) the simulator signs, the bridge checks and signs what it
    sends, and the streams' last signing timestamps are kept in the output folder's state file."""

    def __init__(self, args: argparse.Namespace, out: Path, config: IngestConfig = IngestConfig(),
                 extra_sitl_args: tuple[str, ...] = ()):
        self.args = args
        self.out = out
        self.config = config
        self.extra_sitl_args = extra_sitl_args
        self.stop = StopFlag()
        self.links = LinkSet()
        self.child: SitlChild | None = None
        self.sitl_failed = False
        self.ingest = Ingest(config)
        self.recorder: Recorder | None = None
        self.guidance: Guidance | None = None
        self._previous: dict = {}
        self._timestamps = None  # the signing state file's context, while open

    def __enter__(self) -> "RecordingSession":
        # SIGINT and SIGTERM set a flag that the loop checks, rather than raising in the middle of a
        # write; SIGINT explicitly, since a shell's background job starts with it ignored
        def on_signal(signum, frame) -> None:
            self.stop.set(signal.Signals(signum).name)

        self._previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            if self.args.connect:
                for url in self.args.connect:
                    self.links.add(open_link(url))
            else:
                base, opened = open_port_block(min(self.args.vehicles, _SITL_PORT_SLOTS))
                for link in opened:
                    self.links.add(link)
                self.child = start_fake_sitl(self.args.vehicles, self.args.speedup, self.args.seed, base,
                                             self.extra_sitl_args, getattr(self.args, "signing_key", None))
                self.child.watch(self.stop)
            meta = {"links": " ".join(self.links.links), "command": " ".join(sys.argv),
                    "source": "fake SITL" if self.child else "connect"}
            self.out.parent.mkdir(parents=True, exist_ok=True)
            self._timestamps = keep_timestamps(self.ingest.signatures, self.out.parent / STATE_FILE)
            self._timestamps.__enter__()
            self.recorder = Recorder(self.out, metadata=meta)
        except BaseException:
            self._cleanup()
            raise
        # Guidance asks each new robot for its formation slot (FORM_SLOT_*): the request goes to
        # /mavlink/tx and the answer to /mavlink/rx, so a replay sees the slots the live run saw
        self.guidance = Guidance(Sender(self.links, signing_key=self.config.signing_key,
                                        on_tx=self.recorder.write_raw), self.ingest.robots)
        self.ingest.listeners += [self.recorder, self.guidance]
        return self

    def run(self, duration_s: float | None, status=None) -> tuple[RecordSummary, str]:
        """The live loop until the duration, a signal, the simulator's exit or a write error; returns
        the summary and why it stopped."""
        summary = record_links(self.links, self.ingest, self.recorder, duration_s=duration_s, stop=self.stop,
                               status=status)
        return summary, self.stop.reasons[0] if self.stop.is_set() else summary.stopped_by

    def __exit__(self, *exc) -> None:
        self._cleanup()

    def _cleanup(self) -> None:
        if self.recorder is not None:
            self.recorder.close()
        if self._timestamps is not None:
            self._timestamps.__exit__(None, None, None)
            self._timestamps = None
        self.stop.set("end")  # from here on the simulator's exit is ours, not news
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous = {}
        if self.child is not None:
            self.sitl_failed = self.child.stop()
            self.child = None
        self.links.close()


def check_run_arguments(args: argparse.Namespace) -> dict:
    """The checks `record` and `live` share: a positive duration, a sane simulator, a new file, the
    signing arguments; returns the IngestConfig signing fields."""
    if args.duration is not None and not args.duration > 0:  # NaN is not
        raise UsageError("--duration must be positive")
    if not args.connect and (args.vehicles < 1 or not 0 < args.speedup < math.inf):
        raise UsageError("--vehicles must be at least 1 and --speedup positive")
    if args.out is not None and args.out.exists():
        raise UsageError(f"{args.out} exists; choose another --out")
    return signing_options(args, live=True)


@command
def run(args: argparse.Namespace) -> int:
    signing = check_run_arguments(args)
    out = args.out or default_log_path()
    try:
        with RecordingSession(args, out, IngestConfig(**signing)) as session:
            print(f"recording {', '.join(session.links.links)} to {out} (Ctrl-C to stop)", file=sys.stderr)
            summary, why = session.run(args.duration, status=_status)
            recorder = session.recorder
            counts = recorder.message_counts()
    except LinkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    ingest = session.ingest
    robots = ", ".join(f"uav{s}" for s in sorted(ingest.robots)) or "no robots"
    print(f"{out}: {counts.get('/mavlink/rx', 0)} chunks in {summary.seconds:.1f} s ({robots}; "
          f"{ingest.stats.bad_frames} bad frames); stopped by {why}",
          file=sys.stderr)
    if recorder.error is not None:
        print(f"error: {out}: {recorder.error.strerror or recorder.error}; {recorder.dropped} messages "
              "not written", file=sys.stderr)
    if session.sitl_failed or recorder.error is not None:
        return 1
    # what a replay of the finished file holds: proof that it reads back, and the per-robot summary
    print(inspect.render(inspect.summarise(out, IngestConfig(**{**signing, "signing_clock": False}))))
    return 0
