"""`drone-agent export`: a checkpoint -> the on-board model file, or its detector network alone as ONNX.

    drone-agent export --weights W.pt --out model.onnx.zip [--size 960x544] [--no-int8]
    drone-agent export --weights W.pt --out model.onnx [--size 960x544] [--no-check]

``--out *.onnx.zip`` writes the on-board model file (training/onboard_export.py,
drone_agent/onboard/model_file.py): every network of the pipeline as an ONNX graph with the settings
between them and an int8 copy of the detector network, each graph checked against torch; `run`,
`detect`, `evaluate` and `fleet-sim` load it with ``--weights`` (the shipped one by default).

Any other ``--out`` writes the detector network alone (conv+BN fused), checked with onnxruntime,
for other tools; for a joint checkpoint (the shipped default) its detector part is exported.

Input "image" (1, 3, H, W) RGB in [0, 1] (H, W: --size rounded up to multiples of 32); outputs
"features" (F_t), "seg_logits", "reg", as POINet.forward (the dense baseline's: "features",
"obj_logits", "ctr_logits", "ltrb"; the sidecar's "outputs" lists them). A sidecar ``<out>.json`` holds the
checkpoint's config (stride, box generator), the model id and the input size, so an
onnxruntime pipeline can run the same box generator. The check runs both on one random input
and fails (exit 1) if any output differs by more than 1e-3.

A checkpoint with a box refiner also gets ``<out stem>.refiner.onnx``: one refinement pass for
one image's boxes. Inputs "features" (1, C, h, w) and "seg_prob" (1, 1, h, w) (sigmoid of
"seg_logits", as the box generator saw it) from the first graph, the same "image", and "boxes"
(N, 4, input pixels, x0 y0 x1 y1, N >= 1; for the dense baseline "seg_prob" is the sigmoid of
"obj_logits"); outputs "refined" (N * K, 4, input pixels; K = the sidecar's
"hypotheses", box i's K boxes at rows i * K ...) and, with a score head, "iou" (N * K,): the
predicted IoU of each refined box with its person, which ranks the boxes (score = box score^(1 - a)
x iou^a, with each box in's score repeated K times, then NMS; a and the NMS IoU are in the sidecar). It is checked
against torch the same way, on more boxes than it was traced with.
"""

from __future__ import annotations

import argparse
import json
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from common.cli import EXIT_RUNTIME, EXIT_USAGE, EXIT_WEIGHTS, ensure_writable_file, fail, positive_int, set_examples
from common.errors import ConfigError, WeightsError
from drone_agent.onboard.model_file import SUFFIX as MODEL_SUFFIX
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH,
    build_detector,
    detector_part,
    file_sha256,
    fuse_conv_bn,
    load_state,
    read_checkpoint,
)
from drone_agent.perception.postprocess import PostConfig, RefinerPost
from drone_agent.training.onboard_export import CHECK_ATOL, ExportCheckError, RefinerGraph, export_model

REFINER_INPUTS = ("features", "seg_prob", "image", "boxes")


def _check(path: Path, inputs: dict, ref) -> float:
    """Largest |onnxruntime - torch| over the outputs; raises ExportCheckError past CHECK_ATOL."""
    import onnxruntime as ort

    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = sess.run(None, {k: v.numpy() for k, v in inputs.items()})
    diff = max(float(np.abs(g - r.numpy()).max()) for g, r in zip(got, ref))
    if diff > CHECK_ATOL:
        raise ExportCheckError(f"expected {path.name}'s outputs within {CHECK_ATOL} of torch, got a difference of {diff:.2e}")
    return diff


