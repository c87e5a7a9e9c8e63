"""Alert rules with injected now_ms: onset, de-duplication, re-onset, seeding, zones."""

from __future__ import annotations

import json

import pytest

from common.errors import ConfigError
from common.report import decode_alert, encode_alert
from ground_station.alerts import (
    CASUALTY,
    UAV_LOST,
    UAV_STALE,
    ZONE,
    AlertEngine,
    LyingRule,
    UavLostRule,
    UavStaleRule,
    Zone,
    ZoneRule,
    default_rules,
    load_zones,
)
from ground_station.fleet import LYING, FleetState
from tests.ground_station.doubles_link import T0_MS, person, report

SQUARE = Zone("field", ((35.0, 139.0), (35.0, 139.01), (35.01, 139.01), (35.01, 139.0)))


def lying_fleet(durations_s: list[float], primary: int = LYING) -> FleetState:
    fleet = FleetState(person_timeout_ms=60_000)
    for i, t in enumerate(durations_s):
        fleet.apply_report(report(seq=i, stamp_ms=T0_MS + int(t * 1000), people=[person(4, primary=primary)]),
                           T0_MS + int(t * 1000))
    return fleet


@pytest.mark.parametrize(
    "times_s, primary, expected",
    [([], LYING, 0), ([0, 10, 29.9], LYING, 0), ([0, 10, 30], LYING, 1), ([0, 40], 0, 0)],
)
def test_lying_rule_threshold(times_s, primary, expected) -> None:
    rule = LyingRule(lying_s=30)
    now = T0_MS + 40_000
    alerts = rule.trigger(lying_fleet(times_s, primary).snapshot(now), now)
    assert len(alerts) == expected
    for a in alerts:
        assert (a.type, a.uav, a.track, a.lat_deg) == (CASUALTY, "u1", 4, 35.0)
        assert a.extra["lying_s"] >= 30 and a.extra["condition"] == "lying:u1/4"
        assert decode_alert(encode_alert(a)) == a  # every alert a rule makes is encodable


def test_lying_once_per_onset() -> None:
    rule = LyingRule(lying_s=5)
    fleet = FleetState(person_timeout_ms=60_000)
    raised = []
    # lying 0-10 s, standing 11-16 s (longer than the rule's end_after_ms), lying again from 17 s
    for i, t in enumerate(range(0, 30)):
        primary = 0 if 11 <= t <= 16 else LYING
        now = T0_MS + t * 1000
        fleet.apply_report(report(seq=i, stamp_ms=now, people=[person(4, primary=primary)]), now)
        raised += [(t, a.id) for a in rule.trigger(fleet.snapshot(now), now)]
    assert rule.end_after_ms == 5000
    assert [t for t, _ in raised] == [5, 22]
    assert raised[0][1] != raised[1][1]
    assert rule.pop_ended() == ["lying:u1/4"] and rule.pop_ended() == []


def test_lying_flicker_is_one_alert() -> None:
    """A lying person that one report calls sitting, or two in a row, is one casualty, not three."""
    rule = LyingRule(lying_s=5)
    fleet = FleetState(person_timeout_ms=60_000)
    raised = []
    for i, t in enumerate(range(0, 40)):
        primary = 3 if t in (12, 20, 21, 30) else LYING
        now = T0_MS + t * 1000
        fleet.apply_report(report(seq=i, stamp_ms=now, people=[person(4, primary=primary)]), now)
        raised += [t for _ in rule.trigger(fleet.snapshot(now), now)]
    assert raised == [5] and rule.pop_ended() == []


def test_fused_person_lying_in_one_drone_is_one_alert() -> None:
    """Two drones disagree (one sees lying, one sitting) and the fused vote says sitting; the
    casualty holds on the one drone's steady view and is raised once, with its duration."""
    from ground_station.fleet import FusionHook
    from ground_station.fusion import Fusion

    fleet = FleetState(person_timeout_ms=60_000)
    hook = FusionHook(Fusion(gate_m=3.0, window_ms=5000), every_ms=0)
    rule = LyingRule(lying_s=5)
    raised = []
    for i, t in enumerate(range(0, 30)):
        now = T0_MS + t * 1000
        fleet.apply_report(report("a", seq=i, stamp_ms=now, people=[person(1, primary=LYING)]), now)
        # b is the more certain: the vote's tie goes to its Sitting every time
        fleet.apply_report(report("b", seq=i, stamp_ms=now, people=[person(5, primary=3, lat_deg=35.00001, pos_err_m=1.0)]), now)
        snap = fleet.snapshot(now)
        snap = snap.with_people(hook(snap.people, now))
        raised += [(t, a.extra["person"], a.extra["lying_s"]) for a in rule.trigger(snap, now)]
    assert len(raised) == 1 and raised[0][1] == "fused-1" and raised[0][2] >= 5
    assert raised[0][0] == 5
    assert [p.primary for p in snap.people] == [3]  # what the map shows: the vote, Sitting


