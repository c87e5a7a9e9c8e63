"""Perception: checkpoint -> network -> box generator -> Detections in frame pixels.

Stages are named methods (after torchvision's detection models): ``prepare`` (resize, BGR->RGB,
[0, 1]), ``detect_raw`` (the network and the box generator: boxes in map cells + F_t), and the
mapping back to frame pixels (``boxes.map_boxes_to_frame``). ``__call__`` chains them.
``JointPerception``, for a "joint" checkpoint, adds the tracker and ActivityNet after
``detect_raw``: candidate boxes -> tracker (after the global image shift, for the camera's own
motion) -> crops + attention -> one batched BNLSTM step for all tracks -> heads -> confidence ->
NMS -> Detections with track ids, primary_p, secondary_p and conf = the ActivityNet confidence.
Every setting after the networks comes from the checkpoint's ``postprocess.PostConfig``.

Checkpoint (CONTRACTS.md): ``config`` holds the detector's POINetConfig keys and "input_wh",
"post" (PostConfig), and for a joint model "activity" (ActivityConfig) and "detector" (which
network: "poinet", the default when absent, or "dense-baseline"); a joint model's
``state_dict`` keys are "poinet.*" (the detector part, whichever network it is: the name
predates the choice) and "activity.*".

For inference the network's conv + BN pairs are fused and it runs channels-last (NHWC), then
``network`` traces it once per input shape with TorchScript, freezes it and runs
``torch.jit.optimize_for_inference`` on it, which lets oneDNN fuse each convolution with its
ReLU6 (about a tenth less time for the network at 2 threads on this project's CPU, a sixth at 1). Where tracing fails the
eager network runs, with a logged warning. A checkpoint written by ``drone-agent quantize`` carries an
int8 network (quantize.py), which then runs in place of the float one, traced and frozen the same way.

``Perception.load`` takes two inference settings: ``input_wh``, the network input size in place of
the checkpoint's (multiples of 32; a frame is resized to fit it, keeping its aspect), and
``tiling`` (tiling.py): the frame cut into overlapping tiles of one size, each one through
the detector, their boxes merged into the whole frame's. A joint model's tracker and ActivityNet
then see the merged boxes of the whole frame; each box's ActivityNet crop comes from the feature
map of the tile that found it.
"""

from __future__ import annotations

import logging
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.errors import WeightsError
from drone_agent.perception.activity import ActivityConfig, ActivityNet, ActivityRuntime, GlobalShift
from drone_agent.perception.boxes import BoxConfig, generate_boxes, map_boxes_to_frame
from drone_agent.perception.dense import DenseBaseline, DenseBaselineConfig, decode_dense
from drone_agent.perception.frames import DEFAULT_INPUT_WH, check_frame, file_sha256, network_size, pad_to, resize_to
from drone_agent.perception.poinet import POINet, POINetConfig
from drone_agent.perception.postprocess import PostConfig
from drone_agent.perception.quantize import TupleOutputs, load_int8
from drone_agent.perception.refine import second_look
from drone_agent.perception.tiling import RawDetections, Tiling, check_input_wh, merged_tiles, tile_windows
from drone_agent.perception.types import Detections

log = logging.getLogger(__name__)

CKPT_FORMAT = "drone-fleet-ckpt/1"
MODEL_KINDS = ("poinet", "joint", "dense-baseline")
DEFAULT_WEIGHTS = Path(__file__).resolve().parent.parent / "weights" / "default.pt"
MAX_TRACED_SHAPES = 4  # traced networks kept (one per input shape)


