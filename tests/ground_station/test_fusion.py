"""Fusion of people seen by several drones into one picture."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from common.geo import en_to_latlon, latlon_to_en
from ground_station.fusion import FusedPerson, Fusion, PersonObservation, observations_from_report

LAT0, LON0 = -35.3632, 149.1652


def obs(uav, track, east, north, err=2.0, stamp=0, primary=None, secondary=None):
    lat, lon = en_to_latlon(LAT0, LON0, np.array([[east, north]]))
    return PersonObservation(uav, track, float(lat[0]), float(lon[0]), err, stamp, primary, secondary)


def en(p: FusedPerson):
    return latlon_to_en(LAT0, LON0, [p.lat_deg], [p.lon_deg])[0]


def three_drones_five_people(rng, truth, noise_m=1.0, stamp=0, track_base=0):
    out = []
    for u in range(3):
        for k, (e, n) in enumerate(truth):
            de, dn = rng.normal(0, noise_m, 2)
            out.append(obs(f"uav{u}", track_base + 100 * u + k, e + de, n + dn, 1.5, stamp, k % 5, (k + u) % 8))
    return out


def test_three_overlapping_drones_five_people_fuse_to_five():
    rng = np.random.default_rng(0)
    truth = np.array([[0, 0], [8, 3], [-6, 9], [15, -12], [-20, -4]], dtype=float)
    fusion = Fusion(gate_m=3.0, window_ms=3000)
    people = fusion.update(three_drones_five_people(rng, truth), now_ms=0)
    assert len(people) == 5
    for p in people:
        assert len(p.members) == 3 and {u for u, _ in p.members} == {"uav0", "uav1", "uav2"}
        assert len({t % 100 for _, t in p.members}) == 1          # the same person in all three
        k = next(iter(p.members))[1] % 100
        assert np.hypot(*(en(p) - truth[k])) < 2.0
        assert p.err_m == pytest.approx(1.5 / np.sqrt(3), rel=1e-6)  # three equal sightings
        assert p.primary == k % 5
    assert [p.id for p in people] == [1, 2, 3, 4, 5]


@pytest.mark.parametrize("seed", range(5))
def test_many_noisy_trials_count_right(seed):
    rng = np.random.default_rng(100 + seed)
    truth = rng.uniform(-40, 40, (5, 2))
    while min(np.hypot(*(a - b)) for i, a in enumerate(truth) for b in truth[i + 1:]) < 6.0:
        truth = rng.uniform(-40, 40, (5, 2))
    assert len(Fusion().update(three_drones_five_people(rng, truth, noise_m=1.0), 0)) == 5


def test_same_uav_people_are_never_fused():
    # two people a metre apart seen by one drone stay two, however close
    fusion = Fusion(gate_m=5.0)
    people = fusion.update([obs("a", 1, 0, 0), obs("a", 2, 0.5, 0), obs("a", 3, 0.0, 0.2)], 0)
    assert len(people) == 3 and all(len(p.members) == 1 for p in people)
    # with a second drone seeing one of them, it joins exactly one
    people = fusion.update([obs("b", 7, 0.1, 0.0)], 0)
    assert len(people) == 3 and sorted(len(p.members) for p in people) == [1, 1, 2]


# (what, observations, now_ms, expected count)
TABLE = [
    ("empty", [], 0, 0),
    ("one", [obs("a", 1, 0, 0)], 0, 1),
    ("two drones, same spot", [obs("a", 1, 0, 0), obs("b", 1, 1, 0)], 0, 1),
    ("two drones, far apart", [obs("a", 1, 0, 0), obs("b", 1, 30, 0)], 0, 2),
    ("beyond the chi2 gate and the minimum gate", [obs("a", 1, 0, 0, err=0.5), obs("b", 1, 4, 0, err=0.5)], 0, 2),
    ("within the minimum gate though sigmas are tiny", [obs("a", 1, 0, 0, err=0.1), obs("b", 1, 2.5, 0, err=0.1)], 0, 1),
    ("large errors widen the gate", [obs("a", 1, 0, 0, err=8), obs("b", 1, 15, 0, err=8)], 0, 1),
    ("but never beyond max_gate_m", [obs("a", 1, 0, 0, err=100), obs("b", 1, 30, 0, err=100)], 0, 2),
    ("stale observation dropped", [obs("a", 1, 0, 0, stamp=0), obs("b", 1, 0, 0, stamp=5000)], 5000, 1),
    ("all stale", [obs("a", 1, 0, 0, stamp=0)], 10_000, 0),
    ("bad positions rejected", [PersonObservation("a", 1, float("nan"), LON0, 1.0, 0),
                                PersonObservation("a", 2, 95.0, LON0, 1.0, 0),
                                PersonObservation("a", 3, LAT0, LON0, float("inf"), 0)], 0, 0),
]


@pytest.mark.parametrize("what,observations,now_ms,count", TABLE, ids=[t[0] for t in TABLE])
def test_gating_table(what, observations, now_ms, count):
    assert len(Fusion(gate_m=3.0, window_ms=3000, max_gate_m=25.0).update(observations, now_ms)) == count


def test_rejections_are_counted():
    fusion = Fusion()
    fusion.update([PersonObservation("a", 1, float("nan"), 0.0, 1.0, 0), PersonObservation("a", 2, 0.0, 0.0, -1.0, 0)], 0)
    assert fusion.rejected == 2 and fusion.people == []


def test_ids_stay_stable_while_people_move_and_members_change():
    rng = np.random.default_rng(1)
    truth = np.array([[0, 0], [10, 0], [0, 10], [-10, -10], [20, 20]], dtype=float)
    fusion = Fusion()
    first = fusion.update(three_drones_five_people(rng, truth), 0)
    ids = {next(iter(p.members))[1] % 100: p.id for p in first}
    for step in range(1, 6):
        truth = truth + np.array([0.8, 0.3])  # everyone walks ~1 m per second
        # tracks renumbered on every drone each step: only position links them to the old ids
        frame = three_drones_five_people(rng, truth, stamp=1000 * step, track_base=1000 * step)
        people = fusion.update(frame, 1000 * step)
        assert len(people) == 5 and all(p.last_seen_ms == 1000 * step for p in people)
        for p in people:
            k = next(iter(p.members))[1] % 100
            assert p.id == ids[k]


def test_a_new_person_gets_a_fresh_id_and_a_gone_one_leaves_after_the_window():
    fusion = Fusion(window_ms=2000)
    a = fusion.update([obs("a", 1, 0, 0, stamp=0), obs("b", 9, 0.5, 0, stamp=0)], 0)
    assert [p.id for p in a] == [1]
    b = fusion.update([obs("a", 2, 40, 0, stamp=1000)], 1000)
    assert sorted(p.id for p in b) == [1, 2]
    c = fusion.update([obs("a", 2, 40, 0, stamp=2500)], 2500)
    assert [p.id for p in c] == [2]
    assert fusion.update([], 10_000) == []


def test_renumbered_tracks_are_superseded_and_lost_ones_held_for_the_window():
    fusion = Fusion(window_ms=3000)
    fusion.update([obs("a", 1, 0, 0, stamp=0), obs("a", 2, 20, 0, stamp=0)], 0)
    # a's next frame: track 1 became track 5 (same place), track 2 is out of view for now
    people = fusion.update([obs("a", 5, 0.3, 0, stamp=500)], 500)
    assert [(p.id, p.members) for p in people] == [(1, frozenset({("a", 5)})), (2, frozenset({("a", 2)}))]
    assert ("a", 1) not in {m for p in fusion.update([], 600) for m in p.members}   # gone for good
    # two people of one frame never supersede each other, however close
    people = fusion.update([obs("b", 1, 40, 0, stamp=600), obs("b", 2, 40.5, 0, stamp=600)], 600)
    assert len(people) == 4
    # track 2 stays until the window passes
    assert [p.id for p in fusion.update([], 3001)] == [1, 3, 4]


def test_newest_observation_per_track_wins_and_old_ones_do_not_replace_it():
    fusion = Fusion()
    fusion.update([obs("a", 1, 0, 0, stamp=1000)], 1000)
    people = fusion.update([obs("a", 1, 50, 0, stamp=500)], 1000)  # an older, late report
    assert len(people) == 1 and abs(en(people[0])[0]) < 1e-6


def test_action_vote_and_last_seen():
    fusion = Fusion()
    people = fusion.update([obs("a", 1, 0, 0, err=1.0, stamp=100, primary=4, secondary=7),
                            obs("b", 1, 0.5, 0, err=3.0, stamp=300, primary=1, secondary=2),
                            obs("c", 1, 0.2, 0.3, err=2.0, stamp=200, primary=1, secondary=None)], 300)
    (p,) = people
    assert p.primary == 1 and p.secondary == 7 and p.last_seen_ms == 300
    assert p.members == frozenset({("a", 1), ("b", 1), ("c", 1)})


def test_observations_from_report():
    person = lambda track, lat, err: SimpleNamespace(track=track, lat_deg=lat, lon_deg=None if lat is None else LON0,
                                                     pos_err_m=err, primary=1, secondary=7)
    report = SimpleNamespace(uav="uav-1", stamp_ms=1234, people=(person(1, LAT0, 2.5), person(2, None, None), person(3, LAT0, None)))
    got = observations_from_report(report, default_err_m=9.0)
    assert got == [PersonObservation("uav-1", 1, LAT0, LON0, 2.5, 1234, 1, 7), PersonObservation("uav-1", 3, LAT0, LON0, 9.0, 1234, 1, 7)]
    assert observations_from_report(SimpleNamespace(uav="x", stamp_ms=0, people=())) == []


@pytest.mark.parametrize("kwargs", [dict(gate_m=0), dict(gate_m=30, max_gate_m=20), dict(window_ms=0), dict(min_err_m=0)])
def test_bad_parameters(kwargs):
    with pytest.raises(ValueError, match="expected"):
        Fusion(**kwargs)


def biased_drones(seed, biases, n=12, spacing_m=2.5, noise_m=0.3):
    rng = np.random.default_rng(seed)
    truth = []
    while len(truth) < n:
        c = rng.uniform(-15, 15, 2)
        if all(np.hypot(*(c - q)) >= spacing_m for q in truth):
            truth.append(c)
    return [obs(f"u{u}", k, *(t + np.asarray(b) + rng.normal(0, noise_m, 2)), err=1.0)
            for u, b in enumerate(biases) for k, t in enumerate(truth)]


def right_and_pure(people, n):
    return len(people) == n and all(len({t for _, t in p.members}) == 1 for p in people)


def test_registration_removes_per_drone_offsets():
    # each drone's people are shifted together (GPS / heading bias) by about the spacing of the crowd
    biases = [(0.0, 0.0), (2.2, 0.5), (-1.0, -2.0)]
    registered = [right_and_pure(Fusion().update(biased_drones(s, biases), 0), 12) for s in range(10)]
    plain = [right_and_pure(Fusion(register_iterations=0).update(biased_drones(s, biases), 0), 12) for s in range(10)]
    assert sum(registered) >= 9 and sum(plain) <= 1, (registered, plain)
    # the picture as a whole stays at the drones' mean offset
    people = Fusion().update(biased_drones(0, biases, n=5, spacing_m=6.0, noise_m=0.0), 0)
    plain = Fusion(register_iterations=0, gate_m=5.0).update(biased_drones(0, biases, n=5, spacing_m=6.0, noise_m=0.0), 0)
    assert right_and_pure(people, 5) and right_and_pure(plain, 5)
    mean = lambda ps: np.mean([en(p) for p in ps], axis=0)  # noqa: E731
    np.testing.assert_allclose(mean(people), mean(plain), atol=0.05)
    # registration needs people in common: one shared person does not move anybody
    one = Fusion().update([obs("a", 1, 0, 0), obs("b", 1, 2, 0)], 0)
    assert len(one) == 1 and en(one[0])[0] == pytest.approx(1.0, abs=1e-6)
