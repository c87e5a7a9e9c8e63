"""The evaluation of the paper's tables: detection AP, action AP, identity switches, timing.

Metrics over flat box tables, plus one shell, ``evaluate_model``, that runs a perception
pipeline over a data set split and scores it. Average precision is pycocotools' (``COCOeval``,
box IoU), fed with these tables; what this module adds is how the tables map onto COCO:

- IoU of boxes without the "+1"; IoU 0.5 is a match (>=): ``params.iouThrs = [0.5]``.
- Per image, detections are taken by decreasing score (ties: input order) and each is matched
  greedily to the unmatched ground-truth box of highest IoU that is not ignored, else to the best
  ignored one; a detection matched to an ignored box is ignored. Precision is made monotone and
  read at COCO's 101 recall thresholds; AP = their mean. With no non-ignored ground truth, AP is
  undefined: None (JSON null), where COCO writes -1.
- No cap on detections per image: ``params.maxDets`` is set to the largest number of detections
  any image has (COCO's 100 would drop boxes of crowded frames). ``max_dets`` caps on request.
- Height bands, not COCO's areas: every annotation's "area" is set to its box height in pixels
  (detections too, which COCO would give w x h), so ``params.areaRng`` selects heights. COCO's
  ranges are closed, ours half-open [lo, hi): the upper end is ``nextafter(hi, -inf)``, which for
  floats is exactly "< hi". Ground truth outside the band is ignored, and so are unmatched
  detections outside it, as COCO does with areas.
- Ignore regions (``crowd``) are COCO's ``iscrowd``: IoU = intersection / detection area, any
  number of detections absorbed. Boxes merely ignored (matched at most once, like out-of-band
  ones) get "area" -1, below every range: pycocotools overwrites an "ignore" key with iscrowd, so
  the area is the only way to mark them.
- Action AP: one COCO category per action class. Every predicted box is a detection of every
  class c, scored conf x p(c); the ground truth of c is the boxes carrying c (plus the ignore
  regions, in every class).
- Counts (true and false positives, non-ignored ground truth) are read from COCO's per-image
  results (``evalImgs``), and the video bootstrap re-accumulates those per-image results over
  each resample (matching is per image, so it is the same as evaluating the resampled set).
"""

from __future__ import annotations

import contextlib
import copy
import io
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval, Params
from scipy.optimize import linear_sum_assignment

from common.actions import PRIMARY, SECONDARY, SECONDARY_WITH_NONE
from common.errors import ConfigError
from drone_agent.perception.box_ops import centre_hits, iou_matrix

IOU_THRESHOLD = 0.5
# COCO's recall thresholds 0, 0.01, ..., 1 (cocoeval's own array).
RECALL_THRESHOLDS = Params(iouType="bbox").recThrs
# Person height bands at the evaluated frame size, half-open: [lo, hi) pixels.
HEIGHT_BANDS_PX: dict[str, tuple[float, float]] = {
    "small": (0.0, 16.0),
    "medium": (16.0, 32.0),
    "large": (32.0, math.inf),
}
WARMUP_FRAMES = 3
MIN_TIMED_FRAMES = 30


# --------------------------------------------------------------------------- box tables


def _as_boxes(xyxy, name: str) -> np.ndarray:
    a = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    if not np.isfinite(a).all():
        raise ConfigError(f"expected finite {name} boxes, got NaN or inf")
    if (a[:, 2] < a[:, 0]).any() or (a[:, 3] < a[:, 1]).any():
        raise ConfigError(f"expected {name} boxes with x1 >= x0 and y1 >= y0, got an inverted box")
    return a


def _as_index(values, n: int, name: str) -> np.ndarray:
    a = np.asarray(values, dtype=np.int64).reshape(-1)
    if len(a) != n:
        raise ConfigError(f"expected {n} {name} values, got {len(a)}")
    return a


@dataclass(frozen=True)
class GroundTruth:
    """Visible person boxes of many frames ("images"), flattened.

    image: (G,) image index of each box, in [0, n_images). Images of one video are consecutive
    and in frame order (identity switches rely on it); ``image_video`` (n_images,) says which.
    primary: (G,) index in PRIMARY, -1 where no primary action is given.
    secondary: (G,) index in SECONDARY_WITH_NONE (last = none).
    crowd: (G,) True for ignore regions.
    """

    image: np.ndarray
    xyxy: np.ndarray
    track: np.ndarray
    primary: np.ndarray
    secondary: np.ndarray
    crowd: np.ndarray
    image_video: np.ndarray

    @property
    def n_images(self) -> int:
        return len(self.image_video)

    @classmethod
    def build(
        cls,
        image_video: Sequence[int],
        image: Sequence[int],
        xyxy,
        track: Sequence[int] | None = None,
        primary: Sequence[int] | None = None,
        secondary: Sequence[int] | None = None,
        crowd: Sequence[bool] | None = None,
    ) -> GroundTruth:
        """Validated table; missing columns default to track -1, no actions, no ignore regions."""
        boxes = _as_boxes(xyxy, "ground-truth")
        g = len(boxes)
        iv = np.asarray(image_video, dtype=np.int64).reshape(-1)
        img = _as_index(image, g, "ground-truth image")
        if g and (img.min() < 0 or img.max() >= len(iv)):
            raise ConfigError(f"expected ground-truth image indices in [0, {len(iv)}), got {img.min()}..{img.max()}")
        pri = _as_index(np.full(g, -1) if primary is None else primary, g, "primary")
        sec = _as_index(np.full(g, len(SECONDARY)) if secondary is None else secondary, g, "secondary")
        if g and not ((pri >= -1) & (pri < len(PRIMARY))).all():
            raise ConfigError(f"expected primary in [-1, {len(PRIMARY)}), got {pri.min()}..{pri.max()}")
        if g and not ((sec >= 0) & (sec < len(SECONDARY_WITH_NONE))).all():
            raise ConfigError(f"expected secondary in [0, {len(SECONDARY_WITH_NONE)}), got {sec.min()}..{sec.max()}")
        trk = _as_index(np.full(g, -1) if track is None else track, g, "track")
        crw = np.zeros(g, bool) if crowd is None else np.asarray(crowd, dtype=bool).reshape(-1)
        if len(crw) != g:
            raise ConfigError(f"expected {g} crowd flags, got {len(crw)}")
        return cls(img, boxes, trk, pri, sec, crw, iv)


