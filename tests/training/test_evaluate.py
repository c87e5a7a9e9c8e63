"""Pure metrics of drone_agent.training.evaluate: hand-made cases and the pycocotools cross-check."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest

from common.actions import PRIMARY, SECONDARY
from common.errors import ConfigError
from drone_agent.training.evaluate import (
    RECALL_THRESHOLDS,
    GroundTruth,
    Predictions,
    action_ap,
    average_precision,
    bootstrap_difference,
    bootstrap_intervals,
    detection_ap,
    mean_ap,
    score,
    timing_stats,
    track_counts,
)

BOX = [0.0, 0.0, 10.0, 10.0]


def ap(gt, dt, scores, gt_img=None, dt_img=None, **kw):
    gt = np.asarray(gt, float).reshape(-1, 4)
    dt = np.asarray(dt, float).reshape(-1, 4)
    gt_img = np.zeros(len(gt), int) if gt_img is None else gt_img
    dt_img = np.zeros(len(dt), int) if dt_img is None else dt_img
    return average_precision(gt_img, gt, dt_img, dt, scores, **kw).ap


def shifted(dx: float) -> list[float]:
    return [dx, 0.0, 10.0 + dx, 10.0]


# --------------------------------------------------------------------------- hand-made AP

# IoU of BOX and shifted(dx) = (10 - dx) / (10 + dx): 0.5 at dx = 10/3.
# one FP above the TP: precision 0 then 1/2, envelope 1/2 everywhere -> 0.5.
# one miss of 4: recall 3/4 at precision 1: thresholds 0, 0.01, ..., 0.75 -> 76 of 101.
HAND_CASES = [
    ("empty gt and predictions", [], [], [], None),
    ("empty gt, one prediction", [], [BOX], [0.9], None),
    ("empty predictions", [BOX], [], [], 0.0),
    ("perfect", [BOX, [20, 20, 30, 40]], [[20, 20, 30, 40], BOX], [0.3, 0.8], 1.0),
    ("one miss of four", [[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10], [60, 0, 70, 10]],
     [[0, 0, 10, 10], [20, 0, 30, 10], [40, 0, 50, 10]], [0.9, 0.8, 0.7], 76 / 101),
    ("false positive above the true one", [BOX], [[50, 50, 60, 60], BOX], [0.9, 0.8], 0.5),
    ("false positive below the true one", [BOX], [[50, 50, 60, 60], BOX], [0.1, 0.8], 1.0),
    ("shift just under IoU 0.5", [BOX], [shifted(3.3)], [0.9], 1.0),
    ("shift just over IoU 0.5", [BOX], [shifted(3.4)], [0.9], 0.0),
    ("IoU exactly 0.5 matches", [[0, 0, 10, 10]], [[0, 0, 10, 5]], [0.9], 1.0),
    ("duplicate detection is a false positive", [BOX], [BOX, BOX], [0.9, 0.8], 1.0),
    ("duplicate above: tp then fp", [BOX, [20, 0, 30, 10]], [BOX, BOX, [20, 0, 30, 10]], [0.9, 0.8, 0.7],
     # tp, fp, tp: recall .5 @ 1, recall 1 @ 2/3 -> 51 points at 1, 50 at 2/3
     (51 + 50 * 2 / 3) / 101),
]


@pytest.mark.parametrize("name,gt,dt,scores,expected", HAND_CASES, ids=[c[0] for c in HAND_CASES])
def test_hand_made_ap(name, gt, dt, scores, expected):
    got = ap(gt, dt, scores)
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected, abs=1e-12)


def test_recall_thresholds_are_cocos():
    assert len(RECALL_THRESHOLDS) == 101 and RECALL_THRESHOLDS[75] == 0.75 and RECALL_THRESHOLDS[-1] == 1.0


def test_matches_are_per_image():
    # the same box in another image is not a match
    assert ap([BOX], [BOX], [0.9], gt_img=np.array([0]), dt_img=np.array([1])) == 0.0
    assert ap([BOX, BOX], [BOX, BOX], [0.9, 0.8], gt_img=np.array([0, 1]), dt_img=np.array([1, 0])) == pytest.approx(1.0)


def test_max_dets_per_image():
    # 3 detections, the true one scored lowest: dropped with max_dets=2
    dt = [[50, 50, 60, 60], [70, 70, 80, 80], BOX]
    assert ap([BOX], dt, [0.9, 0.8, 0.7], max_dets=2) == 0.0
    assert ap([BOX], dt, [0.9, 0.8, 0.7], max_dets=3) == pytest.approx(1 / 3)


def test_crowd_region_absorbs_detections():
    # two small detections inside a crowd region: ignored, not false positives
    region = [0, 0, 100, 100]
    assert ap([BOX, region], [BOX, [40, 40, 50, 50], [60, 60, 70, 70]], [0.5, 0.9, 0.8], gt_crowd=[False, True]) == pytest.approx(1.0)
    assert ap([BOX], [BOX, [40, 40, 50, 50]], [0.5, 0.9]) == 0.5


@pytest.mark.parametrize(
    "bad",
    [
        dict(dt=[[0, 0, np.nan, 1]], scores=[0.5]),
        dict(dt=[[5, 0, 1, 1]], scores=[0.5]),
        dict(dt=[BOX], scores=[np.inf]),
        dict(dt=[BOX], scores=[0.5, 0.4]),
    ],
)
def test_bad_input_is_a_named_error(bad):
    with pytest.raises(ConfigError):
        ap([BOX], bad["dt"], bad["scores"])


# --------------------------------------------------------------------------- height bands


def test_height_bands():
    # heights 10 (small), 20 (medium), 40 (large); detections: a small FP (.95), the small TP (.9),
    # an unmatched FP of height 20 (.8), the large TP (.7).
    gt = GroundTruth.build([0], [0, 0, 0], [[0, 0, 5, 10], [20, 0, 30, 20], [40, 0, 60, 40]])
    xyxy = np.array([[100, 100, 105, 110], [0, 0, 5, 10], [100, 0, 110, 20], [40, 0, 60, 40]], float)
    pred = Predictions(np.zeros(4, int), xyxy, np.array([0.95, 0.9, 0.8, 0.7]), np.full(4, -1), None, None)
    res = detection_ap(gt, pred)
    # all: fp tp fp tp over 3 gt -> envelope 1/2 up to recall 2/3 (67 thresholds)
    assert res["all"].ap == pytest.approx(0.5 * 67 / 101, abs=1e-12)
    # small: the medium-height FP and the large TP are ignored -> fp, tp
    assert res["small"].ap == pytest.approx(0.5, abs=1e-12)
    # medium: the height-20 FP counts, both TPs match ignored gt, the small FP is outside
    assert res["medium"].ap == 0.0 and res["medium"].fp == 1 and res["medium"].tp == 0
    # large: only the large TP counts
    assert res["large"].ap == pytest.approx(1.0) and (res["large"].tp, res["large"].fp) == (1, 0)
    assert [res[b].n_gt for b in ("all", "small", "medium", "large")] == [3, 1, 1, 1]


def test_band_edges_are_half_open():
    # a person exactly 16 px tall is "medium", not "small"
    gt = GroundTruth.build([0], [0], [[0, 0, 8, 16]])
    pred = Predictions(np.zeros(1, int), np.array([[0, 0, 8, 16.0]]), np.array([0.9]), np.full(1, -1), None, None)
    res = detection_ap(gt, pred)
    assert res["small"].ap is None and res["medium"].ap == pytest.approx(1.0) and res["large"].ap is None


# --------------------------------------------------------------------------- action AP


def _probs(k: int, **by_index: float) -> np.ndarray:
    p = np.zeros(k)
    for i, v in by_index.items():
        p[int(i[1:])] = v
    return p


def test_action_ap_hand_made():
    walking, sitting = PRIMARY.index("Walking"), PRIMARY.index("Sitting")
    carrying = SECONDARY.index("Carrying")
    none = len(SECONDARY)
    # A walks and carries in image 0, B sits (no secondary) in image 1; boxes found perfectly.
    gt = GroundTruth.build([0, 1], [0, 1], [BOX, BOX], primary=[walking, sitting], secondary=[carrying, none])
    primary_p = np.array([_probs(5, **{f"c{walking}": 0.8, f"c{sitting}": 0.2}),
                          _probs(5, **{f"c{walking}": 0.9, f"c{sitting}": 0.1})])
    secondary_p = np.array([_probs(8, **{f"c{carrying}": 0.7, f"c{none}": 0.3}),
                            _probs(8, **{f"c{carrying}": 0.3, f"c{none}": 0.7})])
    pred = Predictions(np.array([0, 1]), np.array([BOX, BOX], float), np.array([1.0, 1.0]), np.full(2, -1), primary_p, secondary_p)
    primary, secondary = action_ap(gt, pred)
    # walking: B (.9, not walking) above A (.8) -> fp, tp -> 0.5; sitting: A (.2) fp above B (.1) -> 0.5
    assert primary["Walking"].ap == pytest.approx(0.5) and primary["Sitting"].ap == pytest.approx(0.5)
    assert primary["Standing"].ap is None and primary["Running"].ap is None and primary["Lying"].ap is None
    assert secondary["Carrying"].ap == pytest.approx(1.0)
    assert all(secondary[c].ap is None for c in SECONDARY if c != "Carrying")
    assert mean_ap(primary) == pytest.approx(0.5) and mean_ap(secondary) == pytest.approx(1.0)
    # the detection confidence multiplies the action probability: A at conf 1, B at conf .5 -> walking 1.0
    pred2 = Predictions(pred.image, pred.xyxy, np.array([1.0, 0.5]), pred.track, primary_p, secondary_p)
    assert action_ap(gt, pred2)[0]["Walking"].ap == pytest.approx(1.0)

    res = score(gt, pred)
    assert res["primary_map"] == pytest.approx(0.5) and res["secondary_map"] == pytest.approx(1.0)
    assert res["primary_ap"]["Running"] is None and "none" not in res["secondary_ap"]
    no_head = score(gt, Predictions(pred.image, pred.xyxy, pred.conf, pred.track, None, None))
    assert no_head["primary_map"] is None and no_head["secondary_map"] is None and no_head["det_ap50"] == pytest.approx(1.0)


def test_detection_recall_by_primary_action():
    walking, sitting = PRIMARY.index("Walking"), PRIMARY.index("Sitting")
    other = [100.0, 100.0, 110.0, 130.0]
    # image 0: A walks (found) and C walks (missed); image 1: B sits (missed); a far false positive
    gt = GroundTruth.build([0, 1], [0, 0, 1], [BOX, [200.0, 0.0, 210.0, 20.0], other], primary=[walking, walking, sitting])
    far = [300.0, 300.0, 310.0, 330.0]
    pred = Predictions(np.array([0, 1]), np.array([BOX, far], float), np.array([0.9, 0.8]), np.full(2, -1), None, None)
    res = score(gt, pred)["det_recall_by_primary"]
    assert res["Walking"] == pytest.approx(0.5) and res["Sitting"] == pytest.approx(0.0) and res["Standing"] is None
    found_b = Predictions(np.array([0, 1]), np.array([BOX, other], float), np.array([0.9, 0.01]), np.full(2, -1), None, None)
    assert score(gt, found_b)["det_recall_by_primary"]["Sitting"] == pytest.approx(1.0)  # any score counts


def test_score_on_empty_everything():
    gt = GroundTruth.build([], [], np.zeros((0, 4)))
    res = score(gt, Predictions.from_detections([]))
    assert res["det_ap50"] is None and res["primary_map"] is None and res["id_switches_per_100"] is None


# --------------------------------------------------------------------------- identity switches


def _box(x: float) -> list[float]:
    return [x, 0.0, x + 10.0, 20.0]


def test_identity_switches_hand_made():
    # (video, [(gt track, x)], [(pred track, x)]) per frame; GT 1 at x=0, GT 2 at x=50
    frames = [
        (0, [(1, 0), (2, 50)], [(10, 0), (20, 50)]),
        (0, [(1, 0), (2, 50)], [(10, 0), (20, 50), (-1, 100)]),   # untracked prediction ignored
        (0, [(1, 0), (2, 50)], [(11, 0), (20, 50)]),              # GT 1 -> 11: switch
        (0, [(1, 0), (2, 50)], [(20, 50)]),                       # GT 1 missed
        (0, [(1, 0), (2, 50)], [(11, 0), (20, 50)]),              # back to 11 after the gap: no switch
        (0, [(1, 0), (2, 50)], [(20, 0), (11, 50)]),              # swap: two switches
        (0, [(1, 0)], [(20, 2), (30, 0)]),                        # 30 overlaps more, 20 still valid: kept
        (1, [(1, 0)], [(99, 0)]),                                 # new video: no switch
        (1, [], [(99, 0)]),                                       # a false positive
    ]
    image_video, g_img, g_xyxy, g_trk, p_img, p_xyxy, p_trk = [], [], [], [], [], [], []
    for i, (v, gts, preds) in enumerate(frames):
        image_video.append(v)
        for t, x in gts:
            g_img.append(i), g_xyxy.append(_box(x)), g_trk.append(t)
        for t, x in preds:
            p_img.append(i), p_xyxy.append(_box(x)), p_trk.append(t)
    gt = GroundTruth.build(image_video, g_img, g_xyxy, g_trk)
    n = len(p_img)
    pred = Predictions(np.array(p_img), np.array(p_xyxy, float), np.ones(n), np.array(p_trk), None, None)
    c = track_counts(gt, pred)
    assert (c.frames, c.gt_boxes, c.id_switches) == (9, 14, 3)
    assert c.matches == 13 and c.misses == 1 and c.false_positives == 2
    assert c.id_switches_per_100 == pytest.approx(100 * 3 / 9)
    untracked = Predictions(pred.image, pred.xyxy, pred.conf, np.full(n, -1), None, None)
    assert track_counts(gt, untracked) is None


# --------------------------------------------------------------------------- timing


@pytest.mark.parametrize("n,ok", [(0, False), (29, False), (30, True)])
def test_timing_needs_30_frames(n, ok):
    ms = [10.0 + (i % 2) for i in range(n)]
    if not ok:
        with pytest.raises(ConfigError, match="30 timed frames"):
            timing_stats(ms)
        return
    t = timing_stats(ms)
    assert t["ms_mean"] == pytest.approx(10.5) and t["ms_median"] == pytest.approx(10.5)
    assert t["ms_2sigma"] == pytest.approx(2 * np.std(ms, ddof=1))


# --------------------------------------------------------------------------- pycocotools


def _random_case(seed: int, grid: bool):
    """Images (some empty), jittered detections of the ground truth plus false positives."""
    rng = np.random.default_rng(seed)
    n_img = 25
    gt_img, gt_xywh, dt_img, dt_xywh = [], [], [], []
    for i in range(n_img):
        n_gt = 0 if i % 7 == 3 else int(rng.integers(0, 7))
        for _ in range(n_gt):
            xywh = [rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(3, 40), rng.uniform(3, 60)]
            gt_img.append(i), gt_xywh.append(xywh)
            for _ in range(int(rng.integers(0, 3))):  # 0, 1 or 2 detections near it
                j = np.asarray(xywh) + rng.normal(0, 2.5, 4) * [1, 1, 0.5, 0.5]
                dt_img.append(i), dt_xywh.append([j[0], j[1], max(j[2], 1), max(j[3], 1)])
        if i % 7 != 5:
            for _ in range(int(rng.integers(0, 4))):
                dt_img.append(i), dt_xywh.append([rng.uniform(0, 200), rng.uniform(0, 200), rng.uniform(3, 40), rng.uniform(3, 60)])
    gt_xywh = np.asarray(gt_xywh, float).reshape(-1, 4)
    dt_xywh = np.asarray(dt_xywh, float).reshape(-1, 4)
    scores = rng.random(len(dt_xywh))
    if grid:  # exact arithmetic, ties in IoU and score
        gt_xywh, dt_xywh, scores = np.round(gt_xywh * 2) / 2, np.round(dt_xywh * 2) / 2, np.round(scores * 8) / 8
    crowd = rng.random(len(gt_xywh)) < 0.1
    return n_img, np.asarray(gt_img, int), gt_xywh, np.asarray(dt_img, int), dt_xywh, scores, crowd


def _coco_ap(n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd, band=None, max_dets=100):
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    if len(dt_xywh) == 0:
        return None
    anns = [
        {"id": k + 1, "image_id": int(i) + 1, "category_id": 1, "bbox": [float(v) for v in b],
         "area": float(b[3]), "iscrowd": int(c)}
        for k, (i, b, c) in enumerate(zip(gt_img, gt_xywh, crowd))
    ]
    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt = COCO()
        coco_gt.dataset = {"images": [{"id": i + 1} for i in range(n_img)], "annotations": anns,
                           "categories": [{"id": 1, "name": "person"}]}
        coco_gt.createIndex()
        coco_dt = coco_gt.loadRes([
            {"image_id": int(i) + 1, "category_id": 1, "bbox": [float(v) for v in b], "score": float(s)}
            for i, b, s in zip(dt_img, dt_xywh, scores)
        ])
        for a in coco_dt.dataset["annotations"]:
            a["area"] = a["bbox"][3]  # "area" = height: COCO's area ranges become height bands
        ev = COCOeval(coco_gt, coco_dt, "bbox")
        ev.params.maxDets = [max_dets]
        # COCO's ranges are closed; ours are [lo, hi)
        ev.params.areaRng = [[0, 1e10] if band is None else [band[0], np.nextafter(min(band[1], 1e10), -np.inf)]]
        ev.params.areaRngLbl = ["x"]
        ev.evaluate()
        ev.accumulate()
    p = ev.eval["precision"][0, :, 0, 0, 0]
    return None if (p < 0).all() else float(p.mean())


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("grid", [False, True])
@pytest.mark.parametrize("band", [None, (0.0, 16.0), (16.0, 32.0), (32.0, np.inf)])
def test_matches_pycocotools(seed, grid, band):
    n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd = _random_case(seed, grid)
    to_xyxy = lambda b: np.c_[b[:, :2], b[:, :2] + b[:, 2:]]  # noqa: E731
    expected = _coco_ap(n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd, band)
    got = average_precision(gt_img, to_xyxy(gt_xywh), dt_img, to_xyxy(dt_xywh), scores, gt_crowd=crowd, height_band_px=band).ap
    if expected is None:
        assert got is None
    else:
        assert got == pytest.approx(expected, abs=1e-6)


@pytest.mark.parametrize("max_dets", [1, 3])
def test_max_dets_matches_pycocotools(max_dets):
    n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd = _random_case(11, False)
    to_xyxy = lambda b: np.c_[b[:, :2], b[:, :2] + b[:, 2:]]  # noqa: E731
    expected = _coco_ap(n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd, max_dets=max_dets)
    got = average_precision(gt_img, to_xyxy(gt_xywh), dt_img, to_xyxy(dt_xywh), scores, gt_crowd=crowd, max_dets=max_dets).ap
    assert got == pytest.approx(expected, abs=1e-6)


def test_predictions_from_detections():
    from drone_agent.perception.types import Detections

    p5, p8 = np.full((1, 5), 0.2, np.float32), np.full((1, 8), 0.125, np.float32)
    one = Detections(np.array([BOX], np.float32), np.array([0.9], np.float32), np.array([7]), p5, p8)
    # an empty frame may leave the action columns None (the container's default)
    pred = Predictions.from_detections([Detections(), one, Detections()])
    assert pred.image.tolist() == [1] and pred.track.tolist() == [7] and pred.primary_p.shape == (1, 5)
    assert Predictions.from_detections([]).primary_p is None
    assert Predictions.from_detections([Detections(), Detections()]).secondary_p is None
    no_head = Detections(np.array([BOX], np.float32), np.array([0.9], np.float32))
    assert Predictions.from_detections([no_head, Detections()]).primary_p is None
    with pytest.raises(ConfigError, match="every frame with detections"):
        Predictions.from_detections([one, no_head])


def _videos_table(found_per_video):
    """One frame per video, one person per frame; the detector finds the person of video v when
    found_per_video[v], else it puts a box elsewhere."""
    n = len(found_per_video)
    gt = GroundTruth.build(np.arange(n), np.arange(n), np.tile(BOX, (n, 1)))
    far = [50.0, 50.0, 60.0, 60.0]
    xyxy = np.array([BOX if f else far for f in found_per_video], float)
    pred = Predictions(np.arange(n), xyxy, np.full(n, 0.9), np.full(n, -1), None, None)
    return gt, pred


def test_bootstrap_over_videos_spans_the_per_video_spread():
    gt, pred = _videos_table([True] * 10)
    b = bootstrap_intervals(gt, pred, 50)
    assert b["det_ap50"] == pytest.approx([1.0, 1.0]) and b["primary_map"] is None and b["resamples"] == 50
    gt, pred = _videos_table([True] * 5 + [False] * 5)  # AP moves with how many found videos a resample draws
    full = detection_ap(gt, pred)["all"].ap
    lo, hi = bootstrap_intervals(gt, pred, 400, seed=1)["det_ap50"]
    assert lo < full < hi and hi - lo > 0.2
    assert bootstrap_intervals(gt, pred, 400, seed=1)["det_ap50"] == [lo, hi]  # seeded
    with pytest.raises(ConfigError, match="resamples"):
        bootstrap_intervals(gt, pred, 1)


def test_paired_bootstrap_sees_a_difference_that_each_interval_hides():
    """A finds the person of every video B finds, and one more in ten: their own intervals
    overlap, but on the same resampled videos A is never behind."""
    found_b = [True] * 5 + [False] * 5
    gt, pred_b = _videos_table(found_b)
    _, pred_a = _videos_table([True] * 6 + [False] * 4)
    own_a, own_b = (bootstrap_intervals(gt, p, 300, seed=2)["det_ap50"] for p in (pred_a, pred_b))
    assert own_a[0] < own_b[1]  # the two intervals overlap
    d = bootstrap_difference(gt, pred_a, pred_b, 300, seed=2)["det_ap50"]
    assert d["a_minus_b"][0] >= 0.0 and d["a_minus_b"][1] > 0.0 and d["a_ahead"] > 0.5
    same = bootstrap_difference(gt, pred_b, pred_b, 50)["det_ap50"]
    assert same["a_minus_b"] == [0.0, 0.0] and same["a_ahead"] == 0.0


# --------------------------------------------------------------------------- the library mapping, cross-checked


def test_empty_case_matches_pycocotools():
    """No ground truth and no detections: COCO leaves precision at -1 (undefined), AP is None."""
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    with contextlib.redirect_stdout(io.StringIO()):
        coco_gt, coco_dt = COCO(), COCO()
        for c in (coco_gt, coco_dt):
            c.dataset = {"images": [{"id": 1}], "annotations": [], "categories": [{"id": 1}]}
            c.createIndex()
        ev = COCOeval(coco_gt, coco_dt, "bbox")
        ev.params.iouThrs = np.array([0.5])
        ev.evaluate()
        ev.accumulate()
    assert (ev.eval["precision"] == -1).all()
    r = average_precision([], np.zeros((0, 4)), [], np.zeros((0, 4)), [])
    assert r.ap is None and (r.n_gt, r.tp, r.fp) == (0, 0, 0) and (r.precision_101 == 0).all()
    res = score(GroundTruth.build([0, 0], [], np.zeros((0, 4))), Predictions.from_detections([]))
    assert res["det_ap50"] is None and all(res[f"det_ap50_{b}"] is None for b in ("small", "medium", "large"))


def test_no_cap_on_detections_per_image():
    # 150 false positives above the one true detection: COCO's default maxDets=100 would drop it
    far = [[200.0 + 3 * k, 200.0, 202.0 + 3 * k, 210.0] for k in range(150)]
    scores = np.r_[np.linspace(0.9, 0.5, 150), 0.1]
    got = ap([BOX], far + [BOX], scores)
    assert got == pytest.approx(1 / 151, abs=1e-12)
    n_img, gt_img, dt_img = 1, np.array([0]), np.zeros(151, int)
    to_xywh = lambda b: np.c_[b[:, :2], b[:, 2:] - b[:, :2]]  # noqa: E731
    expected = _coco_ap(n_img, gt_img, to_xywh(np.array([BOX])), dt_img, to_xywh(np.array(far + [BOX])), scores,
                        np.zeros(1, bool), max_dets=1000)
    assert got == pytest.approx(expected, abs=1e-12)
    assert ap([BOX], far + [BOX], scores, max_dets=100) == 0.0


@pytest.mark.parametrize("seed", range(4))
def test_score_matches_pycocotools_per_class(seed):
    """Detection bands, per-class action AP and the mAPs of ``score`` against pycocotools run
    directly (loadRes, one class at a time) on random tables with ignore regions."""
    n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd = _random_case(seed, seed % 2 == 1)
    rng = np.random.default_rng(100 + seed)
    primary = rng.integers(-1, len(PRIMARY), len(gt_img))
    secondary = rng.integers(0, len(SECONDARY) + 1, len(gt_img))
    primary_p = rng.dirichlet(np.ones(len(PRIMARY)), len(dt_img))
    secondary_p = rng.dirichlet(np.ones(len(SECONDARY) + 1), len(dt_img))
    to_xyxy = lambda b: np.c_[b[:, :2], b[:, :2] + b[:, 2:]]  # noqa: E731
    gt = GroundTruth.build(np.zeros(n_img, int), gt_img, to_xyxy(gt_xywh), None, primary, secondary, crowd)
    pred = Predictions(dt_img, to_xyxy(dt_xywh), scores, np.full(len(dt_img), -1), primary_p, secondary_p)
    res = score(gt, pred)
    for band, key in ((None, "det_ap50"), ((0.0, 16.0), "det_ap50_small"), ((16.0, 32.0), "det_ap50_medium"),
                      ((32.0, np.inf), "det_ap50_large")):
        expected = _coco_ap(n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd, band, max_dets=1000)
        assert (res[key] is None) if expected is None else res[key] == pytest.approx(expected, abs=1e-6), key
    for group, names, gt_class, probs in (("primary", PRIMARY, primary, primary_p),
                                          ("secondary", SECONDARY, secondary, secondary_p)):
        expected_aps = []
        for c, name in enumerate(names):
            sel = (gt_class == c) | crowd
            expected = _coco_ap(n_img, gt_img[sel], gt_xywh[sel], dt_img, dt_xywh, scores * probs[:, c], crowd[sel],
                                max_dets=1000)
            got = res[f"{group}_ap"][name]
            assert (got is None) if expected is None else got == pytest.approx(expected, abs=1e-6), (group, name)
            if expected is not None:
                expected_aps.append(expected)
        assert res[f"{group}_map"] == pytest.approx(np.mean(expected_aps), abs=1e-6)


def test_bootstrap_resample_equals_evaluating_the_resampled_videos():
    """The bootstrap re-accumulates COCO's per-image results; evaluating the repeated videos as a
    data set of their own gives the same figures."""
    from drone_agent.training.evaluate import headline

    n_img, gt_img, gt_xywh, dt_img, dt_xywh, scores, crowd = _random_case(3, True)
    to_xyxy = lambda b: np.c_[b[:, :2], b[:, :2] + b[:, 2:]]  # noqa: E731
    image_video = np.repeat(np.arange(5), 5)  # 25 images, 5 videos
    gt = GroundTruth.build(image_video, gt_img, to_xyxy(gt_xywh), crowd=crowd)
    pred = Predictions(dt_img, to_xyxy(dt_xywh), scores, np.full(len(dt_img), -1), None, None)
    pick = [3, 0, 3, 1, 1]
    images = np.concatenate([np.arange(5 * v, 5 * v + 5) for v in pick])
    g_rows = np.concatenate([np.flatnonzero(gt_img == i) for i in images])
    g_new = np.concatenate([np.full(np.count_nonzero(gt_img == i), k) for k, i in enumerate(images)])
    p_rows = np.concatenate([np.flatnonzero(dt_img == i) for i in images])
    p_new = np.concatenate([np.full(np.count_nonzero(dt_img == i), k) for k, i in enumerate(images)])
    sub_gt = GroundTruth.build(np.repeat(np.arange(5), 5), g_new, gt.xyxy[g_rows], crowd=crowd[g_rows])
    sub_pred = Predictions(p_new, pred.xyxy[p_rows], scores[p_rows], np.full(len(p_rows), -1), None, None)
    from drone_agent.training.evaluate import _Headline

    assert _Headline(gt, pred).values(images)["det_ap50"] == pytest.approx(headline(sub_gt, sub_pred)["det_ap50"], abs=1e-12)
