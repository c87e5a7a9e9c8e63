"""Give a joint checkpoint the box refiner of a detector checkpoint with the same detector network.

The refiner is the only part of the detector trained after the network (``--stage box-refiner``),
so a better refiner for ``poinet.pt`` can go into ``default.pt`` without retraining ActivityNet:
the refiner's tensors, its config keys (``box_refiner``, ``refiner_*``) and ``meta["box_refiner"]``
are copied over. Everything else stays. The detector networks must be equal tensor for tensor.

    .venv/bin/python scripts/swap_refiner.py drone_agent/weights/default.pt runs/poinet_new.pt runs/default_new.pt
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from common.errors import WeightsError  # noqa: E402
from drone_agent.perception.pipeline import read_checkpoint  # noqa: E402

REFINER = "box_refiner."


def swap_refiner(joint: dict, detector: dict) -> dict:
    """A copy of ``joint`` with ``detector``'s box refiner; WeightsError if the networks differ."""
    if joint.get("model") != "joint" or detector.get("model") == "joint":
        raise WeightsError(f"expected a joint and a detector checkpoint, got {joint.get('model')!r} and {detector.get('model')!r}")
    if not detector["config"].get("box_refiner"):
        raise WeightsError("expected a detector checkpoint with a box refiner, got none")
    js, ds = joint["state_dict"], detector["state_dict"]
    net = {k: v for k, v in ds.items() if not k.startswith(REFINER)}
    ours = {k[len("poinet."):]: v for k, v in js.items() if k.startswith("poinet.") and not k.startswith("poinet." + REFINER)}
    if set(net) != set(ours) or any(not torch.equal(v, ours[k]) for k, v in net.items()):
        raise WeightsError("expected the same detector network in both checkpoints, got different tensors")
    state = {k: v for k, v in js.items() if not k.startswith("poinet." + REFINER)}
    state.update({"poinet." + k: v for k, v in ds.items() if k.startswith(REFINER)})
    refiner_cfg = {k: v for k, v in detector["config"].items() if k == "box_refiner" or k.startswith("refiner_")}
    meta = {**joint.get("meta", {}), "box_refiner": detector.get("meta", {}).get("box_refiner")}
    return {**joint, "config": {**joint["config"], **refiner_cfg}, "state_dict": state, "meta": meta}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("joint", type=Path)
    p.add_argument("detector", type=Path)
    p.add_argument("out", type=Path)
    a = p.parse_args()
    try:
        out = swap_refiner(read_checkpoint(a.joint)[0], read_checkpoint(a.detector)[0])
    except WeightsError as exc:
        print(f"swap_refiner: {exc}", file=sys.stderr)
        return 2
    a.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(out, a.out)
    print(f"wrote {a.out}: {a.joint} with the box refiner of {a.detector}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
