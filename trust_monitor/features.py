"""Trust features φ: pure functions over a window's arrays, a registry, and the feasible feature box.

A feature turns one robot's window into one number. The default set is the paper's three:

- ``avg_speed`` (m/s): mean of the 3-D speed |v| over the window's samples.
- ``formation_error`` (m): RMS distance between the robot's offset from the team centroid and its
  formation slot. The centroid at each time is the mean over the robots that have a sample then
  (NaN-aware). The slots come from ``Window.slots_ned`` (NED offsets about the centroid, not rotating
  with travel). **Fallback** when no slots are known: the slot is the robot's own mean offset over the
  window, so the feature measures how steadily the robot keeps its place, not whether the place is right.
- ``heading_variance`` (0..1): circular variance 1 - R of the heading, R = |mean(exp(i·heading))|.

The team-level ψ (the paper's unit: one task trajectory of the whole team) aggregates each feature over
the robots' windows at one time with the feature's own aggregate (mean, or RMS for a distance).

A user adds a feature with :func:`register_feature`; a model stores the names it was trained on.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bridge.window import Window


# ---------------------------------------------------------------- pure feature functions (arrays in)

def avg_speed(vel: np.ndarray) -> float:
    """vel (T, 3) m/s -> mean speed, m/s; NaN rows are ignored (NaN if none is left)."""
    speed = np.linalg.norm(np.asarray(vel, dtype=float), axis=-1)
    return _nanmean(speed)


def formation_error(pos: np.ndarray, team_pos: np.ndarray, slot: np.ndarray | None) -> float:
    """RMS deviation from the formation slot about the team centroid, m.

    pos (T, 3): the robot's positions; team_pos (T, R, 3): every robot's positions at the same times,
    NaN where a robot has no sample (the robot itself is one of the R); slot (3,) the robot's offset
    from the centroid in formation, or None for the fallback (the robot's own mean offset).
    """
    pos = np.asarray(pos, dtype=float)
    offset = pos - _centroid(np.asarray(team_pos, dtype=float))
    offset = offset[np.isfinite(offset).all(axis=1)]
    if len(offset) == 0:
        return float("nan")
    target = offset.mean(axis=0) if slot is None else np.asarray(slot, dtype=float)
    return float(np.sqrt(np.mean(np.sum((offset - target) ** 2, axis=1))))


def heading_variance(heading: np.ndarray) -> float:
    """heading (T,) rad -> circular variance 1 - R in [0, 1]; NaN samples are ignored."""
    h = np.asarray(heading, dtype=float)
    h = h[np.isfinite(h)]
    if len(h) == 0:
        return float("nan")
    r = np.hypot(np.cos(h).mean(), np.sin(h).mean())
    return float(np.clip(1.0 - r, 0.0, 1.0))


def _nanmean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if len(x) else float("nan")


def _centroid(team_pos: np.ndarray) -> np.ndarray:
    """team_pos (T, R, 3) -> (T, 3) mean over the robots with a sample; NaN where none has one."""
    valid = np.isfinite(team_pos).all(axis=-1, keepdims=True)  # (T, R, 1)
    total = np.where(valid, team_pos, 0.0).sum(axis=1)
    count = valid.sum(axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return total / count


# ---------------------------------------------------------------- registry

def rms(values: np.ndarray) -> float:
    """Team aggregate for distances: root mean square over robots, NaN-aware."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if len(v) else float("nan")


def mean(values: np.ndarray) -> float:
    """Team aggregate for rates and spreads: mean over robots, NaN-aware."""
    return _nanmean(np.asarray(values, dtype=float))


@dataclass(frozen=True)
class FeatureSpec:
    """One trust feature: how to compute it from a window, how to aggregate it over a team, its range."""

    name: str
    unit: str
    of_window: Callable[[Window], float]
    team_aggregate: Callable[[np.ndarray], float]
    low: float  # feasible range: what the vehicles can be made to produce (active learning's box)
    high: float


def _slot(w: Window) -> np.ndarray | None:
    return None if w.slots_ned is None else w.slots_ned[w.index]


REGISTRY: dict[str, FeatureSpec] = {}


def register_feature(spec: FeatureSpec, *, replace: bool = False) -> None:
    """Add a feature to the registry (``replace=True`` to redefine an existing name)."""
    if spec.name in REGISTRY and not replace:
        raise ValueError(f"feature {spec.name!r} is already registered")
    if not spec.low < spec.high:
        raise ValueError(f"feature {spec.name!r}: low {spec.low} must be below high {spec.high}")
    REGISTRY[spec.name] = spec


# The default feasible feature box: the fake SITL's behaviour parameters cover it.
for _spec in (
    FeatureSpec("avg_speed", "m/s", lambda w: avg_speed(w.vel_ned), mean, 0.0, 12.0),
    FeatureSpec("formation_error", "m", lambda w: formation_error(w.pos_ned, w.team_pos_ned, _slot(w)),
                rms, 0.0, 15.0),
    FeatureSpec("heading_variance", "1", lambda w: heading_variance(w.heading), mean, 0.0, 1.0),
):
    register_feature(_spec)

DEFAULT_FEATURES: tuple[str, ...] = ("avg_speed", "formation_error", "heading_variance")


@dataclass(frozen=True)
class FeatureSet:
    """A named, versioned definition of what the features mean. A model stores the set it was trained
    on, and scoring refuses windows of another set (a changed definition makes old labels wrong)."""

    name: str
    version: int
    features: tuple[str, ...]

    @property
    def id(self) -> str:
        return f"{self.name}/{self.version}"


ROBOT_SET = FeatureSet("robot-relative", 1, DEFAULT_FEATURES)  # per-robot windows (the live unit)
TEAM_SET = FeatureSet("team", 1, DEFAULT_FEATURES)  # the paper's team-level ψ (one per trajectory)


def specs(names: Sequence[str]) -> list[FeatureSpec]:
    """The registered specs for ``names``; a clear error names any unknown feature."""
    unknown = [n for n in names if n not in REGISTRY]
    if unknown:
        raise KeyError(f"unknown feature(s) {unknown}; registered: {sorted(REGISTRY)}")
    return [REGISTRY[n] for n in names]


def feature_box(names: Sequence[str] = DEFAULT_FEATURES) -> tuple[np.ndarray, np.ndarray]:
    """The feasible box of ``names``: (low (F,), high (F,))."""
    s = specs(names)
    return np.array([f.low for f in s]), np.array([f.high for f in s])


def to_box_unit(psi: np.ndarray, names: Sequence[str] = DEFAULT_FEATURES) -> np.ndarray:
    """ψ (N, F) in the order of ``names`` -> (N, F) with the feasible box mapped to [-1, 1]."""
    low, high = feature_box(names)
    return 2 * (np.asarray(psi, dtype=float) - low) / (high - low) - 1


# ---------------------------------------------------------------- windows -> ψ

def window_features(window: Window, names: Sequence[str] = DEFAULT_FEATURES) -> np.ndarray:
    """One robot's window -> ψ (F,) in the order of ``names``."""
    return np.array([f.of_window(window) for f in specs(names)], dtype=float)


def team_features(windows: Sequence[Window], names: Sequence[str] = DEFAULT_FEATURES) -> np.ndarray:
    """All robots' windows at one time -> the team-level ψ (F,): each feature aggregated over robots."""
    if not windows:
        raise ValueError("team_features needs at least one window")
    per_robot = np.stack([window_features(w, names) for w in windows])  # (R, F)
    return np.array([f.team_aggregate(per_robot[:, j]) for j, f in enumerate(specs(names))])


def hop_features(windows: Sequence[Window], names: Sequence[str] = DEFAULT_FEATURES) -> np.ndarray:
    """All robots' windows of one hop -> ψ (R, F), rows in the order of ``windows``."""
    if not windows:
        return np.zeros((0, len(names)))
    return np.stack([window_features(w, names) for w in windows])
