"""The operator's command language: every command, its aliases, and one-line errors for bad input."""
from __future__ import annotations

import pytest

from trust_monitor.operator.commands import ACCEPTED, Command, CommandError, parse


@pytest.mark.parametrize("line, want", [
    ("rate 3 1", Command("rate", sysid=3, key=1)),
    ("RATE uav12 5", Command("rate", sysid=12, key=5)),
    ("prefer 2 uav5", Command("prefer", sysid=2, other=5)),
    ("answer 7 4", Command("answer", qid=7, key=4)),
    ("answer Q8 2", Command("answer", qid=8, key=2)),
    ("answer q8 uav5", Command("answer", qid=8, pick=5)),
    ("hold 3", Command("hold", sysid=3)),
    ("Hold uav3", Command("hold", sysid=3)),
    ("loiter 3", Command("hold", sysid=3)),
    ("rtl 4", Command("rtl", sysid=4)),
    ("Return 4", Command("rtl", sysid=4)),
    ("land 1", Command("land", sysid=1)),
    ("Land uav1", Command("land", sysid=1)),
    ("resume 2", Command("resume", sysid=2)),
    ("Mission 2", Command("resume", sysid=2)),
    ("ack 5", Command("ack", sysid=5)),
    ("resolve uav5", Command("resolve", sysid=5)),
    ("why 6", Command("why", sysid=6)),
    ("undo", Command("undo")),
    ("help", Command("help")),
    ("status", Command("status")),
    ("quit", Command("quit")),
    ("exit", Command("quit")),
    ("sleep 2.5", Command("sleep", seconds=2.5)),
    ("  rate 3 2   # looked bad", Command("rate", sysid=3, key=2)),
])
def test_commands(line, want):
    assert parse(line) == want


@pytest.mark.parametrize("line", ["", "   ", "# a comment"])
def test_blank_lines_are_nothing(line):
    assert parse(line) is None


@pytest.mark.parametrize("line, message", [
    ("fly 3", f"unknown command 'fly'; accepted: {ACCEPTED}"),
    ("rate 3", "usage: rate N K"),
    ("rate 3 6", "K must be 1..5, not '6'"),
    ("rate 3 0", "K must be 1..5"),
    ("rate x3 2", "'x3' is not a robot"),
    ("rate 0 2", "'0' is not a robot"),
    ("rate 256 2", "'256' is not a robot"),
    ("prefer 3 3", "two different robots"),
    ("prefer 3", "usage: prefer A B"),
    ("answer z 1", "'z' is not a question"),
    ("answer 7 9", "the answer must be 1..5"),
    ("hold", "usage: hold N"),
    ("Mission", "usage: mission N"),
    ("land 1 2", "usage: land N"),
    ("why", "usage: why N"),
    ("undo 3", "usage: undo"),
    ("sleep soon", "sleep takes 0..3600 seconds"),
])
def test_bad_input_is_one_line(line, message):
    with pytest.raises(CommandError) as err:
        parse(line)
    text = str(err.value)
    assert message in text and "\n" not in text


def test_px4_modes_are_shown_with_qgroundcontrols_names():
    from trust_monitor.operator.commands import qgc_mode

    assert [qgc_mode(m) for m in ("MISSION", "LOITER", "RTL", "LAND", "TAKEOFF")] == \
        ["Mission", "Hold", "Return", "Land", "Takeoff"]
    assert qgc_mode("GUIDED") == "GUIDED" and qgc_mode(None) is None  # ArduPilot's as they are
