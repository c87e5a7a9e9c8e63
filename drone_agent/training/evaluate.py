"""The evaluation of the paper's tables: detection AP, action AP, identity switches, timing.

Pure metrics (vectorised numpy) over flat box tables, plus one shell, ``evaluate_model``, that
runs a perception pipeline over a data set split and scores it.

Conventions (those of COCO's ``cocoeval`` for boxes, checked against pycocotools in the tests):

- IoU of boxes xyxy without the "+1"; IoU 0.5 is a match (>=).
- Per image, detections are taken by decreasing score (ties: input order), at most
  ``max_dets`` (100) per image. Each one is matched greedily to the unmatched ground-truth box
  of highest IoU >= 0.5 that is not ignored; if there is none, to the best ignored one. A
  detection matched to an ignored box is ignored (neither true nor false positive).
- Ignore regions (``crowd``, COCO's iscrowd): IoU = intersection / detection area, and a region
  can absorb any number of detections.
- Precision is made monotone (the envelope from the right) and read at the 101 recall
  thresholds 0, 0.01, ..., 1 (0 beyond the highest recall); AP = their mean. With no
  non-ignored ground truth, AP is undefined: None (JSON null).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.actions import PRIMARY, SECONDARY, SECONDARY_WITH_NONE
from common.errors import ConfigError
from drone_agent.perception.nms import iou_matrix

IOU_THRESHOLD = 0.5
MAX_DETS = 100
# COCO's recall thresholds, computed exactly as cocoeval does.
RECALL_THRESHOLDS = np.linspace(0.0, 1.00, int(np.round((1.00 - 0.0) / 0.01)) + 1)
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
    ) -> "GroundTruth":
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
    def from_detections(cls, per_image: Sequence) -> "Predictions":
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


def _pair_iou(d: np.ndarray, g: np.ndarray, crowd: np.ndarray) -> np.ndarray:
    """IoU of row-aligned box pairs; for crowd regions intersection / detection area."""
    iw = np.minimum(d[:, 2], g[:, 2]) - np.maximum(d[:, 0], g[:, 0])
    ih = np.minimum(d[:, 3], g[:, 3]) - np.maximum(d[:, 1], g[:, 1])
    inter = np.where((iw > 0) & (ih > 0), iw * ih, 0.0)
    da = (d[:, 2] - d[:, 0]) * (d[:, 3] - d[:, 1])
    ga = (g[:, 2] - g[:, 0]) * (g[:, 3] - g[:, 1])
    union = np.where(crowd, da, da + ga - inter)
    return np.divide(inter, union, out=np.zeros_like(inter), where=inter > 0)


def _outside(heights: np.ndarray, band: tuple[float, float] | None) -> np.ndarray:
    if band is None:
        return np.zeros(len(heights), bool)
    return (heights < band[0]) | (heights >= band[1])


def _greedy_match(
    gt_image: np.ndarray, gt_xyxy: np.ndarray, gt_ignore: np.ndarray, gt_crowd: np.ndarray,
    dt_image: np.ndarray, dt_xyxy: np.ndarray, dt_rank: np.ndarray, iou_threshold: float,
) -> np.ndarray:
    """Matched ground-truth index per detection (-1: none), COCO's greedy rule.

    Detections of different images never compete, so all images are matched at once, one
    per-image score rank at a time (<= max_dets steps of vector work).
    """
    n_dt = len(dt_image)
    match = np.full(n_dt, -1, dtype=np.int64)
    if n_dt == 0 or len(gt_image) == 0:
        return match
    # Ground truth sorted by image, non-ignored first, then input order: COCO's scan order.
    g_order = np.lexsort((gt_ignore, gt_image))
    g_img = gt_image[g_order]
    lo = np.searchsorted(g_img, dt_image, side="left")
    cnt = np.searchsorted(g_img, dt_image, side="right") - lo
    pair_dt = np.repeat(np.arange(n_dt), cnt)
    starts = np.cumsum(cnt) - cnt
    pair_pos = np.repeat(lo, cnt) + (np.arange(len(pair_dt)) - np.repeat(starts, cnt))
    pair_gt = g_order[pair_pos]
    iou = _pair_iou(dt_xyxy[pair_dt], gt_xyxy[pair_gt], gt_crowd[pair_gt])
    ok = iou >= min(iou_threshold, 1 - 1e-10)
    pair_dt, pair_pos, pair_gt, iou = pair_dt[ok], pair_pos[ok], pair_gt[ok], iou[ok]
    # Within a detection, the preferred candidate sorts last: non-ignored, highest IoU, and on
    # ties the later one in scan order (cocoeval replaces its best on equal IoU).
    rank = dt_rank[pair_dt]
    srt = np.lexsort((pair_pos, iou, ~gt_ignore[pair_gt], pair_dt, rank))
    pair_dt, pair_gt, rank = pair_dt[srt], pair_gt[srt], rank[srt]
    taken = np.zeros(len(gt_image), bool)
    bounds = np.flatnonzero(np.r_[True, rank[1:] != rank[:-1], True]) if len(rank) else np.zeros(1, np.int64)
    for s, e in zip(bounds[:-1], bounds[1:]):
        d, g = pair_dt[s:e], pair_gt[s:e]
        free = ~taken[g] | gt_crowd[g]
        d, g = d[free], g[free]
        if len(d) == 0:
            continue
        last = np.r_[d[1:] != d[:-1], True]
        match[d[last]] = g[last]
        taken[g[last]] = True
    return match


def average_precision(
    gt_image, gt_xyxy, dt_image, dt_xyxy, dt_score, *,
    gt_ignore=None, gt_crowd=None, height_band_px: tuple[float, float] | None = None,
    iou_threshold: float = IOU_THRESHOLD, max_dets: int = MAX_DETS,
) -> APResult:
    """COCO-style AP of one class over many images (see the module docstring).

    Image indices are any integers (order = image order, which breaks score ties).
    ``height_band_px`` = [lo, hi): ground truth whose height is outside the band is ignored
    (so are the detections matched to it), and so are unmatched detections whose height is
    outside the band. ``gt_ignore``: boxes ignored like that (matched at most once);
    ``gt_crowd``: ignore regions.
    """
    gt_xyxy = _as_boxes(gt_xyxy, "ground-truth")
    dt_xyxy = _as_boxes(dt_xyxy, "predicted")
    gt_image = _as_index(gt_image, len(gt_xyxy), "ground-truth image")
    dt_image = _as_index(dt_image, len(dt_xyxy), "detection image")
    dt_score = np.asarray(dt_score, dtype=np.float64).reshape(-1)
    if len(dt_score) != len(dt_xyxy) or not np.isfinite(dt_score).all():
        raise ConfigError(f"expected {len(dt_xyxy)} finite scores, got {len(dt_score)} (or NaN)")
    if max_dets < 1:
        raise ConfigError(f"expected max_dets >= 1, got {max_dets}")
    g = len(gt_xyxy)
    crowd = np.zeros(g, bool) if gt_crowd is None else np.asarray(gt_crowd, bool).reshape(-1)
    ignore = np.zeros(g, bool) if gt_ignore is None else np.asarray(gt_ignore, bool).reshape(-1)
    if len(crowd) != g or len(ignore) != g:
        raise ConfigError(f"expected {g} ignore / crowd flags, got {len(ignore)} / {len(crowd)}")
    ignore = ignore | crowd | _outside(gt_xyxy[:, 3] - gt_xyxy[:, 1], height_band_px)

    # Per image by decreasing score (stable), at most max_dets.
    order = np.lexsort((-dt_score, dt_image))
    img_sorted = dt_image[order]
    first = np.r_[True, img_sorted[1:] != img_sorted[:-1]] if len(order) else np.zeros(0, bool)
    rank = np.arange(len(order)) - np.maximum.accumulate(np.where(first, np.arange(len(order)), 0))
    keep = order[rank < max_dets]
    rank = rank[rank < max_dets]

    match = _greedy_match(gt_image, gt_xyxy, ignore, crowd, dt_image[keep], dt_xyxy[keep], rank, iou_threshold)
    matched = match >= 0
    heights = dt_xyxy[keep, 3] - dt_xyxy[keep, 1]
    dt_ignored = _outside(heights, height_band_px) & ~matched
    dt_ignored[matched] = ignore[match[matched]]

    # All images together by decreasing score; ties keep image order, then per-image rank.
    s = np.argsort(-dt_score[keep], kind="stable")
    s = s[~dt_ignored[s]]
    tp = matched[s]
    n_gt = int(np.count_nonzero(~ignore))
    tpc = np.cumsum(tp)
    fpc = np.cumsum(~tp)
    if n_gt == 0:
        return APResult(None, np.zeros(len(RECALL_THRESHOLDS)), 0, int(tpc[-1]) if len(s) else 0, len(s))
    rc = tpc / n_gt
    pr = tpc / (fpc + tpc + np.spacing(1))
    envelope = np.maximum.accumulate(pr[::-1])[::-1]
    at = np.searchsorted(rc, RECALL_THRESHOLDS, side="left")
    q = np.zeros(len(RECALL_THRESHOLDS))
    inside = at < len(envelope)
    q[inside] = envelope[at[inside]]
    n_tp = int(tpc[-1]) if len(s) else 0
    return APResult(float(q.mean()), q, n_gt, n_tp, len(s) - n_tp)


def mean_ap(results: dict[str, APResult]) -> float | None:
    """Mean of the defined APs; None when no class has ground truth."""
    aps = [r.ap for r in results.values() if r.ap is not None]
    return float(np.mean(aps)) if aps else None


def detection_ap(gt: GroundTruth, pred: Predictions, **kw) -> dict[str, APResult]:
    """Person-box AP, keys "all" and the HEIGHT_BANDS_PX names (rule: ``average_precision``)."""
    bands: dict[str, tuple[float, float] | None] = {"all": None, **HEIGHT_BANDS_PX}
    return {
        name: average_precision(
            gt.image, gt.xyxy, pred.image, pred.xyxy, pred.conf, gt_crowd=gt.crowd, height_band_px=band, **kw
        )
        for name, band in bands.items()
    }


def detection_recall_by_primary(gt: GroundTruth, pred: Predictions, **kw) -> dict[str, float | None]:
    """Per primary action, the fraction of its people that some detection finds (IoU 0.5, any
    score, the AP matching rules; None: no such people). An action's AP is bounded by it, so it
    says whether the detector or the action head loses an action."""
    out = {}
    for c, name in enumerate(PRIMARY):
        r = average_precision(gt.image, gt.xyxy, pred.image, pred.xyxy, pred.conf, gt_crowd=gt.crowd,
                              gt_ignore=gt.primary != c, **kw)
        out[name] = r.tp / r.n_gt if r.n_gt else None
    return out


def action_ap(gt: GroundTruth, pred: Predictions, **kw) -> tuple[dict[str, APResult], dict[str, APResult]] | None:
    """Per-class AP of (box, action) detections: (primary {class: AP}, secondary {class: AP}).

    Every predicted box is a detection of every class c, scored conf x p(c), matched at IoU 0.5
    to the ground-truth boxes carrying c (others are not ground truth of c). Secondary "none"
    is not a class here. None when the predictions carry no action probabilities.
    """
    if pred.primary_p is None or pred.secondary_p is None:
        return None

    def per_class(names: Sequence[str], gt_class: np.ndarray, probs: np.ndarray) -> dict[str, APResult]:
        out = {}
        for c, name in enumerate(names):
            sel = (gt_class == c) | gt.crowd
            out[name] = average_precision(
                gt.image[sel], gt.xyxy[sel], pred.image, pred.xyxy, pred.conf * probs[:, c], gt_crowd=gt.crowd[sel], **kw
            )
        return out

    return per_class(PRIMARY, gt.primary, pred.primary_p), per_class(SECONDARY, gt.secondary, pred.secondary_p)


def _take_videos(gt: GroundTruth, pred: Predictions, pick: np.ndarray) -> tuple[GroundTruth, Predictions]:
    """The ground truth and predictions of the videos ``pick`` (indices into the videos present,
    repeats allowed), renumbered as a data set of len(pick) videos."""
    _, first, count = np.unique(gt.image_video, return_index=True, return_counts=True)
    g_img, g_rows, p_img, p_rows, iv = [], [], [], [], []
    off = 0
    for k, v in enumerate(pick):
        s, c = first[v], count[v]
        gs = np.flatnonzero((gt.image >= s) & (gt.image < s + c))
        ps = np.flatnonzero((pred.image >= s) & (pred.image < s + c))
        g_rows.append(gs); g_img.append(gt.image[gs] - s + off)
        p_rows.append(ps); p_img.append(pred.image[ps] - s + off)
        iv.append(np.full(c, k))
        off += c
    g, q = np.concatenate(g_rows), np.concatenate(p_rows)
    sub_gt = GroundTruth(np.concatenate(g_img), gt.xyxy[g], gt.track[g], gt.primary[g], gt.secondary[g], gt.crowd[g],
                         np.concatenate(iv))
    sub_pred = Predictions(np.concatenate(p_img), pred.xyxy[q], pred.conf[q], pred.track[q],
                           None if pred.primary_p is None else pred.primary_p[q],
                           None if pred.secondary_p is None else pred.secondary_p[q])
    return sub_gt, sub_pred


HEADLINE = ("det_ap50", "primary_map", "secondary_map")


def headline(gt: GroundTruth, pred: Predictions) -> dict[str, float | None]:
    """det AP50 (all heights) and the two action mAPs (None without action columns)."""
    out = {"det_ap50": average_precision(gt.image, gt.xyxy, pred.image, pred.xyxy, pred.conf, gt_crowd=gt.crowd).ap,
           "primary_map": None, "secondary_map": None}
    actions = action_ap(gt, pred)
    if actions is not None:
        out["primary_map"], out["secondary_map"] = mean_ap(actions[0]), mean_ap(actions[1])
    return out


def _resampled(gt: GroundTruth, preds: Sequence[Predictions], n: int, seed: int) -> dict[str, list[list[float]]]:
    """Per headline key, per resample of the videos with replacement, the value of each of
    ``preds`` on the same resampled videos (resamples where some value is undefined are left out)."""
    if n < 2:
        raise ConfigError(f"expected at least 2 bootstrap resamples, got {n}")
    rng = np.random.default_rng(seed)
    n_videos = len(np.unique(gt.image_video))
    draws: dict[str, list[list[float]]] = {k: [] for k in HEADLINE}
    for _ in range(n):
        pick = rng.integers(0, n_videos, n_videos)
        values = [headline(*_take_videos(gt, p, pick)) for p in preds]
        for k in HEADLINE:
            if all(v[k] is not None for v in values):
                draws[k].append([v[k] for v in values])
    return draws


def _interval(values, level: float) -> list[float] | None:
    tail = 100.0 * (1.0 - level) / 2.0
    return [float(np.percentile(values, tail)), float(np.percentile(values, 100.0 - tail))] if len(values) >= 2 else None


def bootstrap_intervals(gt: GroundTruth, pred: Predictions, n: int, seed: int = 0, level: float = 0.95) -> dict:
    """Percentile intervals of det_ap50, primary_map and secondary_map over ``n`` resamples of the
    videos with replacement: how much the figures would move on another draw of as many videos
    like these. {key: [low, high]} (None where undefined), plus "resamples" and "level"."""
    draws = _resampled(gt, [pred], n, seed)
    return {**{k: _interval([d[0] for d in v], level) for k, v in draws.items()}, "resamples": n, "level": level}


def bootstrap_difference(gt: GroundTruth, pred_a: Predictions, pred_b: Predictions, n: int, seed: int = 0,
                         level: float = 0.95) -> dict:
    """Paired: both models on the same resampled videos. Per headline key, the interval of
    a - b and the share of resamples in which a is ahead ("a_ahead"). Much narrower than either
    model's own interval, because the videos that are hard for one are hard for the other."""
    draws = _resampled(gt, [pred_a, pred_b], n, seed)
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
    video_names: tuple[str, ...]
    ms: tuple[float, ...]                # per-frame inference times after the warm-up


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


