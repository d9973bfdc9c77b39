"""The bridge's `trust-monitor` subcommands: record, inspect, export-tlog, recover.

Each module exposes `configure(parser)` and `run(args) -> int` (see trust_monitor/cli.py). Errors a
person must act on (a missing file, a file that is not a log) end the command with one line on
stderr and exit status 1; argparse itself exits 2 on bad usage.
"""
from __future__ import annotations

import argparse
import functools
import logging
import sys
from collections.abc import Callable

from bridge.mcap_log import LogFormatError
from bridge.signing import parse_signing_key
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


SIGNING_HELP = """MAVLink2 signing of what is received. No key: signatures are carried, not checked. \
--signing-key alone: signed frames are checked (wrong or replayed signatures dropped and counted); \
unsigned frames and MAVLink1 are accepted and counted. With --require-signing: only correctly \
signed MAVLink2 frames are used; unsigned, MAVLink1, wrongly signed and replayed frames are counted \
and dropped before they reach robots, windows, link health or guidance."""


def add_signing_arguments(parser: argparse.ArgumentParser) -> None:
    """--signing-key and --require-signing, for every command that reads MAVLink."""
    group = parser.add_argument_group("signing", SIGNING_HELP)
    group.add_argument("--signing-key", metavar="KEY",
                       help="64 hex digits, or a passphrase (SHA-256, as MAVProxy); commands that send sign with it")
    group.add_argument("--require-signing", action="store_true",
                       help="use only correctly signed frames (needs --signing-key)")


def signing_options(args: argparse.Namespace, live: bool) -> dict:
    """IngestConfig fields for the signing arguments. `live`: the links are live, so new signing
    streams are also judged against the wall clock (off for recordings, whose frames are old)."""
    if args.require_signing and not args.signing_key:
        raise UsageError("--require-signing needs --signing-key")
    if not args.signing_key:
        return {}
    try:
        key = parse_signing_key(args.signing_key)
    except ValueError as err:
        raise UsageError(f"--signing-key: {err}") from None
    return {"signing_key": key, "require_signing": args.require_signing, "signing_clock": live}