def _export_refiner(model, post: RefinerPost, x: Tensor, out: Path, opset: int, check: bool) -> dict:
    """Writes ``<out stem>.refiner.onnx``; returns its sidecar entry (with the post-processing around it)."""
    stride, cfg = int(model.config.stride), model.config
    graph = RefinerGraph(model.box_refiner, stride).eval()
    gen = torch.Generator().manual_seed(1)

    def some_boxes(n: int) -> Tensor:
        h, w = x.shape[2:]
        c = torch.rand(n, 2, generator=gen) * torch.tensor([w, h])
        half = 3.0 + torch.rand(n, 2, generator=gen) * 30.0
        return torch.cat([c - half, c + half], dim=1)

    with torch.inference_mode():
        net = model(x)
        maps = (net["features"], torch.sigmoid(net[model.PERSON_LOGITS]), x)
        outputs = ["refined"] + (["iou"] if cfg.refiner_score else [])
        path = out.with_name(out.stem + ".refiner.onnx")
        with warnings.catch_warnings():  # the tracer's notes on the crop code's shape checks
            warnings.simplefilter("ignore")
            torch.onnx.export(graph, maps + (some_boxes(5),), str(path), dynamo=False, input_names=list(REFINER_INPUTS),
                              output_names=outputs, opset_version=max(opset, 16),  # grid_sample needs opset 16
                              dynamic_axes={"boxes": {0: "n"}, **{k: {0: "n_out"} for k in outputs}})
        entry = {"file": path.name, "inputs": list(REFINER_INPUTS), "outputs": outputs, "passes": 1,
                 "score_weight": post.score_weight if cfg.refiner_score else None,
                 "nms_iou": post.nms_iou if cfg.refiner_score else None,
                 "split": post.split,  # perception/refine.py: split_proposals before the refiner
                 "hypotheses": cfg.refiner_hypotheses,  # boxes out per box in
                 "set_nms": post.set_nms}  # the hypotheses of one box in do not drop each other
        if check:
            boxes = some_boxes(11)  # not the traced count: the box axis is dynamic
            entry["max_abs_diff"] = _check(path, dict(zip(REFINER_INPUTS, maps + (boxes,))), graph(*maps, boxes))
    return entry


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
    kind, state = detector_part(ckpt, str(path))  # of a joint one, the detector (ActivityNet runs per box)
    model = build_detector(kind, ckpt["config"])
    load_state(model, state, str(path))
    model = fuse_conv_bn(model.eval())
    w, h = size_wh or parse_size("x".join(str(v) for v in ckpt["config"].get("input_wh", DEFAULT_INPUT_WH)))
    x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    out.parent.mkdir(parents=True, exist_ok=True)
    with torch.inference_mode():
        ref = model(x)
        torch.onnx.export(model, (x,), str(out), dynamo=False, input_names=["image"],
                          output_names=list(model.OUTPUTS), opset_version=opset)
    sidecar = {
        "model_id": f"{ckpt['model']}-w{ckpt['config'].get('width', '?')}-{file_sha256(path)[:8]}",
        "input_wh": [w, h], "input": "RGB [0, 1], (1, 3, H, W)", "outputs": list(model.OUTPUTS),
        "config": ckpt["config"], "source": str(path),
    }
    if check:
        sidecar["max_abs_diff"] = _check(out, {"image": x}, [ref[k] for k in model.OUTPUTS])
    if model.box_refiner is not None:  # it runs per box after the box generator: a second graph
        sidecar["box_refiner"] = _export_refiner(model, PostConfig.from_checkpoint_config(ckpt["config"]).refiner, x, out,
                                                 opset, check)
    Path(str(out) + ".json").write_text(json.dumps(sidecar, indent=1))
    return sidecar


# --------------------------------------------------------------------------- command line

PROG = "drone-agent export"
EXAMPLES = (
    "drone-agent export --out model.onnx.zip                  # the whole pipeline, for run / detect",
    "drone-agent export --out model.onnx",
    "drone-agent export --weights runs/det.pt --out det.onnx --size 1280x720",
)
OPSETS = (11, 20)  # torch.onnx.export(dynamo=False) writes up to 20; below 11 Resize differs from torch


def size_arg(text: str) -> tuple[int, int]:
    """argparse type of --size: ``parse_size``."""
    try:
        return parse_size(text)
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def opset_arg(text: str) -> int:
    value = positive_int(text)
    if not OPSETS[0] <= value <= OPSETS[1]:
        raise argparse.ArgumentTypeError(f"expected an ONNX opset from {OPSETS[0]} to {OPSETS[1]}, got {value}")
    return value


def add_arguments(p) -> None:
    set_examples(p, EXAMPLES)
    p.add_argument("--weights", default=None, help="checkpoint; none given: the shipped weights")
    p.add_argument("--out", required=True, metavar="FILE",
                   help="FILE.onnx.zip: the on-board model file (every graph + settings); FILE.onnx: the detector network "
                        "alone, with its sidecar FILE.onnx.json (and FILE.refiner.onnx for a box refiner)")
    p.add_argument("--size", type=size_arg, default=None, metavar="WxH",
                   help="network input size, rounded up to multiples of 32 (for a model file: its default input, which "
                        "run / detect --input-size can change); none given: the checkpoint's (e.g. 960x544)")
    p.add_argument("--opset", type=opset_arg, default=17, help="ONNX opset")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime comparison (.onnx only)")
    p.add_argument("--no-int8", action="store_true", help="model file without the int8 detector network")


def main(args) -> int:
    out = Path(args.out)
    try:
        ensure_writable_file(out, "ONNX file")
        if args.weights is not None and Path(args.weights).resolve() == out.resolve():
            raise ConfigError(f"expected --out to differ from the checkpoint {args.weights}")
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    size = parse_size(args.size) if isinstance(args.size, str) else args.size
    if out.name.endswith(MODEL_SUFFIX):
        return _main_model(args, out)
    try:
        info = export_onnx(args.weights, out, size, args.opset, check=not args.no_check)
    except ExportCheckError as exc:
        return fail(PROG, exc, EXIT_RUNTIME)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except OSError as exc:
        return fail(PROG, f"expected to write {out}, got {exc}", EXIT_RUNTIME)
    diff = info.get("max_abs_diff")
    print(f"wrote {args.out} ({info['model_id']}, input {info['input_wh'][0]}x{info['input_wh'][1]}"
          + (f", max |onnx - torch| = {diff:.1e})" if diff is not None else ")"))
    return 0


def _main_model(args, out: Path) -> int:
    try:
        info = export_model(args.weights, out, int8=not args.no_int8, input_wh=args.size)
    except ExportCheckError as exc:
        return fail(PROG, exc, EXIT_RUNTIME)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    except OSError as exc:
        return fail(PROG, f"expected to write {out}, got {exc}", EXIT_RUNTIME)
    diff = max(info["export"]["max_abs_diff"].values())
    print(f"wrote {out} ({info['model_id']}, graphs {', '.join(sorted(info['export']['max_abs_diff']))}"
          f"{' + int8 detector' if info['export']['int8_calibration'] else ''}, max |onnx - torch| = {diff:.1e})")
    return 0
