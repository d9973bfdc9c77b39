"""Counters: every outcome of the simulator's input and output, so bad input is counted, never silent."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass
class Counters:
    datagrams_in: int = 0
    messages_in: int = 0  # valid MAVLink messages received
    bad_frames: int = 0  # garbage bytes, CRC failures, malformed frames
    truncated_frames: int = 0  # a datagram that ended inside a frame
    unknown_messages: int = 0  # well-formed frames of message ids this dialect does not define
    wrong_target: int = 0  # messages addressed to another system or component
    unsigned_rejected: int = 0  # commands, mode changes, parameter and mission writes without a signature
    bad_signature_rejected: int = 0  # the same with a wrong, stale or replayed signature
    lost_to_link_loss: int = 0  # datagrams dropped in or out by an injected link loss
    commands: int = 0  # COMMAND_LONG/COMMAND_INT/SET_MODE handled (acknowledged)
    commands_unsupported: int = 0
    param_sets: int = 0
    handler_errors: int = 0  # a message that made its handler fail (logged): the vehicle carries on
    rejected_params: int = 0  # PARAM_SET/READ of an unknown name or index, or a non-finite value
    messages_sent: int = 0
    datagrams_sent: int = 0
    bytes_sent: int = 0
    send_errors: int = 0  # sendto failures (no route, buffer full): counted, the stream goes on
