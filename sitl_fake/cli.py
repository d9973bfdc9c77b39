"""`sitl-fake`: run a team of fake PX4 multirotors that speak real MAVLink over UDP.

Runs in the foreground until Ctrl-C (or SIGTERM) or until --duration simulated seconds have passed.
Logs to stderr what it serves (ports, system ids, scenario) and, every few seconds, how it runs.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import signal
import sys
import time
from pathlib import Path

from sitl_fake.config import SitlConfig
from sitl_fake.faults import KINDS, FaultSpec
from sitl_fake.scenario import Scenario, ScenarioError
from sitl_fake.telemetry import STREAM_RATES

log = logging.getLogger("sitl_fake")
STATUS_EVERY_S = 10.0  # wall seconds between status lines
SIGNAL_POLL_S = 0.1  # how soon a stop signal is acted on

EPILOG = f"""\
fault specs: SYSID:KIND@ONSET[:MAGNITUDE][+DURATION]   (ONSET, DURATION in simulated seconds)
  e.g. 3:drift@20   3:drift@20:8   2:link_loss@30+15   4:speed_surge@10:2.5+60
  kinds and their magnitude (default):
{chr(10).join(f"    {k.name:16s} {k.unit} (default {k.default:g})" for k in KINDS.values())}

streams (default Hz, simulated time): {", ".join(f"{n} {hz:g}" for n, hz in STREAM_RATES.items())}

ports (PX4 multi-vehicle layout): vehicle i (sysid i+1) binds --bind-gcs+i and --bind-api+i, sends
its GCS stream to --host:--gcs-port and its API stream to --host:--api-port+min(i, --api-ports - 1).
Replies go to the sender; anyone who sends a vehicle MAVLink also gets its stream for 10 s.