def read_checkpoint(weights: str | Path | None) -> tuple[dict, Path]:
    """The checkpoint dict at ``weights`` (None = the shipped default), validated; WeightsError."""
    path = DEFAULT_WEIGHTS if weights is None else Path(weights)
    if not path.is_file():
        hint = " (the shipped default; train one with `drone-agent train` or pass --weights)" if weights is None else ""
        raise WeightsError(f"expected a checkpoint file, got missing path {path}{hint}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a corrupt file
        raise WeightsError(f"expected a torch checkpoint at {path}, got an unreadable file ({exc})") from exc
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        got = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise WeightsError(f"expected a checkpoint of format {CKPT_FORMAT!r} at {path}, got {got!r}")
    for key, typ in (("model", str), ("config", dict), ("state_dict", dict)):
        if not isinstance(ckpt.get(key), typ):
            raise WeightsError(f"expected checkpoint key {key!r} of type {typ.__name__} in {path}, got {type(ckpt.get(key)).__name__}")
    if ckpt["model"] not in MODEL_KINDS:
        raise WeightsError(f"expected model in {MODEL_KINDS} in {path}, got {ckpt['model']!r}")
    return ckpt, path


def build_detector(kind: str, config: dict) -> nn.Module:
    """An untrained network of ``kind`` ("poinet" or "dense-baseline") from a checkpoint config."""
    if kind == POINet.KIND:
        return POINet(POINetConfig.from_dict(config))
    if kind == DenseBaseline.KIND:
        return DenseBaseline(DenseBaselineConfig.from_dict(config))
    raise WeightsError(f"expected a detector model ({POINet.KIND!r} or {DenseBaseline.KIND!r}), got {kind!r}")


def decode_detector(model: nn.Module, out: dict[str, Tensor], box_cfg: BoxConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(boxes (N, 4) in map cells, scores (N,), person map (h, w) in [0, 1]) of image 0 of a
    detector's output: POINet's box generator on S and R, or the dense baseline's decoder. The
    person map (S, or the baseline's objectness) is what the box refiner crops."""
    person = torch.sigmoid(out[model.PERSON_LOGITS][0, 0]).numpy()
    if model.KIND == DenseBaseline.KIND:
        boxes_map, scores = decode_dense(out)
    else:
        boxes_map, scores = generate_boxes(person, out["reg"][0].numpy(), box_cfg)
    return boxes_map, scores, person


def int8_network(ckpt: dict, model: nn.Module, path: Path, wanted: bool = True) -> nn.Module | None:
    """The checkpoint's int8 network for its (unfused, float) detector ``model``, if it has one and
    ``wanted``; None otherwise, or where it cannot run here (quantize.load_int8 logs why)."""
    if not wanted or "int8" not in ckpt:
        return None
    return load_int8(model, ckpt["int8"], str(path))


def load_state(model: nn.Module, state_dict: dict, where: str) -> None:
    try:
        model.load_state_dict(state_dict, strict=True)
    except RuntimeError as exc:
        raise WeightsError(f"expected weights that fit the checkpoint's config in {where}, got: {str(exc)[:400]}") from exc


def fuse_conv_bn(module: nn.Module) -> nn.Module:
    """Fold every Conv2d directly followed by BatchNorm2d in an nn.Sequential (eval mode, in place)."""
    for child in module.children():
        if isinstance(child, nn.Sequential):
            names = list(child._modules)
            for a, b in zip(names, names[1:]):
                conv, bn = child._modules[a], child._modules[b]
                if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                    child._modules[a] = fuse_conv_bn_eval(conv, bn)
                    child._modules[b] = nn.Identity()
        fuse_conv_bn(child)
    return module


def split_state_dict(state_dict: dict, prefixes: tuple[str, ...], where: str) -> dict[str, dict]:
    """{"poinet": {...}, "activity": {...}} from keys "poinet.*", "activity.*"; WeightsError otherwise."""
    parts: dict[str, dict] = {p: {} for p in prefixes}
    for key, value in state_dict.items():
        head, _, rest = key.partition(".")
        if head not in parts or not rest:
            raise WeightsError(f"expected state_dict keys starting with {prefixes} in {where}, got {key!r}")
        parts[head][rest] = value
    return parts


def detector_part(ckpt: dict, where: str) -> tuple[str, dict]:
    """(detector kind, its state_dict) of a detector or joint checkpoint."""
    if ckpt["model"] != "joint":
        return ckpt["model"], ckpt["state_dict"]
    kind = ckpt["config"].get("detector", POINet.KIND)
    return kind, split_state_dict(ckpt["state_dict"], ("poinet", "activity"), where)["poinet"]


def _input_size(config: dict, input_wh) -> tuple[int, int]:
    """The checkpoint's input size, or ``input_wh`` in its place (checked: multiples of 32)."""
    return tuple(config.get("input_wh", DEFAULT_INPUT_WH)) if input_wh is None else check_input_wh(input_wh)


class Perception:
    def __init__(self, model: nn.Module, kind: str, model_id: str, post: PostConfig = PostConfig(),
                 input_wh: tuple[int, int] = DEFAULT_INPUT_WH, threads: int = 2, optimise: bool = True,
                 int8: nn.Module | None = None, tiling: Tiling | None = None):
        if tiling is not None and not isinstance(tiling, Tiling):
            raise TypeError(f"expected a Tiling or None, got {type(tiling).__name__}")
        self.kind = kind
        self.model_id = model_id
        self.post = post
        self.input_wh = tuple(input_wh)
        self.tiling = tiling  # None or 1 x 1: the whole frame at once
        self.threads = threads
        torch.set_num_threads(threads)
        model.eval()
        if optimise:
            fuse_conv_bn(model)
            model.to(memory_format=torch.channels_last)
        # the float network runs channels-last; the int8 one takes NCHW input faster (its normalisation and
        # quantisation of the input, before the first convolution, run on the plain layout)
        self.channels_last = optimise and int8 is None
        self.model = model
        self.stride = int(model.config.stride)
        self.int8 = int8  # quantize.load_int8's network, run in place of the float one; None: float
        self.trace = optimise  # False: ``network`` runs the eager network (for comparisons)
        self._traced: dict[tuple[int, ...], torch.jit.ScriptModule | None] = {}

    @classmethod
    def load(cls, weights: str | Path | None = None, threads: int = 2, int8: bool = True,
             input_wh: tuple[int, int] | None = None, tiling: Tiling | None = None) -> Perception:
        """The pipeline of a checkpoint; ``int8=False`` runs the float network of a quantised one;
        ``input_wh`` replaces the checkpoint's input size, ``tiling`` cuts frames into tiles."""
        ckpt, path = read_checkpoint(weights)
        if ckpt["model"] == "joint":
            return JointPerception.from_checkpoint(ckpt, path, threads, int8, input_wh, tiling)
        kind, cfg = ckpt["model"], ckpt["config"]
        model = build_detector(kind, cfg)
        load_state(model, ckpt["state_dict"], str(path))
        model_id = f"{kind}-w{cfg.get('width', '?')}-{file_sha256(path)[:8]}"
        return cls(model, kind, model_id, PostConfig.from_checkpoint_config(cfg), _input_size(cfg, input_wh), threads,
                   int8=int8_network(ckpt, model, path, int8), tiling=tiling)

    def reset(self) -> None:
        """New video: the detector keeps no state between frames (joint pipelines do)."""

    @property
    def tiled(self) -> bool:
        return self.tiling is not None and self.tiling.count > 1

    def network_scale(self, frame_wh: tuple[int, int]) -> float:
        """Network-input pixels per frame pixel at which a frame of ``frame_wh`` is seen (that of
        its tiles when tiled): what a person's height in frame pixels is multiplied by."""
        if self.tiled:
            x0, y0, x1, y1 = tile_windows(frame_wh, self.tiling)[0]
            frame_wh = (int(x1 - x0), int(y1 - y0))
        return network_size(frame_wh, self.input_wh)[1]

    def prepare(self, frame_bgr: np.ndarray) -> tuple[Tensor, tuple[float, float]]:
        """Network input (1, 3, H, W) RGB [0, 1], H, W multiples of 32, and scale_xy."""
        check_frame(frame_bgr)
        h, w = frame_bgr.shape[:2]
        (rw, rh), scale = network_size((w, h), self.input_wh)
        img = resize_to(frame_bgr, (rw, rh), scale)
        rgb = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        if (pad_to(rh), pad_to(rw)) != (rh, rw):  # zeros below and right
            rgb = cv2.copyMakeBorder(rgb, 0, pad_to(rh) - rh, 0, pad_to(rw) - rw, cv2.BORDER_CONSTANT, value=0)
        x = torch.from_numpy(rgb).permute(2, 0, 1).unsqueeze(0).float().div_(255.0)  # NHWC in memory
        x = x.contiguous(memory_format=torch.channels_last if self.channels_last else torch.contiguous_format)
        return x, (rw / w, rh / h)

    def network(self, x: Tensor) -> dict[str, Tensor]:
        """The detector network's outputs for ``prepare``'s x (no gradients): the traced, frozen and
        optimised network of x's shape when ``trace`` is on (traced at its first use), else eager."""
        if not self.trace:
            with torch.inference_mode():
                return self._eager(x)
        key = tuple(x.shape)
        if key not in self._traced:
            if len(self._traced) >= MAX_TRACED_SHAPES:  # a source whose frame size keeps changing: bound the memory
                self._traced.clear()
            self._traced[key] = self._trace(x)
        fn = self._traced[key]
        with torch.inference_mode():
            return self._eager(x) if fn is None else dict(zip(self.model.OUTPUTS, fn(x)))

    def _eager(self, x: Tensor) -> dict[str, Tensor]:
        return self.model(x) if self.int8 is None else dict(zip(self.model.OUTPUTS, self.int8(x)))

    def _trace(self, x: Tensor) -> torch.jit.ScriptModule | None:
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # TracerWarnings about the input checks, constant here
                net = TupleOutputs(self.model).eval() if self.int8 is None else self.int8
                fn = torch.jit.freeze(torch.jit.trace(net, x, check_trace=False))  # checked below, once
                if self.int8 is None:  # oneDNN's conv + ReLU6 fusion (the int8 graph has its own fused ops)
                    fn = torch.jit.optimize_for_inference(fn)
                got, want = fn(x), self._eager(x)
            for name, a in zip(self.model.OUTPUTS, got):
                if not torch.allclose(a, want[name], atol=1e-3, rtol=1e-3):
                    raise RuntimeError(f"its {name} differ from the eager network's by up to {float((a - want[name]).abs().max()):.3g}")
            return fn
        except Exception as exc:  # noqa: BLE001 - any failure to trace leaves the eager network, which is exact
            why = str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
            log.warning("running the detector network eagerly for input %s: tracing it failed (%s)", tuple(x.shape), why)
            return None

    def detect_raw(self, frame_bgr: np.ndarray) -> RawDetections:
        """The detector stage on the whole frame, or on its tiles with their boxes merged."""
        return self._detect_tiles(frame_bgr) if self.tiled else self._detect_whole(frame_bgr)

    def _detect_tiles(self, frame_bgr: np.ndarray) -> RawDetections:
        check_frame(frame_bgr)
        h, w = frame_bgr.shape[:2]
        windows = tile_windows((w, h), self.tiling)
        parts = [self._detect_whole(frame_bgr[y0:y1, x0:x1]) for x0, y0, x1, y1 in windows]
        return merged_tiles(parts, windows, (w, h), self.tiling.nms_iou, torch.cat)

    def _detect_whole(self, frame_bgr: np.ndarray) -> RawDetections:
        x, scale_xy = self.prepare(frame_bgr)
        out = self.network(x)
        boxes_map, scores, seg = decode_detector(self.model, out, self.post.box)
        if self.model.box_refiner is not None:
            boxes_map, scores = second_look(self.model.box_refiner, self.post.refiner, out["features"], seg, x,
                                            boxes_map, scores, self.stride)
        h, w = frame_bgr.shape[:2]
        return RawDetections(boxes_map, scores, out["features"], self.stride, scale_xy, (w, h))

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        raw = self.detect_raw(frame_bgr)
        return Detections(raw.to_frame(), np.clip(raw.scores, 0, 1).astype(np.float32))


def checkpoint_dict(kind: str, config: dict, state_dict: dict, meta: dict) -> dict:
    """A checkpoint in the CONTRACTS.md format."""
    return {
        "format": CKPT_FORMAT,
        "model": kind,
        "config": config,
        "state_dict": state_dict,
        "classes": {"primary": list(PRIMARY), "secondary": list(SECONDARY_WITH_NONE)},
        "meta": meta,
    }


class JointPerception(Perception):
    """A "joint" checkpoint's pipeline: the detector, then tracks, actions and confidence."""

    def __init__(self, model: nn.Module, activity: ActivityNet, model_id: str, post: PostConfig = PostConfig(),
                 input_wh: tuple[int, int] = DEFAULT_INPUT_WH, threads: int = 2, optimise: bool = True,
                 int8: nn.Module | None = None, tiling: Tiling | None = None):
        super().__init__(model, "joint", model_id, post, input_wh, threads, optimise, int8, tiling)
        activity.eval()
        if optimise:
            fuse_conv_bn(activity)
        self.activity = activity
        self.runtime = ActivityRuntime(activity, post.runtime)
        self.shift = GlobalShift()

    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: Path, threads: int = 2, int8: bool = True,
                        input_wh: tuple[int, int] | None = None, tiling: Tiling | None = None) -> JointPerception:
        cfg = ckpt["config"]
        if not isinstance(cfg.get("activity"), dict):
            raise WeightsError(f"expected config['activity'] (ActivityConfig) in the joint checkpoint {path}, got none")
        kind, detector_state = detector_part(ckpt, str(path))
        detector = build_detector(kind, cfg)
        activity = ActivityNet(ActivityConfig.from_dict(cfg["activity"]))
        load_state(detector, detector_state, f"{path} (detector)")
        load_state(activity, split_state_dict(ckpt["state_dict"], ("poinet", "activity"), str(path))["activity"],
                   f"{path} (activity)")
        model_id = f"joint-w{cfg.get('width', '?')}-{file_sha256(path)[:8]}"
        return cls(detector, activity, model_id, PostConfig.from_checkpoint_config(cfg), _input_size(cfg, input_wh),
                   threads, int8=int8_network(ckpt, detector, path, int8), tiling=tiling)

    def reset(self) -> None:
        """New video: drop the tracks and their recurrent state."""
        self.runtime.reset()
        self.shift.reset()

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        raw = self.detect_raw(frame_bgr)
        boxes_in = np.asarray(raw.boxes_map, np.float32).reshape(-1, 4) * raw.stride
        shift_xy = None
        if self.activity.config.ego_motion:  # frame pixels -> network-input pixels
            shift_xy = self.shift(frame_bgr) * np.asarray(raw.scale_xy)
        act = self.runtime(raw.features, boxes_in, raw.scores, shift_xy, raw.tile, raw.tile_origin)
        xyxy = map_boxes_to_frame(act.xyxy / raw.stride, raw.stride, raw.scale_xy, raw.frame_wh)
        return Detections(xyxy, act.conf, act.track, act.primary_p, act.secondary_p)
