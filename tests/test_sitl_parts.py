"""The fake SITL's parts on their own: frames, signatures, the planner, fault specs, scenarios, params."""
from __future__ import annotations

import collections
import hashlib
import math
import random

import numpy as np
import pytest
from pymavlink.dialects.v10 import common as mavlink1
from pymavlink.dialects.v20 import common as mavlink2
from scipy.special import j0

from sitl_fake import FakeSitl, FaultSpec, Scenario, ScenarioError, SitlConfig
from sitl_fake.behaviour import sway_amplitude
from sitl_fake.city import CityLayout, StreetMap
from sitl_fake.framing import Framer
from sitl_fake.params import BY_NAME, ParamStore, decode_value, encode_value
from sitl_fake.signing import BAD, SIGNED, UNSIGNED, SignatureCheck, Signer, parse_key


def _built_messages() -> dict[str, tuple]:
    """Every streamed/requested message, with values from a vehicle in flight (not default zeros)."""
    sitl = FakeSitl(SitlConfig(vehicles=2, faults=("2:gps_glitch@1",)))
    for _ in range(400):
        sitl._step(0.05)  # 20 s: armed, flying the mission, glitching
    v = sitl.units[1].vehicle
    out = {name: build(v, sitl.t) for name, build in sitl.telemetry.builders.items()}
    out["STATUSTEXT"] = (4, b"Takeoff detected", 0, 0)
    out["PARAM_VALUE"] = v.params.param_value(3)
    return out


@pytest.mark.parametrize("version", [2, 1])
def test_frames_are_byte_identical_to_pymavlink(version):
    module = mavlink2 if version == 2 else mavlink1
    for name, values in _built_messages().items():
        cls = getattr(module, f"MAVLink_{name.lower()}_message")
        framer = Framer(2, 1, mavlink1=version == 1)
        framer.seq = 17
        mav = module.MAVLink(None, 2, 1)
        mav.seq = 17
        assert framer.frame(name, values) == cls(*values[: len(cls.fieldnames)]).pack(mav), name


def test_signed_frames_verify_in_pymavlink_and_in_our_check():
    key = parse_key("a passphrase")
    assert key == hashlib.sha256(b"a passphrase").digest()
    assert parse_key("00" * 32) == bytes(32)
    frame = Framer(3, 1, signer=Signer(key)).frame("HEARTBEAT", (2, 12, 0, 0, 3, 3))
    rx = mavlink2.MAVLink(None, 255, 190)
    rx.signing.secret_key = key
    (msg,) = rx.parse_buffer(frame)
    assert msg.get_signed()
    check = SignatureCheck(key)
    assert check.check(frame, 3, 1) == SIGNED
    assert check.check(frame, 3, 1) == BAD  # the same timestamp again: a replay
    assert SignatureCheck(bytes(32)).check(frame, 3, 1) == BAD  # another key
    assert check.check(Framer(3, 1).frame("HEARTBEAT", (2, 12, 0, 0, 3, 3)), 3, 1) == UNSIGNED


def _bfs_distance(streets: StreetMap, a, b) -> int:
    seen, todo = {a: 0}, collections.deque([a])
    while todo:
        n = todo.popleft()
        for m in streets.neighbours(n):
            if m not in seen:
                seen[m] = seen[n] + 1
                todo.append(m)
    return seen[b]


def test_astar_routes_follow_open_streets_and_are_shortest():
    layout = CityLayout(blocks_n=8, blocks_e=10, closed_fraction=0.3)
    streets = StreetMap(layout, random.Random(1))
    assert streets.closed  # the seed closed some streets, and the grid is still connected
    rng = random.Random(2)
    for _ in range(40):
        a, b = rng.choice(streets.nodes), rng.choice(streets.nodes)
        for turn_cost in (0.0, 0.5):
            route = streets.plan(a, b, turn_cost)
            assert route[0] == a and route[-1] == b
            assert all(m in streets.neighbours(n) for n, m in zip(route, route[1:]))
        assert len(streets.plan(a, b, 0.0)) - 1 == _bfs_distance(streets, a, b)