def test_a_renamed_person_at_the_same_spot_is_the_same_alert() -> None:
    """The fused person behind a casualty gets a new key (a new track, a new fused id) 1 m away:
    no second alert; the alert ends, under its first key, once neither key holds."""
    from dataclasses import replace

    from ground_station.fleet import PersonView

    rule = LyingRule(lying_s=5)
    base = PersonView(key="fused-1", uav="u1", track=4, xyxy=(0, 0, 1, 1), primary=LYING, secondary=None, conf=0.9,
                      lat_deg=35.0, lon_deg=139.0, pos_err_m=1.0, first_seen_ms=T0_MS, last_seen_ms=T0_MS + 10_000,
                      primary_since_ms=T0_MS, rx_ms=T0_MS)
    fleet = FleetState()
    snap = fleet.snapshot(T0_MS)
    renamed = replace(base, key="fused-21", lat_deg=35.000006, primary_since_ms=T0_MS + 2000)
    far = replace(base, key="fused-9", lat_deg=35.0001)  # 11 m away: another casualty
    now = T0_MS + 10_000
    assert [a.extra["person"] for a in rule.trigger(snap.with_people([base]), now)] == ["fused-1"]
    assert rule.trigger(snap.with_people([base, renamed]), now + 1000) == []
    assert rule.trigger(snap.with_people([renamed]), now + 9000) == []  # fused-1 gone, its twin holds on
    assert rule.pop_ended() == []
    assert [a.extra["person"] for a in rule.trigger(snap.with_people([renamed, far]), now + 9500)] == ["fused-9"]
    rule.trigger(snap.with_people([far]), now + 20_000)
    assert rule.pop_ended() == []  # not yet: end_after_ms
    rule.trigger(snap.with_people([far]), now + 25_000)
    assert rule.pop_ended() == ["lying:fused-1"]


def test_lost_and_stale_rules() -> None:
    fleet = FleetState()
    engine = AlertEngine([UavLostRule(), UavStaleRule(stale_s=10)])
    fleet.apply_report(report("a", seq=0), T0_MS)
    fleet.apply_report(report("b", seq=0), T0_MS)
    fleet.set_alive("a", True, T0_MS)
    fleet.set_alive("b", True, T0_MS)

    def run(t_s: float) -> list[tuple[str, str]]:
        now = T0_MS + int(t_s * 1000)
        return [(a.type, a.uav) for a in engine.run(fleet.snapshot(now), now)]

    assert run(5) == []
    fleet.set_alive("a", False, T0_MS + 6000)
    assert run(6) == [(UAV_LOST, "a")]
    assert run(7) == []
    fleet.apply_report(report("b", seq=1, stamp_ms=T0_MS + 9000), T0_MS + 9000)
    assert run(18.9) == []
    assert run(19) == [(UAV_STALE, "b")]  # a lost UAV is not also stale
    assert run(30) == []
    fleet.set_alive("a", True, T0_MS + 31_000)  # back: the lost condition ends, stale counts from now
    assert run(31) == [] and engine.pop_ended() == ["lost:a"]
    assert run(41) == [(UAV_STALE, "a")]


def test_stale_uav_that_never_reported() -> None:
    fleet = FleetState()
    fleet.set_alive("c", True, T0_MS)
    rule = UavStaleRule(stale_s=2)
    assert rule.trigger(fleet.snapshot(T0_MS + 1999), T0_MS + 1999) == []
    assert [a.uav for a in rule.trigger(fleet.snapshot(T0_MS + 2000), T0_MS + 2000)] == ["c"]