@dataclass(frozen=True)
class Predictions:
    """Detections of many images, flattened (see ``types.Detections`` for the columns)."""

    image: np.ndarray
    xyxy: np.ndarray
    conf: np.ndarray
    track: np.ndarray
    primary_p: np.ndarray | None
    secondary_p: np.ndarray | None

    @classmethod
    def from_detections(cls, per_image: Sequence) -> Predictions:
        """Concatenate one ``Detections`` per image (index = image). The action columns are
        present when any image carries them; then every image with boxes must (an empty one may
        leave them None)."""
        n = [len(d) for d in per_image]
        image = np.repeat(np.arange(len(per_image), dtype=np.int64), n)
        cat = lambda arrs, shape: np.concatenate(arrs) if arrs else np.zeros(shape)  # noqa: E731
        xyxy = _as_boxes(cat([np.asarray(d.xyxy, np.float64).reshape(-1, 4) for d in per_image], (0, 4)), "predicted")
        conf = cat([np.asarray(d.conf, np.float64) for d in per_image], (0,))
        if not np.isfinite(conf).all():
            raise ConfigError("expected finite confidences, got NaN or inf")
        track = cat([np.asarray(d.track, np.int64) for d in per_image], (0,)).astype(np.int64)

        def probs(name: str, k: int) -> np.ndarray | None:
            cols = [getattr(d, name) for d in per_image]
            if all(c is None for c in cols):
                return None
            if any(c is None and len(d) for c, d in zip(cols, per_image)):
                raise ConfigError(f"expected {name} in every frame with detections, got frames without")
            p = np.concatenate([np.zeros((0, k)) if c is None else np.asarray(c, np.float64).reshape(-1, k) for c in cols])
            if not np.isfinite(p).all():
                raise ConfigError(f"expected finite {name}, got NaN or inf")
            return p

        return cls(image, xyxy, conf, track, probs("primary_p", len(PRIMARY)), probs("secondary_p", len(SECONDARY_WITH_NONE)))


# --------------------------------------------------------------------------- average precision


@dataclass(frozen=True)
class APResult:
    """AP of one class. precision_101: interpolated precision at RECALL_THRESHOLDS."""

    ap: float | None
    precision_101: np.ndarray
    n_gt: int   # non-ignored ground-truth boxes
    tp: int     # true positives over all scores
    fp: int     # false positives over all scores


@dataclass(frozen=True)
class _Boxes:
    """One side of a COCO evaluation, flat: image position, category index, xyxy, the "area"
    COCO reads (box height; -1 for ignored ground truth) and iscrowd (ground truth) or score."""

    image: np.ndarray
    cat: np.ndarray
    xyxy: np.ndarray
    area: np.ndarray
    value: np.ndarray

    @classmethod
    def tiled(cls, image, xyxy, value, k: int, area=None) -> _Boxes:
        """The same boxes once per category 0..k-1 (``value`` and ``area``: (k * n,) or (n,))."""
        n = len(xyxy)
        height = xyxy[:, 3] - xyxy[:, 1]
        value = np.asarray(value).reshape(-1)
        return cls(np.tile(image, k), np.repeat(np.arange(k), n), np.tile(xyxy, (k, 1)),
                   np.tile(height, k) if area is None else area, value if len(value) == k * n else np.tile(value, k))

    def annotations(self, key: str) -> list[dict]:
        """COCO annotations (ids from 1; images and categories from 1); ``key``: iscrowd or score."""
        x0, y0 = self.xyxy[:, 0], self.xyxy[:, 1]
        w, h = self.xyxy[:, 2] - x0, self.xyxy[:, 3] - y0
        values = self.value.astype(int if key == "iscrowd" else float).tolist()
        return [
            {"id": n, "image_id": i, "category_id": c, "bbox": [a, b, cw, ch], "area": ar, key: v}
            for n, i, c, a, b, cw, ch, ar, v in zip(
                range(1, len(self.image) + 1), (self.image + 1).tolist(), (self.cat + 1).tolist(), x0.tolist(),
                y0.tolist(), w.tolist(), h.tolist(), self.area.astype(float).tolist(), values)
        ]


def _height_range(band: tuple[float, float] | None) -> list[float]:
    """COCO's closed area range for the heights [lo, hi): the upper end is the float below hi, so
    that "<= end" is exactly "< hi". Heights are >= 0 (and ignored boxes sit at -1, below)."""
    if band is None:
        return [0.0, math.inf]
    lo, hi = band
    return [max(float(lo), 0.0), float(np.nextafter(hi, -np.inf)) if math.isfinite(hi) else math.inf]


