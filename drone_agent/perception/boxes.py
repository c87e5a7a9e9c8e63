"""The box generator (the paper's Alg. 2), vectorised, and the mapping back to frame pixels.

Given S (probabilities) and R (r0, r1) at the map stride, in map cells:

1. mask = S >= seg_threshold; connected components smaller than ``min_component_cells`` are
   dropped (cv2.connectedComponentsWithStats, 8-connectivity).
2. R' = S * R on the kept cells.
3. Corner candidates by a max filter (cv2.dilate): a top-left candidate p1 is a cell whose R'_0
   is the maximum of its half window {p, left, up}; a bottom-right candidate p2 likewise for
   R'_1 over {p, right, down}. Inside one box r0 strictly grows towards the top-left corner, so
   the half window finds exactly that corner, and a neighbour on the far side (another person
   just right of or below it) cannot mask it, as it could in a full 3x3 window; leaving the
   diagonal out keeps a person whose corner touches another's diagonally. At most ``max_candidates`` of each kind (highest values) are kept.
4. Every pair (p1, p2) in the same component with p2 at or below-right of p1 (and within
   ``max_box_cells``) is a candidate box [p1x, p1y, p2x + 1, p2y + 1] (cell edges). The pair
   count is bounded by max_candidates ** 2.
5. The delta test: at least ``delta`` (0.9) of the cells of the box are segmented, by an
   integral image (cv2.integral), O(1) per pair. Score = mean S inside (integral image too)
   times exp(-rms^2 / 2 reg_sigma^2), rms = how far R inside the box is from the r0, r1 the
   paper's equations give for that box (integral images again, O(1) per box). This separates
   a person from the union with a touching neighbour, which the delta test cannot.
6. (after step 7, on the kept boxes) Sub-cell refinement (``refine = "diagonal"``): r0 at p1 says
   how far the cell centre lies from the true corner along the diagonal (e1 = 1 - r0 =
   (p1 - c0) . u / alpha); each corner moves along u to agree, by at most half a cell. A no-op
   on ground-truth maps of cell-aligned boxes. ``refine = "none"`` keeps the cell boxes.
7. Dedup: first a box that contains (IoA >= ``contain_ioa``) two distinct smaller boxes
   (mutual IoU < 0.5) covering at least ``contain_cover`` of it is dropped: it is the union of
   touching people (p1 of one paired with p2 of the other), which passes the delta test. Then
   among boxes overlapping with IoU > ``dedup_iou`` the best scored stays. Known limit: where
   two people overlap, p1 of the one in front paired with p2 of the one behind can give an
   extra box over the overlap; the R misfit lowers its score but does not remove it.

``decoder = "moments"`` is a second generator, not in the paper, for the blurred S a network
trained for an hour on a CPU gives (its corners are rarely where Alg. 2 needs them): each
connected component of S >= ``moment_threshold`` is one person, its box centred on the
S-weighted mean of its cells with sides sqrt((``moment_k`` sigma)^2 + 1), sigma the S-weighted
standard deviation (k = sqrt(12) = 3.46 is exact for a uniformly filled cell box; more where S
falls off towards the edges), scored by the component's peak S. With ``moment_split_dip`` > 0 a
component with two S peaks and a dip between them is split first (touching people).
``decoder = "both"`` pools the boxes of the two generators before the dedup. The shipped POINet
weights use "moments"; "both" makes the box-refiner stage's training proposals (more boxes per
person to learn from). "corners" (the paper) is what checkpoints without a "decoder" entry use.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import cv2
import numpy as np

from common.errors import ConfigError
from drone_agent.perception.box_ops import ioa_matrix, iou_matrix
from drone_agent.perception.settings import retired_settings


@dataclass(frozen=True, slots=True)
class BoxConfig:
    seg_threshold: float = 0.5
    min_component_cells: int = 1  # 1 keeps single-cell people (6 px tall at stride 4 = 1.5 cells)
    peak_min: float = 0.2  # minimum R' at a corner candidate
    delta: float = 0.9  # minimum segmented fraction of a candidate box
    max_candidates: int = 400  # per corner kind; bounds the pairs at max_candidates ** 2
    max_box_cells: int = 128  # longest side of a box in cells
    refine: str = "diagonal"  # sub-cell refinement of corner boxes: "diagonal" or "none"
    dedup_iou: float = 0.6
    contain_ioa: float = 0.9
    contain_cover: float = 0.7
    min_score: float = 0.0
    reg_sigma: float = 0.15  # score *= exp(-rms^2 / 2 sigma^2), rms = R's misfit to the box (0: off)
    max_boxes: int = 200  # boxes entering the dedup (by score)
    decoder: str = "corners"  # "corners" (Alg. 2), "moments" (components of S) or "both"
    moment_threshold: float = 0.25  # S level that cuts the components of the moment decoder
    moment_k: float = 3.8  # box side / S-weighted standard deviation of the component's cells
    moment_split_dip: float = 0.0  # > 0: split a component at S peaks with a dip below this x the lower peak between them
    moment_peak_min: float = 0.4  # S of a peak that may start its own part

    def __post_init__(self) -> None:
        if self.decoder not in DECODERS:
            raise ConfigError(f"expected decoder in {DECODERS}, got {self.decoder!r}")
        if self.refine not in REFINES:
            raise ConfigError(f"expected refine in {REFINES}, got {self.refine!r}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> BoxConfig:
        """From a checkpoint's "box" entry (``retired_settings`` checks keys of removed modes)."""
        return cls(**retired_settings(d or {}, RETIRED, {f.name for f in fields(cls)}, "box"))


