"""How far are the synthetic labels from what can be seen of each person?

The generator labels a person with the tight box of every body part it draws, seen or not: limbs in
clothes of the ground's colour, parts under a canopy or behind another person all count. A detector,
like a human annotator, can only box what it sees. This script re-renders N frames per video of a
synthetic set (same seeds, so the same frames: the labels are checked against the set's) with the
generator's visible-extent measurement on (``SceneStream(visible_contrast=C)``), and prints by person
height:

- IoU of each label with the person's visible extent (the box of its pixels that differ from what
  lies beneath by more than C, before haze and noise, and that nothing covers); the share at IoU >= 0.5
  is the recall, at IoU 0.5, of a detector that boxes exactly what can be seen;
- with ``--weights``, the share of people that a detector's box (any score) matches at IoU >= 0.5
  against the label and against the visible extent;
- with ``--png``, a grid of the people whose label and visible extent differ most (IoU < 0.5):
  label green, visible extent blue, the detector's best box red.

    .venv/bin/python scripts/diag_label_extent.py --data data/val4 --frames 5 \
        --weights drone_agent/weights/dense.pt --png runs/label_extent.jpg
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet, read_frame  # noqa: E402
from drone_agent.data.synth import GENERATOR_VERSION, SceneStream  # noqa: E402
from drone_agent.perception.nms import iou_matrix  # noqa: E402
from drone_agent.training.tiles import box_tile, write_grid  # noqa: E402

BANDS = (("all", 0, np.inf), ("< 16 px", 0, 16), ("16-32 px", 16, 32), (">= 32 px", 32, np.inf))


def pair_iou(a: np.ndarray, b: np.ndarray) -> float:
    return float(iou_matrix(a[None], b[None])[0, 0])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="a set written by drone-agent synth (its manifest gives the seeds)")
    p.add_argument("--frames", type=int, default=5, help="frames per video (spread over the video)")
    p.add_argument("--contrast", type=float, default=24.0, help="a pixel is seen when it differs by more than this (0-255)")
    p.add_argument("--weights", default=None, help="also match this detector's boxes (any score) to both")
    p.add_argument("--png", default=None)
    p.add_argument("--min-height", type=float, default=24.0, help="grid tiles only of people at least this tall (px)")
    p.add_argument("--tiles", type=int, default=32)
    p.add_argument("--json", default=None, help="write the table here")
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args()
    manifest = json.loads((Path(a.data) / "manifest.json").read_text())
    if manifest.get("version") != GENERATOR_VERSION:
        print(f"expected a set of generator version {GENERATOR_VERSION}, got {manifest.get('version')!r}", file=sys.stderr)
        return 2
    size, fps = tuple(manifest["parameters"]["size"]), float(manifest["parameters"]["fps"])
    data = DataSet.open(a.data, split="test")
    seeds = {v["name"]: int(v["seed"]) for v in manifest["videos"]}
    per = None
    if a.weights:
        from drone_agent.perception.pipeline import Perception

        per = Perception.load(a.weights, threads=a.threads)
    rows, tiles = [], []  # rows: height, IoU(label, visible), det vs label, det vs visible
    for video in data.videos:
        stream = SceneStream(seeds[video.name], size, jpeg_roundtrip=False, visible_contrast=a.contrast)
        for f in np.linspace(0, len(video.frame_paths) - 1, a.frames).astype(int):
            frame = stream.advance_to(int(f) / fps)
            written = {lb.track_id: lb for lb in video.labels.get(int(f), ()) if not lb.lost}
            again = {lb.track_id: lb for lb in frame.labels if not lb.lost}
            if set(written) != set(again) or any(np.abs(np.subtract(written[t].xyxy, again[t].xyxy)).max() > 0.06 for t in written):
                print(f"expected re-rendered labels equal to {video.name} frame {f}'s: was the set written by this generator?", file=sys.stderr)
                return 2
            if not written:
                continue
            img = read_frame(video.frame_paths[f])
            boxes = per.detect_raw(img).to_frame() if per is not None else np.zeros((0, 4), np.float32)
            for t, lb in written.items():
                truth = np.asarray(lb.xyxy, np.float32)
                seen = frame.visible.get(t)
                vis = np.asarray(seen, np.float32) if seen is not None else None
                iou_tv = pair_iou(truth, vis) if vis is not None else 0.0
                det_t = det_v = 0.0
                best = None
                if len(boxes):
                    it = iou_matrix(truth[None], boxes)[0]
                    best, det_t = boxes[int(it.argmax())], float(it.max())
                    det_v = float(iou_matrix(vis[None], boxes)[0].max()) if vis is not None else 0.0
                height = float(truth[3] - truth[1])
                rows.append((height, iou_tv, det_t, det_v, vis is None))
                if a.png and len(tiles) < a.tiles and iou_tv < 0.5 and height >= a.min_height and vis is not None:
                    drawn = [(truth, (0, 255, 0)), (vis, (255, 128, 0))] + ([(best, (0, 0, 255))] if best is not None else [])
                    action = lb.actions[0] if lb.actions else "-"
                    tiles.append(box_tile(img, drawn, f"{iou_tv:.2f} {action}"))
    if not rows:
        print(f"no visible people in {a.data}", file=sys.stderr)
        return 1
    r = np.asarray(rows, float)
    print(f"{a.data}, {a.frames} frames per video, contrast {a.contrast:g}: {len(r)} labelled people")
    head = f"{'people':>10s} {'n':>6s} {'unseen':>7s} {'IoU(label, seen)':>17s} {'>=0.5':>6s} {'>=0.7':>6s}"
    if per is not None:
        head += f" {'det@0.5 label':>14s} {'det@0.5 seen':>13s}"
    print(head)
    table = {}
    for name, lo, hi in BANDS:
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        if not m.any():
            continue
        row = {"people": int(m.sum()), "unseen": float(r[m, 4].mean()), "iou_median": float(np.median(r[m, 1])),
               "label_seen_iou50": float(np.mean(r[m, 1] >= 0.5)), "label_seen_iou70": float(np.mean(r[m, 1] >= 0.7))}
        line = (f"{name:>10s} {row['people']:6d} {row['unseen']:7.3f} {row['iou_median']:17.3f} "
                f"{row['label_seen_iou50']:6.3f} {row['label_seen_iou70']:6.3f}")
        if per is not None:
            row["det_label_iou50"], row["det_seen_iou50"] = float(np.mean(r[m, 2] >= 0.5)), float(np.mean(r[m, 3] >= 0.5))
            line += f" {row['det_label_iou50']:14.3f} {row['det_seen_iou50']:13.3f}"
        table[name] = row
        print(line)
    if a.json:
        Path(a.json).write_text(json.dumps({"data": a.data, "frames": a.frames, "contrast": a.contrast,
                                            "weights": a.weights, "bands": table}, indent=1))
    if a.png and tiles:
        write_grid(a.png, tiles, 8)
        print(f"grid (label green, visible extent blue, detector red): {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
