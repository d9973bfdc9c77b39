"""Shared test helpers: free loopback ports, a generated team log, and the ../shared data folder.

Only the tests about real recordings (their counts, their damage) use ../shared/data/tlogs and skip
without it; everything else runs on generated traffic. `TEST_SHARED_DIR=/nonexistent pytest` runs the
suite as a fresh clone without the folder does.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

from bridge.frames import RawChunk
from bridge.synthetic import team_stream
from bridge.tlog import write_chunks
from trust_monitor.sitl_flights import free_udp_port  # noqa: F401  (tests import it from here)

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("TEST_SHARED_DIR") or REPO.parent / "shared")
TEAM_VEHICLES, TEAM_SECONDS = 3, 30.0


def team_chunks() -> list[RawChunk]:
    """A generated 30 s, three-vehicle team (one datagram per frame, a link per vehicle)."""
    return list(team_stream(TEAM_VEHICLES, TEAM_SECONDS))


@pytest.fixture(scope="session")
def team_tlog(tmp_path_factory) -> Path:
    """team_chunks() as a tlog."""
    path = tmp_path_factory.mktemp("team") / "team.tlog"
    write_chunks(team_chunks(), path)
    return path


@pytest.fixture
def tlog_dir() -> Path:
    d = SHARED / "data" / "tlogs"
    if not d.is_dir():
        pytest.skip(f"real telemetry logs not found: {d} (no ../shared folder, or TEST_SHARED_DIR points elsewhere)")
    return d