def test_team_route_is_deterministic_per_seed_and_comes_home():
    def route(seed):
        sitl = FakeSitl(SitlConfig(seed=seed))
        return sitl.team.route.points, sitl.team.route.stops, sitl.team.targets, sitl.team.launch_ned
    points, stops, targets, launch = route(4)
    assert route(4) == (points, stops, targets, launch)
    assert route(5)[0] != points
    assert len(targets) == 2 and len(stops) == 3  # two targets, then home
    assert points[0] == points[-1] == launch
    # every leg runs along a street: north-south or east-west
    assert all(abs(p[0] - q[0]) < 1e-9 or abs(p[1] - q[1]) < 1e-9 for p, q in zip(points, points[1:]))


def test_fault_specs_parse_and_refuse_nonsense():
    assert FaultSpec.parse("3:drift@20") == FaultSpec(3, "drift", 20.0, 12.0)
    assert FaultSpec.parse("3:drift@20:8") == FaultSpec(3, "drift", 20.0, 8.0)
    assert FaultSpec.parse("2:link_loss@30.5+15") == FaultSpec(2, "link_loss", 30.5, 1.0, 15.0)
    assert str(FaultSpec.parse("4:speed_surge@10:2.5+60")) == "4:speed_surge@10:2.5+60"
    for bad in ("drift@20", "3:drift", "3:warp@20", "0:drift@1", "3:stall@1:2", "3:drift@-1", "x:drift@1"):
        with pytest.raises(ValueError):
            FaultSpec.parse(bad)


def test_a_later_fault_of_a_kind_replaces_the_earlier_one_once():
    from sitl_fake.faults import FaultSchedule

    forever, brief = FaultSpec.parse("1:drift@1"), FaultSpec.parse("1:drift@2:5+1")
    schedule = FaultSchedule([brief, forever])
    seen = {}
    for step in range(100):
        t = step * 0.05
        for what, spec in schedule.advance(t):
            seen.setdefault((what, str(spec)), []).append(round(t, 2))
        if 2.0 <= t < 3.0:
            assert schedule.magnitude("drift") == 5.0
    assert seen == {("onset", str(forever)): [1.0], ("end", str(forever)): [2.0],
                    ("onset", str(brief)): [2.0], ("end", str(brief)): [3.0]}
    assert schedule.magnitude("drift") is None


def test_scenarios_validate_with_clear_messages():
    with pytest.raises(ScenarioError, match="unknown scenario key"):
        Scenario.from_json({"altitde_m": 3})
    with pytest.raises(ScenarioError, match="then must be one of"):
        Scenario.from_json({"then": "dance"})
    with pytest.raises(ScenarioError, match="unknown parameter 'TM_NOPE'"):
        Scenario.from_json({"team_params": {"TM_NOPE": 1}})
    with pytest.raises(ScenarioError, match="bad scenario"):
        Scenario.from_json({"home": {"lat": 1}})
    # values of the wrong type are refused with a message, not a TypeError deep in the simulator
    for bad, message in (({"home": {"lat": "x", "lon": 8.5, "alt": 400}}, "home needs lat"),
                         ({"epoch_unix": "soon"}, "epoch_unix must be a number"),
                         ({"city": {"blocks_n": "8"}}, "city needs at least one block"),
                         ({"city": {"blocks_e": 2.5}}, "city needs at least one block"),
                         ({"team_params": [1, 2]}, "team_params is"),
                         ({"vehicle_params": [1]}, "bad scenario")):
        with pytest.raises(ScenarioError, match=message):
            Scenario.from_json(bad)
    with pytest.raises(ValueError, match="system 9, but there are 6 vehicles"):
        FakeSitl(SitlConfig(scenario=Scenario.from_json({"vehicle_params": {"9": {"TM_FORM_ERR": 3}}})))
    with pytest.raises(ValueError, match="2 slots for 3 vehicles"):
        FakeSitl(SitlConfig(vehicles=3, scenario=Scenario(slots=((0, 0, 0), (5, 0, 0)))))
    slots = Scenario(slots=((0, 0), (10, 0), (0, 10))).formation(3)
    assert np.allclose(np.mean(slots, axis=0), 0.0)  # slots are about the centroid


