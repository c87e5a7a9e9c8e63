"""Fleet state with injected receive times: sequence accounting, people, liveliness, snapshot."""

from __future__ import annotations

import pytest

from ground_station.fleet import LYING, FleetState
from tests.ground_station.doubles_link import T0_MS, person, report, status


def feed(fleet: FleetState, seqs_stamps: list[tuple[int, int]]) -> list[str]:
    return [fleet.apply_report(report(seq=s, stamp_ms=T0_MS + t), T0_MS + t).kind for s, t in seqs_stamps]


@pytest.mark.parametrize(
    "sequence, kinds, lost, dups, reordered, restarts",
    [
        ([], [], 0, 0, 0, 0),
        ([(0, 0), (1, 100), (2, 200)], ["new"] * 3, 0, 0, 0, 0),
        ([(5, 0), (6, 100)], ["new"] * 2, 0, 0, 0, 0),  # a GS started late: no loss before the first
        ([(0, 0), (3, 300)], ["new", "new"], 2, 0, 0, 0),
        ([(0, 0), (3, 300), (1, 100)], ["new", "new", "late"], 1, 0, 1, 0),
        ([(0, 0), (2, 200), (1, 100), (1, 100)], ["new", "new", "late", "duplicate"], 0, 1, 1, 0),
        ([(0, 0), (1, 100), (1, 100)], ["new", "new", "duplicate"], 0, 1, 0, 0),
        ([(0, 0), (50, 5000), (0, 9000), (1, 9100)], ["new", "new", "restart", "new"], 49, 0, 0, 1),
        ([(0, 0), (10, 1000), (10, 2000)], ["new", "new", "restart"], 9, 0, 0, 1),
    ],
    ids=["empty", "in-order", "late-start", "gap", "reorder", "reorder-dup", "dup", "restart", "restart-same-seq"],
)
def test_sequence_accounting(sequence, kinds, lost, dups, reordered, restarts) -> None:
    fleet = FleetState()
    assert feed(fleet, sequence) == kinds
    totals = fleet.totals()
    assert (totals["lost"], totals["duplicates"], totals["reordered"], totals["restarts"]) == (lost, dups, reordered, restarts)


def test_huge_gap_is_bounded_in_memory() -> None:
    fleet = FleetState()
    feed(fleet, [(0, 0), (10_000_000, 1000)])
    assert fleet.totals()["lost"] == 9_999_999
    assert feed(fleet, [(9_999_999, 900)]) == ["late"]


def test_only_newest_report_updates_pose() -> None:
    fleet = FleetState()
    fleet.apply_report(report(seq=0, stamp_ms=T0_MS, lat_deg=1.0, lon_deg=1.0), T0_MS)
    fleet.apply_report(report(seq=2, stamp_ms=T0_MS + 200, lat_deg=2.0, lon_deg=2.0), T0_MS + 200)
    fleet.apply_report(report(seq=1, stamp_ms=T0_MS + 100, lat_deg=9.0, lon_deg=9.0), T0_MS + 250)
    u = fleet.snapshot(T0_MS + 300).uav("u1")
    assert (u.lat_deg, u.seq, u.reports, u.lost, u.reordered) == (2.0, 2, 2, 0, 1)
    assert u.latency_ms == 0


def test_person_action_streak_and_position() -> None:
    fleet = FleetState(person_timeout_ms=5000)
    steps = [(0, LYING, 35.0), (1000, LYING, None), (2000, None, 35.1), (3000, LYING, 35.2)]
    for i, (t, primary, lat) in enumerate(steps):
        fleet.apply_report(report(seq=i, stamp_ms=T0_MS + t, people=[person(7, primary=primary, lat_deg=lat)]), T0_MS + t)
    [p] = fleet.snapshot(T0_MS + 3000).people
    assert (p.key, p.primary, p.primary_since_ms, p.primary_for_ms) == ("u1/7", LYING, T0_MS, 3000)
    assert p.lat_deg == 35.2 and p.sources == (("u1", 7),)
    fleet.apply_report(report(seq=9, stamp_ms=T0_MS + 4000, people=[person(7, primary=0)]), T0_MS + 4000)
    [p] = fleet.snapshot(T0_MS + 4000).people
    assert (p.primary, p.primary_for_ms) == (0, 0)


def test_position_kept_when_a_frame_has_none() -> None:
    fleet = FleetState()
    fleet.apply_report(report(seq=0, people=[person(1, lat_deg=35.5)]), T0_MS)
    fleet.apply_report(report(seq=1, stamp_ms=T0_MS + 100, people=[person(1, lat_deg=None)]), T0_MS + 100)
    assert fleet.snapshot(T0_MS + 100).people[0].lat_deg == 35.5