class _CocoRun:
    """One pycocotools evaluation (IoU threshold, K categories x height ranges), evaluated once.

    ``results`` accumulates it over all images or over a sequence of image positions (repeats
    allowed, in that order), reusing COCO's per-image matches: matching never crosses images.
    """

    def __init__(self, n_images: int, n_cats: int, gt: _Boxes, dt: _Boxes, ranges: Sequence[Sequence[float]],
                 iou_threshold: float = IOU_THRESHOLD, max_dets: int | None = None):
        if max_dets is not None and max_dets < 1:
            raise ConfigError(f"expected max_dets >= 1, got {max_dets}")
        if max_dets is None:  # no cap: the most detections of any image and category
            max_dets = max(1, int(np.bincount(dt.image * n_cats + dt.cat).max())) if len(dt.image) else 1
        self.n_images, self.n_cats, self.n_ranges = n_images, n_cats, len(ranges)
        images = [{"id": i} for i in range(1, n_images + 1)]
        cats = [{"id": c} for c in range(1, n_cats + 1)]
        with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its progress
            coco_gt, coco_dt = COCO(), COCO()
            coco_gt.dataset = {"images": images, "categories": cats, "annotations": gt.annotations("iscrowd")}
            # Detections are given as a data set of their own rather than through loadRes, which
            # would set "area" to w x h.
            coco_dt.dataset = {"images": images, "categories": cats, "annotations": dt.annotations("score")}
            coco_gt.createIndex()
            coco_dt.createIndex()
            ev = COCOeval(coco_gt, coco_dt, "bbox")
            p = ev.params
            p.imgIds, p.catIds = list(range(1, n_images + 1)), list(range(1, n_cats + 1))
            p.iouThrs = np.array([float(iou_threshold)])
            p.maxDets = [int(max_dets)]
            p.areaRng = [list(r) for r in ranges]
            p.areaRngLbl = [str(a) for a in range(len(ranges))]
            ev.evaluate()
        self._ev = ev

    def _accumulated(self, images: np.ndarray | None) -> COCOeval:
        ev = self._ev
        if images is not None:
            ev = copy.copy(ev)
            i0 = self.n_images
            ev.evalImgs = [self._ev.evalImgs[ka * i0 + int(i)] for ka in range(self.n_cats * self.n_ranges) for i in images]
            ev._paramsEval = copy.deepcopy(self._ev._paramsEval)
            ev._paramsEval.imgIds = list(range(1, len(images) + 1))
            ev.params = copy.deepcopy(ev._paramsEval)
        with contextlib.redirect_stdout(io.StringIO()):
            ev.accumulate()
        return ev

    def aps(self, images: np.ndarray | None = None) -> np.ndarray:
        """(K, A) APs, NaN where undefined (no non-ignored ground truth)."""
        precision = self._accumulated(images).eval["precision"][0, :, :, :, 0]
        return np.where((precision < 0).any(axis=0), np.nan, precision.mean(axis=0))

    def results(self, images: np.ndarray | None = None) -> list[list[APResult]]:
        """APResult per category, per height range."""
        ev = self._accumulated(images)
        precision = ev.eval["precision"][0, :, :, :, 0]
        n_i = len(ev._paramsEval.imgIds)
        out = []
        for k in range(self.n_cats):
            row = []
            for a in range(self.n_ranges):
                start = (k * self.n_ranges + a) * n_i
                per_image = [e for e in ev.evalImgs[start:start + n_i] if e is not None]
                n_gt, tp, fp = _counts(per_image)
                q = precision[:, k, a]
                defined = n_gt > 0 and (q >= 0).all()
                row.append(APResult(float(q.mean()) if defined else None, q.copy() if defined else np.zeros(len(q)),
                                    n_gt, tp, fp))
            out.append(row)
        return out


def _counts(per_image: list[dict]) -> tuple[int, int, int]:
    """Non-ignored ground truth, true and false positives, from COCO's per-image results."""
    if not per_image:
        return 0, 0, 0
    matched = np.concatenate([e["dtMatches"][0] for e in per_image]) > 0
    counted = ~np.concatenate([e["dtIgnore"][0] for e in per_image]).astype(bool)
    gt_ignored = np.concatenate([np.asarray(e["gtIgnore"], float) for e in per_image])
    return (int(np.count_nonzero(gt_ignored == 0)), int(np.count_nonzero(matched & counted)),
            int(np.count_nonzero(~matched & counted)))


def average_precision(
    gt_image, gt_xyxy, dt_image, dt_xyxy, dt_score, *,
    gt_ignore=None, gt_crowd=None, height_band_px: tuple[float, float] | None = None,
    iou_threshold: float = IOU_THRESHOLD, max_dets: int | None = None,
) -> APResult:
    """COCO AP of one class over many images (see the module docstring).

    Image indices are any integers (order = image order, which breaks score ties).
    ``height_band_px`` = [lo, hi): ground truth whose height is outside the band is ignored
    (so are the detections matched to it), and so are unmatched detections whose height is
    outside the band. ``gt_ignore``: boxes ignored like that (matched at most once);
    ``gt_crowd``: ignore regions. ``max_dets``: at most that many detections per image (default:
    all).
    """
    gt_xyxy = _as_boxes(gt_xyxy, "ground-truth")
    dt_xyxy = _as_boxes(dt_xyxy, "predicted")
    gt_image = _as_index(gt_image, len(gt_xyxy), "ground-truth image")
    dt_image = _as_index(dt_image, len(dt_xyxy), "detection image")
    dt_score = np.asarray(dt_score, dtype=np.float64).reshape(-1)
    if len(dt_score) != len(dt_xyxy) or not np.isfinite(dt_score).all():
        raise ConfigError(f"expected {len(dt_xyxy)} finite scores, got {len(dt_score)} (or NaN)")
    g = len(gt_xyxy)
    crowd = np.zeros(g, bool) if gt_crowd is None else np.asarray(gt_crowd, bool).reshape(-1)
    ignore = np.zeros(g, bool) if gt_ignore is None else np.asarray(gt_ignore, bool).reshape(-1)
    if len(crowd) != g or len(ignore) != g:
        raise ConfigError(f"expected {g} ignore / crowd flags, got {len(ignore)} / {len(crowd)}")
    images, position = np.unique(np.r_[gt_image, dt_image], return_inverse=True)
    gt = _Boxes(position[:g], np.zeros(g, np.int64), gt_xyxy,
                np.where(ignore, -1.0, gt_xyxy[:, 3] - gt_xyxy[:, 1]), crowd)
    dt = _Boxes.tiled(position[g:], dt_xyxy, dt_score, 1)
    run = _CocoRun(len(images), 1, gt, dt, [_height_range(height_band_px)], iou_threshold, max_dets)
    return run.results()[0][0]


def mean_ap(results: dict[str, APResult]) -> float | None:
    """Mean of the defined APs; None when no class has ground truth."""
    aps = [r.ap for r in results.values() if r.ap is not None]
    return float(np.mean(aps)) if aps else None


def _n_images(gt: GroundTruth, pred: Predictions) -> int:
    if len(pred.image) and pred.image.min() < 0:
        raise ConfigError(f"expected prediction image indices >= 0, got {pred.image.min()}")
    return max(gt.n_images, int(pred.image.max()) + 1 if len(pred.image) else 0)


def _detection_run(gt: GroundTruth, pred: Predictions, bands: Sequence[tuple[float, float] | None], **kw) -> _CocoRun:
    return _CocoRun(_n_images(gt, pred), 1, _Boxes.tiled(gt.image, gt.xyxy, gt.crowd, 1),
                    _Boxes.tiled(pred.image, pred.xyxy, pred.conf, 1), [_height_range(b) for b in bands], **kw)


