"""How far are a detector's boxes from the people it almost finds?

For N frames per video of a labelled set, runs a checkpoint's detector (any kind; of a joint one,
its detector's boxes, before tracking) and, for every visible person, takes the best IoU of any
box, at any score:

- prints recall at IoU 0.1 / 0.3 / 0.5 / 0.7 (any score) by person height, for occluded people, for
  people whose box overlaps another person's (more than TOUCH of its area) and by primary action;
- writes a grid PNG of people whose best box has IoU in [0.2, 0.5) (a near miss: found, but placed
  or sized wrongly), ground truth green, best box red, with the IoU and the person's first action;
- prints how those near-miss boxes differ from the truth (median width and height ratio).

    .venv/bin/python scripts/diag_localisation.py --weights drone_agent/weights/dense.pt --data data/val4 \
        --frames 5 --min-height 32 --png docs/localisation_misses.jpg
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.actions import PRIMARY  # noqa: E402
from drone_agent.data.okutama import DataSet, read_frame  # noqa: E402
from drone_agent.perception.nms import iou_matrix  # noqa: E402
from drone_agent.perception.pipeline import Perception  # noqa: E402
from drone_agent.training.tiles import box_tile, write_grid  # noqa: E402

NEAR_MISS = (0.2, 0.5)
TOUCH = 0.1  # share of a person's box covered by another person's box


def covered_by_others(truth: np.ndarray) -> np.ndarray:
    """(N,) the largest share of each box's area that one other box covers."""
    if len(truth) < 2:
        return np.zeros(len(truth))
    lo, hi = np.maximum(truth[:, None, :2], truth[None, :, :2]), np.minimum(truth[:, None, 2:], truth[None, :, 2:])
    inter = np.clip(hi - lo, 0, None).prod(axis=2)
    np.fill_diagonal(inter, 0)
    area = np.clip(truth[:, 2:] - truth[:, :2], 1e-6, None).prod(axis=1)
    return inter.max(axis=1) / area


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=5, help="frames per video (spread over the video)")
    p.add_argument("--min-height", type=float, default=0.0, help="near-miss tiles only of people at least this tall (px)")
    p.add_argument("--png", default=None, help="grid of near misses to write (.png, or .jpg: smaller)")
    p.add_argument("--tiles", type=int, default=48)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    per = Perception.load(a.weights, threads=a.threads)
    data = DataSet.open(a.data, split="test")
    if not data.videos:
        print(f"expected test-split videos in {a.data}, got none", file=sys.stderr)
        return 2
    rows, tiles, misses = [], [], []  # rows: (height, occluded, best IoU, touching, primary)
    for video in data.videos:
        for f in np.linspace(0, len(video.frame_paths) - 1, a.frames).astype(int):
            people = [lb for lb in video.labels.get(int(f), ()) if not lb.lost]
            if not people:
                continue
            img = read_frame(video.frame_paths[f])
            boxes = per.detect_raw(img).to_frame()
            truth = np.asarray([lb.xyxy for lb in people], np.float32)
            iou = iou_matrix(truth, boxes) if len(boxes) else np.zeros((len(truth), 1))
            touching = covered_by_others(truth) > TOUCH
            for i, lb in enumerate(people):
                j, best = int(iou[i].argmax()), float(iou[i].max())
                height = truth[i, 3] - truth[i, 1]
                rows.append((height, lb.occluded, best, touching[i], -1 if lb.primary is None else lb.primary))
                if not (NEAR_MISS[0] <= best < NEAR_MISS[1] and height >= a.min_height):
                    continue
                g, b = truth[i], boxes[j]
                action = lb.actions[0] if lb.actions else "-"
                misses.append(((b[2] - b[0]) / (g[2] - g[0]), (b[3] - b[1]) / (g[3] - g[1]), action))
                if a.png and len(tiles) < a.tiles:
                    tiles.append(box_tile(img, [(g, (0, 255, 0)), (b, (0, 0, 255))], f"{best:.2f} {action}"))
    if not rows:
        print(f"no visible people in {a.data}", file=sys.stderr)
        return 1
    r = np.asarray(rows, float)
    print(f"{a.weights} on {a.data}, {a.frames} frames per video: {len(r)} people ({r[:, 1].mean():.1%} occluded)")
    print(f"{'people':>17s} {'n':>6s}" + "".join(f"  IoU>={t:.1f}" for t in (0.1, 0.3, 0.5, 0.7)))
    groups = [("all", r[:, 0] >= 0), ("< 16 px", r[:, 0] < 16), ("16-32 px", (r[:, 0] >= 16) & (r[:, 0] < 32)),
              (">= 32 px", r[:, 0] >= 32), ("occluded", r[:, 1] == 1),
              ("touching", r[:, 3] == 1), ("apart", r[:, 3] == 0)]
    for c, name in enumerate(PRIMARY):
        groups += [(name, r[:, 4] == c), (f"{name} touching", (r[:, 4] == c) & (r[:, 3] == 1))]
    for name, m in groups:
        if m.any():
            print(f"{name:>17s} {int(m.sum()):6d}" + "".join(f"  {np.mean(r[m, 2] >= t):8.3f}" for t in (0.1, 0.3, 0.5, 0.7)))
    if misses:
        wr, hr = (np.asarray([m[k] for m in misses]) for k in (0, 1))
        print(f"near misses (best IoU {NEAR_MISS[0]}-{NEAR_MISS[1]}, >= {a.min_height:g} px): {len(misses)}; "
              f"box / truth width median {np.median(wr):.2f} (10-90 %: {np.quantile(wr, 0.1):.2f}-{np.quantile(wr, 0.9):.2f}), "
              f"height median {np.median(hr):.2f} ({np.quantile(hr, 0.1):.2f}-{np.quantile(hr, 0.9):.2f})")
        print("by action:", ", ".join(f"{k} {v}" for k, v in Counter(m[2] for m in misses).most_common()))
    if a.png and tiles:
        write_grid(a.png, tiles, 8)
        print(f"near-miss grid (truth green, best box red): {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
