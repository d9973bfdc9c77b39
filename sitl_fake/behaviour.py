"""Behaviour parameters ψ_c -> motion: how TM_FORM_ERR and TM_HDG_JIT become offsets and heading sway.

Both are built so the trust feature they target equals the parameter by construction, in
expectation over a 10 s window (see sitl_fake/README.md for the derivation and its limits):

- Formation: the vehicle flies `e = TM_FORM_ERR` metres from its slot, on a circle about it that
  turns once every WANDER_PERIOD_S, so its distance from the slot is e at every instant. The
  vehicles' phases are spread evenly round the circle, so when the whole team has the same e their
  offsets cancel and the centroid stays on the route.
- Heading: yaw sways about the course as A·sin(2π f t + φ). For a phase uniform over the sway, the
  mean of exp(i·A·sin φ) is the Bessel function J0(A), so the circular variance 1 − R of the heading
  is 1 − J0(A): we pick A with 1 − J0(A) = h. A stays below J0's first zero (2.405 rad), where the
  variance reaches 1, and f ~ 0.2 Hz keeps the yaw rate under 2.405·2π·0.22 ≈ 3.3 rad/s (PX4's
  200 °/s limit) while a 10 s window still holds about two sways.
"""
from __future__ import annotations

import functools
import math

from scipy.special import j0

WANDER_PERIOD_S = 120.0  # one turn of the offset round the slot: slow, so it adds ~e·0.05 m/s of speed
SWAY_FREQ_HZ = (0.18, 0.22)  # per-vehicle sway frequency range
J0_FIRST_ZERO = 2.404825557695773


@functools.lru_cache(maxsize=256)
def sway_amplitude(variance: float) -> float:
    """A (rad) with 1 − J0(A) = variance, for variance in [0, 1] (bisection; J0 falls monotonically there)."""
    variance = min(max(variance, 0.0), 1.0)
    lo, hi = 0.0, J0_FIRST_ZERO
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if 1.0 - j0(mid) < variance:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def slot_offset(distance: float, phase: float) -> tuple[float, float, float, float]:
    """(north, east, v_north, v_east) of the offset from the slot at this wander phase (rad)."""
    omega = 2 * math.pi / WANDER_PERIOD_S
    c, s = math.cos(phase), math.sin(phase)
    return distance * c, distance * s, -distance * omega * s, distance * omega * c