def detection_ap(gt: GroundTruth, pred: Predictions, **kw) -> dict[str, APResult]:
    """Person-box AP, keys "all" and the HEIGHT_BANDS_PX names (rule: ``average_precision``)."""
    bands: dict[str, tuple[float, float] | None] = {"all": None, **HEIGHT_BANDS_PX}
    return dict(zip(bands, _detection_run(gt, pred, list(bands.values()), **kw).results()[0]))


def detection_recall_by_primary(gt: GroundTruth, pred: Predictions, **kw) -> dict[str, float | None]:
    """Per primary action, the fraction of its people that some detection finds (IoU 0.5, any
    score, the AP matching rules; not given: no such people). An action's AP is bounded by it, so it
    says whether the detector or the action head loses an action.

    One category per action: every box is ground truth, those of other actions ignored (matched
    at most once, "area" -1), and every detection is a detection of it at its confidence."""
    k, g = len(PRIMARY), len(gt.image)
    cat = np.repeat(np.arange(k), g)
    area = np.where(np.tile(gt.primary, k) == cat, np.tile(gt.xyxy[:, 3] - gt.xyxy[:, 1], k), -1.0)
    run = _CocoRun(_n_images(gt, pred), k, _Boxes.tiled(gt.image, gt.xyxy, gt.crowd, k, area=area),
                   _Boxes.tiled(pred.image, pred.xyxy, pred.conf, k), [_height_range(None)], **kw)
    return {name: r.tp / r.n_gt if r.n_gt else None for name, (r,) in zip(PRIMARY, run.results())}


def _action_run(gt: GroundTruth, pred: Predictions, **kw) -> _CocoRun | None:
    """Categories: PRIMARY, then SECONDARY (not "none"). Ground truth of a class: its boxes and
    the ignore regions; every predicted box is a detection of every class at conf x p(class)."""
    if pred.primary_p is None or pred.secondary_p is None:
        return None
    gt_class = [gt.primary == c for c in range(len(PRIMARY))] + [gt.secondary == c for c in range(len(SECONDARY))]
    rows = [np.flatnonzero(sel | gt.crowd) for sel in gt_class]
    r = np.concatenate(rows)
    height = gt.xyxy[r, 3] - gt.xyxy[r, 1]
    gts = _Boxes(gt.image[r], np.repeat(np.arange(len(rows)), [len(x) for x in rows]), gt.xyxy[r], height, gt.crowd[r])
    probs = np.concatenate([pred.primary_p, pred.secondary_p[:, :len(SECONDARY)]], axis=1)
    scores = (pred.conf[:, None] * probs).T.reshape(-1)  # category-major, like _Boxes.tiled
    dts = _Boxes.tiled(pred.image, pred.xyxy, scores, len(rows))
    return _CocoRun(_n_images(gt, pred), len(rows), gts, dts, [_height_range(None)], **kw)


def action_ap(gt: GroundTruth, pred: Predictions, **kw) -> tuple[dict[str, APResult], dict[str, APResult]] | None:
    """Per-class AP of (box, action) detections: (primary {class: AP}, secondary {class: AP}).

    Every predicted box is a detection of every class c, scored conf x p(c), matched at IoU 0.5
    to the ground-truth boxes carrying c (others are not ground truth of c). Secondary "none"
    is not a class here. None when the predictions carry no action probabilities.
    """
    run = _action_run(gt, pred, **kw)
    if run is None:
        return None
    res = [r for (r,) in run.results()]
    return dict(zip(PRIMARY, res[:len(PRIMARY)])), dict(zip(SECONDARY, res[len(PRIMARY):]))


HEADLINE = ("det_ap50", "primary_map", "secondary_map")
# headline detection figures: key -> IoU threshold (a COCO folder adds det_ap30, see score_detections)
DETECTION_HEADLINE: dict[str, float] = {"det_ap50": IOU_THRESHOLD}
ACTION_HEADLINE = ("primary_map", "secondary_map")


class _Headline:
    """The headline figures of one model, evaluated once, for all images or any resample of them:
    the detection APs of ``detection`` (key -> IoU threshold) and, with ``actions``, the two
    action mAPs."""

    def __init__(self, gt: GroundTruth, pred: Predictions, detection: Mapping[str, float] = DETECTION_HEADLINE,
                 actions: bool = True):
        self._det = {k: _detection_run(gt, pred, [None], iou_threshold=iou) for k, iou in detection.items()}
        self._with_actions = actions
        self._actions = _action_run(gt, pred) if actions else None

    def values(self, images: np.ndarray | None = None) -> dict[str, float | None]:
        as_float = lambda v: None if np.isnan(v) else float(v)  # noqa: E731
        out: dict[str, float | None] = {k: as_float(run.aps(images)[0, 0]) for k, run in self._det.items()}
        if self._with_actions:
            out.update({k: None for k in ACTION_HEADLINE})
        if self._actions is not None:
            aps = self._actions.aps(images)[:, 0]
            for key, part in (("primary_map", aps[:len(PRIMARY)]), ("secondary_map", aps[len(PRIMARY):])):
                defined = part[~np.isnan(part)]
                out[key] = float(np.mean(defined)) if len(defined) else None
        return out


def headline(gt: GroundTruth, pred: Predictions) -> dict[str, float | None]:
    """det AP50 (all heights) and the two action mAPs (None without action columns)."""
    return _Headline(gt, pred).values()


def _picks(n_groups: int, n: int, seed: int) -> list[np.ndarray]:
    """``n`` draws of ``n_groups`` group indices with replacement: the resamples every bootstrap
    of one seed shares, so that figures resampled by different functions stay paired."""
    if n < 2:
        raise ConfigError(f"expected at least 2 bootstrap resamples, got {n}")
    rng = np.random.default_rng(seed)
    return [rng.integers(0, n_groups, n_groups) for _ in range(n)]


