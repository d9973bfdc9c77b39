"""`trust-monitor study`: teach the monitor an operator's trust from as few answers as possible.

Flies tasks in the bundled fake SITL (in-process, real MAVLink over loopback UDP, each flight
recorded to MCAP under --out), with behaviour parameters set over MAVLink PARAM_SET; asks the operator
to rate robots' windows (1-5) and to compare pairs; trains the two-step STL model; lets active
learning propose feature targets, flies them (six vehicles: up to six targets a flight) through a
parameter mapping calibrated from the flights so far; asks again, until --budget questions were
asked (held-out ones included) or the held-out accuracy stops improving. Writes DIR/model.pt (for
`live --model` and `replay --model`), DIR/feedback.sqlite, DIR/questions.jsonl and DIR/report.md.
Rerun is not used (`--rerun off` is the only mode): the terminal shows each window's summary.
"""
from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

from bridge.commands import UsageError, command
from trust_monitor.bench.runner import positive
from trust_monitor.teaching.answerers import OperatorError, parse_operator
from trust_monitor.teaching.flights import FlightError
from trust_monitor.teaching.loop import Study, StudyConfig
from trust_monitor.teaching import report

QUICK = {"budget": 30, "seconds": 100.0}


def configure(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.add_argument("--operator", metavar="WHO", default=None,
                        help="human (default on a terminal), sim (the reference simulated operator), sim:SEED "
                             "(participant SEED mod 10 of the benchmark's population), or py:FILE:NAME (an object "
                             "or class in FILE with rate(psi) -> 1..5 and prefer(psi_a, psi_b) -> 0|1)")
    parser.add_argument("--unit", choices=("robot", "team"), default="robot",
                        help="robot: rate each robot's 10 s window (default); team: the paper's protocol, one "
                             "rating per team trajectory")
    parser.add_argument("--budget", type=positive, metavar="N",
                        help="questions to ask, held-out ones included (default 60; 30 with --quick)")
    parser.add_argument("--quick", action="store_true", help="CI-sized: budget 30, 100 s flights")
    parser.add_argument("--out", type=Path, metavar="DIR", help="study folder (default logs/study-<time>)")
    parser.add_argument("--rerun", choices=("off",), default="off",
                        help="Rerun viewer: only 'off' is supported (the terminal shows each window)")
    parser.add_argument("--seed", type=int, default=0, help="seed of flights, questions and training (default 0)")
    parser.add_argument("--speedup", type=float, default=100.0, help="simulation speed-up (default %(default)s)")


@command
def run(args: argparse.Namespace) -> int:
    spec = args.operator or ("human" if sys.stdin.isatty() else None)
    if spec is None:
        raise UsageError("--operator is needed when stdin is not a terminal (human, sim, sim:SEED, py:FILE:NAME)")
    if not args.speedup > 0:
        raise UsageError("--speedup must be positive")
    try:
        answerer = parse_operator(spec, args.seed)
    except OperatorError as err:
        raise UsageError(str(err)) from None
    budget = args.budget or (QUICK["budget"] if args.quick else 60)
    try:
        cfg = StudyConfig(unit=args.unit, budget=budget, seed=args.seed, speedup=args.speedup,
                          seconds=QUICK["seconds"] if args.quick else StudyConfig.seconds)
    except ValueError as err:
        raise UsageError(str(err)) from None
    out = args.out or Path("logs") / time.strftime("study-%Y%m%d-%H%M%S")
    if (out / "feedback.sqlite").exists():
        raise UsageError(f"{out} already holds a study; choose another --out")
    study = Study(cfg, answerer, out, progress=True)
    try:
        result = study.run()
    except (OperatorError, FlightError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        study.store.close()
    path = report.write(result, out, "trust-monitor " + shlex.join(sys.argv[1:]))
    scores = report.held_out_scores(result)
    acc = "n/a" if scores["model"] is None else f"{100 * scores['model']:.0f} % (best constant {100 * scores['constant']:.0f} %)"
    print(f"study: {result.asked.count} questions, {result.flights} flights, {result.wall_s:.0f} s; "
          f"held-out accuracy {acc}; stopped: {result.stopped}", file=sys.stderr)
    print(f"wrote {out / 'model.pt' if result.model is not None else '(no model)'}, {out / 'feedback.sqlite'}, {path}")
    return 0
