"""Shared test helpers: free loopback ports and the ../shared data folder."""
from __future__ import annotations

import socket
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (the kernel picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def tlog_dir() -> Path:
    d = SHARED / "data" / "tlogs"
    if not d.is_dir():
        pytest.skip(f"real telemetry logs not found: {d} (the ../shared folder is absent)")
    return d
