"""Per-robot features isolate the faulty robot: flown fake-SITL data, over real UDP, through the bridge.

Six vehicles fly the same seed with and without one fault; window by window (same robot, same t_end)
the other robots' features must not move (trust_monitor/README.md "Features"). The first corner of
the route (seed 0) comes at about 35–45 s, so faults set in at 35 s, during the turn.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sitl_fake import Scenario
from trust_monitor import features as F
from trust_monitor.bench.isolation import Flight, fly, hop_psi, mean_centroid_psi

UNTIL_S = 62.0
ONSET_S = 35.0
SPEEDUP = 60.0
# fault kind -> the robot that has it (a different one each time)
FAULTS = {"stall": 2, "drift": 3, "speed_surge": 4, "gps_glitch": 5, "erratic_heading": 6, "link_loss": 1}
LIMITS = np.array([0.3, 0.5, 0.02])  # avg_speed m/s, formation_error m, heading_variance


def slotted(flight: Flight) -> dict[tuple[int, float], object]:
    """The windows whose team slots are all known (the parameters have been read back), by (sysid, t_end)."""
    return {(w.sysid, w.t_end): w for w in flight.windows
            if w.slots_ned is not None and np.isfinite(w.slots_ned).all()}


def paired(a: Flight, b: Flight, b_slotted: bool = True) -> list[tuple]:
    """(sysid, t_end − epoch, window a, window b) for the windows both flights have at the same
    sample instants (with every slot known; in b too unless `b_slotted` is False); most must be
    (else telemetry was lost and the comparison means little)."""
    wa = slotted(a)
    wb = slotted(b) if b_slotted else {(w.sysid, w.t_end): w for w in b.windows}
    common = [k for k in wa if k in wb]
    same = [k for k in common if np.array_equal(wa[k].t, wb[k].t)]
    assert len(common) > 100 and len(same) >= 0.9 * len(common), \
        f"only {len(same)} of {len(common)} windows have the same samples in both flights"
    return [(s, t - a.epoch_unix, wa[(s, t)], wb[(s, t)]) for s, t in same]


@pytest.fixture(scope="module")
def flights():
    """flights(kind): the flight with that fault (None: healthy), flown once per module."""
    done: dict[str | None, Flight] = {}

    def get(kind: str | None) -> Flight:
        if kind not in done:
            faults = [] if kind is None else [f"{FAULTS[kind]}:{kind}@{ONSET_S:g}"]
            done[kind] = fly(faults, until_s=UNTIL_S, speedup=SPEEDUP)
        return done[kind]
    return get


@pytest.fixture(scope="module")
def healthy(flights) -> Flight:
    return flights(None)


@pytest.mark.parametrize("kind", sorted(FAULTS))
def test_a_fault_on_one_robot_moves_only_that_robots_features(flights, healthy, kind):
    sysid, flight = FAULTS[kind], flights(kind)
    psi_h, psi_f = hop_psi(healthy.windows), hop_psi(flight.windows)
    moved, old_moved = np.zeros(3), 0.0
    pairs = paired(healthy, flight)
    assert max(t for s, t, _, _ in pairs if s != sysid) > ONSET_S + 20  # the others after the onset
    for s, t, wh, wf in pairs:
        d = np.abs(psi_f[(s, wf.t_end)] - psi_h[(s, wh.t_end)])
        if s == sysid:
            moved = np.fmax(moved, d)
        else:
            assert np.all(d < LIMITS), f"{kind} on uav{sysid} moved uav{s}'s features by {d} at {t:.0f} s"
            old_moved = max(old_moved, abs(mean_centroid_psi(wf)[0] - mean_centroid_psi(wh)[0]))
    if kind == "link_loss":  # it drops out: no windows of it after the onset (plus the gap allowance)
        assert not [w for w in flight.windows if w.sysid == sysid and w.t_start - flight.epoch_unix > ONSET_S + 3]
        return
    # the fault itself shows (else this flight tests nothing) ...
    feature = 2 if kind == "erratic_heading" else 1
    assert moved[feature] > 3 * LIMITS[feature], f"{kind} did not move uav{sysid}'s own features: {moved}"
    if kind != "erratic_heading":  # ... and the mean centroid would have moved the others
        assert old_moved > LIMITS[1]


def corner_windows(flight: Flight) -> list[float]:
    """t_end of the hops whose team course (mean velocity over robots) turns by 80° or more."""
    hops: dict[float, list] = {}
    for w in flight.windows:
        hops.setdefault(w.t_end, []).append(w)
    out = []
    for t_end, ws in hops.items():
        v0 = np.mean([w.vel_ned[0, :2] for w in ws], axis=0)
        v1 = np.mean([w.vel_ned[-1, :2] for w in ws], axis=0)
        turn = abs((np.arctan2(v1[1], v1[0]) - np.arctan2(v0[1], v0[0]) + np.pi) % (2 * np.pi) - np.pi)
        if len(ws) == 6 and min(np.hypot(*v0), np.hypot(*v1)) > 1.0 and turn > np.radians(80):
            out.append(t_end)
    return out


def test_a_formation_turning_a_corner_keeps_every_heading_variance_low(healthy):
    corners = corner_windows(healthy)
    assert len(corners) >= 3, "the route's first corner is not in the flight"
    psi = hop_psi(healthy.windows)
    raw = []
    for w in healthy.windows:
        if w.t_end in corners:
            assert psi[(w.sysid, w.t_end)][2] < 0.05, f"uav{w.sysid} at {w.t_end - healthy.epoch_unix:.0f} s"
            raw.append(F.circular_variance(w.heading))
    assert max(raw) > 0.05  # the raw heading variance would have flagged the turn


def test_erratic_heading_lifts_that_robots_heading_variance(flights):
    sysid, flight = FAULTS["erratic_heading"], flights("erratic_heading")
    psi = hop_psi(flight.windows)
    after = [psi[(w.sysid, w.t_end)][2] for w in flight.windows
             if w.sysid == sysid and w.t_start - flight.epoch_unix >= ONSET_S + 3]  # the sway grows in 2 s
    assert len(after) >= 10 and min(after) > 0.3


def test_a_robot_without_a_slot_gets_the_fallback_never_nan(healthy):
    # the slots as the SITL has them, except uav6's: it flies with no slot known to the bridge
    slots = dict(enumerate(Scenario().formation(6)[:5], start=1))
    flight = fly(until_s=UNTIL_S, speedup=SPEEDUP, slots=slots)
    psi = hop_psi(flight.windows)
    late = [w for w in flight.windows if w.t_start - flight.epoch_unix > 20]
    assert late and all(np.isnan(w.slots_ned[w.team_sysids.index(6)]).all() for w in late)
    assert all(np.isfinite(psi[(w.sysid, w.t_end)]).all() for w in flight.windows)
    # healthy, it keeps its place: the fallback (own mean offset from the team) reads its steadiness
    assert max(psi[(6, w.t_end)][1] for w in late if w.sysid == 6) < 1.0
    # and the robots with slots read as when every slot is known
    psi_h = hop_psi(healthy.windows)
    for s, t, wh, wf in paired(healthy, flight, b_slotted=False):
        if s != 6:
            d = np.abs(psi[(s, wf.t_end)] - psi_h[(s, wh.t_end)])
            assert np.all(d < LIMITS), f"uav{s} at {t:.0f} s moved by {d}"
    # no slot known at all (a vehicle without the parameters): every robot gets the fallback
    unslotted = hop_psi([dataclasses.replace(w, slots_ned=None) for w in healthy.windows])
    assert all(np.isfinite(v).all() for v in unslotted.values())
    assert max(v[1] for (s, t), v in unslotted.items() if t - healthy.epoch_unix > 20) < 1.0


def test_a_hop_computes_the_team_reference_once_per_shared_team_array(healthy, monkeypatch):
    calls = []
    original = F.team_reference
    monkeypatch.setattr(F, "team_reference", lambda *a: calls.append(1) or original(*a))
    t_end = sorted({w.t_end for w in healthy.windows})[-5]
    hop = [w for w in healthy.windows if w.t_end == t_end]
    shared = len({id(w.team_pos_ned) for w in hop})  # lockstep: windows cut together share one
    assert len(hop) == 6 and shared < 6
    psi = F.hop_features(hop)
    assert len(calls) == shared and psi.shape == (6, 3)
    for w, row in zip(hop, psi):
        np.testing.assert_array_equal(F.window_features(w), row)
