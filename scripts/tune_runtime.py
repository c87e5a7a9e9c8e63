"""Choose a joint checkpoint's runtime settings (tracker, NMS, confidence blend) on a validation set.

Runs the full pipeline over the validation videos once per combination of ``--grid`` values
(keys of RuntimeConfig, ``tracker.`` + a TrackerConfig key for the tracker's) and prints det AP50,
primary and secondary mAP and identity switches for each. ``--write OUT.pt`` stores the
combination with the highest det AP50 + primary mAP + secondary mAP as the checkpoint's runtime
config. Pick settings on a validation set, never on the test set.

    .venv/bin/python scripts/tune_runtime.py --weights drone_agent/weights/default.pt --data data/val3 \
        --grid det_weight=0,0.5,1 --write runs/tuned.pt
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.perception.joint_pipeline import JointPerception, runtime_config_from_dict, runtime_config_to_dict  # noqa: E402
from drone_agent.perception.pipeline import read_checkpoint  # noqa: E402
from drone_agent.training.evaluate import evaluate_model  # noqa: E402


def with_setting(runtime: dict, key: str, value: float) -> dict:
    """A copy of the runtime dict with ``key`` (``name`` or ``tracker.name``) set, typed as the default."""
    out = {**runtime, "tracker": dict(runtime.get("tracker", {}))}
    target, name = (out["tracker"], key.split(".", 1)[1]) if key.startswith("tracker.") else (out, key)
    if name not in target:
        raise SystemExit(f"tune_runtime: unknown runtime key {key!r} (known: {sorted(out)} and tracker.{sorted(out['tracker'])})")
    target[name] = type(target[name])(value)
    return out


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True, type=Path, help="joint checkpoint")
    p.add_argument("--data", required=True, type=Path, help="validation set")
    p.add_argument("--grid", nargs="+", required=True, help="key=v1,v2,... (RuntimeConfig keys, tracker.KEY for the tracker)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--write", type=Path, default=None, help="copy of --weights with the best combination as its runtime config")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    ckpt, path = read_checkpoint(a.weights)
    if ckpt["model"] != "joint":
        raise SystemExit(f"tune_runtime: expected a joint checkpoint, got {ckpt['model']!r}")
    base = runtime_config_to_dict(runtime_config_from_dict(ckpt["config"].get("runtime")))
    grid = [(k, v.split(",")) for k, v in (g.split("=", 1) for g in a.grid)]
    dataset = DataSet.open(a.data, split="test")
    best = None
    for values in itertools.product(*(vals for _, vals in grid)):
        runtime = base
        for (key, _), value in zip(grid, values):
            runtime = with_setting(runtime, key, float(value))
        ckpt["config"]["runtime"] = runtime
        t0 = time.time()
        perception = JointPerception.from_checkpoint(ckpt, path, threads=a.threads)
        r = evaluate_model(dataset, perception, split="test", progress=False)
        total = sum(r[k] or 0.0 for k in ("det_ap50", "primary_map", "secondary_map"))
        setting = ", ".join(f"{k}={v}" for (k, _), v in zip(grid, values))
        print(f"{setting}: det AP50 {r['det_ap50']:.3f} (<16 {r['det_ap50_small']:.3f}) primary {r['primary_map']:.3f} "
              f"secondary {r['secondary_map']:.3f} id sw/100 {r['id_switches_per_100']:.2f} ({time.time() - t0:.0f} s)", flush=True)
        if best is None or total > best[0]:
            best = (total, runtime, setting)
    print(f"best on {a.data}: {best[2]}")
    if a.write:
        ckpt["config"]["runtime"] = best[1]
        runtime_config_from_dict(best[1])  # still a valid RuntimeConfig
        ckpt.setdefault("meta", {})["runtime_tuned_on"] = {"data": str(a.data), "grid": a.grid, "best": best[2]}
        torch.save(ckpt, a.write)
        print(f"wrote {a.write} with runtime {best[1]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
