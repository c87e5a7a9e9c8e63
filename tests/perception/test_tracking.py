import numpy as np
import pytest

from common.errors import ConfigError
from drone_agent.perception.tracking import Tracker, TrackerConfig


def box(x, y=0.0, w=10.0, h=20.0):
    return (x, y, x + w, y + h)


# (name, config, frames of boxes, expected public ids per frame, expected died keys per frame)
CASES = [
    ("empty frames", TrackerConfig(), [[], [], []], [[], [], []], [(), (), ()]),
    ("birth after k=3", TrackerConfig(min_hits=3), [[box(0)], [box(1)], [box(2)], [box(3)]],
     [[-1], [-1], [0], [0]], [(), (), (), ()]),
    ("k=1 confirms at once", TrackerConfig(min_hits=1), [[box(0)], [box(0)]], [[0], [0]], [(), ()]),
    ("tentative dies on its first miss", TrackerConfig(min_hits=3), [[box(0)], [], [box(0)]],
     [[-1], [], [-1]], [(), (0,), ()]),
    ("death after m=2 misses", TrackerConfig(min_hits=1, max_misses=2), [[box(0)], [], [], [box(0)]],
     [[0], [], [], [1]], [(), (), (0,), ()]),
    ("survives m-1 misses", TrackerConfig(min_hits=1, max_misses=3), [[box(0)], [], [], [box(0)]],
     [[0], [], [], [0]], [(), (), (), ()]),
    ("far jump is a new track", TrackerConfig(min_hits=1), [[box(0)], [box(200)]], [[0], [1]], [(), ()]),  # the old track is only missed once
    ("two people, second arrives later", TrackerConfig(min_hits=2), [[box(0)], [box(0), box(100)], [box(100), box(0)]],
     [[-1], [0, -1], [1, 0]], [(), (), ()]),
]


@pytest.mark.parametrize("name, cfg, frames, ids, died", CASES, ids=[c[0] for c in CASES])
def test_tracker_table(name, cfg, frames, ids, died):
    tracker = Tracker(cfg)
    for boxes, want_ids, want_died in zip(frames, ids, died):
        upd = tracker.update(np.array(boxes, dtype=np.float32).reshape(-1, 4))
        assert upd.track.tolist() == want_ids
        assert upd.died == want_died
        assert np.all(upd.key >= 0) and upd.key.dtype == np.int64 and not upd.dropped.any()
        confirmed = upd.track >= 0
        assert np.array_equal(upd.track[confirmed], upd.key[confirmed])


def test_ids_are_per_instance():
    a, b = Tracker(TrackerConfig(min_hits=1)), Tracker(TrackerConfig(min_hits=1))
    assert a.update(np.array([box(0), box(50)])).track.tolist() == [0, 1]
    assert b.update(np.array([box(0)])).track.tolist() == [0]
    assert a.reset() == (0, 1)
    assert a.update(np.array([box(0)])).track.tolist() == [2]  # counter is not reused


def test_crossing_paths_keep_ids_with_constant_velocity():
    tracker = Tracker(TrackerConfig(min_hits=1, iou_gate=0.1))
    rng = np.random.default_rng(0)
    ids_a, ids_b = set(), set()
    for t in range(10):
        dets = np.array([box(7.0 * t, 2.0), box(63.0 - 7.0 * t, 0.0)])
        order = rng.permutation(2)
        upd = tracker.update(dets[order])
        track = np.empty(2, dtype=np.int64)
        track[order] = upd.track
        ids_a.add(int(track[0]))
        ids_b.add(int(track[1]))
    assert ids_a == {0} and ids_b == {1}


def test_prediction_bridges_a_missed_frame():
    wide = lambda x: box(x, w=30.0)  # noqa: E731
    tracker = Tracker(TrackerConfig(min_hits=1, max_misses=3, iou_gate=0.3))
    tracker.update(np.array([wide(0)]))
    assert tracker.update(np.array([wide(10)])).track.tolist() == [0]
    tracker.update(np.zeros((0, 4)))
    upd = tracker.update(np.array([wide(30)]))  # IoU 0.2 with the last box: matched only through the prediction
    assert upd.track.tolist() == [0]
    assert tracker.update(np.array([wide(40), wide(500)])).track.tolist() == [0, 1]


@pytest.mark.parametrize("kwargs", [{"iou_gate": 0.0}, {"min_hits": 0}, {"max_misses": 0}, {"velocity_gain": 1.5}])
def test_bad_config(kwargs):
    with pytest.raises(ConfigError):
        TrackerConfig(**kwargs)


@pytest.mark.parametrize("ego_motion, switches", [(True, False), (False, True)])
def test_a_panning_camera_keeps_ids_when_the_image_shift_is_given(ego_motion, switches):
    """A person walking 1 px/frame while the camera pans: the image moves 12 px/frame, then
    stops. With the shift, the track follows the ground; without it, the stop breaks it."""
    tracker = Tracker(TrackerConfig(min_hits=1, ego_motion=ego_motion))
    ids = set()
    x = 0.0
    for t in range(12):
        shift = -12.0 if t < 6 else 0.0  # the ground moves left in the image while the drone flies right
        x += shift + 1.0
        upd = tracker.update(np.array([box(x)]), np.array([shift if t else 0.0, 0.0]))
        ids.add(int(upd.track[0]))
    assert (len(ids) > 1) == switches


def test_a_second_box_on_a_confirmed_track_is_a_duplicate_without_a_track():
    person, upper = box(0, h=20.0), (1.0, 0.0, 9.0, 8.0)  # upper: inside person (IoU 0.32, IoS 1)
    for ios, want in ((0.0, False), (0.7, True)):
        tracker = Tracker(TrackerConfig(min_hits=1, duplicate_ios=ios))
        tracker.update(np.array([person]))
        upd = tracker.update(np.array([person, upper]))
        assert upd.dropped.tolist() == [False, want] and upd.track[0] == 0
        assert (upd.key[1] == -1) == want and len(tracker.live_keys) == (1 if want else 2)
    # next to a tentative track, or apart from the tracked box, a box starts its own track
    tentative = Tracker(TrackerConfig(min_hits=3, duplicate_ios=0.7))
    tentative.update(np.array([person]))
    assert not tentative.update(np.array([person, upper])).dropped.any()
    apart = Tracker(TrackerConfig(min_hits=1, duplicate_ios=0.7))
    apart.update(np.array([person]))
    assert not apart.update(np.array([person, box(8.0)])).dropped.any()  # touching neighbour: IoS 0.2
    with pytest.raises(ConfigError):
        TrackerConfig(duplicate_ios=1.5)
