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


def test_implausible_jump_is_refused_and_lost_stays_bounded() -> None:
    fleet = FleetState()
    assert feed(fleet, [(0, 0), (10_000_000, 1000), (2**31, 1100)]) == ["new", "jump", "jump"]
    assert fleet.totals()["lost"] == 0 and fleet.totals()["refused"] == 2
    # a gap its stamps explain (a ground station that heard nothing for 60 s at 10 Hz) counts
    assert feed(fleet, [(600, 60_000)]) == ["new"]
    assert fleet.totals()["lost"] == 599


def _real(fleet: FleetState, seqs, t0_s: float, boot=None, uav="u1") -> list[str]:
    """Reports of seqs at 5 Hz from t0_s, received as captured."""
    out = []
    for i, seq in enumerate(seqs):
        t = T0_MS + int((t0_s + i * 0.2) * 1000)
        out.append(fleet.apply_report(report(uav=uav, seq=seq, stamp_ms=t, boot=boot), t).kind)
    return out


@pytest.mark.parametrize("boot", [None, 77], ids=["no-boot", "boot"])
@pytest.mark.parametrize("forged", [(2**32 - 1, 10 * 365 * 86_400_000), (2**32 - 1, 0), (2**31, 5000)],
                         ids=["seq-max-10-years", "seq-max-now", "seq-2^31-in-skew"])
def test_a_forged_report_silences_no_one(boot, forged) -> None:
    fleet = FleetState()
    assert _real(fleet, range(0, 10), 0.0, boot) == ["new"] * 10
    seq, ahead_ms = forged
    t = T0_MS + 2000
    forged_kind = fleet.apply_report(report(seq=seq, stamp_ms=t + ahead_ms, boot=boot), t).kind
    assert forged_kind in ("future", "jump")
    assert _real(fleet, range(10, 85), 2.0, boot) == ["new"] * 75  # 15 s of real reports, all taken
    u = fleet.snapshot(T0_MS + 17_000).uav("u1")
    assert (u.seq, u.lost, u.refused, u.duplicates) == (84, 0, 1, 0)


@pytest.mark.parametrize("boot, first", [(None, ["restart"]), (5, ["jump", "jump", "new"])], ids=["no-boot", "boot"])
def test_a_forged_first_report_is_outvoted_by_the_real_ones(boot, first) -> None:
    fleet = FleetState()
    assert fleet.apply_report(report(seq=2**31, stamp_ms=T0_MS, boot=boot), T0_MS).kind == "new"  # nothing to hold it against
    kinds = _real(fleet, range(0, 10), 0.2, boot)
    assert kinds == first + ["new"] * (10 - len(first))
    u = fleet.snapshot(T0_MS + 3000).uav("u1")
    assert (u.seq, u.lost) == (9, 0)


def test_boots_are_separate_streams() -> None:
    fleet = FleetState()
    assert _real(fleet, range(0, 5), 0.0, boot=1) == ["new"] * 5
    assert _real(fleet, range(0, 5), 1.0, boot=2) == ["restart"] + ["new"] * 4  # seq afresh, not duplicates
    # the first run's history arrives later (replayed from the agent's queue): late, not applied
    t = T0_MS + 3000
    assert fleet.apply_report(report(seq=5, stamp_ms=T0_MS + 950, boot=1), t).kind == "late"
    assert fleet.apply_report(report(seq=5, stamp_ms=T0_MS + 950, boot=1), t).kind == "duplicate"
    u = fleet.snapshot(t).uav("u1")
    assert (u.boot, u.seq, u.restarts, u.late, u.duplicates, u.lost) == (2, 4, 1, 1, 1, 0)


def test_replayed_history_fills_the_gap_and_is_late() -> None:
    fleet = FleetState()
    _real(fleet, range(0, 5), 0.0, boot=3)
    _real(fleet, range(30, 35), 6.0, boot=3)  # 25 reports queued on the agent during an outage
    assert fleet.totals()["lost"] == 25
    now = T0_MS + 8000
    kinds = [fleet.apply_report(report(seq=s, stamp_ms=T0_MS + 1000 + 200 * (s - 5), boot=3,
                                       people=[person(1, primary=LYING)]), now).kind for s in range(5, 30)]
    assert set(kinds) == {"late"}
    assert fleet.totals()["lost"] == 0 and fleet.totals()["late"] == 25
    assert fleet.snapshot(now).people == ()  # history moves no one on the map


def test_old_reports_are_late_even_in_order() -> None:
    fleet = FleetState(late_ms=5000)
    assert fleet.apply_report(report(seq=0, stamp_ms=T0_MS, people=[person(1)]), T0_MS + 6000).kind == "late"
    assert fleet.snapshot(T0_MS + 6000).people == ()


@pytest.mark.parametrize("roster, max_uavs, admitted, refused",
                         [(None, 64, 64, 2000 - 64), (("u1", "u7"), 64, 2, 1998), (None, 0, 0, 2000), ((), 64, 0, 2000)],
                         ids=["cap", "roster", "cap-0", "empty-roster"])
def test_admission_of_uav_ids(roster, max_uavs, admitted, refused) -> None:
    fleet = FleetState(roster=roster, max_uavs=max_uavs)
    for i in range(2000):
        fleet.apply_report(report(uav=f"u{i}", seq=0), T0_MS)
        fleet.set_alive(f"u{i}", True, T0_MS)
    snap = fleet.snapshot(T0_MS)
    assert len(snap.uavs) == admitted
    assert snap.refused_uavs == 2 * refused and len(snap.refused_uav_ids) <= 32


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
