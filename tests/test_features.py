"""Trust features on hand-made trajectories with known answers."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from bridge.window import Window
from trust_monitor import features as F

T = np.linspace(0.0, 10.0, 101)
SLOTS = np.array([[5.0, 0, 0], [-5.0, 0, 0], [0, 5.0, 0], [0, -5.0, 0]])  # about the centroid


def make_window(team_pos: np.ndarray, index: int = 0, heading=None, slots=SLOTS) -> Window:
    """A window for robot ``index`` of a team whose positions are team_pos (T, R, 3)."""
    pos = team_pos[:, index]
    vel = np.gradient(pos, T, axis=0)
    if heading is None:
        heading = np.arctan2(vel[:, 1], vel[:, 0])
    return Window(sysid=index + 1, t_start=T[0], t_end=T[-1] + 0.1, t=T, pos_ned=pos, vel_ned=vel,
                  heading=heading, team_sysids=tuple(range(1, team_pos.shape[1] + 1)),
                  team_pos_ned=team_pos, slots_ned=slots)


def formation_flight(speed=4.0) -> np.ndarray:
    """(T, 4, 3) a rigid formation flying north at ``speed``."""
    centre = np.stack([speed * T, np.zeros_like(T), np.full_like(T, -20.0)], axis=1)
    return centre[:, None, :] + SLOTS[None]


def test_straight_line_speed_and_heading():
    w = make_window(formation_flight(speed=4.0))
    assert F.avg_speed(w.vel_ned) == pytest.approx(4.0)
    assert F.heading_variance(w.heading) == pytest.approx(0.0, abs=1e-12)


def test_circle_speed_and_heading_variance():
    radius, omega = 20.0, 2 * np.pi / 10.0  # one full turn over the window (T[-1] = 10 s)
    ang = omega * T[:-1]  # drop the repeated end point so headings are evenly spread
    vel = np.stack([-radius * omega * np.sin(ang), radius * omega * np.cos(ang), np.zeros_like(ang)], 1)
    assert F.avg_speed(vel) == pytest.approx(radius * omega)
    assert F.heading_variance(ang + np.pi / 2) == pytest.approx(1.0, abs=1e-9)
    # half a turn: R = |mean(exp(iθ))| over θ uniform in [0, π) -> 2/π
    assert F.heading_variance(np.linspace(0, np.pi, 10001)) == pytest.approx(1 - 2 / np.pi, abs=1e-3)


def test_heading_variance_wraps_around_pi():
    assert F.heading_variance(np.array([np.pi - 0.01, -np.pi + 0.01])) == pytest.approx(0.0, abs=1e-3)


def test_perfect_formation_has_zero_error_with_and_without_slots():
    team = formation_flight()
    for i in range(4):
        assert F.formation_error(team[:, i], team, SLOTS[i]) == pytest.approx(0.0, abs=1e-9)
        assert F.formation_error(team[:, i], team, None) == pytest.approx(0.0, abs=1e-9)


def test_one_robot_drifting():
    team = formation_flight()
    v, r = 0.5, team.shape[1]
    team[:, 0, 1] += v * T  # robot 0 drifts east at 0.5 m/s
    # its offset from the centroid moves by drift·(R-1)/R; the others' by drift/R
    expect_0 = (r - 1) / r * v * np.sqrt(np.mean(T**2))
    expect_other = v / r * np.sqrt(np.mean(T**2))
    assert F.formation_error(team[:, 0], team, SLOTS[0]) == pytest.approx(expect_0)
    assert F.formation_error(team[:, 1], team, SLOTS[1]) == pytest.approx(expect_other)
    # fallback (no slots): deviation from its own mean offset, the spread of the drift
    assert F.formation_error(team[:, 0], team, None) == pytest.approx((r - 1) / r * v * T.std())


def test_missing_samples_are_ignored():
    team = formation_flight()
    team[::2, 3] = np.nan  # robot 3 misses every other sample
    # the centroid over the remaining robots is off by -slot3/3 at those times
    err = F.formation_error(team[:, 0], team, SLOTS[0])
    assert np.isfinite(err) and err > 0
    team[:, 1:] = np.nan  # robot 0 alone: the centroid is itself, offset 0, slot (5,0,0) -> 5 m
    assert F.formation_error(team[:, 0], team, SLOTS[0]) == pytest.approx(5.0)
    assert np.isnan(F.formation_error(np.full((3, 3), np.nan), np.full((3, 2, 3), np.nan), None))
    assert np.isnan(F.avg_speed(np.full((3, 3), np.nan)))
    assert np.isnan(F.heading_variance(np.array([np.nan])))


def test_window_and_team_features():
    team = formation_flight(speed=3.0)
    team[:, 0, 1] += 0.5 * T
    windows = [make_window(team, i) for i in range(4)]
    psi = F.window_features(windows[0])
    assert psi.shape == (3,)
    assert psi[0] == pytest.approx(np.hypot(3.0, 0.5), rel=1e-6)
    assert psi[1] == pytest.approx(F.formation_error(team[:, 0], team, SLOTS[0]))
    per_robot = np.stack([F.window_features(w) for w in windows])
    team_psi = F.team_features(windows)
    assert team_psi[0] == pytest.approx(per_robot[:, 0].mean())
    assert team_psi[1] == pytest.approx(np.sqrt(np.mean(per_robot[:, 1] ** 2)))
    assert team_psi[2] == pytest.approx(per_robot[:, 2].mean())
    no_slots = make_window(team, 0, slots=None)
    assert F.window_features(no_slots)[1] == pytest.approx(F.formation_error(team[:, 0], team, None))


def test_registry_add_feature_and_box():
    low, high = F.feature_box()
    assert low.tolist() == [0.0, 0.0, 0.0] and high.tolist() == [12.0, 15.0, 1.0]
    assert F.to_box_unit(np.stack([low, (low + high) / 2, high])).tolist() == [[-1] * 3, [0] * 3, [1] * 3]
    spec = F.FeatureSpec("altitude_mean_test", "m", lambda w: float(-w.pos_ned[:, 2].mean()), F.mean, 0, 120)
    F.register_feature(spec)
    try:
        w = make_window(formation_flight())
        assert F.window_features(w, ("avg_speed", "altitude_mean_test"))[1] == pytest.approx(20.0)
        with pytest.raises(ValueError, match="already registered"):
            F.register_feature(spec)
    finally:
        del F.REGISTRY["altitude_mean_test"]
    with pytest.raises(KeyError, match="unknown feature"):
        F.feature_box(("avg_speed", "nope"))
    with pytest.raises(ValueError, match="below"):
        F.register_feature(F.FeatureSpec("bad_box", "1", lambda w: 0.0, F.mean, 1.0, 1.0))


def test_package_import_stays_light():
    code = "import sys, trust_monitor, trust_monitor.features; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"  # torch loads only when the model is first used
