"""Time the perception pipeline per frame: median, mean and 2 sigma over N runs.

    .venv/bin/python scripts/bench_pipeline.py [--weights W.pt] [--threads 2] [--runs 30]
        [--seed 4] [--min-people 8] [--gt-boxes] [--eager] [--float] [--json OUT.json]

Frames: consecutive 960x544 frames of a synthetic SceneStream starting where at least
``--min-people`` people are visible (so tracks live across the timed runs). Times three things
per frame: the full ``Perception.__call__``, its detector stage (``detect_raw``: network + box
generator, timed inside the same call) and the difference (tracker, ActivityNet, NMS, mapping). With ``--gt-boxes``
the detector's boxes are replaced by the ground-truth boxes of the frame (the network still
runs), so the ActivityNet part is timed with exactly the people in view, whatever the weights.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drone_agent.data.synth import SceneStream  # noqa: E402
from drone_agent.perception.pipeline import Perception, RawDetections  # noqa: E402

WARMUP = 3


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms, np.float64)
    return {"median_ms": float(np.median(a)), "mean_ms": float(a.mean()), "2sigma_ms": float(2 * a.std(ddof=1)), "runs": len(a)}


def frames_with_people(seed: int, n: int, min_people: int, size=(960, 544)) -> list:
    stream = SceneStream(seed, size)
    t = 0.0
    while True:
        f = stream.advance_to(t)
        if sum(not lb.lost for lb in f.labels) >= min_people or t > 120:
            break
        t += 1.0
    frames = [f] + [stream.advance_to(t + (k + 1) / 10.0) for k in range(n - 1)]  # 10 fps
    return frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped default)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=30)
    p.add_argument("--seed", type=int, default=4)
    p.add_argument("--min-people", type=int, default=8)
    p.add_argument("--gt-boxes", action="store_true", help="feed the ground-truth boxes instead of the detector's")
    p.add_argument("--json", default=None, help="write the figures here too")
    p.add_argument("--eager", action="store_true", help="run the detector network eagerly, not traced (for comparison)")
    p.add_argument("--float", action="store_true", help="run the float network of an int8 checkpoint (for comparison)")
    args = p.parse_args(argv)

    perception = Perception.load(args.weights, threads=args.threads, int8=not args.float)
    perception.trace = not args.eager
    frames = frames_with_people(args.seed, WARMUP + args.runs, args.min_people)
    real_detect = perception.detect_raw
    truth: dict[int, np.ndarray] = {}

    detect_ms: list[float] = []

    def detect_with_truth(frame_bgr):
        t0 = time.perf_counter()
        raw = real_detect(frame_bgr)
        detect_ms.append((time.perf_counter() - t0) * 1e3)
        if not args.gt_boxes:
            return raw
        boxes = truth[id(frame_bgr)]
        sx, sy = raw.scale_xy
        boxes_map = boxes * np.array([sx, sy, sx, sy], np.float32) / raw.stride
        return RawDetections(boxes_map, np.ones(len(boxes), np.float32), raw.features, raw.stride, raw.scale_xy, raw.frame_wh)

    perception.detect_raw = detect_with_truth
    full, det, people, out_boxes = [], [], [], []
    perception.reset()
    for k, f in enumerate(frames):
        img = f.image
        truth[id(img)] = np.array([lb.xyxy for lb in f.labels if not lb.lost], np.float32).reshape(-1, 4)
        t0 = time.perf_counter()
        dets = perception(img)
        t1 = time.perf_counter()
        if k >= WARMUP:
            full.append((t1 - t0) * 1e3)
            det.append(detect_ms[-1])
            people.append(len(truth[id(img)]))
            out_boxes.append(len(dets))
    rest = [a - b for a, b in zip(full, det)]
    res = {
        "model": perception.model_id, "threads": args.threads, "traced": perception.trace, "int8": perception.int8 is not None,
        "frame_wh": list(frames[0].image.shape[1::-1]),
        "gt_boxes": args.gt_boxes, "people_mean": float(np.mean(people)), "detections_mean": float(np.mean(out_boxes)),
        "full": stats(full), "detector": stats(det), "after_detector": stats(rest),
    }
    for name in ("full", "detector", "after_detector"):
        s = res[name]
        print(f"{name:15s} median {s['median_ms']:7.2f} ms  mean {s['mean_ms']:7.2f} ms  2sigma {s['2sigma_ms']:6.2f} ms  "
              f"({s['runs']} runs)")
    print(f"model {res['model']}, {args.threads} threads, {res['people_mean']:.1f} people in view, "
          f"{res['detections_mean']:.1f} detections per frame{' (ground-truth boxes fed)' if args.gt_boxes else ''}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
