"""A checkpoint -> the on-board model file (drone_agent/onboard/model_file.py): every network of the
pipeline as an ONNX graph, the settings between them, and an int8 copy of the detector network
(onnxruntime static quantisation, QDQ, calibrated on synthetic frames).

Each graph is checked against torch with onnxruntime on inputs it was not traced with (another
input size for the detector, another box count for the refiner and ActivityNet); a difference
over ``CHECK_ATOL`` fails the export (ExportCheckError).
"""

from __future__ import annotations

import io
import logging
import platform
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from common.errors import WeightsError
from drone_agent.onboard.model_file import write_model
from drone_agent.perception.activity import ActivityConfig, ActivityNet
from drone_agent.perception.boxes import DECODERS_READING_R
from drone_agent.perception.frames import file_sha256
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH,
    build_detector,
    detector_part,
    fuse_conv_bn,
    load_state,
    read_checkpoint,
    split_state_dict,
)
from drone_agent.perception.poinet import POINet
from drone_agent.perception.postprocess import PostConfig
from drone_agent.perception.refine import apply_hypotheses

log = logging.getLogger(__name__)

OPSET = 17  # grid_sample needs 16
CHECK_ATOL = 1e-3


class ExportCheckError(WeightsError):
    """The exported ONNX model does not reproduce the torch outputs."""


class RefinerGraph(nn.Module):
    """One pass of a detector's box refiner over one image's boxes, as a graph of tensors only."""

    def __init__(self, refiner: nn.Module, stride: int):
        super().__init__()
        self.refiner, self.stride = refiner, stride

    def forward(self, features, seg_prob, image, boxes):
        idx = torch.zeros_like(boxes[:, 0], dtype=torch.int64)
        maps, img, log_wh, squares = self.refiner.inputs(features, seg_prob, image, boxes, idx, self.stride)
        deltas, logits = self.refiner(maps, img, log_wh)
        refined = apply_hypotheses(boxes, squares, deltas)  # box i's K hypotheses at rows i * K ...
        return (refined,) if logits is None else (refined, torch.sigmoid(logits).reshape(-1))


CALIBRATION_FRAMES = 24
CALIBRATION_SEED = 2024


class DetectorGraph(nn.Module):
    """POINet -> (F_t, sigmoid of S[, R]): what the box generator and the refiner read. Without
    ``with_reg`` the graph leaves R out, and with it the regression head (the moments decoder reads
    S only; onnxruntime runs every node of a graph whichever outputs are asked for)."""

    def __init__(self, model: nn.Module, with_reg: bool = True):
        super().__init__()
        self.model = model
        self.with_reg = with_reg

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        out = self.model(image)
        maps = (out["features"], torch.sigmoid(out["seg_logits"]))
        return (*maps, out["reg"]) if self.with_reg else maps


class ActivityGraph(nn.Module):
    """One ActivityNet step for N tracks, the recurrent state in and out, probabilities out."""

    INPUTS = ("features", "boxes", "tile", "prev", "h", "c", "step")
    OUTPUTS = ("h_out", "c_out", "primary_p", "secondary_p", "conf")

    def __init__(self, net: ActivityNet):
        super().__init__()
        self.net = net

    def forward(self, features, boxes, tile, prev, h, c, step):
        z = self.net.encode(features, boxes, tile, prev)
        h2, c2, out = self.net.step(z, h, c, step)
        return h2, c2, torch.softmax(out["primary"], 1), torch.softmax(out["secondary"], 1), torch.sigmoid(out["conf"])


