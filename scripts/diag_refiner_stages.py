"""Where a detector with a box refiner loses people: recall after each stage of its second look.

For N frames per video of a labelled set, runs a checkpoint's detector (of a joint one, its
detector) and, for every visible person, takes the best IoU of any box after each stage:
the box generator's boxes ("decoded"), with ``refiner_split``'s halves ("+split"), after the
refiner (all its hypotheses, before NMS: "refined") and the output ("final", after the score and
NMS). Prints the share of people with a box at IoU >= 0.5 after each stage, for all people, those
whose box another person's covers by more than 10 % ("touching") and the rest.

    .venv/bin/python scripts/diag_refiner_stages.py --weights drone_agent/weights/poinet.pt --data data/val4 --frames 8
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from diag_localisation import TOUCH, covered_by_others  # noqa: E402
from drone_agent.data.okutama import DataSet, read_frame  # noqa: E402
from drone_agent.perception.boxes import map_boxes_to_frame  # noqa: E402
from drone_agent.perception.nms import iou_matrix  # noqa: E402
from drone_agent.perception.pipeline import Perception, decode_detector  # noqa: E402
from drone_agent.perception.refine import refine_boxes, rescore, split_proposals  # noqa: E402

STAGES = ("decoded", "+split", "refined", "final")


def stage_boxes(per: Perception, frame: np.ndarray) -> list[np.ndarray]:
    """The boxes (frame pixels) after each of STAGES for one frame."""
    net = per.model
    x, scale_xy = per.prepare(frame)
    out = per.network(x)  # as Perception runs it
    boxes, scores, seg = decode_detector(net, out, per.box_cfg)
    split, split_scores = split_proposals(boxes, scores, net.config.refiner_split)
    refined, iou = refine_boxes(net.box_refiner, out["features"], seg, x, split, per.stride, net.config.refiner_passes)
    final, _ = rescore(net.config, refined, np.repeat(split_scores, net.box_refiner.hypotheses), iou)
    wh = (frame.shape[1], frame.shape[0])
    return [map_boxes_to_frame(b, per.stride, scale_xy, wh) for b in (boxes, split, refined, final)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=8, help="frames per video (spread over the video)")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    per = Perception.load(a.weights, threads=a.threads)
    if getattr(per.model, "box_refiner", None) is None:
        print(f"expected a detector with a box refiner in {a.weights}, got none", file=sys.stderr)
        return 2
    data = DataSet.open(a.data, split="test")
    rows = []  # touching, then the best IoU after each stage
    for video in data.videos:
        for f in np.linspace(0, len(video.frame_paths) - 1, a.frames).astype(int):
            people = [lb for lb in video.labels.get(int(f), ()) if not lb.lost]
            if not people:
                continue
            truth = np.asarray([lb.xyxy for lb in people], np.float32)
            best = [iou_matrix(truth, b).max(axis=1) if len(b) else np.zeros(len(truth))
                    for b in stage_boxes(per, read_frame(video.frame_paths[f]))]
            rows += np.column_stack([covered_by_others(truth) > TOUCH] + best).tolist()
    if not rows:
        print(f"no visible people in {a.data}", file=sys.stderr)
        return 1
    r = np.asarray(rows, float)
    print(f"{a.weights} on {a.data}, {a.frames} frames per video: {len(r)} people; "
          f"share with a box at IoU >= 0.5 after each stage")
    print(f"{'people':>10s} {'n':>6s}" + "".join(f" {s:>8s}" for s in STAGES))
    for name, m in (("all", r[:, 0] >= 0), ("touching", r[:, 0] == 1), ("apart", r[:, 0] == 0)):
        if m.any():
            print(f"{name:>10s} {int(m.sum()):6d}" + "".join(f" {np.mean(r[m, 1 + k] >= 0.5):8.3f}" for k in range(len(STAGES))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