def _resampled(gt: GroundTruth, preds: Sequence[Predictions], n: int, seed: int,
               detection: Mapping[str, float] = DETECTION_HEADLINE, actions: bool = True) -> dict[str, list[list[float]]]:
    """Per headline key, per resample of the videos with replacement, the value of each of
    ``preds`` on the same resampled videos (resamples where some value is undefined are left out).
    Images of one video are consecutive; a resample is the images of the drawn videos, in draw
    order. (Images that are each their own "video" are resampled one by one.)"""
    _, first, count = np.unique(gt.image_video, return_index=True, return_counts=True)
    picks = _picks(len(first), n, seed)
    runs = [_Headline(gt, p, detection, actions) for p in preds]
    keys = (*detection, *(ACTION_HEADLINE if actions else ()))
    draws: dict[str, list[list[float]]] = {k: [] for k in keys}
    for pick in picks:
        images = np.concatenate([np.arange(first[v], first[v] + count[v]) for v in pick])
        values = [r.values(images) for r in runs]
        for k in keys:
            if all(v[k] is not None for v in values):
                draws[k].append([v[k] for v in values])
    return draws


def _interval(values, level: float) -> list[float] | None:
    tail = 100.0 * (1.0 - level) / 2.0
    return [float(np.percentile(values, tail)), float(np.percentile(values, 100.0 - tail))] if len(values) >= 2 else None


def bootstrap_intervals(gt: GroundTruth, pred: Predictions, n: int, seed: int = 0, level: float = 0.95,
                        detection: Mapping[str, float] = DETECTION_HEADLINE, actions: bool = True) -> dict:
    """Percentile intervals of det_ap50, primary_map and secondary_map over ``n`` resamples of the
    videos with replacement: how much the figures would move on another draw of as many videos
    like these. {key: [low, high]} (None where undefined), plus "resamples" and "level".
    ``detection`` (key -> IoU threshold) names the detection figures; ``actions=False`` leaves
    the action mAPs out."""
    draws = _resampled(gt, [pred], n, seed, detection, actions)
    return {**{k: _interval([d[0] for d in v], level) for k, v in draws.items()}, "resamples": n, "level": level}


def bootstrap_difference(gt: GroundTruth, pred_a: Predictions, pred_b: Predictions, n: int, seed: int = 0,
                         level: float = 0.95, detection: Mapping[str, float] = DETECTION_HEADLINE,
                         actions: bool = True, centre: bool = False) -> dict:
    """Paired: both models on the same resampled videos. Per headline key, the interval of
    a - b and the share of resamples in which a is ahead ("a_ahead"). Much narrower than either
    model's own interval, because the videos that are hard for one are hard for the other.
    ``detection`` and ``actions`` as for bootstrap_intervals; ``centre`` adds det_ap_centre
    (images resampled one by one: for a COCO folder, whose images are each their own video)."""
    draws = _resampled(gt, [pred_a, pred_b], n, seed, detection, actions)
    if centre:
        draws["det_ap_centre"] = _centre_ap_draws(gt, [pred_a, pred_b], n, seed)
    out: dict = {"resamples": n, "level": level}
    for k, v in draws.items():
        d = np.array([a - b for a, b in v])
        out[k] = None if len(d) < 2 else {"a_minus_b": _interval(d, level), "a_ahead": float(np.mean(d > 0))}
    return out


# --------------------------------------------------------------------------- identity switches


@dataclass(frozen=True, slots=True)
class TrackCounts:
    """CLEAR-MOT style counts (no MOTA): per frame, GT and predicted tracks matched at IoU 0.5."""

    frames: int
    gt_boxes: int
    matches: int
    misses: int            # ground-truth boxes without a match
    false_positives: int   # tracked predictions without a match
    id_switches: int       # a GT track matched to a different predicted id than at its last match

    @property
    def id_switches_per_100(self) -> float:
        return 100.0 * self.id_switches / self.frames if self.frames else 0.0


def _groups(image: np.ndarray, n_images: int) -> list[np.ndarray]:
    order = np.argsort(image, kind="stable")
    return np.split(order, np.searchsorted(image[order], np.arange(1, n_images)))


def track_counts(gt: GroundTruth, pred: Predictions, iou_threshold: float = IOU_THRESHOLD) -> TrackCounts | None:
    """Identity switches and simple counts; None when no prediction carries a track id >= 0.

    Only predictions with track >= 0 take part. Per frame, a correspondence of the previous frame
    is kept while its IoU stays >= the threshold; the remaining tracks are assigned by maximum
    IoU (Hungarian), pairs under the threshold dropped. A switch is counted when a GT track is
    matched to another predicted id than at its last match in the same video (gaps allowed).
    """
    tracked = pred.track >= 0
    if not tracked.any():
        return None
    p_img, p_xyxy, p_trk = pred.image[tracked], pred.xyxy[tracked], pred.track[tracked]
    g_by_img, p_by_img = _groups(gt.image, gt.n_images), _groups(p_img, gt.n_images)
    matches = switches = fps = 0
    video = None
    current: dict[int, int] = {}
    last: dict[int, int] = {}
    for i in range(gt.n_images):
        if gt.image_video[i] != video:
            video, current, last = gt.image_video[i], {}, {}
        gi, pi = g_by_img[i], p_by_img[i]
        g_ids, p_ids = gt.track[gi], p_trk[pi]
        iou = iou_matrix(gt.xyxy[gi], p_xyxy[pi])
        pairs: dict[int, int] = {}  # row in gi -> row in pi
        g_row = {int(t): r for r, t in enumerate(g_ids)}
        p_row = {int(t): r for r, t in enumerate(p_ids)}
        for g_id, p_id in current.items():
            r, c = g_row.get(g_id), p_row.get(p_id)
            if r is not None and c is not None and iou[r, c] >= iou_threshold:
                pairs[r] = c
        free_r = np.array([r for r in range(len(gi)) if r not in pairs], dtype=np.int64)
        used_c = set(pairs.values())
        free_c = np.array([c for c in range(len(pi)) if c not in used_c], dtype=np.int64)
        if len(free_r) and len(free_c):
            sub = iou[np.ix_(free_r, free_c)]
            rr, cc = linear_sum_assignment(-sub)
            for r, c in zip(rr, cc):
                if sub[r, c] >= iou_threshold:
                    pairs[int(free_r[r])] = int(free_c[c])
        current = {}
        for r, c in pairs.items():
            g_id, p_id = int(g_ids[r]), int(p_ids[c])
            if g_id in last and last[g_id] != p_id:
                switches += 1
            last[g_id] = current[g_id] = p_id
        matches += len(pairs)
        fps += len(pi) - len(pairs)
    return TrackCounts(gt.n_images, len(gt.image), matches, len(gt.image) - matches, fps, switches)