@pytest.mark.parametrize(
    "lat, lon, inside",
    [(35.005, 139.005, True), (35.02, 139.005, False), (34.99, 139.005, False), (35.005, 139.02, False), (35.0099, 139.0001, True)],
)
def test_zone_contains(lat, lon, inside) -> None:
    assert SQUARE.contains(lat, lon) is inside


def test_concave_zone() -> None:
    # an L shape: the notch (upper right) is outside
    ell = Zone("ell", ((0, 0), (0, 2), (1, 2), (1, 1), (2, 1), (2, 0)))
    assert ell.contains(0.5, 1.5) and ell.contains(1.5, 0.5) and not ell.contains(1.5, 1.5)


def test_zone_rule() -> None:
    """Raised once a located person has been seen inside for confirm_s; outside or unlocated: never."""
    fleet, rule = FleetState(), ZoneRule([SQUARE], confirm_s=1.0)
    raised = []
    for i, t_ms in enumerate((0, 500, 999, 1000, 1500)):
        now = T0_MS + t_ms
        fleet.apply_report(report(seq=i, stamp_ms=now, people=[
            person(1, lat_deg=35.005, lon_deg=139.005), person(2, lat_deg=36.0), person(3, lat_deg=None)]), now)
        raised += [(t_ms, a.type, a.track, a.extra["zone"]) for a in rule.trigger(fleet.snapshot(now), now)]
    assert raised == [(1000, ZONE, 1, "field")]


def test_zone_flicker_raises_nothing() -> None:
    """A detection inside for two frames (a bin taken for a person), and one that steps out in
    between, do not add up to the confirmation time."""
    fleet, rule = FleetState(), ZoneRule([SQUARE], confirm_s=1.0)
    inside, outside = dict(lat_deg=35.005, lon_deg=139.005), dict(lat_deg=35.02, lon_deg=139.005)
    raised = []
    for i in range(30):  # 10 reports a second
        now = T0_MS + i * 100
        flicker = person(1, **(inside if i in (3, 4) else outside))
        stepping = person(2, **(outside if i in (5, 12, 26) else inside))
        fleet.apply_report(report(seq=i, stamp_ms=now, people=[flicker, stepping]), now)
        raised += [(i, a.track) for a in rule.trigger(fleet.snapshot(now), now)]
    # out at 5 and 12 restarts the clock: inside since 13, for 1 s at 23; out at 26 (raised by then) is no new onset
    assert raised == [(23, 2)]
    with pytest.raises(ConfigError, match="confirm_s"):
        ZoneRule([SQUARE], confirm_s=-1)


def test_seed_prevents_duplicate_after_restart() -> None:
    now = T0_MS + 40_000
    first = AlertEngine(default_rules(lying_s=30))
    [alert] = first.run(lying_fleet([0, 40]).snapshot(now), now)
    # a new ground station: fresh state, rules seeded with the stored active alert
    engine = AlertEngine(default_rules(lying_s=30))
    assert engine.seed([alert], now) == 1
    fleet = FleetState(person_timeout_ms=60_000)
    raised = []
    for i, t in enumerate(range(41, 80)):
        t_ms = T0_MS + t * 1000
        fleet.apply_report(report(seq=i, stamp_ms=t_ms, people=[person(4, primary=LYING)]), t_ms)
        raised += engine.run(fleet.snapshot(t_ms), t_ms)
    assert raised == []


def test_seeded_condition_ends_after_grace() -> None:
    now = T0_MS
    engine = AlertEngine([UavLostRule()])
    [alert] = UavLostRule().trigger(_lost_snapshot(now), now)
    engine.seed([alert], now)
    empty = FleetState().snapshot(now)
    engine.run(empty, now + 4999)
    assert engine.pop_ended() == []
    engine.run(empty, now + 5000)
    assert engine.pop_ended() == ["lost:u1"]


def _lost_snapshot(now: int):
    fleet = FleetState()
    fleet.set_alive("u1", False, now)
    return fleet.snapshot(now)


