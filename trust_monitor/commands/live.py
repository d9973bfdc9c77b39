"""`trust-monitor live`: watch the team's trust live and bring the operator only the robots that need them.

With no arguments it starts the bundled fake SITL (six vehicles) with two faults, so there is
something to see (uav2 stalls at 30 s, uav5's heading goes erratic at 40 s; `--fault` replaces them,
`--fault none` flies a healthy team), scores every robot's 10 s window once a second with the trust
model (the bundled one, or `--model`), escalates the robots whose trust is confidently low, whose
link is lost or whose battery is critical, and prints each escalation as it opens and closes plus a
per-robot line every few seconds. Everything is recorded in one MCAP file (`--out`, default
logs/run-<time>.mcap: raw MAVLink, states, trust, escalations, questions); the simulator's ground
truth goes beside it (<run>.truth.jsonl). `--connect URL` (repeatable) watches real vehicles or a
PX4/ArduPilot SITL instead. Ctrl-C, SIGTERM or the end of `--duration` finish the file cleanly.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from bridge.commands import UsageError, add_signing_arguments, command
from bridge.commands.record import RecordingSession, check_run_arguments
from bridge.ingest import IngestConfig
from bridge.links import LinkError
from bridge.mcap_log import default_log_path
from sitl_fake.faults import FaultSpec
from trust_monitor.default_model import load_model
from trust_monitor.monitor import McapSink, TrustMonitor
from trust_monitor.scoring import TrustRecord
from trust_monitor.summary import RunSummary

DEFAULT_FAULTS = ("2:stall@30", "5:erratic_heading@40")
_STATUS_EVERY_S = 5.0


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--connect", action="append", metavar="URL", default=[],
                        help="a mavutil connection string (udpin:0.0.0.0:14540, tcp:HOST:PORT, a serial device, "
                             "a .tlog/.mcap file); repeat for several links. Default: the bundled fake SITL")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S wall seconds (default: Ctrl-C)")
    parser.add_argument("--model", type=Path, metavar="M", help="a model file (default: the bundled model)")
    parser.add_argument("--out", type=Path, metavar="FILE", help="MCAP file to write (default: logs/run-<time>.mcap)")
    parser.add_argument("--no-prompt", action="store_true", help="no operator input (the monitor only prints)")
    add_signing_arguments(parser)
    sitl = parser.add_argument_group("bundled fake SITL (only without --connect)")
    sitl.add_argument("--vehicles", type=int, default=6, help="vehicles to simulate (default %(default)s)")
    sitl.add_argument("--speedup", type=float, default=1.0, help="simulation speed, x real time (default %(default)s)")
    sitl.add_argument("--seed", type=int, default=0, help="scenario seed (default %(default)s)")
    sitl.add_argument("--fault", action="append", metavar="SPEC", default=[],
                      help="SYSID:KIND@ONSET[:MAGNITUDE][+DURATION] as sitl-fake takes it (repeatable; replaces "
                           f"the default faults {' '.join(DEFAULT_FAULTS)}; 'none' for a healthy team)")


def fault_args(specs: list[str], vehicles: int) -> tuple[str, ...]:
    """--fault values -> the simulator's arguments; UsageError with the reason for a bad one."""
    chosen = list(DEFAULT_FAULTS) if not specs else [] if specs == ["none"] else specs
    out: list[str] = []
    for text in chosen:
        try:
            spec = FaultSpec.parse(text)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if spec.sysid > vehicles:
            if not specs:
                continue  # a default fault for a vehicle a small team does not have
            raise UsageError(f"--fault {text}: there are only {vehicles} vehicles")
        out += ["--fault", str(spec)]
    return tuple(out)


class Console:
    """A monitor sink for the terminal: escalations as they open and close, questions, and a line
    per robot every few seconds. Times are team time since the first hop."""

    def __init__(self, out=sys.stdout, every_s: float = _STATUS_EVERY_S):
        self.out = out
        self.every_s = every_s
        self.t0: float | None = None
        self._next = time.monotonic() + every_s

    def _t(self, t: float) -> str:
        if self.t0 is None:
            self.t0 = t
        return f"[{t - self.t0:7.1f} s]"

    def on_trust(self, t: float, records: list[TrustRecord]) -> None:
        stamp = self._t(t)
        if time.monotonic() < self._next:
            return
        self._next = time.monotonic() + self.every_s
        print(f"{stamp} " + "  ".join(_robot_cell(r) for r in records), file=self.out, flush=True)

    def on_escalation(self, e: dict) -> None:
        if e["event"] == "open":
            trust = "" if e["trust"] is None else f" trust {e['trust']:+.2f}"
            driver = f", driver {e['driver']}" if e.get("driver") else ""
            print(f"{self._t(e['opened_t'])} ESCALATION #{e['id']} uav{e['sysid']}: {e['reason']}{trust}{driver}",
                  file=self.out, flush=True)
        else:
            print(f"{self._t(e['closed_t'])} closed #{e['id']} uav{e['sysid']} {e['reason']}: {e['how']} after "
                  f"{e['closed_t'] - e['opened_t']:.0f} s", file=self.out, flush=True)

    def on_question(self, q: dict) -> None:
        robots = " and ".join(f"uav{s}" for s in q["sysids"])
        ask = f"rate {robots}'s last 10 s (1-5)" if q["kind"] == "rate" else f"which did you trust more, {robots}?"
        print(f"{self._t(q['t'])} Q{q['id']}: {ask}", file=self.out, flush=True)


def _robot_cell(r: TrustRecord) -> str:
    if r.trust is None:
        return f"uav{r.sysid} {r.state:>9}"
    flag = "!" if r.upper is not None and r.upper < -0.25 else " "
    return f"uav{r.sysid} {r.trust:+.2f}{flag}{'' if r.state == 'flying' else ' ' + r.state}"


@command
def run(args: argparse.Namespace) -> int:
    signing = check_run_arguments(args)
    if args.connect and args.fault:
        raise UsageError("--fault is for the bundled fake SITL; it cannot be used with --connect")
    faults = () if args.connect else fault_args(args.fault, args.vehicles)
    try:
        model = load_model(args.model)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    out = args.out or default_log_path()
    sitl_args = faults if args.connect else faults + ("--truth", str(out.with_suffix(".truth.jsonl")))
    console, summary = Console(), RunSummary()
    try:
        with RecordingSession(args, out, IngestConfig(**signing), extra_sitl_args=sitl_args) as session:
            monitor = TrustMonitor(model, session.ingest, [McapSink(session.recorder, session.ingest), summary,
                                                           console])
            session.ingest.listeners.append(monitor)
            source = ", ".join(session.links.links) if args.connect else \
                f"the bundled fake SITL ({args.vehicles} vehicles at {args.speedup:g}x; faults " \
                f"{' '.join(faults[1::2]) or 'none'})"
            print(f"watching {source} with model {model.version}; recording to {out} (Ctrl-C to stop)",
                  file=sys.stderr)
            run_summary, why = session.run(args.duration)
            session.ingest.finish()  # the last windows are scored too, as a replay of the file scores them
            recorder = session.recorder
    except LinkError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(summary.render(console.t0))
    print(f"{out}: {run_summary.seconds:.1f} s, {len(session.ingest.robots)} robots; stopped by {why}. "
          f"Re-score it with: trust-monitor replay {out}", file=sys.stderr)
    if recorder.error is not None:
        print(f"error: {out}: {recorder.error.strerror or recorder.error}; {recorder.dropped} messages "
              "not written", file=sys.stderr)
        return 1
    return 1 if session.sitl_failed else 0