# --------------------------------------------------------------------------- timing and results


def timing_stats(ms: Sequence[float]) -> dict[str, float]:
    """ms_mean, ms_2sigma (2 x sample standard deviation), ms_median of per-frame times."""
    a = np.asarray(ms, dtype=np.float64)
    if len(a) < MIN_TIMED_FRAMES:
        raise ConfigError(f"expected >= {MIN_TIMED_FRAMES} timed frames (after {WARMUP_FRAMES} warm-up), got {len(a)}")
    return {"ms_mean": float(a.mean()), "ms_2sigma": float(2.0 * a.std(ddof=1)), "ms_median": float(np.median(a))}


def _ap_value(r: APResult | None) -> float | None:
    return None if r is None else r.ap


def score(gt: GroundTruth, pred: Predictions) -> dict:
    """The metric part of the results: AP keys, action maps, tracking counts and PR curves."""
    det = detection_ap(gt, pred)
    actions = action_ap(gt, pred)
    tracks = track_counts(gt, pred)
    out: dict = {
        "det_ap50": det["all"].ap,
        **{f"det_ap50_{band}": det[band].ap for band in HEIGHT_BANDS_PX},
        "primary_map": None, "secondary_map": None,
        "primary_ap": {c: None for c in PRIMARY}, "secondary_ap": {c: None for c in SECONDARY},
        "id_switches_per_100": None if tracks is None else tracks.id_switches_per_100,
        "tracking": None if tracks is None else {
            k: getattr(tracks, k) for k in ("frames", "gt_boxes", "matches", "misses", "false_positives", "id_switches")
        },
        "det_recall_by_primary": detection_recall_by_primary(gt, pred),
        "n_gt": {"all": det["all"].n_gt, **{band: det[band].n_gt for band in HEIGHT_BANDS_PX}},
        "n_pred": int(len(pred.conf)),
        "pr_curves": {"recall": RECALL_THRESHOLDS.tolist(), "det": {k: r.precision_101.tolist() for k, r in det.items()}},
    }
    if actions is not None:
        primary, secondary = actions
        out["primary_map"], out["secondary_map"] = mean_ap(primary), mean_ap(secondary)
        out["primary_ap"] = {c: r.ap for c, r in primary.items()}
        out["secondary_ap"] = {c: r.ap for c, r in secondary.items()}
        for group, res in (("primary", primary), ("secondary", secondary)):
            out["pr_curves"][group] = {c: r.precision_101.tolist() for c, r in res.items() if r.ap is not None}
    return out


# --------------------------------------------------------------------------- the shell


@dataclass(frozen=True)
class Collected:
    """What one pass of a model over a split produced."""

    gt: GroundTruth
    pred: Predictions
    frames: tuple[tuple[int, int], ...]  # per image: (video index in the data set, frame)
    video_names: tuple[str, ...]         # a COCO folder: the images' file names
    ms: tuple[float, ...]                # per-frame inference times after the warm-up
    scale: tuple[float, ...] = ()        # a COCO folder: per image, network-input pixels per frame pixel


def _visible_ground_truth(videos, frames_per_video: Sequence[int]) -> tuple[GroundTruth, tuple[tuple[int, int], ...]]:
    image_video, frames, img, xyxy, track, pri, sec = [], [], [], [], [], [], []
    for v, (video, n) in enumerate(zip(videos, frames_per_video)):
        for f in range(n):
            i = len(image_video)
            image_video.append(v)
            frames.append((v, f))
            for lb in video.labels.get(f, ()):
                if lb.lost:
                    continue
                img.append(i)
                xyxy.append(lb.xyxy)
                track.append(lb.track_id)
                pri.append(-1 if lb.primary is None else lb.primary)
                sec.append(lb.secondary)
    gt = GroundTruth.build(image_video, img, np.asarray(xyxy, np.float64).reshape(-1, 4), track, pri, sec)
    return gt, tuple(frames)


def frames_to_evaluate(videos, max_frames: int | None = None) -> list[int]:
    """Frames to run per video (the first ``max_frames`` of each); ConfigError unless there are
    enough to time (WARMUP_FRAMES + MIN_TIMED_FRAMES), so a run is refused before it starts."""
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"expected max_frames >= 1, got {max_frames}")
    videos = tuple(videos)
    counts = [len(v.frame_paths) if max_frames is None else min(max_frames, len(v.frame_paths)) for v in videos]
    total = sum(counts)
    if total - WARMUP_FRAMES < MIN_TIMED_FRAMES:
        raise ConfigError(
            f"expected >= {WARMUP_FRAMES + MIN_TIMED_FRAMES} frames ({WARMUP_FRAMES} warm-up + "
            f"{MIN_TIMED_FRAMES} timed) in {len(videos)} videos, got {total}"
        )
    return counts


def collect(
    dataset, perception, max_frames: int | None = None, progress: bool = True,
    clock: Callable[[], float] = time.perf_counter, read: Callable | None = None,
) -> Collected:
    """Run perception over every video of ``dataset`` in frame order (reset per video), timing
    every call after the first WARMUP_FRAMES. ``max_frames``: only the first N of each video."""
    from tqdm import tqdm

    from drone_agent.data.okutama import read_frame

    read = read_frame if read is None else read
    videos = tuple(dataset.videos)
    counts = frames_to_evaluate(videos, max_frames)
    total = sum(counts)
    gt, frames = _visible_ground_truth(videos, counts)
    dets, ms = [], []
    with tqdm(total=total, desc="evaluate", unit="frame", disable=not progress) as bar:
        for video, n in zip(videos, counts):
            perception.reset()
            for f in range(n):
                frame = read(video.frame_paths[f])
                t0 = clock()
                d = perception(frame)
                t1 = clock()
                if len(dets) >= WARMUP_FRAMES:
                    ms.append((t1 - t0) * 1000.0)
                dets.append(d)
                bar.update(1)
    return Collected(gt, Predictions.from_detections(dets), frames, tuple(v.name for v in videos), tuple(ms))


