"""The operator's command language, parsed without side effects.

    rate N K       robot N's last 10 s, K = 1..5 (1 = no trust, 5 = full trust)
    prefer A B     robot A's last 10 s was more trustworthy than robot B's
    answer Q K     question Q: K = 1..5 for a rate question; for a prefer question 1 or 2 (the first or
                   second robot it names), or the robot itself (uavN, or its number if not 1 or 2)
    hold N | rtl N | land N | resume N     guidance; also as QGC names PX4's modes: Hold, Return, Land,
                   Mission (mission = resume, return = rtl)
    ack N          seen the robot's escalation (it stays open)
    resolve N      close the robot's escalation (handled)
    why N          features, band, the nearest labelled examples
    status         the robots' lines again
    undo           withdraw your last rating, preference or answer
    sleep S        (scripts) wait S seconds before the next line
    help | quit

Robots are numbers (their MAVLink system id) or `uavN`; questions `7` or `Q7`; words in any case.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

GUIDANCE = {"hold": "hold", "loiter": "hold", "rtl": "rtl", "return": "rtl", "land": "land",
            "resume": "resume", "mission": "resume"}
ROBOT_ONLY = ("ack", "resolve", "why")
NO_ARGS = ("undo", "help", "quit", "exit", "status")
COMMAND_WORDS = sorted({"rate", "prefer", "answer", "sleep", *GUIDANCE, *ROBOT_ONLY, *NO_ARGS})

ACCEPTED = ("rate N K | prefer A B | answer Q K | hold N | rtl N | land N | resume N | ack N | resolve N | "
            "why N | status | undo | help | quit")
HELP = __doc__.split("\n\n")[1]

_ROBOT = re.compile(r"(?:uav)?(\d{1,3})", re.IGNORECASE)
_QUESTION = re.compile(r"q?(\d{1,9})", re.IGNORECASE)


class CommandError(ValueError):
    """A line that is not a command; the message is the one line to show."""


@dataclass(frozen=True)
class Command:
    name: str  # rate | prefer | answer | hold | rtl | land | resume | ack | resolve | why | status | undo
    #            | sleep | help | quit
    sysid: int | None = None  # the robot (prefer: A)
    other: int | None = None  # prefer: B
    key: int | None = None  # rate: 1..5; answer: 1..5 or 1..2
    qid: int | None = None  # answer: the question
    pick: int | None = None  # answer: the robot named as uavN
    seconds: float | None = None  # sleep


def robot(word: str) -> int:
    m = _ROBOT.fullmatch(word)
    if m is None or not 1 <= int(m.group(1)) <= 255:
        raise CommandError(f"'{word}' is not a robot: give its number or uavN (1..255)")
    return int(m.group(1))


def _key(word: str, high: int, what: str) -> int:
    if not word.isdigit() or not 1 <= int(word) <= high:
        raise CommandError(f"{what} must be 1..{high}, not '{word}'")
    return int(word)


def parse(line: str) -> Command | None:
    """One line -> a Command, None for a blank line or a comment (#...); CommandError otherwise."""
    words = line.split("#", 1)[0].split()
    if not words:
        return None
    name, args = words[0].lower(), words[1:]
    if name not in COMMAND_WORDS:
        raise CommandError(f"unknown command '{words[0]}'; accepted: {ACCEPTED}")

    def need(n: int, usage: str) -> None:
        if len(args) != n:
            raise CommandError(f"usage: {usage}")

    if name in NO_ARGS:
        need(0, name)
        return Command("quit" if name == "exit" else name)
    if name in GUIDANCE:
        need(1, f"{name} N (a robot: 3 or uav3)")
        return Command(GUIDANCE[name], sysid=robot(args[0]))
    if name in ROBOT_ONLY:
        need(1, f"{name} N (a robot: 3 or uav3)")
        return Command(name, sysid=robot(args[0]))
    if name == "rate":
        need(2, "rate N K (robot N's last 10 s; K = 1 no trust .. 5 full trust)")
        return Command("rate", sysid=robot(args[0]), key=_key(args[1], 5, "K"))
    if name == "prefer":
        need(2, "prefer A B (robot A's last 10 s more trustworthy than B's)")
        a, b = robot(args[0]), robot(args[1])
        if a == b:
            raise CommandError("prefer needs two different robots")
        return Command("prefer", sysid=a, other=b)
    if name == "answer":
        need(2, "answer Q K (K = 1..5 for a rate question; 1, 2 or uavN for a prefer question)")
        m = _QUESTION.fullmatch(args[0])
        if m is None:
            raise CommandError(f"'{args[0]}' is not a question: give its number, e.g. 7 or Q7")
        if args[1].lower().startswith("uav"):
            return Command("answer", qid=int(m.group(1)), pick=robot(args[1]))
        return Command("answer", qid=int(m.group(1)), key=_key(args[1], 5, "the answer"))
    # sleep
    need(1, "sleep S (seconds)")
    try:
        seconds = float(args[0])
    except ValueError:
        seconds = -1.0
    if not 0 <= seconds <= 3600:
        raise CommandError(f"sleep takes 0..3600 seconds, not '{args[0]}'")
    return Command("sleep", seconds=seconds)


# PX4 flight modes as pymavlink names them -> as QGroundControl shows them (the names operators know)
QGC_MODES = {"MISSION": "Mission", "LOITER": "Hold", "RTL": "Return", "LAND": "Land", "TAKEOFF": "Takeoff",
             "OFFBOARD": "Offboard", "POSCTL": "Position", "ALTCTL": "Altitude", "MANUAL": "Manual",
             "STABILIZED": "Stabilized", "ACRO": "Acro", "RTGS": "Return to GCS", "FOLLOWME": "Follow Me"}


def qgc_mode(mode: str | None) -> str | None:
    """A mode name as QGroundControl shows it for PX4 (others, e.g. ArduPilot's, as they are)."""
    return None if mode is None else QGC_MODES.get(mode, mode)
