"""Pictures of an evaluation (``drone-agent evaluate --pictures DIR``): every evaluated frame with
its ground truth and the model's detections, and one contact sheet of the people.

In each frame (written as JPEG under the source's relative name):

- ground-truth boxes: thin white;
- detections scoring at least ``min_score``, with their score: green where they match a truth at
  IoU >= ``iou`` ("found"), red where they match none ("false positive"); a detection is matched
  greedily by decreasing score to the unmatched truth of highest IoU, each truth at most once
  (COCO's rule); detections inside an ignore region that match no truth are grey. With ``iou``
  None a detection finds a truth when its centre lies in the truth's box, the nearest such truth
  by centre (the rule of evaluate's centre-hit AP, for sets of loose boxes such as a COCO folder's);
- truths that no drawn detection matches: orange, without a caption (it would hide small people;
  the legend names the colour);
- a legend in the top-left corner.

``contact_sheet.jpg``: one tile per person (a scaled crop around the truth, the matching detection
drawn too; captions "found 0.82", "missed", or "missed (0.12)" where the best detection at that
IoU scored below ``min_score``), then one per false positive, highest scores first; at most
``MAX_PEOPLE_TILES`` people (evenly spread over the set) and ``MAX_FP_TILES`` false positives.
Drawing: drone_agent/annotate.py (boxes and labels) and drone_agent/training/tiles.py (tiles).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from drone_agent.annotate import FONT, draw_box, line_width
from drone_agent.perception.box_ops import centre_hits, ioa_matrix, iou_matrix
from drone_agent.training.tiles import box_tile, write_grid

TRUTH_BGR = (255, 255, 255)
FOUND_BGR = (60, 200, 60)
FALSE_BGR = (40, 40, 230)
MISSED_BGR = (0, 165, 255)
IGNORED_BGR = (160, 160, 160)
SHEET = "contact_sheet.jpg"
SHEET_COLS = 16
MAX_PEOPLE_TILES = 320
MAX_FP_TILES = 160
JPEG_QUALITY = 90


@dataclass(frozen=True)
class FrameMatch:
    """One frame's matching: per detection (drawn ones only) and per truth."""

    det: np.ndarray      # (D,) indices into the frame's detections that are drawn (score >= min_score)
    det_truth: np.ndarray  # (D,) matched truth index or -1
    det_ignored: np.ndarray  # (D,) unmatched but inside an ignore region
    truth_det: np.ndarray  # (G,) matched drawn detection (index into ``det``) or -1
    truth_best_below: np.ndarray  # (G,) best score < min_score of a detection that would match it, NaN if none


def _pair_scores(det_xyxy: np.ndarray, gt_xyxy: np.ndarray, iou: float | None) -> tuple[np.ndarray, np.ndarray]:
    """(D, G) preference of each detection for each truth and whether the pair may match: the IoU, at
    least ``iou``; or (``iou`` None) minus the squared centre distance, where the detection's centre
    lies in the truth's box."""
    if iou is not None:
        ious = iou_matrix(det_xyxy, gt_xyxy)
        return ious, ious >= iou
    inside, d2 = centre_hits(det_xyxy, gt_xyxy)
    return -d2, inside