DECODERS = ("corners", "moments", "both")
DECODERS_READING_R = ("corners", "both")  # "moments" reads S alone
REFINES = ("diagonal", "none")
# settings of modes this version no longer has, and the value that meant "off": a checkpoint that
# holds another value was made for a mode that is gone, and is refused
RETIRED = {"plane_ridge": None, "component_boxes": False, "soft_mask": True}
_KERNEL_UP_LEFT = np.array([[0, 1], [1, 1]], np.uint8)  # anchor (1, 1): {p, left, up}
_KERNEL_DOWN_RIGHT = np.array([[1, 1], [1, 0]], np.uint8)  # anchor (0, 0): {p, right, down}


def _half_window_max(a: np.ndarray, up_left: bool) -> np.ndarray:
    """Max over {p, left, up} (up_left) or {p, right, down}."""
    kernel, anchor = (_KERNEL_UP_LEFT, (1, 1)) if up_left else (_KERNEL_DOWN_RIGHT, (0, 0))
    return cv2.dilate(a, kernel, anchor=anchor, borderType=cv2.BORDER_CONSTANT, borderValue=0)


def _box_sum(ii: np.ndarray, x0: np.ndarray, y0: np.ndarray, x1: np.ndarray, y1: np.ndarray) -> np.ndarray:
    """Sums over cells [x0, x1) x [y0, y1) from an integral image (h + 1, w + 1)."""
    return ii[y1, x1] - ii[y0, x1] - ii[y1, x0] + ii[y0, x0]


def _candidates(peaks: np.ndarray, values: np.ndarray, limit: int) -> tuple[np.ndarray, np.ndarray]:
    ys, xs = np.nonzero(peaks)
    if len(xs) > limit:
        top = np.argsort(-values[ys, xs], kind="stable")[:limit]
        ys, xs = ys[top], xs[top]
    return xs, ys


def _plane_rms(reg: np.ndarray, kept: np.ndarray, bx0, by0, bx1, by1) -> np.ndarray:
    """RMS difference, over the cells of each box, between the measured (r0, r1) and the values
    the paper's equations give for that box, in O(1) per box from integral images: r1 of a box
    is the plane a . p + c with a = (w, h) / alpha^2, c = -(x0 w + y0 h) / alpha^2, r0 = 1 - r1."""
    h, w = kept.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    r0, r1 = reg[0] * kept, reg[1] * kept
    maps = {"r0": r0, "r1": r1, "r0r0": r0 * r0, "r1r1": r1 * r1, "r0x": r0 * xs, "r0y": r0 * ys,
            "r1x": r1 * xs, "r1y": r1 * ys, "x": xs, "y": ys, "xx": xs * xs, "yy": ys * ys, "xy": xs * ys}
    S = {k: _box_sum(cv2.integral(np.ascontiguousarray(v, np.float64), sdepth=cv2.CV_64F), bx0, by0, bx1, by1)
         for k, v in maps.items()}
    n = ((bx1 - bx0) * (by1 - by0)).astype(np.float64)
    bw, bh = (bx1 - bx0).astype(np.float64), (by1 - by0).astype(np.float64)
    a2 = bw * bw + bh * bh
    ax, ay, c = bw / a2, bh / a2, -(bx0 * bw + by0 * bh) / a2
    q = (ax * ax * S["xx"] + ay * ay * S["yy"] + c * c * n + 2 * ax * ay * S["xy"]
         + 2 * ax * c * S["x"] + 2 * ay * c * S["y"])  # sum of e^2
    sse1 = S["r1r1"] - 2 * (ax * S["r1x"] + ay * S["r1y"] + c * S["r1"]) + q
    sse0 = (S["r0r0"] - 2 * S["r0"] + n
            + 2 * (ax * (S["r0x"] - S["x"]) + ay * (S["r0y"] - S["y"]) + c * (S["r0"] - n)) + q)
    return np.sqrt(np.clip((sse0 + sse1) / (2 * n), 0, None))


