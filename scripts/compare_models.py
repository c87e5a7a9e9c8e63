"""Is model A ahead of model B, or is it chance? A paired bootstrap over the videos or images.

Runs both models over the same videos of a data set (as ``drone-agent evaluate`` does), then
resamples the videos with replacement ``--resamples`` times and scores both models on each
resample: the 95 % interval of A - B for det AP50, primary mAP and secondary mAP, and the share of
resamples in which A is ahead. On a COCO folder (``DIR/coco.json``, such as the real frames) the
images are resampled and the figures are det AP30, det AP50 and the centre-hit AP, with heights in
network-input pixels as ``evaluate`` gives them. Use it on a validation set to decide; an interval
that spans 0 is not a difference these videos can show. ``--input-size`` and ``--tiles`` apply to
both models.

    .venv/bin/python scripts/compare_models.py --data data/val --a runs/a.pt --b drone_agent/weights/default.pt
    .venv/bin/python scripts/compare_models.py --data ../shared/data/real/sdd_val --a runs/a.pt --b runs/b.onnx.zip --tiles 2x2
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.errors import FleetError  # noqa: E402
from drone_agent import inference  # noqa: E402
from drone_agent.data.coco import CocoFolder  # noqa: E402
from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.onboard.loader import load  # noqa: E402
from drone_agent.training.evaluate import (  # noqa: E402
    COCO_DETECTION,
    HEADLINE,
    at_network_scale,
    bootstrap_difference,
    collect,
    collect_folder,
    headline,
    score_detections,
)


def main() -> int:
    try:
        return compare()
    except FleetError as exc:  # a missing model, a malformed data set: one line
        print(f"compare_models: {exc}", file=sys.stderr)
        return 2


def compare() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--a", required=True, type=Path, help="model A (checkpoint or on-board model file)")
    p.add_argument("--b", required=True, type=Path, help="model B")
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each video")
    p.add_argument("--resamples", type=int, default=500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--float", action="store_true", help="the float network of a model that has an int8 one")
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    inference.add_arguments(p)
    a = p.parse_args()
    options = inference.load_options(a.input_wh, a.tiles, a.tile_overlap)
    models = {name: load(weights, threads=a.threads, int8=not a.float, **options) for name, weights in (("a", a.a), ("b", a.b))}
    if CocoFolder.is_one(a.data):
        folder = CocoFolder.open(a.data)
        runs = {name: collect_folder(folder, m, max_frames=a.max_frames, progress=False) for name, m in models.items()}
        gt = runs["a"].gt
        keys = (*COCO_DETECTION, "det_ap_centre")
        # paired in frame pixels: the two models may see the frames at different scales
        diff = bootstrap_difference(gt, runs["a"].pred, runs["b"].pred, a.resamples, detection=COCO_DETECTION,
                                    actions=False, centre=True)
        scores = {name: score_detections(*at_network_scale(runs[name])) for name in models}
        figures = {name: {k: scores[name][k] for k in keys} for name in models}
        count = {"images": gt.n_images}
    else:
        ds = DataSet.open(a.data, split=a.split)
        runs = {name: collect(ds, m, max_frames=a.max_frames, progress=False) for name, m in models.items()}
        gt = runs["a"].gt
        keys = HEADLINE
        diff = bootstrap_difference(gt, runs["a"].pred, runs["b"].pred, a.resamples)
        figures = {name: headline(gt, runs[name].pred) for name in models}
        count = {"videos": len(ds.videos)}
    out = {"data": str(a.data), **count, "a": str(a.a), "b": str(a.b), **diff}
    for name in models:
        out[name + "_figures"] = figures[name]
    (unit, n), = count.items()
    print(f"{a.data}: {n} {unit}, {a.resamples} paired resamples; A = {a.a}, B = {a.b}")
    for k in keys:
        fa, fb, d = out["a_figures"][k], out["b_figures"][k], diff[k]
        if d is None:
            print(f"  {k:<14} undefined")
            continue
        lo, hi = d["a_minus_b"]
        print(f"  {k:<14} A {fa:.3f}  B {fb:.3f}  A - B 95 % [{lo:+.3f}, {hi:+.3f}]  A ahead in {100 * d['a_ahead']:.0f} %")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=1))
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
