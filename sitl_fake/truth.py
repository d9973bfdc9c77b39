"""Ground truth of a run: one JSON object per line, written as things happen, so escalations can be scored.

Record kinds (field "event"): "start" (the scenario, slots, boot offsets, clock epoch), "fault_onset"
and "fault_end" (the injected fault), "param_set" (a behaviour or limit changed at run time),
"command" (arm, disarm, takeoff, a mode change, and its result; DO_CHANGE_SPEED is a "param_set" of
TM_CRUISE_SPD), "target" (a patrolling team planned its next target), "stop". Every record carries
"t" (simulated seconds since start) and "time_unix_usec" (the simulated clock that SYSTEM_TIME
reports); records about one vehicle also carry "sysid" and its "time_boot_ms".
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import IO


class TruthLog:
    """Appends records to a JSON lines file, flushed per line (a killed run keeps what it wrote)."""

    def __init__(self, path: Path | None):
        self.path = path
        self._file: IO[str] | None = None

    def open(self) -> None:
        """Create the file (and its folder); OSError if it cannot be written."""
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", encoding="utf-8")

    def write(self, record: dict) -> None:
        if self._file is not None:
            self._file.write(json.dumps(record, separators=(",", ":")) + "\n")
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def read_truth(path: Path) -> list[dict]:
    """All records of a truth file (for tests and scoring)."""
    with path.open(encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]