def match_frame(gt_xyxy: np.ndarray, gt_crowd: np.ndarray, det_xyxy: np.ndarray, det_conf: np.ndarray,
                min_score: float, iou: float | None) -> FrameMatch:
    """Greedy matching of one frame's drawn detections to its truths (see the module docstring)."""
    gt_xyxy = np.asarray(gt_xyxy, np.float64).reshape(-1, 4)
    crowd = np.asarray(gt_crowd, bool).reshape(-1)
    conf = np.asarray(det_conf, np.float64).reshape(-1)
    det_xyxy = np.asarray(det_xyxy, np.float64).reshape(-1, 4)
    people = np.flatnonzero(~crowd)
    order = np.argsort(-conf, kind="stable")
    drawn = order[conf[order] >= min_score]
    prefer, may = _pair_scores(det_xyxy, gt_xyxy[people], iou)  # (all detections, people)
    det_truth = np.full(len(drawn), -1, np.int64)
    truth_det = np.full(len(gt_xyxy), -1, np.int64)
    for k, d in enumerate(drawn):
        free = may[d] & (truth_det[people] < 0)
        if free.any():
            g = people[int(np.argmax(np.where(free, prefer[d], -np.inf)))]
            det_truth[k], truth_det[g] = g, k
    inside = ioa_matrix(gt_xyxy[crowd], det_xyxy[drawn]).max(axis=0) >= 0.5 if crowd.any() and len(drawn) \
        else np.zeros(len(drawn), bool)
    best_below = np.full(len(gt_xyxy), np.nan)
    below = conf < min_score
    for j, g in enumerate(people):
        hit = below & may[:, j]
        if hit.any():
            best_below[g] = conf[hit].max()
    return FrameMatch(drawn, det_truth, inside & (det_truth < 0), truth_det, best_below)


