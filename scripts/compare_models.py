"""Is model A ahead of model B, or is it chance? A paired bootstrap over the videos.

Runs both checkpoints over the same videos of a data set (as ``drone-agent evaluate`` does), then
resamples the videos with replacement ``--resamples`` times and scores both models on each
resample: the 95 % interval of A - B for det AP50, primary mAP and secondary mAP, and the share of
resamples in which A is ahead. Use it on a validation set to decide; an interval that spans 0 is
not a difference these videos can show.

    .venv/bin/python scripts/compare_models.py --data data/val --a runs/a.pt --b drone_agent/weights/default.pt
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.perception.pipeline import Perception  # noqa: E402
from drone_agent.training.evaluate import HEADLINE, bootstrap_difference, collect, headline  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, type=Path)
    p.add_argument("--a", required=True, type=Path, help="checkpoint A")
    p.add_argument("--b", required=True, type=Path, help="checkpoint B")
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--max-frames", type=int, default=None, help="only the first N frames of each video")
    p.add_argument("--resamples", type=int, default=500)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="also write the comparison here")
    a = p.parse_args()
    ds = DataSet.open(a.data, split=a.split)
    runs = {}
    for name, weights in (("a", a.a), ("b", a.b)):
        runs[name] = collect(ds, Perception.load(weights, threads=a.threads), max_frames=a.max_frames, progress=False)
    gt = runs["a"].gt
    diff = bootstrap_difference(gt, runs["a"].pred, runs["b"].pred, a.resamples)
    out = {"data": str(a.data), "videos": len(ds.videos), "a": str(a.a), "b": str(a.b), **diff}
    for name in ("a", "b"):
        out[name + "_figures"] = headline(gt, runs[name].pred)
    print(f"{a.data}: {len(ds.videos)} videos, {a.resamples} paired resamples; A = {a.a}, B = {a.b}")
    for k in HEADLINE:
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
