"""Does a checkpoint's box refiner move its boxes closer to the people? IoU before and after.

For 4 frames per video, each box the box generator decodes is matched to the person it overlaps
most; over the boxes at IoU >= 0.2 before refining, prints the mean IoU and the share at IoU >= 0.5,
before and after the refiner. Use a validation set (and a training set, to see memorising).

    .venv/bin/python scripts/refiner_iou.py --weights drone_agent/weights/poinet.pt --data data/val3
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.perception.boxes import _iou_matrix, generate_boxes  # noqa: E402
from drone_agent.perception.pipeline import Perception  # noqa: E402
from drone_agent.perception.refine import refine_boxes  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--videos", type=int, default=40, help="first N videos of the split")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    per = Perception.load(a.weights, threads=a.threads)
    det = getattr(per, "detector", per)
    refiner = getattr(det.model, "box_refiner", None)
    if refiner is None:
        raise SystemExit(f"{a.weights} has no box refiner")
    before, after = [], []
    for video in DataSet.open(a.data, split=a.split).videos[: a.videos]:
        for f in np.linspace(0, len(video.frame_paths) - 1, 4).astype(int):
            truth = np.array([lb.xyxy for lb in video.labels.get(int(f), ()) if not lb.lost], np.float64).reshape(-1, 4)
            if len(truth) == 0:
                continue
            x, scale_xy = det.prepare(cv2.imread(str(video.frame_paths[f])))
            with torch.inference_mode():
                out = det.model(x)
            boxes, _ = generate_boxes(torch.sigmoid(out["seg_logits"][0, 0]).numpy(), out["reg"][0].numpy(), det.box_cfg)
            if len(boxes) == 0:
                continue
            refined = refine_boxes(refiner, out, x, boxes, det.stride)
            truth = truth * np.array([scale_xy[0], scale_xy[1]] * 2)
            before += _iou_matrix(boxes.astype(np.float64) * det.stride, truth)[0].max(axis=1).tolist()
            after += _iou_matrix(refined.astype(np.float64) * det.stride, truth)[0].max(axis=1).tolist()
    b, r = np.array(before), np.array(after)
    m = b >= 0.2
    print(f"{m.sum()} matched boxes (IoU >= 0.2 before): mean IoU {b[m].mean():.3f} -> {r[m].mean():.3f}, "
          f"IoU >= 0.5 {np.mean(b[m] >= 0.5):.3f} -> {np.mean(r[m] >= 0.5):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