The scenario file (JSON), the behaviour parameters (TM_CRUISE_SPD, TM_FORM_ERR, TM_HDG_JIT) and how they
map to the trust features are documented in sitl_fake/README.md; --dump-scenario prints a full example.
"""


def _speedup(text: str) -> float:
    if text in ("max", "inf"):
        return math.inf
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0:
        raise argparse.ArgumentTypeError("must be > 0 (or 'max')")
    return value


def _fault(text: str) -> FaultSpec:
    try:
        return FaultSpec.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _rate(text: str) -> tuple[str, float]:
    name, _, hz = text.partition("=")
    try:
        return name.strip().upper(), float(hz)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected NAME=HZ, e.g. ATTITUDE=20, got {text!r}") from None


def _port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"not a port number: {value}")
    return value


def configure(parser: argparse.ArgumentParser) -> None:
    run = parser.add_argument_group("the run")
    run.add_argument("--vehicles", type=int, default=6, metavar="N", help="number of vehicles, sysid 1..N (default 6)")
    run.add_argument("--seed", type=int, default=0, help="seed of everything random: city, targets, boot times (default 0)")
    run.add_argument("--scenario", type=Path, metavar="FILE", help="scenario JSON file (see sitl_fake/README.md)")
    run.add_argument("--fault", type=_fault, action="append", default=[], metavar="SPEC",
                     help="inject a fault, e.g. 3:drift@20:8 (repeatable; see below)")
    run.add_argument("--speedup", type=_speedup, default=1.0, metavar="X",
                     help="simulated seconds per wall second (default 1; 'max' = as fast as possible)")
    run.add_argument("--duration", type=float, metavar="S", help="stop after S simulated seconds (exit 0)")
    run.add_argument("--truth", type=Path, metavar="FILE",
                     help="ground-truth JSON lines of injected faults (default logs/sitl_truth_<timestamp>.jsonl)")
    run.add_argument("--no-truth", action="store_true", help="do not write a ground-truth file")
    run.add_argument("--dump-scenario", action="store_true", help="print the effective scenario as JSON and exit")
    wire = parser.add_argument_group("the wire")
    wire.add_argument("--signing-key", metavar="KEY",
                      help="MAVLink2 signing key: 64 hex digits, or a passphrase (SHA-256, as MAVProxy); "
                           "unsigned commands and parameter writes are then refused")
    wire.add_argument("--mavlink1", action="store_true", help="speak MAVLink1 instead of MAVLink2")
    wire.add_argument("--host", default="127.0.0.1", help="address the streams are sent to (default 127.0.0.1)")
    wire.add_argument("--gcs-port", type=_port, default=14550, help="all vehicles' GCS streams go here (default 14550)")
    wire.add_argument("--no-gcs-stream", action="store_true", help="send only the API streams")
    wire.add_argument("--api-port", type=_port, default=14540, help="vehicle i's API stream goes to this + min(i, --api-ports - 1) (default 14540)")
    wire.add_argument("--api-ports", type=int, default=10, metavar="K",
                      help="distinct API destination ports (default 10 as PX4; 1 = every vehicle to --api-port)")
    wire.add_argument("--no-api-stream", action="store_true", help="send only the GCS streams")
    wire.add_argument("--bind-host", help="address to bind (default 127.0.0.1 if --host is loopback, else 0.0.0.0)")
    wire.add_argument("--bind-gcs", type=_port, default=18570, help="vehicle i binds this + i for its GCS link (default 18570; 0 = ephemeral)")
    wire.add_argument("--bind-api", type=_port, default=14580, help="vehicle i binds this + i for its API link (default 14580; 0 = ephemeral)")
    wire.add_argument("--rate", type=_rate, action="append", default=[], metavar="NAME=HZ",
                      help="stream rate override in simulated Hz, e.g. ATTITUDE=20 (repeatable; 0 turns a stream off)")
    wire.add_argument("--no-bundle", action="store_true", help="one MAVLink frame per datagram (default: a step's frames share one, as PX4)")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"], help="stderr log level (default INFO)")


def build_config(args: argparse.Namespace) -> SitlConfig:
    """SitlConfig from parsed arguments; ValueError (incl. ScenarioError) with a one-line reason."""
    scenario = Scenario.load(args.scenario) if args.scenario else Scenario()
    if args.no_truth:
        truth = None
    else:
        truth = args.truth or Path("logs") / time.strftime("sitl_truth_%Y%m%d_%H%M%S.jsonl")
    config = SitlConfig(
        vehicles=args.vehicles, seed=args.seed, scenario=scenario, faults=tuple(args.fault), speedup=args.speedup,
        duration=args.duration, signing_key=args.signing_key, mavlink1=args.mavlink1, host=args.host,
        gcs_port=None if args.no_gcs_stream else args.gcs_port, api_port=None if args.no_api_stream else args.api_port,
        api_ports=args.api_ports, bind_host=args.bind_host, bind_gcs=args.bind_gcs, bind_api=args.bind_api,
        truth=truth, rates=dict(args.rate), bundle=not args.no_bundle,
    )
    config.validate()
    return config


def _status(sitl, wall0: float) -> str:
    c = sitl.counters
    wall = max(time.monotonic() - wall0, 1e-9)
    flying = sum(not sitl.vehicle(s).landed for s in sitl.bound_ports)
    return (f"t={sitl.sim_time:.0f} s simulated ({sitl.sim_time / wall:.1f}x), {flying}/{len(sitl.bound_ports)} flying, "
            f"{c.messages_sent / wall:.0f} msg/s out, in: {c.messages_in} ok, {c.bad_frames + c.truncated_frames} bad, "
            f"{c.unsigned_rejected + c.bad_signature_rejected} refused unsigned")


def run(args: argparse.Namespace) -> int:
    from sitl_fake.sim import FakeSitl  # the simulator pulls in scipy; --help stays quick without it

    logging.basicConfig(level=args.log_level, stream=sys.stderr, format="%(asctime)s sitl-fake %(levelname)s %(message)s")
    config = build_config(args)
    if args.dump_scenario:
        scenario = config.scenario.to_json()
        scenario["faults"] = [str(f) for f in config.fault_specs()]
        print(json.dumps(scenario, indent=2))
        return 0
    sitl = FakeSitl(config)

    stop_signals: list[int] = []

    def on_signal(signum, _frame) -> None:
        # no locks in here: a second signal can arrive while this handler runs (a lock taken here,
        # e.g. by Event.set, then deadlocks the process with itself)
        stop_signals.append(signum)

    # explicit handlers: Ctrl-C must work even when started from a script that ignores SIGINT
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    sitl.start()
    wall0 = last_status = time.monotonic()
    while sitl.running and not stop_signals:
        sitl.join(SIGNAL_POLL_S)
        if time.monotonic() - last_status >= STATUS_EVERY_S:
            last_status = time.monotonic()
            log.info("%s", _status(sitl, wall0))
    if stop_signals:
        signum = stop_signals[0]
        log.info("stopping (%s)", "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name)
    sitl.stop()
    log.info("stopped at t=%.1f s simulated", sitl.sim_time)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="sitl-fake", description=__doc__.splitlines()[0], epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    configure(parser)
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (ValueError, ScenarioError) as exc:
        parser.error(str(exc))  # exit 2: the arguments (or the scenario they name) cannot run
    except OSError as exc:
        where = f" ({exc.filename})" if exc.filename else ""
        print(f"sitl-fake: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:  # Ctrl-C during start-up
        return 0
    except RuntimeError as exc:  # the loop failed (a bug): one line here, the traceback is in the log
        print(f"sitl-fake: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
