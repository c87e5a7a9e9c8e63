"""`drone-agent export`: a POINet checkpoint -> ONNX (conv+BN fused), checked with onnxruntime.
For a joint checkpoint (the shipped default) its POINet part is exported.

    drone-agent export --weights W.pt --out model.onnx [--size 960x544] [--no-check]

Input "image" (1, 3, H, W) RGB in [0, 1] (H, W: --size rounded up to multiples of 32); outputs
"features" (F_t), "seg_logits", "reg", as POINet.forward. A sidecar ``<out>.json`` holds the
checkpoint's config (stride, box generator), the model id and the input size, so an
onnxruntime pipeline can run the same box generator. The check runs both on one random input
and fails (exit 1) if any output differs by more than 1e-3.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch

from common.errors import ConfigError, WeightsError
from drone_agent.perception.joint_pipeline import split_state_dict
from drone_agent.perception.pipeline import DEFAULT_INPUT_WH, build_detector, file_sha256, fuse_conv_bn, load_state, read_checkpoint


OUTPUTS = ("features", "seg_logits", "reg")
CHECK_ATOL = 1e-3


class ExportCheckError(WeightsError):
    """The exported ONNX model does not reproduce the torch outputs."""


def add_arguments(p) -> None:
    p.add_argument("--weights", default=None, help="checkpoint (default: the shipped weights)")
    p.add_argument("--out", required=True, help="ONNX file to write")
    p.add_argument("--size", default=None, help="network input WxH (default: the checkpoint's, e.g. 960x544)")
    p.add_argument("--opset", type=int, default=17)
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison")


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise ConfigError(f"expected --size WxH, got {text!r}") from exc
    if w < 1 or h < 1:
        raise ConfigError(f"expected a positive --size, got {text!r}")
    return -(-w // 32) * 32, -(-h // 32) * 32


def export_onnx(weights: str | Path | None, out: Path, size_wh: tuple[int, int] | None = None,
                opset: int = 17, check: bool = True) -> dict:
    """Write the ONNX model and its sidecar JSON; returns the sidecar dict (with "max_abs_diff")."""
    ckpt, path = read_checkpoint(weights)
    state = ckpt["state_dict"]
    if ckpt["model"] == "joint":  # its detector part (ActivityNet runs per box, outside this graph)
        state = split_state_dict(state, ("poinet", "activity"), str(path))["poinet"]
    elif ckpt["model"] != "poinet":
        raise WeightsError(f"expected a 'poinet' or 'joint' checkpoint to export, got {ckpt['model']!r}")
    model = build_detector("poinet", ckpt["config"])
    load_state(model, state, str(path))
    model = fuse_conv_bn(model.eval())
    w, h = size_wh or parse_size("x".join(str(v) for v in ckpt["config"].get("input_wh", DEFAULT_INPUT_WH)))
    x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.inference_mode():
        ref = model(x)
        torch.onnx.export(model, (x,), str(out), dynamo=False, input_names=["image"],
                          output_names=list(OUTPUTS), opset_version=opset)
    sidecar = {
        "model_id": f"{ckpt['model']}-w{ckpt['config'].get('width', '?')}-{file_sha256(path)[:8]}",
        "input_wh": [w, h], "input": "RGB [0, 1], (1, 3, H, W)", "outputs": list(OUTPUTS),
        "config": ckpt["config"], "source": str(path),
    }
    if ckpt["config"].get("box_refiner"):  # it runs per box after the box generator, outside this graph
        sidecar["box_refiner"] = ("not exported: boxes from this graph are the box generator's, unrefined"
                                  + (" and ranked by its own score" if ckpt["config"].get("refiner_score") else ""))
    if check:
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out), providers=["CPUExecutionProvider"])
        got = sess.run(list(OUTPUTS), {"image": x.numpy()})
        diff = max(float(np.abs(g - ref[k].numpy()).max()) for g, k in zip(got, OUTPUTS))
        sidecar["max_abs_diff"] = diff
        if diff > CHECK_ATOL:
            raise ExportCheckError(f"expected ONNX outputs within {CHECK_ATOL} of torch, got a difference of {diff:.2e}")
    Path(str(out) + ".json").write_text(json.dumps(sidecar, indent=1))
    return sidecar


def main(args) -> int:
    try:
        size = parse_size(args.size) if args.size else None
        info = export_onnx(args.weights, Path(args.out), size, args.opset, check=not args.no_check)
    except ExportCheckError as exc:
        print(f"drone-agent export: {exc}", file=sys.stderr)
        return 1
    except (WeightsError, ConfigError) as exc:
        print(f"drone-agent export: {exc}", file=sys.stderr)
        return 2
    diff = info.get("max_abs_diff")
    print(f"wrote {args.out} ({info['model_id']}, input {info['input_wh'][0]}x{info['input_wh'][1]}"
          + (f", max |onnx - torch| = {diff:.1e})" if diff is not None else ")"))
    return 0