def test_people_expire_and_restart_clears_tracks() -> None:
    fleet = FleetState(person_timeout_ms=1000)
    fleet.apply_report(report(seq=5, people=[person(1), person(2)]), T0_MS)
    assert len(fleet.snapshot(T0_MS + 1000).people) == 2
    assert len(fleet.snapshot(T0_MS + 1001).people) == 0
    fleet.apply_report(report(seq=6, stamp_ms=T0_MS + 2000, people=[person(1)]), T0_MS + 2000)
    fleet.apply_report(report(seq=0, stamp_ms=T0_MS + 3000, people=[person(3)]), T0_MS + 3000)  # restarted agent
    assert [p.track for p in fleet.snapshot(T0_MS + 3000).people] == [3]


def test_liveliness_and_status() -> None:
    fleet = FleetState()
    assert fleet.set_alive("u2", True, T0_MS)
    assert not fleet.set_alive("u2", True, T0_MS + 1)
    assert fleet.set_alive("u2", False, T0_MS + 2)
    fleet.apply_status(status("u2", seq=1, stamp_ms=T0_MS + 10), T0_MS + 10)
    fleet.apply_status(status("u2", seq=0, stamp_ms=T0_MS + 5), T0_MS + 11)  # older one arrives late
    u = fleet.snapshot(T0_MS + 20).uav("u2")
    assert (u.alive, u.alive_changed_ms, u.status.seq, u.reports, u.last_report_rx_ms) == (False, T0_MS + 2, 1, 0, None)


def test_report_rate() -> None:
    fleet = FleetState()
    for i in range(25):  # 5 Hz for 5 s
        fleet.apply_report(report(seq=i, stamp_ms=T0_MS + 200 * i), T0_MS + 200 * i)
    assert fleet.snapshot(T0_MS + 4800).uav("u1").report_hz == pytest.approx(5.2, abs=0.3)
    assert fleet.snapshot(T0_MS + 60_000).uav("u1").report_hz == 0.0


def test_snapshot_sorted_and_with_people() -> None:
    fleet = FleetState()
    for uav in ("b", "a", "c"):
        fleet.apply_report(report(uav=uav, people=[person(1)]), T0_MS)
    snap = fleet.snapshot(T0_MS)
    assert [u.uav for u in snap.uavs] == ["a", "b", "c"]
    assert snap.with_people(snap.people[:1]).people == snap.people[:1]
    assert snap.uav("zz") is None


def test_fusion_hook_merges_two_uavs_and_passes_unlocated() -> None:
    from ground_station.fleet import FusionHook
    from ground_station.fusion import Fusion

    fleet = FleetState()
    for i, t in enumerate((0, 1000, 2000)):
        now = T0_MS + t
        fleet.apply_report(report("a", seq=i, stamp_ms=now, people=[person(1, primary=LYING, lat_deg=35.0, lon_deg=139.0)]), now)
        fleet.apply_report(report("b", seq=i, stamp_ms=now, people=[person(5, primary=LYING, lat_deg=35.00001, lon_deg=139.0),
                                                                    person(6, lat_deg=None)]), now)
    hook = FusionHook(Fusion(gate_m=3.0, window_ms=5000))
    people = hook(fleet.snapshot(T0_MS + 2000).people, T0_MS + 2000)
    fused = [p for p in people if p.key.startswith("fused-")]
    assert len(people) == 2 and len(fused) == 1
    [f] = fused
    assert set(f.sources) == {("a", 1), ("b", 5)} and f.primary == LYING and f.primary_for_ms == 2000
    assert [p.key for p in people if not p.key.startswith("fused-")] == ["b/6"]
    assert hook(fleet.snapshot(T0_MS + 2200).people, T0_MS + 2200)[-1].key == f.key  # stable id


def test_fusion_hook_rate_limit() -> None:
    from ground_station.fleet import FusionHook
    from ground_station.fusion import Fusion

    fleet = FleetState()
    fleet.apply_report(report("a", seq=0, people=[person(1)]), T0_MS)
    hook = FusionHook(Fusion(), every_ms=1000)
    assert len(hook(fleet.snapshot(T0_MS).people, T0_MS)) == 1
    fleet.apply_report(report("a", seq=1, stamp_ms=T0_MS + 500, people=[person(1), person(2, lon_deg=139.1), person(3, lat_deg=None)]),
                       T0_MS + 500)
    people = hook(fleet.snapshot(T0_MS + 500).people, T0_MS + 500)
    assert hook.runs == 1 and [p.key for p in people] == ["a/3", "fused-1"]  # the unlocated one is fresh
    assert len(hook(fleet.snapshot(T0_MS + 1000).people, T0_MS + 1000)) == 3 and hook.runs == 2


def test_fusion_hook_background_worker() -> None:
    import time

    from ground_station.fleet import FusionHook
    from ground_station.fusion import Fusion

    fleet = FleetState()
    fleet.apply_report(report("a", seq=0, people=[person(1), person(2, lat_deg=None)]), T0_MS)
    hook = FusionHook(Fusion(), every_ms=0, background=True)
    try:
        people = fleet.snapshot(T0_MS).people
        assert [p.key for p in hook(people, T0_MS)] == ["a/2"]  # the first run is still going
        deadline = time.monotonic() + 10
        while hook.runs == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
            result = hook(people, T0_MS + 1)
        assert [p.key for p in result] == ["a/2", "fused-1"]
    finally:
        hook.close()