def results_of(collected: Collected, model_id: str, data_path, split: str, label_set: str | None = None) -> dict:
    """The results dict of a collected run (contract keys first)."""
    metrics = score(collected.gt, collected.pred)
    return {
        "model": model_id,
        "data": {"path": str(data_path), "split": split, "label_set": label_set},
        "frames": len(collected.frames),
        "videos": len(collected.video_names),
        **{k: metrics.pop(k) for k in (
            "det_ap50", "det_ap50_small", "det_ap50_medium", "det_ap50_large",
            "primary_map", "secondary_map", "primary_ap", "secondary_ap", "id_switches_per_100",
        )},
        **timing_stats(collected.ms),
        "timed_frames": len(collected.ms),
        "video_names": list(collected.video_names),
        **metrics,
    }


def evaluate_model(
    dataset, perception, split: str = "test", max_frames: int | None = None, progress: bool = True,
    clock: Callable[[], float] = time.perf_counter, label_set: str = "MultiActionLabels",
) -> dict:
    """Evaluate ``perception`` on the ``split`` videos of ``dataset`` (a DataSet or its root).

    A DataSet instance is taken as already holding that split's videos (``split`` and
    ``label_set`` are then only recorded); a path is opened with them. Ground truth: the visible
    (lost == 0) boxes. Returns the results dict (det_ap50, ..., ms_mean, ms_2sigma).
    """
    from drone_agent.data.okutama import DataSet

    if isinstance(dataset, (str, Path)):
        dataset = DataSet.open(dataset, split=split, label_set=label_set)
    collected = collect(dataset, perception, max_frames=max_frames, progress=progress, clock=clock)
    return results_of(collected, str(perception.model_id), dataset.root, split, label_set)


def coco_results(collected: Collected, image_ids: Iterable[int], category_id: int = 1) -> list[dict]:
    """COCO results (``category_id``, bbox x, y, w, h, score) of the predictions; ``image_ids`` per image."""
    ids = np.asarray(list(image_ids), dtype=np.int64)
    if len(ids) != len(collected.frames):
        raise ConfigError(f"expected {len(collected.frames)} image ids, got {len(ids)}")
    p = collected.pred
    wh = p.xyxy[:, 2:] - p.xyxy[:, :2]
    return [
        {"image_id": int(ids[i]), "category_id": int(category_id),
         "bbox": [round(float(x), 2), round(float(y), 2), round(float(w), 2), round(float(h), 2)],
         "score": round(float(s), 5)}
        for i, (x, y), (w, h), s in zip(p.image, p.xyxy[:, :2], wh, p.conf)
    ]


# --------------------------------------------------------------------------- COCO folders

# a COCO folder's detection figures: key -> IoU threshold (IoU 0.3 first: real sets' boxes are loose)
COCO_DETECTION: dict[str, float] = {"det_ap30": 0.3, "det_ap50": IOU_THRESHOLD}


def collect_folder(
    folder, perception, max_frames: int | None = None, progress: bool = True,
    clock: Callable[[], float] = time.perf_counter, read: Callable | None = None,
) -> Collected:
    """Run perception over every image of a ``data.coco.CocoFolder`` (the first ``max_frames``),
    each one on its own (``reset`` before it). Every image is timed; one whose size differs from
    the previous image's is run once untimed first, so that the time leaves out what a new input
    shape costs once (tracing the network for it). Each image's network scale (its tiles' when
    tiled) is kept for the height bands."""
    from tqdm import tqdm

    from drone_agent.data.okutama import read_frame

    read = read_frame if read is None else read
    images = folder.images if max_frames is None else folder.images[:max_frames]
    img, xyxy, crowd = [], [], []
    for i, im in enumerate(images):
        img += [i] * len(im.xyxy)
        xyxy.append(im.xyxy)
        crowd.append(im.crowd)
    gt = GroundTruth.build(np.arange(len(images)), img, np.concatenate(xyxy) if xyxy else np.zeros((0, 4)),
                           crowd=np.concatenate(crowd) if crowd else np.zeros(0, bool))
    dets, ms, scale = [], [], []
    shape = None
    with tqdm(total=len(images), desc="evaluate", unit="frame", disable=not progress) as bar:
        for im in images:
            frame = read(im.path)
            if frame.shape != shape:
                perception.reset()
                perception(frame)
                shape = frame.shape
            perception.reset()
            t0 = clock()
            d = perception(frame)
            t1 = clock()
            ms.append((t1 - t0) * 1000.0)
            dets.append(d)
            scale.append(float(perception.network_scale((frame.shape[1], frame.shape[0]))))
            bar.update(1)
    return Collected(gt, Predictions.from_detections(dets), tuple((i, 0) for i in range(len(images))),
                     tuple(im.file_name for im in images), tuple(ms), tuple(scale))


def at_network_scale(collected: Collected) -> tuple[GroundTruth, Predictions]:
    """Ground truth and predictions with each image's boxes in network-input pixels (frame pixels
    x the image's scale): the same matches and APs, heights as the network saw them."""
    if len(collected.scale) != collected.gt.n_images:
        raise ConfigError(f"expected one scale per image, got {len(collected.scale)} for {collected.gt.n_images} images")
    s = np.asarray(collected.scale, np.float64)
    gt, pred = collected.gt, collected.pred
    return (GroundTruth(gt.image, gt.xyxy * s[gt.image, None], gt.track, gt.primary, gt.secondary, gt.crowd, gt.image_video),
            Predictions(pred.image, pred.xyxy * s[pred.image, None], pred.conf, pred.track, None, None))


def centre_ap(gt: GroundTruth, pred: Predictions) -> APResult:
    """Person AP where a detection finds a person when its box centre lies inside that person's
    box, whatever the two boxes' sizes: a figure of finding people that a set's box convention
    (such as loose boxes that take in the shadow) does not decide. Detections are taken by
    descending score; each claims the unclaimed truth whose centre is nearest its own among
    those whose boxes hold it; each truth is found once. Ignore regions are left out."""
    keep = ~gt.crowd
    return _centre_ap(gt.image[keep], gt.xyxy[keep], pred.image, pred.xyxy, pred.conf)


