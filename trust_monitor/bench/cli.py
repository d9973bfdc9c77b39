"""`trust-monitor bench [BENCHMARK] ...`: a benchmark per name, `paper` when none is given.

Each benchmark module exposes HELP, ``configure(parser)`` and ``run(args) -> int``; adding one is one
line in BENCHMARKS. `trust-monitor bench --quick` is `trust-monitor bench paper --quick`. A
benchmark's options go after its name.
"""
from __future__ import annotations

import argparse
import importlib

from bridge.commands import command

# name -> module; the first is the default
BENCHMARKS: dict[str, str] = {
    "paper": "trust_monitor.bench.paper",
    "uncertainty": "trust_monitor.bench.uncertainty",
    "escalation": "trust_monitor.bench.escalation",
    "load": "trust_monitor.bench.load",
    "study": "trust_monitor.bench.study",
}
DEFAULT = next(iter(BENCHMARKS))


def configure(parser: argparse.ArgumentParser) -> None:
    modules = {name: importlib.import_module(module) for name, module in BENCHMARKS.items()}
    modules[DEFAULT].configure(parser)  # `bench [options]` runs the default benchmark
    sub = parser.add_subparsers(dest="benchmark", metavar="BENCHMARK",
                                title=f"benchmarks (default: {DEFAULT})")
    for name, module in modules.items():
        module.configure(sub.add_parser(name, help=module.HELP, description=module.HELP))


@command
def run(args: argparse.Namespace) -> int:
    return importlib.import_module(BENCHMARKS[args.benchmark or DEFAULT]).run(args)