def draw_frame(frame: np.ndarray, gt_xyxy: np.ndarray, gt_crowd: np.ndarray, det_xyxy: np.ndarray,
               det_conf: np.ndarray, m: FrameMatch, min_score: float, iou: float | None) -> np.ndarray:
    """A copy of the frame with truths, detections, misses and the legend drawn."""
    img = frame.copy()
    lw = line_width(img.shape)
    thin = max(1, lw // 2)
    for g, box in enumerate(np.asarray(gt_xyxy).reshape(-1, 4)):
        x0, y0, x1, y1 = (int(round(float(v))) for v in box)
        cv2.rectangle(img, (x0, y0), (x1, y1), IGNORED_BGR if gt_crowd[g] else TRUTH_BGR, thin, cv2.LINE_AA)
    for k in range(len(m.det) - 1, -1, -1):  # the most confident drawn last, on top
        d = m.det[k]
        colour = FOUND_BGR if m.det_truth[k] >= 0 else IGNORED_BGR if m.det_ignored[k] else FALSE_BGR
        draw_box(img, det_xyxy[d], f"{float(det_conf[d]):.2f}", colour, lw)
    for g in np.flatnonzero((m.truth_det < 0) & ~np.asarray(gt_crowd, bool)):
        draw_box(img, gt_xyxy[g], "", MISSED_BGR, lw)  # no caption: on small people it would hide them (legend)
    _legend(img, lw, min_score, iou)
    return img


def _legend(img: np.ndarray, lw: int, min_score: float, iou: float | None) -> None:
    """A compact key in the top-left corner, on black."""
    found = "found (centre in its box)" if iou is None else f"found (IoU >= {iou:g})"
    rows = [("truth", TRUTH_BGR), (found, FOUND_BGR), ("false positive", FALSE_BGR),
            ("missed truth", MISSED_BGR), (f"detections >= {min_score:.2f} drawn", None)]
    scale, thick = max(0.35, lw / 4), max(1, lw // 2)
    text_h = cv2.getTextSize("Ag", FONT, scale, thick)[0][1]
    row, pad = text_h + 2 * lw + 2, lw + 1
    tw = max(cv2.getTextSize(t, FONT, scale, thick)[0][0] for t, _ in rows)
    cv2.rectangle(img, (0, 0), (2 * pad + row + pad + tw, 2 * pad + row * len(rows)), (0, 0, 0), -1)
    for r, (text, colour) in enumerate(rows):
        y = pad + r * row
        if colour is not None:
            cv2.rectangle(img, (pad + lw, y + lw), (pad + row - lw, y + row - lw), colour, max(1, lw // 2))
        cv2.putText(img, text, (2 * pad + row, y + (row + text_h) // 2), FONT, scale, (255, 255, 255), thick, cv2.LINE_AA)


@dataclass(frozen=True)
class PicturesWritten:
    folder: Path
    frames: int
    sheet: Path | None  # None: no person and no false positive to show
    people_tiles: int
    people: int
    fp_tiles: int
    false_positives: int


def _spread(n: int, k: int) -> np.ndarray:
    """Up to ``k`` of the indices 0..n-1, evenly spread."""
    return np.arange(n) if n <= k else np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def _by_image(image: np.ndarray, n: int) -> list[np.ndarray]:
    """Row indices of each image 0..n-1, in table order."""
    order = np.argsort(image, kind="stable")
    return np.split(order, np.searchsorted(image[order], np.arange(1, n)))


def write_pictures(out_dir, items: Sequence[tuple[str, Path]], gt, pred, min_score: float = 0.3, iou: float | None = 0.3,
                   read: Callable | None = None) -> PicturesWritten:
    """Every image i of ``items`` ((output name, source path), in GroundTruth / Predictions image
    order) drawn into ``out_dir``/<name>.jpg, then the contact sheet. ``gt``, ``pred``: the
    evaluation's tables (frame pixels)."""
    from drone_agent.data.okutama import read_frame

    read = read_frame if read is None else read
    out_dir = Path(out_dir)
    frames = []  # per image: its boxes and matching (tables only: the sheet's tiles are chosen before reading)
    people, fps = [], []  # (image, truth index) / (score, image, drawn detection k)
    g_rows, p_rows = _by_image(gt.image, len(items)), _by_image(pred.image, len(items))
    for i in range(len(items)):
        gsel, psel = g_rows[i], p_rows[i]
        g_xyxy, g_crowd, d_xyxy, d_conf = gt.xyxy[gsel], gt.crowd[gsel], pred.xyxy[psel], pred.conf[psel]
        m = match_frame(g_xyxy, g_crowd, d_xyxy, d_conf, min_score, iou)
        frames.append((g_xyxy, g_crowd, d_xyxy, d_conf, m))
        people += [(i, int(g)) for g in np.flatnonzero(~g_crowd)]
        fps += [(float(d_conf[m.det[k]]), i, int(k)) for k in np.flatnonzero((m.det_truth < 0) & ~m.det_ignored)]
    fps.sort(key=lambda t: (-t[0], t[1], t[2]))
    chosen_people = [people[j] for j in _spread(len(people), MAX_PEOPLE_TILES)]
    chosen_fps = fps[:MAX_FP_TILES]
    person_tiles: dict[tuple[int, int], np.ndarray] = {}
    fp_tiles: dict[tuple[int, int], np.ndarray] = {}
    for i, (name, path) in enumerate(items):
        frame = read(path)
        g_xyxy, g_crowd, d_xyxy, d_conf, m = frames[i]
        target = out_dir / Path(name).with_suffix(".jpg")
        target.parent.mkdir(parents=True, exist_ok=True)
        if not cv2.imwrite(str(target), draw_frame(frame, g_xyxy, g_crowd, d_xyxy, d_conf, m, min_score, iou),
                           [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]):
            raise OSError(f"cannot write {target}")
        for _, g in (p for p in chosen_people if p[0] == i):
            k = m.truth_det[g]
            if k >= 0:
                d = m.det[k]
                tile = box_tile(frame, [(g_xyxy[g], TRUTH_BGR), (d_xyxy[d], FOUND_BGR)], f"{i}: found {float(d_conf[d]):.2f}")
            else:
                below = m.truth_best_below[g]
                caption = f"{i}: missed" if np.isnan(below) else f"{i}: missed ({below:.2f})"
                tile = box_tile(frame, [(g_xyxy[g], MISSED_BGR)], caption)
            person_tiles[(i, g)] = tile
        for score, _, k in (f for f in chosen_fps if f[1] == i):
            fp_tiles[(i, k)] = box_tile(frame, [(d_xyxy[m.det[k]], FALSE_BGR)], f"{i}: FP {score:.2f}")
    tiles = [person_tiles[p] for p in chosen_people] + [fp_tiles[(i, k)] for _, i, k in chosen_fps]
    sheet = None
    if tiles:
        sheet = out_dir / SHEET
        write_grid(sheet, tiles, min(SHEET_COLS, len(tiles)))
    return PicturesWritten(out_dir, len(items), sheet, len(chosen_people), len(people), len(chosen_fps), len(fps))