def test_params_clamp_and_encode_like_px4():
    store = ParamStore({"TM_HDG_JIT": 0.3, "MAV_SYS_ID": 7})
    assert store["TM_HDG_JIT"] == 0.3 and store["MAV_SYS_ID"] == 7
    assert store.set("TM_CRUISE_SPD", 99.0) == 12.0  # clamped to its range
    assert store.set("MAV_SYS_ID", 9) == 7  # read-only
    with pytest.raises(ValueError):
        store.set("TM_FORM_ERR", float("nan"))
    cells = BY_NAME["BAT1_N_CELLS"]
    assert decode_value(cells, encode_value(cells, 6), mavlink2.MAV_PARAM_TYPE_INT32) == 6.0
    assert all(len(name) <= 16 for name in BY_NAME)


def test_sway_amplitude_inverts_the_circular_variance():
    for h in (0.0, 0.1, 0.5, 0.9, 1.0):
        a = sway_amplitude(h)
        assert abs(1 - j0(a) - h) < 1e-6
        phase = np.linspace(0, 2 * math.pi, 10_000, endpoint=False)  # a whole sway, sampled evenly
        assert abs(1 - abs(np.exp(1j * a * np.sin(phase)).mean()) - h) < 1e-3


def test_random_parameters_faults_and_commands_never_break_the_model():
    """Fuzz, bounded: random parameter values over their whole ranges, every fault kind, random commands
    with hostile numbers; the model keeps stepping and every message it emits still packs."""
    from sitl_fake.faults import KINDS
    from sitl_fake.params import SPECS
    from sitl_fake.signing import UNSIGNED

    commands = [400, 22, 21, 20, 176, 300, 193, 17, 178, 511, 510, 512, 520, 410, 31000]
    numbers = [0.0, 1.0, -1.0, 4.0, 3.0, 5.0, 21196.0, 1e9, -1e9, float("nan"), float("inf"), 2.5, 30.0, 33.0]
    for seed in range(6):
        rng = random.Random(seed)
        params = {s.name: rng.uniform(s.lo, s.hi) for s in SPECS if s.name not in ("MAV_SYS_ID", "FORM_SLOT_N", "FORM_SLOT_E")}
        faults = tuple(f"{rng.randint(1, 3)}:{kind}@{rng.uniform(0, 20):.1f}:{rng.uniform(k.lo, k.hi):.2f}"
                       + (f"+{rng.uniform(1, 10):.1f}" if rng.random() < 0.5 else "")
                       for kind, k in KINDS.items())
        scenario = Scenario(team_params=params, then=rng.choice(["return", "hold", "patrol"]), dwell_s=1.0)
        sitl = FakeSitl(SitlConfig(vehicles=3, seed=seed, scenario=scenario, faults=faults))
        for step in range(1200):
            sitl._step(0.05)
            if step % 20 == 0:
                unit = rng.choice(sitl.units)
                p = [rng.choice(numbers) for _ in range(7)]
                msg = mavlink2.MAVLink_command_long_message(unit.vehicle.sysid, 1, rng.choice(commands), 0, *p)
                msg._header = mavlink2.MAVLink_header(msg.id, srcSystem=255, srcComponent=190)
                for name, values in unit.dispatcher.handle(msg, UNSIGNED, sitl.t):
                    assert unit.framer.frame(name, values)
        for unit in sitl.units:
            v = unit.vehicle.view(sitl.t)
            assert all(math.isfinite(x) for x in (*v.pos_ned, *v.vel_ned, v.yaw, v.roll, v.pitch, v.voltage))
            assert v.pos_ned[2] <= 1e-9  # never below the ground


def test_a_patrolling_team_keeps_finding_targets_and_records_them(tmp_path):
    from sitl_fake.truth import read_truth

    scenario = Scenario(then="patrol", n_targets=1, dwell_s=2.0, city=CityLayout(blocks_n=2, blocks_e=2),
                        team_params={"TM_CRUISE_SPD": 12.0})
    sitl = FakeSitl(SitlConfig(vehicles=2, scenario=scenario, truth=tmp_path / "truth.jsonl"))
    sitl.truth.open()
    for _ in range(int(300 / 0.05)):
        sitl._step(0.05)
    sitl.truth.close()
    legs = [r for r in read_truth(tmp_path / "truth.jsonl") if r["event"] == "target"]
    assert len(legs) >= 3 and len(sitl.team.targets) == len(legs) + 1
    assert all(sitl.vehicle(s).mode.name == "MISSION" and not sitl.vehicle(s).landed for s in (1, 2))
    assert sitl.team.s > 800.0
