"""Action AP of a joint checkpoint with the detector's boxes replaced by the ground truth.

    .venv/bin/python scripts/eval_oracle_boxes.py --data data/test --weights W.pt --json OUT.json [--max-frames N]

A diagnostic of ActivityNet alone: the network still runs on every frame (F_t for the crops),
but the candidate boxes are the visible ground-truth boxes of the frame (score 1), so tracking,
the BNLSTM, the confidence and NMS see every person exactly. The JSON is the evaluation's
(``drone_agent.training.evaluate``): primary_map / secondary_map here bound what the action
head can reach with a perfect detector; det_ap50 shows what the confidence + NMS keep.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.perception.pipeline import Perception, RawDetections  # noqa: E402
from drone_agent.training.evaluate import evaluate_model  # noqa: E402


class OracleBoxes:
    """Wraps a Perception; frames must come in the evaluation's order (reset() per video)."""

    def __init__(self, perception: Perception, dataset: DataSet):
        self.p, self.videos = perception, dataset.videos
        self.model_id = perception.model_id + "+oracle-boxes"
        self.video, self.frame = -1, 0
        real = perception.detect_raw

        def detect_raw(frame_bgr):
            raw = real(frame_bgr)
            labels = self.videos[self.video].labels.get(self.frame, ())
            boxes = np.array([lb.xyxy for lb in labels if not lb.lost], np.float32).reshape(-1, 4)
            sx, sy = raw.scale_xy
            boxes_map = boxes * np.array([sx, sy, sx, sy], np.float32) / raw.stride
            return RawDetections(boxes_map, np.ones(len(boxes), np.float32), raw.features, raw.stride, raw.scale_xy, raw.frame_wh)

        perception.detect_raw = detect_raw

    def reset(self) -> None:
        self.video, self.frame = self.video + 1, 0
        self.p.reset()

    def __call__(self, frame_bgr):
        out = self.p(frame_bgr)
        self.frame += 1
        return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--weights", required=True)
    ap.add_argument("--json", required=True)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args(argv)
    ds = DataSet.open(args.data, split="test")
    oracle = OracleBoxes(Perception.load(args.weights, threads=args.threads), ds)
    res = evaluate_model(ds, oracle, split="test", max_frames=args.max_frames, progress=False)
    Path(args.json).write_text(json.dumps(res, indent=1))
    keys = ("det_ap50", "primary_map", "secondary_map", "id_switches_per_100")
    print(" ".join(f"{k} {res[k]:.4f}" if isinstance(res[k], float) else f"{k} {res[k]}" for k in keys))
    print("primary", {k: None if v is None else round(v, 3) for k, v in res["primary_ap"].items()})
    print("secondary", {k: None if v is None else round(v, 3) for k, v in res["secondary_ap"].items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
