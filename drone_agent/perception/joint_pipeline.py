"""Perception for a "joint" checkpoint (detector + ActivityNet): tracks, actions, confidence.

detector (``Perception.detect_raw``) -> candidate boxes -> tracker -> (global image shift, for
the camera's own motion) -> crops + attention ->
one batched BNLSTM step for all tracks -> heads -> confidence -> NMS -> Detections with track
ids, primary_p, secondary_p and conf = the ActivityNet confidence.

Checkpoint: ``config`` is the detector's (POINetConfig keys, "box", "input_wh") plus
"activity" (ActivityConfig), optionally "runtime" (tracker / NMS settings) and "detector" (which
network: "poinet", the default when absent, or "dense-baseline"); ``state_dict`` keys are
"poinet.*" (the detector part, whichever network it is: the name predates the choice) and
"activity.*".
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np
from torch import nn

from common.errors import WeightsError
from drone_agent.perception.activity import ActivityConfig, ActivityNet, ActivityRuntime, GlobalShift, RuntimeConfig
from drone_agent.perception.boxes import BoxConfig, map_boxes_to_frame
from drone_agent.perception.pipeline import (DEFAULT_INPUT_WH, Perception, build_detector, file_sha256, fuse_conv_bn,
                                            int8_network, load_state)
from drone_agent.perception.poinet import POINet
from drone_agent.perception.tracking import TrackerConfig
from drone_agent.perception.types import Detections


def runtime_config_from_dict(d: dict | None) -> RuntimeConfig:
    d = dict(d or {})
    try:
        tracker = TrackerConfig(**d.pop("tracker", {}))
        return RuntimeConfig(tracker=tracker, **d)
    except TypeError as exc:
        raise WeightsError(f"expected runtime config keys of RuntimeConfig, got {sorted(d)} ({exc})") from exc


def runtime_config_to_dict(cfg: RuntimeConfig) -> dict:
    return {
        "tracker": asdict(cfg.tracker),
        "nms_iou": cfg.nms_iou, "min_conf": cfg.min_conf, "max_boxes": cfg.max_boxes, "det_weight": cfg.det_weight,
    }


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


class JointPerception(Perception):
    def __init__(self, model: nn.Module, activity: ActivityNet, model_id: str, box_cfg: BoxConfig = BoxConfig(),
                 input_wh: tuple[int, int] = DEFAULT_INPUT_WH, threads: int = 2, runtime: RuntimeConfig = RuntimeConfig(),
                 optimise: bool = True, int8: nn.Module | None = None):
        super().__init__(model, "joint", model_id, box_cfg, input_wh, threads, optimise, int8)
        activity.eval()
        if optimise:
            fuse_conv_bn(activity)
        self.activity = activity
        self.runtime = ActivityRuntime(activity, runtime)
        self.shift = GlobalShift()

    @classmethod
    def from_checkpoint(cls, ckpt: dict, path: Path, threads: int = 2, int8: bool = True) -> "JointPerception":
        cfg = ckpt["config"]
        if not isinstance(cfg.get("activity"), dict):
            raise WeightsError(f"expected config['activity'] (ActivityConfig) in the joint checkpoint {path}, got none")
        kind, _ = detector_part(ckpt, str(path))
        detector = build_detector(kind, cfg)
        activity = ActivityNet(ActivityConfig.from_dict(cfg["activity"]))
        parts = split_state_dict(ckpt["state_dict"], ("poinet", "activity"), str(path))
        load_state(detector, parts["poinet"], f"{path} (detector)")
        load_state(activity, parts["activity"], f"{path} (activity)")
        model_id = f"joint-w{cfg.get('width', '?')}-{file_sha256(path)[:8]}"
        return cls(detector, activity, model_id, BoxConfig.from_dict(cfg.get("box")), tuple(cfg.get("input_wh", DEFAULT_INPUT_WH)),
                   threads, runtime_config_from_dict(cfg.get("runtime")), int8=int8_network(ckpt, detector, path, int8))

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
        act = self.runtime(raw.features, boxes_in, raw.scores, shift_xy)
        xyxy = map_boxes_to_frame(act.xyxy / raw.stride, raw.stride, raw.scale_xy, raw.frame_wh)
        return Detections(xyxy, act.conf, act.track, act.primary_p, act.secondary_p)