def _to_onnx(module: nn.Module, args: tuple, inputs: list[str], outputs: list[str], dynamic: dict) -> bytes:
    buf = io.BytesIO()
    with torch.inference_mode(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the tracer's notes on shape checks, constant here
        torch.onnx.export(module, args, buf, dynamo=False, input_names=inputs, output_names=outputs,
                          opset_version=OPSET, dynamic_axes=dynamic)
    return buf.getvalue()


def _check(name: str, graph: bytes, module: nn.Module, feeds: dict[str, Tensor], atol: float = CHECK_ATOL) -> float:
    import onnxruntime as ort

    sess = ort.InferenceSession(graph, providers=["CPUExecutionProvider"])
    got = sess.run(None, {k: v.numpy() for k, v in feeds.items()})
    with torch.inference_mode():
        ref = module(*feeds.values())
    diff = max(float(np.abs(g - r.numpy()).max()) if g.size else 0.0 for g, r in zip(got, ref))
    if diff > atol:
        raise ExportCheckError(f"expected the {name} graph's outputs within {atol} of torch, got a difference of {diff:.2e}")
    return diff


def _boxes(n: int, w: int, h: int, gen: torch.Generator) -> Tensor:
    c = torch.rand(n, 2, generator=gen) * torch.tensor([w, h])
    half = 3.0 + torch.rand(n, 2, generator=gen) * 30.0
    return torch.cat([c - half, c + half], dim=1)


def synthetic_inputs(input_wh: tuple[int, int], count: int, seed: int = CALIBRATION_SEED) -> list[np.ndarray]:
    """``count`` network inputs (1, 3, H, W) of synthetic scenes with people, prepared as the runtime does."""
    from drone_agent.data.synth import SceneStream
    from drone_agent.onboard.pipeline import prepare_input

    out = []
    scenes = max(1, count // 4)
    for k in range(scenes):
        stream = SceneStream(seed + k)
        for j in range(-(-count // scenes)):
            if len(out) < count:
                out.append(prepare_input(stream.advance_to(0.7 * j).image, input_wh)[0])
    return out


def quantize_detector(graph: bytes, calibration: list[np.ndarray]) -> bytes:
    """onnxruntime static int8 of the detector graph: QDQ, per-channel int8 weights with reduce_range
    (7 bits: no saturation in the u8 x s8 products of CPUs without VNNI), uint8 activations
    calibrated (min-max) on ``calibration``."""
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.items = iter(calibration)

        def get_next(self):
            x = next(self.items, None)
            return None if x is None else {"image": x}

    with tempfile.TemporaryDirectory() as tmp:
        src, pre, dst = Path(tmp) / "f.onnx", Path(tmp) / "p.onnx", Path(tmp) / "q.onnx"
        src.write_bytes(graph)
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True)
        quantize_static(str(pre), str(dst), Reader(), quant_format=QuantFormat.QDQ, per_channel=True, reduce_range=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)
        return dst.read_bytes()


def uint8_input(qgraph: bytes) -> bytes | None:
    """The int8 detector graph taking the RGB bytes themselves, (1, 3, H, W) uint8 0-255, where its input
    normalisation is an 8-bit quantisation: (x - m) / s of x = p / 255 equals (p - 255 m) / (255 s), so
    where 255 m is a whole number in 0-255 (the same for every channel) the graph's Sub, Div and input
    QuantizeLinear give way to one DequantizeLinear of the bytes with zero point 255 m and scale
    1 / (255 s), and onnxruntime runs the first convolution on them directly: exact (no rounding of
    the input at all, where calibration rounded it to its measured range) and no float copy of the
    frame. EfficientNet-Lite0's (255 x - 127) / 128 is such a one; ImageNet's mean and std are not
    (None: the graph stays as it is)."""
    import onnx
    from onnx import TensorProto, numpy_helper

    m = onnx.load_from_string(qgraph)
    g = m.graph
    values = {i.name: numpy_helper.to_array(i) for i in g.initializer}

    def users(name: str) -> list:
        return [n for n in g.node if name in n.input]

    if len(g.input) != 1 or g.input[0].name != "image":
        return None
    sub = users("image")
    if len(sub) != 1 or sub[0].op_type != "Sub" or sub[0].input[1] not in values:
        return None
    div = users(sub[0].output[0])
    if len(div) != 1 or div[0].op_type != "Div" or div[0].input[1] not in values:
        return None
    quant = users(div[0].output[0])
    if len(quant) != 1 or quant[0].op_type != "QuantizeLinear":
        return None
    deq = users(quant[0].output[0])
    if not deq or any(n.op_type != "DequantizeLinear" for n in deq):
        return None
    zero = 255.0 * values[sub[0].input[1]].astype(np.float64).ravel()
    scale = 1.0 / (255.0 * values[div[0].input[1]].astype(np.float64).ravel())
    if np.ptp(zero) > 1e-6 or np.ptp(scale) > 1e-9 or abs(zero[0] - round(zero[0])) > 1e-3 or not 0 <= round(zero[0]) <= 255:
        return None
    g.initializer.extend([numpy_helper.from_array(np.array(scale[0], np.float32), "image_u8_scale"),
                          numpy_helper.from_array(np.array(round(zero[0]), np.uint8), "image_u8_zero_point")])
    for n in deq:
        n.input[0], n.input[1], n.input[2] = "image", "image_u8_scale", "image_u8_zero_point"
    dropped = list(sub[0].input[1:]) + list(div[0].input[1:]) + list(quant[0].input[1:])
    for n in (sub[0], div[0], quant[0]):
        g.node.remove(n)
    for init in [i for i in g.initializer if i.name in dropped and not users(i.name)]:
        g.initializer.remove(init)
    g.input[0].type.tensor_type.elem_type = TensorProto.UINT8
    onnx.checker.check_model(m)
    return m.SerializeToString()


def export_model(weights: str | Path | None, out: Path, int8: bool = True, calibration_frames: int = CALIBRATION_FRAMES,
                 input_wh: tuple[int, int] | None = None) -> dict:
    """Write the model file of a checkpoint (None: the shipped one); returns its settings. ``input_wh``: the
    model file's default input size (multiples of 32) in place of the checkpoint's (the graphs take any)."""
    t0 = time.time()
    ckpt, path = read_checkpoint(weights)
    cfg = ckpt["config"]
    kind, det_state = detector_part(ckpt, str(path))
    if kind != POINet.KIND:
        raise WeightsError(f"expected a POINet detector for the on-board model file, got {kind!r} in {path}")
    model = build_detector(kind, cfg)
    load_state(model, det_state, str(path))
    model = fuse_conv_bn(model.eval())
    post = PostConfig.from_checkpoint_config(cfg)
    w, h = tuple(cfg.get("input_wh", DEFAULT_INPUT_WH)) if input_wh is None else tuple(int(v) for v in input_wh)
    stride = int(model.config.stride)
    gen = torch.Generator().manual_seed(0)
    diffs: dict[str, float] = {}
    graphs: dict[str, bytes] = {}

    with_reg = post.box.decoder in DECODERS_READING_R
    det = DetectorGraph(model, with_reg).eval()
    x = torch.rand(1, 3, h, w, generator=gen)
    outputs = ["features", "seg_prob"] + (["reg"] if with_reg else [])
    graphs["detector"] = _to_onnx(det, (x,), ["image"], outputs, {"image": {2: "H", 3: "W"}, **{k: {2: "h", 3: "w"} for k in outputs}})
    other = torch.rand(1, 3, 320, 480, generator=gen)  # another size: the axes are dynamic
    diffs["detector"] = max(_check("detector", graphs["detector"], det, {"image": x}),
                            _check("detector", graphs["detector"], det, {"image": other}))
    with torch.inference_mode():
        feats, seg = det(x)[:2]

    refiner = None
    if model.box_refiner is not None:
        ref = RefinerGraph(model.box_refiner, stride).eval()
        outputs = ["refined"] + (["iou"] if model.config.refiner_score else [])
        graphs["refiner"] = _to_onnx(ref, (feats, seg, x, _boxes(5, w, h, gen)), ["features", "seg_prob", "image", "boxes"],
                                     outputs, {"features": {2: "h", 3: "w"}, "seg_prob": {2: "h", 3: "w"},
                                               "image": {2: "H", 3: "W"}, "boxes": {0: "n"},
                                               **{k: {0: "n_out"} for k in outputs}})
        feeds = {"features": feats, "seg_prob": seg, "image": x, "boxes": _boxes(13, w, h, gen)}
        diffs["refiner"] = _check("refiner", graphs["refiner"], ref, feeds)
        refiner = {"hypotheses": int(model.config.refiner_hypotheses), "score": bool(model.config.refiner_score)}

    activity = None
    if ckpt["model"] == "joint":
        acfg = ActivityConfig.from_dict(cfg["activity"])
        net = ActivityNet(acfg)
        load_state(net, split_state_dict(ckpt["state_dict"], ("poinet", "activity"), str(path))["activity"], f"{path} (activity)")
        net = fuse_conv_bn(net.eval())
        graph = ActivityGraph(net).eval()

        def feeds(n: int, tiles: int) -> dict[str, Tensor]:
            b = _boxes(n, w, h, gen)
            return {"features": torch.cat([feats] * tiles), "boxes": b, "tile": torch.arange(n) % tiles,
                    "prev": b + torch.randn(n, 4, generator=gen), "h": torch.randn(n, acfg.hidden, generator=gen) * 0.3,
                    "c": torch.randn(n, acfg.hidden, generator=gen) * 0.3, "step": torch.arange(n) % (acfg.max_steps + 2)}

        names = list(ActivityGraph.INPUTS)
        dyn = {"features": {0: "t", 2: "h", 3: "w"}, **{k: {0: "n"} for k in names[1:]},
               **{k: {0: "n"} for k in ActivityGraph.OUTPUTS}}
        graphs["activity"] = _to_onnx(graph, tuple(feeds(4, 1).values()), names, list(ActivityGraph.OUTPUTS), dyn)
        diffs["activity"] = max(_check("activity", graphs["activity"], graph, feeds(9, 1)),
                                _check("activity", graphs["activity"], graph, feeds(7, 3)))
        activity = acfg.to_dict()

    calibration = None
    if int8:
        t1 = time.time()
        qgraph = quantize_detector(graphs["detector"], synthetic_inputs((w, h), calibration_frames))
        graphs["detector_int8"] = uint8_input(qgraph) or qgraph
        calibration = {"frames": calibration_frames, "seed": CALIBRATION_SEED, "source": "synthetic scenes (drone_agent/data/synth.py)",
                       "method": "onnxruntime quantize_static, QDQ, per-channel int8 weights (reduce_range), uint8 activations, min-max",
                       "input": "uint8" if graphs["detector_int8"] is not qgraph else "float32",
                       "wall_s": round(time.time() - t1, 1)}
    import onnxruntime as ort

    settings = {
        "model_id": f"{ckpt['model']}-w{cfg.get('width', '?')}-{file_sha256(path)[:8]}-ort",
        "kind": "joint" if ckpt["model"] == "joint" else "poinet",
        "stride": stride, "input_wh": [int(w), int(h)], "post": post.to_dict(), "activity": activity, "refiner": refiner,
        "source": {"checkpoint": path.name, "sha256": file_sha256(path), "model": ckpt["model"]},
        "export": {"torch": torch.__version__, "onnxruntime": ort.__version__, "opset": OPSET, "max_abs_diff": diffs,
                   "int8_calibration": calibration, "python": platform.python_version(), "wall_s": round(time.time() - t0, 1)},
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    write_model(out, settings, graphs)
    return settings
