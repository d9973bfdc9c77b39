"""The bridge's `trust-monitor` subcommands: record, inspect, export-tlog, recover.

Each module exposes `configure(parser)` and `run(args) -> int` (see trust_monitor/cli.py). Errors a
person must act on (a missing file, a file that is not a log) end the command with one line on
stderr and exit status 1; argparse itself exits 2 on bad usage.
"""
from __future__ import annotations

import functools
import logging
import sys
from collections.abc import Callable

from bridge.mcap_log import LogFormatError
from bridge.tlog import TlogFormatError

USER_ERRORS = (OSError, LogFormatError, TlogFormatError)


class UsageError(Exception):
    """Arguments that parse but make no sense together (e.g. output file = input file)."""


def command(run: Callable[..., int]) -> Callable[..., int]:
    """Wrap a subcommand's run(): one-line warnings from the bridge, one-line errors, exit codes."""

    @functools.wraps(run)
    def wrapper(args) -> int:
        logging.basicConfig(level=logging.INFO if getattr(args, "verbose", False) else logging.WARNING,
                            format="%(levelname)s: %(message)s", stream=sys.stderr)
        try:
            return run(args)
        except UsageError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        except USER_ERRORS as err:
            print(f"error: {_one_line(err)}", file=sys.stderr)
            return 1

    return wrapper


def _one_line(err: BaseException) -> str:
    if isinstance(err, OSError) and err.filename is not None:
        return f"{err.filename}: {err.strerror or err}"
    return str(err).splitlines()[0] if str(err) else type(err).__name__