def _refine(boxes: np.ndarray, e1: np.ndarray, e2: np.ndarray, iterations: int = 2) -> np.ndarray:
    """Move each corner along the diagonal so the cell-centre offsets agree with e1 and e2."""
    q0, q1 = boxes[:, :2].copy(), boxes[:, 2:].copy()
    c1_cell = q1 - 1.0  # cell holding the bottom-right corner
    p1c, p2c = q0 + 0.5, c1_cell + 0.5
    c0, c1 = q0, q1
    for _ in range(iterations):
        d = c1 - c0
        alpha = np.linalg.norm(d, axis=1, keepdims=True)
        u = d / np.maximum(alpha, 1e-9)
        s0 = np.sum((p1c - q0) * u, axis=1, keepdims=True) - e1[:, None] * alpha
        s1 = np.sum((p2c - q1) * u, axis=1, keepdims=True) + e2[:, None] * alpha
        c0 = q0 + np.clip(s0, -0.5, 0.5) * u
        c1 = q1 + np.clip(s1, -0.5, 0.5) * u
    return np.concatenate([c0, c1], axis=1)


def moment_boxes(seg: np.ndarray, cfg: BoxConfig) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) float64 in map cells and scores (N,): one per component of S >= moment_threshold
    with at least ``min_component_cells`` cells, from the S-weighted moments of its cells."""
    mask = (seg >= cfg.moment_threshold).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return np.zeros((0, 4)), np.zeros((0,))
    keep = stats[:, cv2.CC_STAT_AREA] >= cfg.min_component_cells
    keep[0] = False
    if cfg.moment_split_dip > 0:  # only kept components are split; their parts are kept
        labels, n = _split_at_peaks(seg, np.where(keep[labels], labels, 0), n, cfg)
        keep = np.r_[keep, np.ones(n - len(keep), bool)]
    # sums over the labelled cells only (a few per cent of the map; the background's label 0 is dropped)
    cells = np.flatnonzero(labels)
    lab = labels.ravel()[cells]
    val = seg.ravel()[cells]
    wgt = val.astype(np.float64)
    ys, xs = np.divmod(cells, seg.shape[1])
    xs, ys = xs + 0.5, ys + 0.5
    sw = np.maximum(np.bincount(lab, wgt, n), 1e-12)
    mx, my = np.bincount(lab, wgt * xs, n) / sw, np.bincount(lab, wgt * ys, n) / sw
    sx = np.sqrt(np.clip(np.bincount(lab, wgt * xs * xs, n) / sw - mx * mx, 0, None))
    sy = np.sqrt(np.clip(np.bincount(lab, wgt * ys * ys, n) / sw - my * my, 0, None))
    peak = np.zeros(n)
    np.maximum.at(peak, lab, val)
    # n filled cells have variance (n^2 - 1) / 12: side = sqrt(k^2 var + 1) is exact for k = sqrt(12)
    half_w = 0.5 * np.sqrt((cfg.moment_k * sx) ** 2 + 1.0)[keep]
    half_h = 0.5 * np.sqrt((cfg.moment_k * sy) ** 2 + 1.0)[keep]
    mx, my = mx[keep], my[keep]
    return np.stack([mx - half_w, my - half_h, mx + half_w, my + half_h], axis=1), peak[keep]


def _line(a: int, b: int, steps: int) -> np.ndarray:
    """np.rint(np.linspace(a, b, steps + 1)) as ints, the same values without linspace's overhead."""
    y = np.arange(steps + 1) * ((b - a) / steps) + a
    y[-1] = b
    return np.rint(y).astype(int)


