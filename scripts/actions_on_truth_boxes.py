"""How much of the action figures is the detector's doing? ActivityNet on the set's true boxes.

Runs a joint on-board model file over the videos of an Okutama-layout set (as ``drone-agent
evaluate`` does) twice: as it is, and with the visible true boxes of each frame (score 1) in place
of its detector's boxes, on the same features, through the same tracker, ActivityNet and
confidence NMS. The gap between the two rows' primary / secondary mAP is what a perfect detector
would give the actions; what is left below 1 on the true boxes is ActivityNet's own. Each row with
its 95 % interval over resampled videos.

    .venv/bin/python scripts/actions_on_truth_boxes.py --data data/act-test --json runs/truth_boxes.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.errors import ConfigError, FleetError  # noqa: E402
from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.onboard.loader import load  # noqa: E402
from drone_agent.onboard.pipeline import OnnxPerception  # noqa: E402
from drone_agent.training.evaluate import bootstrap_intervals, collect, results_of  # noqa: E402

KEYS = ("det_ap50", "primary_map", "secondary_map")


class OnTruthBoxes:
    """A joint model's pipeline with each frame's visible true boxes in place of its detector's.
    Follows ``collect``'s order: ``reset`` starts the next video, each call is its next frame."""

    def __init__(self, per: OnnxPerception, videos):
        self.per, self.videos = per, tuple(videos)
        self.model_id = f"{per.model_id} on the true boxes"
        self.video, self.frame = -1, 0

    def reset(self) -> None:
        self.per.reset()
        self.video, self.frame = self.video + 1, 0

    def __call__(self, frame_bgr: np.ndarray):
        raw = self.per.detect_raw(frame_bgr)
        labels = self.videos[self.video].labels.get(self.frame, ())
        self.frame += 1
        xyxy = np.asarray([lb.xyxy for lb in labels if not lb.lost], np.float64).reshape(-1, 4)
        sx, sy = raw.scale_xy
        boxes_map = (xyxy * np.array([sx, sy, sx, sy]) / raw.stride).astype(np.float32)
        return self.per.track(frame_bgr, dataclasses.replace(raw, boxes_map=boxes_map, scores=np.ones(len(xyxy), np.float32)))


def run(args) -> dict:
    dataset = DataSet.open(args.data, split=args.split)
    per = load(args.weights, threads=args.threads)
    if not isinstance(per, OnnxPerception) or per.runtime is None:
        raise ConfigError(f"expected a joint on-board model file (.onnx.zip with ActivityNet), got {args.weights}")
    rows = {}
    for name in ("detector boxes", "true boxes"):  # collect resets the tracks before each video
        model = per if name == "detector boxes" else OnTruthBoxes(per, dataset.videos)
        collected = collect(dataset, model, max_frames=args.max_frames, progress=not args.no_progress)
        result = results_of(collected, model.model_id, dataset.root, args.split)
        ci = bootstrap_intervals(collected.gt, collected.pred, args.resamples)
        rows[name] = {**{k: result[k] for k in KEYS}, "id_switches_per_100": result["id_switches_per_100"],
                      "ci95": {k: ci[k] for k in KEYS}}
        switches = result["id_switches_per_100"]
        print(f"{name:15s} " + "  ".join(
            f"{k} {result[k]:.3f} ({ci[k][0]:.3f}-{ci[k][1]:.3f})" if result[k] is not None and ci[k] else f"{k} -" for k in KEYS)
            + f"  id switches / 100 frames {'-' if switches is None else f'{switches:.1f}'}")
    return {"model": str(per.model_id), "data": str(args.data), "split": args.split, "frames": result["frames"],
            "resamples": args.resamples, "rows": rows}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path, help="an Okutama-layout set with actions (e.g. data/act-test)")
    p.add_argument("--weights", default=None, help="a joint on-board model file; none given: the shipped one")
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each video")
    p.add_argument("--resamples", type=int, default=500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="also write the figures here")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    try:
        out = run(args)
    except FleetError as exc:  # a missing model or data set, a model without ActivityNet: one line
        print(f"actions_on_truth_boxes: {exc}", file=sys.stderr)
        return 2
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