def _centre_ap(g_img: np.ndarray, g_box: np.ndarray, p_img: np.ndarray, p_box: np.ndarray, p_conf: np.ndarray) -> APResult:
    order = np.argsort(-p_conf, kind="stable")
    claimed = np.zeros(len(g_box), bool)
    hit = np.zeros(len(order), bool)
    by_image = {int(i): np.flatnonzero(g_img == i) for i in np.unique(g_img)}
    for r, k in enumerate(order):
        idx = by_image.get(int(p_img[k]))
        if idx is None:
            continue
        inside, d2 = centre_hits(p_box[k], g_box[idx])
        ok = inside[0] & ~claimed[idx]
        if ok.any():
            claimed[idx[ok][int(np.argmin(d2[0, ok]))]] = True
            hit[r] = True
    n_gt = int(len(g_box))
    tp = np.cumsum(hit)
    recall = tp / max(n_gt, 1)
    precision = tp / np.arange(1, len(hit) + 1)
    p101 = np.zeros(len(RECALL_THRESHOLDS))
    if len(hit):  # COCO's interpolation: precision made non-increasing, read at the 101 recall thresholds
        envelope = np.maximum.accumulate(precision[::-1])[::-1]
        at = np.searchsorted(recall, RECALL_THRESHOLDS, side="left")
        reached = at < len(hit)
        p101[reached] = envelope[at[reached]]
    return APResult(float(p101.mean()) if n_gt else None, p101, n_gt, int(hit.sum()), int((~hit).sum()))


def _centre_ap_draws(gt: GroundTruth, preds: Sequence[Predictions], n: int, seed: int) -> list[list[float]]:
    """det_ap_centre of each of ``preds`` over ``n`` resamples of the images with replacement (each
    drawn image a new one; the same resamples for every model); resamples where a value is
    undefined are left out."""
    keep = ~gt.crowd
    g_img, g_box = gt.image[keep], gt.xyxy[keep]
    g_of = [np.flatnonzero(g_img == i) for i in range(gt.n_images)]
    p_of = [[np.flatnonzero(p.image == i) for i in range(gt.n_images)] for p in preds]

    def drawn(pick, of) -> tuple[np.ndarray, np.ndarray]:  # rows of the drawn images, and their new image numbers
        return (np.concatenate([of[i] for i in pick]),
                np.concatenate([np.full(len(of[i]), k) for k, i in enumerate(pick)]))

    values = []
    for pick in _picks(gt.n_images, n, seed):
        gi, g_new = drawn(pick, g_of)
        aps = []
        for pred, of in zip(preds, p_of):
            pi, p_new = drawn(pick, of)
            aps.append(_centre_ap(g_new, g_box[gi], p_new, pred.xyxy[pi], pred.conf[pi]).ap)
        if all(ap is not None for ap in aps):
            values.append(aps)
    return values


def score_detections(gt: GroundTruth, pred: Predictions) -> dict:
    """Person detection only: per COCO_DETECTION key its AP and AP by height band
    (``<key>_small`` ...), ``<key>_recall`` (the share of people some detection finds at that IoU,
    any score), n_gt, n_pred, PR curves (``det``: IoU 0.5, ``det30``: IoU 0.3)."""
    out: dict = {}
    curves: dict = {"recall": RECALL_THRESHOLDS.tolist()}
    det = {}
    for key, iou in COCO_DETECTION.items():
        det = detection_ap(gt, pred, iou_threshold=iou)
        out[key] = det["all"].ap
        out.update({f"{key}_{band}": det[band].ap for band in HEIGHT_BANDS_PX})
        out[f"{key}_recall"] = det["all"].tp / det["all"].n_gt if det["all"].n_gt else None
        curves["det" if iou == IOU_THRESHOLD else f"det{round(100 * iou)}"] = {k: r.precision_101.tolist() for k, r in det.items()}
    centre = centre_ap(gt, pred)
    out["det_ap_centre"] = centre.ap
    out["det_ap_centre_recall"] = centre.tp / centre.n_gt if centre.n_gt else None
    curves["det_centre"] = {"all": centre.precision_101.tolist()}
    out["n_gt"] = {"all": det["all"].n_gt, **{band: det[band].n_gt for band in HEIGHT_BANDS_PX}}
    out["n_pred"] = int(len(pred.conf))
    out["pr_curves"] = curves
    return out


def folder_results_of(collected: Collected, model_id: str, data_path, people: int) -> dict:
    """The results dict of a COCO folder's run: detection figures with heights in network-input
    pixels, timing over every image (see collect_folder). No action or tracking figures: a COCO
    folder has no action labels and no videos."""
    gt, pred = at_network_scale(collected)
    metrics = score_detections(gt, pred)
    ms = np.asarray(collected.ms, np.float64)
    heads = [k for key in COCO_DETECTION for k in (key, *(f"{key}_{b}" for b in HEIGHT_BANDS_PX), f"{key}_recall")]
    heads += ["det_ap_centre", "det_ap_centre_recall"]
    return {
        "model": model_id,
        "data": {"path": str(data_path), "format": "coco"},
        "frames": len(collected.frames),
        "people": int(people),
        **{k: metrics.pop(k) for k in heads},
        "heights": "network-input pixels",
        "ms_mean": float(ms.mean()) if len(ms) else None,
        "ms_2sigma": float(2.0 * ms.std(ddof=1)) if len(ms) >= 2 else None,
        "ms_median": float(np.median(ms)) if len(ms) else None,
        "timed_frames": len(ms),
        "image_names": list(collected.video_names),
        "network_scale": [round(v, 6) for v in collected.scale],
        **metrics,
    }


def folder_bootstrap(collected: Collected, n: int, seed: int = 0, level: float = 0.95) -> dict:
    """95 % intervals of det_ap30, det_ap50 and det_ap_centre over ``n`` resamples of the images."""
    gt, pred = at_network_scale(collected)
    out = bootstrap_intervals(gt, pred, n, seed, level, detection=COCO_DETECTION, actions=False)
    out["det_ap_centre"] = _interval([d[0] for d in _centre_ap_draws(gt, [pred], n, seed)], level)
    return out