def _split_at_peaks(seg: np.ndarray, labels: np.ndarray, n: int, cfg: BoxConfig) -> tuple[np.ndarray, int]:
    """Touching people make one component with two S peaks and a dip between them: from the
    highest peak down, a peak starts a new part when S along the straight line to every part's
    peak in its component falls below ``moment_split_dip`` x the lower of the two; each cell then
    goes to its nearest part's peak. Returns (labels, label count). A loop over the peaks of
    multi-peak components only (a few per frame)."""
    peaks = (seg >= cv2.dilate(seg, np.ones((3, 3), np.uint8))) & (seg >= cfg.moment_peak_min) & (labels > 0)
    py, px = np.nonzero(peaks)
    comp = labels[py, px]
    multi = np.nonzero(np.bincount(comp, minlength=n) >= 2)[0]
    if len(multi) == 0:
        return labels, n
    labels = labels.copy()
    for c in multi:
        sel = np.nonzero(comp == c)[0]
        sel = sel[np.argsort(-seg[py[sel], px[sel]], kind="stable")]
        kept = [sel[0]]
        for i in sel[1:]:
            separated = True
            for j in kept:
                steps = int(max(abs(py[i] - py[j]), abs(px[i] - px[j]))) + 1
                ly, lx = _line(py[i], py[j], steps), _line(px[i], px[j], steps)
                if seg[ly, lx].min() > cfg.moment_split_dip * min(seg[py[i], px[i]], seg[py[j], px[j]]):
                    separated = False
                    break
            if separated:
                kept.append(i)
        if len(kept) < 2:
            continue
        ys, xs = np.nonzero(labels == c)
        d2 = (ys[:, None] - py[kept][None]) ** 2 + (xs[:, None] - px[kept][None]) ** 2
        part = d2.argmin(axis=1)
        for k in range(1, len(kept)):
            labels[ys[part == k], xs[part == k]] = n
            n += 1
    return labels, n


def generate_boxes(seg_prob: np.ndarray, reg: np.ndarray | None, cfg: BoxConfig = BoxConfig()) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (N, 4) float32 in map cells (x0, y0, x1, y1) and scores (N,) float32. ``reg`` may be
    None for the "moments" decoder, which does not read it."""
    seg = np.ascontiguousarray(seg_prob, np.float32)
    reg = None if reg is None else np.asarray(reg, np.float32)
    if seg.ndim != 2 or (reg is None and cfg.decoder in DECODERS_READING_R) or (reg is not None and reg.shape != (2,) + seg.shape):
        raise ValueError(f"expected seg (h, w) and reg (2, h, w), got {seg.shape} and {None if reg is None else reg.shape}")
    empty = (np.zeros((0, 4), np.float32), np.zeros((0,), np.float32))
    if seg.size == 0:
        return empty
    if cfg.decoder == "moments":
        boxes, scores = moment_boxes(seg, cfg)
        return boxes.astype(np.float32), scores.astype(np.float32)
    boxes, scores = _corner_boxes(seg, reg, cfg)
    if cfg.decoder == "both":
        mb, ms = moment_boxes(seg, cfg)
        boxes, scores = np.concatenate([boxes, mb]), np.concatenate([scores, ms])
        keep = _dedup(boxes, scores, cfg)
        boxes, scores = boxes[keep], scores[keep]
    return boxes.astype(np.float32), scores.astype(np.float32)


def _corner_boxes(seg: np.ndarray, reg: np.ndarray, cfg: BoxConfig) -> tuple[np.ndarray, np.ndarray]:
    """The paper's Alg. 2 (steps 1-7 of the module docstring): boxes (N, 4) and scores (N,) float64."""
    empty = (np.zeros((0, 4)), np.zeros((0,)))
    mask = (seg >= cfg.seg_threshold).astype(np.uint8)
    n_labels, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n_labels <= 1:
        return empty
    small = stats[:, cv2.CC_STAT_AREA] < cfg.min_component_cells
    small[0] = True
    labels = np.where(small[labels], 0, labels)
    kept = (labels > 0).astype(np.float32)
    seg_kept = seg * kept
    r_prime = reg * seg_kept[None]
    r0, r1 = np.ascontiguousarray(r_prime[0]), np.ascontiguousarray(r_prime[1])
    tl = (r0 >= _half_window_max(r0, up_left=True)) & (r0 >= cfg.peak_min) & (kept > 0)
    br = (r1 >= _half_window_max(r1, up_left=False)) & (r1 >= cfg.peak_min) & (kept > 0)
    x1s, y1s = _candidates(tl, r0, cfg.max_candidates)
    x2s, y2s = _candidates(br, r1, cfg.max_candidates)
    # all pairs, vectorised over (N1, N2)
    ok = (
        (labels[y1s, x1s][:, None] == labels[y2s, x2s][None, :])
        & (x2s[None, :] >= x1s[:, None])
        & (y2s[None, :] >= y1s[:, None])
        & (x2s[None, :] - x1s[:, None] < cfg.max_box_cells)
        & (y2s[None, :] - y1s[:, None] < cfg.max_box_cells)
    )
    i1, i2 = np.nonzero(ok)
    bx0, by0, bx1, by1 = x1s[i1], y1s[i1], x2s[i2] + 1, y2s[i2] + 1
    e1 = 1.0 - reg[0][y1s[i1], x1s[i1]].astype(np.float64)
    e2 = 1.0 - reg[1][y2s[i2], x2s[i2]].astype(np.float64)
    if len(bx0) == 0:
        return empty
    cells = ((bx1 - bx0) * (by1 - by0)).astype(np.float64)
    seg_frac = _box_sum(cv2.integral(mask * (labels > 0).astype(np.uint8)), bx0, by0, bx1, by1) / cells
    good = seg_frac >= cfg.delta
    if not np.any(good):
        return empty
    bx0, by0, bx1, by1, cells = bx0[good], by0[good], bx1[good], by1[good], cells[good]
    e1, e2 = e1[good], e2[good]
    scores = _box_sum(cv2.integral(seg_kept, sdepth=cv2.CV_64F), bx0, by0, bx1, by1) / cells
    if cfg.reg_sigma > 0:
        rms = _plane_rms(reg, kept, bx0, by0, bx1, by1)
        scores = scores * np.exp(-0.5 * (rms / cfg.reg_sigma) ** 2)
    boxes = np.stack([bx0, by0, bx1, by1], axis=1).astype(np.float64)
    keep = scores >= cfg.min_score
    kept_idx = _dedup(boxes[keep], scores[keep], cfg)  # on the exact cell boxes, then refine
    boxes, scores = boxes[keep][kept_idx], scores[keep][kept_idx]
    if cfg.refine == "diagonal" and len(boxes):
        boxes = _refine(boxes, e1[keep][kept_idx], e2[keep][kept_idx])
    return boxes, scores.astype(np.float64)