def collect(
    dataset, perception, max_frames: int | None = None, progress: bool = True,
    clock: Callable[[], float] = time.perf_counter, read: Callable | None = None,
) -> Collected:
    """Run perception over every video of ``dataset`` in frame order (reset per video), timing
    every call after the first WARMUP_FRAMES. ``max_frames``: only the first N of each video."""
    from tqdm import tqdm

    from drone_agent.data.okutama import read_frame

    read = read_frame if read is None else read
    if max_frames is not None and max_frames < 1:
        raise ConfigError(f"expected max_frames >= 1, got {max_frames}")
    videos = tuple(dataset.videos)
    counts = [len(v.frame_paths) if max_frames is None else min(max_frames, len(v.frame_paths)) for v in videos]
    total = sum(counts)
    if total - WARMUP_FRAMES < MIN_TIMED_FRAMES:
        raise ConfigError(
            f"expected >= {WARMUP_FRAMES + MIN_TIMED_FRAMES} frames ({WARMUP_FRAMES} warm-up + "
            f"{MIN_TIMED_FRAMES} timed) in {len(videos)} videos, got {total}"
        )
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


def coco_results(collected: Collected, image_ids: Iterable[int]) -> list[dict]:
    """COCO results (category 1, bbox x, y, w, h, score) of the predictions; ``image_ids`` per image."""
    ids = np.asarray(list(image_ids), dtype=np.int64)
    if len(ids) != len(collected.frames):
        raise ConfigError(f"expected {len(collected.frames)} image ids, got {len(ids)}")
    p = collected.pred
    wh = p.xyxy[:, 2:] - p.xyxy[:, :2]
    return [
        {"image_id": int(ids[i]), "category_id": 1,
         "bbox": [round(float(x), 2), round(float(y), 2), round(float(w), 2), round(float(h), 2)],
         "score": round(float(s), 5)}
        for i, (x, y), (w, h), s in zip(p.image, p.xyxy[:, :2], wh, p.conf)
    ]