@pytest.mark.parametrize(
    "content, expected",
    [
        ("", "readable JSON"),
        ("{}", "list of zones"),
        ('{"zones": []}', None),
        ('[{"name": "a", "polygon": [[0, 0], [0, 1]]}]', "at least 3"),
        ('[{"name": "a", "polygon": [[0, 0], [0, 1], [91, 0]]}]', "in range"),
        ('[{"name": "a", "polygon": [[0, 0], [0, 1], [1, "x"]]}]', "in range"),
        ('[{"polygon": [[0, 0], [0, 1], [1, 1]]}]', "name"),
        ('[{"name": "a", "polygon": [[0, 0], [0, 1], [1, 1]]}, {"name": "a", "polygon": [[0, 0], [0, 1], [1, 1]]}]', "distinct"),
        ('{"zones": [{"name": "river", "polygon": [[35, 139], [35, 139.01], [35.01, 139.01]]}]}', None),
    ],
)
def test_load_zones(tmp_path, content: str, expected) -> None:
    path = tmp_path / "zones.json"
    path.write_text(content)
    if expected is None:
        zones = load_zones(path)
        assert len(zones) == len(json.loads(content)["zones"])
    else:
        with pytest.raises(ConfigError, match=expected):
            load_zones(path)


@pytest.mark.parametrize("make", [lambda: LyingRule(-1), lambda: UavStaleRule(0)])
def test_bad_rule_parameters(make) -> None:
    with pytest.raises(ConfigError):
        make()


def test_router_outage_is_one_alert_and_no_uav_is_lost_meanwhile() -> None:
    from dataclasses import replace

    from ground_station.alerts import LINK_GRACE_MS, ROUTER_OUTAGE, UAV_REFUSED

    fleet = FleetState(max_uavs=3)
    engine = AlertEngine(default_rules(stale_s=5))
    for uav in ("a", "b", "c"):
        fleet.apply_report(report(uav, seq=0), T0_MS)
        fleet.set_alive(uav, True, T0_MS)
    link = {"ok": True, "since": T0_MS}

    def run(t_s: float) -> list[tuple[str, str | None]]:
        now = T0_MS + int(t_s * 1000)
        for uav in ("a", "b", "c"):
            if link["ok"] and fleet.snapshot(now).uav(uav).alive:
                fleet.apply_report(report(uav, seq=int(t_s * 10), stamp_ms=now), now)
        snap = replace(fleet.snapshot(now), router_link=link["ok"], router_link_since_ms=link["since"])
        return [(a.type, a.uav) for a in engine.run(snap, now)]

    assert run(1) == []
    link.update(ok=False, since=T0_MS + 2000)  # the router goes: every drone's liveliness goes with it
    for uav in ("a", "b", "c"):
        fleet.set_alive(uav, False, T0_MS + 2000)
    assert run(2.5) == []  # a blink is not an outage yet
    assert run(4) == [(ROUTER_OUTAGE, None)]
    assert run(20) == []  # 16 s without reports: neither lost nor stale, the outage says why
    link.update(ok=True, since=T0_MS + 21_000)
    fleet.set_alive("a", True, T0_MS + 21_100)  # a and b come back, c does not
    fleet.set_alive("b", True, T0_MS + 21_100)
    assert run(21 + LINK_GRACE_MS / 1000 - 0.5) == []
    assert run(21 + LINK_GRACE_MS / 1000) == [(UAV_LOST, "c")]
    assert engine.pop_ended() == ["router:down"]
    fleet.apply_report(report("zz", seq=0), T0_MS + 30_000)  # over the cap of 3
    fleet.apply_report(report("zy", seq=0), T0_MS + 30_000)
    assert run(30) == [(UAV_REFUSED, None)] and run(31) == []


def test_a_uav_is_lost_only_once_its_liveliness_stays_gone_with_the_link_up() -> None:
    from dataclasses import replace

    from ground_station.alerts import LOST_CONFIRM_MS

    fleet = FleetState()
    fleet.set_alive("a", True, T0_MS)
    fleet.set_alive("a", False, T0_MS + 1000)
    rule = UavLostRule()

    def run(t_ms: int) -> list:
        snap = replace(fleet.snapshot(T0_MS + t_ms), router_link=True, router_link_since_ms=T0_MS - 60_000)
        return [a.uav for a in rule.trigger(snap, T0_MS + t_ms)]

    assert run(1000 + LOST_CONFIRM_MS - 1) == []  # the token went a moment before a dying router is seen down
    assert run(1000 + LOST_CONFIRM_MS) == ["a"]
    assert run(1000 + LOST_CONFIRM_MS + 500) == []