def _dedup(boxes: np.ndarray, scores: np.ndarray, cfg: BoxConfig) -> np.ndarray:
    """Indices of the boxes kept, best score first."""
    if len(boxes) == 0:
        return np.zeros((0,), np.int64)
    order = np.argsort(-scores, kind="stable")[: cfg.max_boxes]
    boxes, scores = boxes[order], scores[order]
    iou, ioa = iou_matrix(boxes, boxes), ioa_matrix(boxes, boxes)  # ioa[i, j] = |i & j| / |j|
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    # 1. unions of people: box u holds two distinct (IoU < 0.5) smaller boxes j, k that cover it
    inside = (ioa >= cfg.contain_ioa) & (area[None, :] < area[:, None])
    np.fill_diagonal(inside, False)
    inter = iou * (area[:, None] + area[None, :]) / (1.0 + iou)
    pair_area = np.where(iou < 0.5, area[:, None] + area[None, :] - inter, 0.0)
    covered = np.zeros(len(boxes), bool)
    for u in np.nonzero(inside.sum(axis=1) >= 2)[0]:  # few: only boxes holding two others
        js = np.nonzero(inside[u])[0]
        covered[u] = pair_area[np.ix_(js, js)].max() >= cfg.contain_cover * area[u]
    order, boxes, iou = order[~covered], boxes[~covered], iou[np.ix_(~covered, ~covered)]
    # 2. duplicates: a better-scored kept box overlaps it with IoU > dedup_iou
    dup_of_better = np.triu(iou > cfg.dedup_iou, k=1)
    kept = np.ones(len(boxes), bool)
    for i in range(len(boxes)):
        if kept[i]:
            kept[dup_of_better[i]] = False
    return order[kept]


def map_boxes_to_frame(
    boxes_map: np.ndarray, stride: int, scale_xy: tuple[float, float], frame_wh: tuple[int, int]
) -> np.ndarray:
    """Boxes in map cells -> frame pixels.

    scale_xy: network-input pixels per frame pixel in x and y (the resize applied to the frame);
    boxes are clipped to the frame [0, W] x [0, H]. Returns (N, 4) float32.
    """
    b = np.asarray(boxes_map, np.float64).reshape(-1, 4) * float(stride)
    sx, sy = scale_xy
    if sx <= 0 or sy <= 0:
        raise ValueError(f"expected positive scale_xy, got {scale_xy}")
    b = b / np.array([sx, sy, sx, sy])
    w, h = frame_wh
    b[:, [0, 2]] = np.clip(b[:, [0, 2]], 0, w)
    b[:, [1, 3]] = np.clip(b[:, [1, 3]], 0, h)
    return b.astype(np.float32)
