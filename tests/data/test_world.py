"""The shared synthetic world of the fleet demo: one world, several views, scripted events."""

from __future__ import annotations

import pytest

from common.actions import PRIMARY
from drone_agent.data.world import LIE_DOWN_S, MAX_VIEWS, ZONE_EN, ZONE_ENTRY_S, SharedWorld, view_pose
from drone_agent.sources import SourceError, make_reader, parse_synthetic
from ground_station.alerts import Zone

SIZE = (320, 184)
ZONE = Zone("river", tuple((n, e) for e, n in ZONE_EN))  # (north, east) stands in for (lat, lon) here


def visible(frame) -> dict[int, str]:
    return {lab.track_id: PRIMARY[lab.primary] for lab in frame.labels if not lab.lost and lab.primary is not None}


def test_views_share_the_people_and_their_footprints_overlap() -> None:
    views = [SharedWorld(3, k, SIZE) for k in range(3)]
    frames = [v.advance_to(12.0) for v in views]
    assert frames[0].ground_en == frames[1].ground_en == frames[2].ground_en  # one world
    assert len({(f.pose.east_m, f.pose.north_m) for f in frames}) == 3  # three cameras
    casualty = views[0].scripted_track("casualty")
    assert all(v.scripted_track("casualty") == casualty for v in views)
    seen_by = [k for k, f in enumerate(frames) if casualty in visible(f)]
    assert len(seen_by) >= 2, f"the scripted casualty is seen by views {seen_by} only"
    shared = set(visible(frames[0])) & set(visible(frames[1])) | set(visible(frames[1])) & set(visible(frames[2]))
    assert shared, "no person seen by two neighbouring views"


def test_scripted_casualty_lies_down_and_stays() -> None:
    world = SharedWorld(0, 0, SIZE)
    track = None
    for t in (1.0, LIE_DOWN_S + 1, 30.0, 55.0):
        frame = world.advance_to(t)
        track = world.scripted_track("casualty")
        e, n = frame.ground_en[track]
        want = "Walking" if t < LIE_DOWN_S else "Lying"
        assert [p.primary for p in world._people if p.track == track] == [want], t
        if t > LIE_DOWN_S:
            assert (round(e, 3), round(n, 3)) == (4.0, -4.0)


def test_scripted_person_walks_into_the_zone() -> None:
    world = SharedWorld(0, 1, SIZE)
    for t, inside in ((ZONE_ENTRY_S - 2.0, False), (ZONE_ENTRY_S + 1.0, True), (50.0, True)):
        frame = world.advance_to(t)
        e, n = frame.ground_en[world.scripted_track("zone")]
        assert ZONE.contains(n, e) is inside, (t, e, n)


@pytest.mark.parametrize("view", [0, 1, 2, 5, MAX_VIEWS - 1])
def test_view_poses_circle_the_centre(view) -> None:
    a, b = view_pose(view, 0.0, SIZE), view_pose(view, 30.0, SIZE)
    for p in (a, b):
        assert 6.0 <= (p.east_m ** 2 + p.north_m ** 2) ** 0.5 <= 30.0 and 25 <= p.alt_m <= 50
    assert (a.east_m, a.north_m) != (b.east_m, b.north_m)


def test_source_specs() -> None:
    assert parse_synthetic("synthetic:7") == (7, None)
    assert parse_synthetic("synthetic:7:2") == (7, 2)
    assert parse_synthetic("video.mp4") is None
    for bad in ("synthetic:7:", "synthetic:7:16", "synthetic:7:x", "synthetic::1"):
        with pytest.raises(SourceError, match="expected synthetic:SEED"):
            parse_synthetic(bad)
    assert make_reader("synthetic:7:2").name == "synthetic:7:2"
    with pytest.raises(ValueError, match="expected a view"):
        SharedWorld(0, MAX_VIEWS)
