"""The whole perception pipeline on onnxruntime + numpy + OpenCV: what ``perception/pipeline.py``
does with torch, stage for stage, on the graphs of an on-board model file (model_file.py).

frame -> ``prepare_input`` (resize to fit the input keeping the aspect, RGB, [0, 1], zero padding to
multiples of 32) -> detector graph (F_t, S, R) -> box generator (boxes.py, numpy) -> split proposals,
refiner graph, rescore + NMS (proposals.py) -> for a joint model: global image shift (egomotion.py)
-> tracker (tracking.py) -> activity graph (one step for every box of the frame, each track's
recurrent state fed in and taken out) -> confidence -> NMS -> Detections in frame pixels.
Tiled inference (tiling.py) as the torch pipeline: each tile through the detector, boxes merged.

The int8 detector graph, where the file has one, runs when it is the faster of the two on this CPU:
``choose_network`` times both at start-up (a few forwards each) and logs its pick once.
"""

from __future__ import annotations

import logging
import platform
import time

import cv2
import numpy as np

from common.errors import WeightsError
from drone_agent.onboard import sessions
from drone_agent.onboard.model_file import ModelFile
from drone_agent.perception.box_ops import nms
from drone_agent.perception.boxes import DECODERS_READING_R, generate_boxes, map_boxes_to_frame
from drone_agent.perception.egomotion import GlobalShift
from drone_agent.perception.frames import check_frame, network_size, pad_to, resize_to
from drone_agent.perception.postprocess import PostConfig, RuntimeConfig
from drone_agent.perception.proposals import rescore, split_proposals
from drone_agent.perception.tiling import RawDetections, Tiling, check_input_wh, merged_tiles, tile_windows
from drone_agent.perception.tracking import Tracker, TrackUpdate
from drone_agent.perception.types import Detections, FrameActions

log = logging.getLogger(__name__)

CHOOSE_FORWARDS = 2  # timed forwards of each network at start-up (after one warm-up each)


def prepare_input(frame_bgr: np.ndarray, input_wh: tuple[int, int], dtype=np.float32) -> tuple[np.ndarray, tuple[float, float]]:
    """Network input (1, 3, H, W) RGB, H, W multiples of 32, and scale_xy (as Perception.prepare):
    float32 in [0, 1], or with ``dtype`` uint8 the bytes 0-255 (an int8 graph that takes them)."""
    check_frame(frame_bgr)
    h, w = frame_bgr.shape[:2]
    (rw, rh), scale = network_size((w, h), input_wh)
    img = resize_to(frame_bgr, (rw, rh), scale)
    x = np.zeros((1, 3, pad_to(rh), pad_to(rw)), dtype)  # zero padding right and bottom
    for c, plane in enumerate(cv2.split(img)[::-1]):  # B, G, R planes -> RGB (2.5x faster than cv2.dnn.blobFromImage)
        x[0, c, :rh, :rw] = plane
    if x.dtype != np.uint8:
        x *= np.float32(1.0 / 255.0)
    return x, (rw / w, rh / h)


def input_dtype(sess):
    """The element type of a detector session's "image": uint8 (an int8 graph that takes the bytes) or float32."""
    return np.uint8 if sess.get_inputs()[0].type == "tensor(uint8)" else np.float32


def cpu_name() -> str:
    """The CPU model (from /proc/cpuinfo where there is one)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith(("model name", "hardware", "cpu model")):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> set[str]:
    """The CPU's feature flags (x86 "flags", ARM "Features" of /proc/cpuinfo); empty where unknown."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith(("flags", "features")):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


INT8_DOT_FLAGS = {"avx512_vnni", "avx_vnni", "amx_int8", "asimddp"}  # int8 dot-product instructions (x86 VNNI / AMX, ARM dotprod)


def int8_can_win(flags: set[str]) -> bool:
    """False where the CPU is known to lack int8 dot-product instructions: there the int8 network is no
    faster than the float one (measured on an AMD EPYC without VNNI: 51 against 49 ms), so it is not timed."""
    return not flags or bool(flags & INT8_DOT_FLAGS)


def _forward_ms(sess, feeds: dict) -> float:
    t0 = time.perf_counter()
    sess.run(None, feeds)
    return (time.perf_counter() - t0) * 1000.0


def choose_network(model: ModelFile, threads: int, provider: str, input_wh: tuple[int, int], int8: bool):
    """(detector session, "int8" | "float"): the int8 graph where asked for, present, and faster here:
    by the instruction set (no int8 dot products: float), else by timing both, interleaved. Logged once."""
    if not int8 or "detector_int8" not in model.graphs:
        return sessions.session(model.graphs["detector"], threads, provider), "float"
    if provider != "cpu":
        log.info("detector network: float (int8 is chosen on the CPU provider only)")
        return sessions.session(model.graphs["detector"], threads, provider), "float"
    if not int8_can_win(cpu_flags()):
        log.info("detector network: float (%s has no int8 dot-product instructions: int8 would be no faster)", cpu_name())
        return sessions.session(model.graphs["detector"], threads, provider), "float"
    float_sess = sessions.session(model.graphs["detector"], threads, provider)
    int8_sess = sessions.session(model.graphs["detector_int8"], threads, provider)
    w, h = input_wh
    float_feeds, int8_feeds = ({"image": np.zeros((1, 3, pad_to(h), pad_to(w)), input_dtype(s))} for s in (float_sess, int8_sess))
    _forward_ms(float_sess, float_feeds)  # warm-up: the first forward allocates
    _forward_ms(int8_sess, int8_feeds)
    t_float, t_int8 = [], []
    for _ in range(CHOOSE_FORWARDS):  # interleaved: a busy machine slows both alike
        t_float.append(_forward_ms(float_sess, float_feeds))
        t_int8.append(_forward_ms(int8_sess, int8_feeds))
    f, q = float(np.median(t_float)), float(np.median(t_int8))
    pick = "int8" if q < f else "float"
    log.info("detector network: %s (int8 %.0f ms, float %.0f ms at %dx%d on %s, %d threads)", pick, q, f, w, h, cpu_name(), threads)
    return (int8_sess if pick == "int8" else float_sess), pick


class OnnxPerception:
    """A model file's pipeline; ``__call__(frame_bgr) -> Detections``, ``reset()`` between videos.
    ``stages_ms`` holds the last frame's time per stage."""

    def __init__(self, model: ModelFile, threads: int = 2, int8: bool = True, input_wh: tuple[int, int] | None = None,
                 tiling: Tiling | None = None, provider: str = "cpu"):
        if tiling is not None and not isinstance(tiling, Tiling):
            raise TypeError(f"expected a Tiling or None, got {type(tiling).__name__}")
        s = model.settings
        self.model_file = model
        self.kind = s["kind"]
        self.model_id = model.model_id
        self.stride = int(s["stride"])
        self.post = PostConfig.from_dict(s["post"])
        self.input_wh = tuple(int(v) for v in s["input_wh"]) if input_wh is None else check_input_wh(input_wh)
        self.tiling = tiling
        self.threads = threads
        self.provider = provider
        self.detector, self.network = choose_network(model, threads, provider, self.input_wh, int8)
        self.int8 = True if self.network == "int8" else None  # what `evaluate` reports
        self.input_dtype = input_dtype(self.detector)  # uint8: an int8 graph that takes the frame's bytes
        if self.post.box.decoder in DECODERS_READING_R and "reg" not in {o.name for o in self.detector.get_outputs()}:
            raise WeightsError(f"expected a detector graph with the R output that the {self.post.box.decoder!r} box decoder reads "
                               f"in {model.path}, got none (export the checkpoint again with that decoder)")
        # the per-box graphs are tiny: one thread (a thread pool costs more than it gives on them)
        self.refiner = sessions.session(model.graphs["refiner"], 1, provider) if "refiner" in model.graphs else None
        ref = s.get("refiner") or {}
        self.hypotheses = int(ref.get("hypotheses", 1))
        self.refiner_score = bool(ref.get("score", False))
        self.stages_ms: dict[str, float] = {}
        self.runtime = None
        if self.kind == "joint":
            self.runtime = ActivityRuntime(sessions.session(model.graphs["activity"], 1, provider), s["activity"], self.post.runtime)
            self.shift = GlobalShift()

    def reset(self) -> None:
        if self.runtime is not None:
            self.runtime.reset()
            self.shift.reset()

    @property
    def tiled(self) -> bool:
        return self.tiling is not None and self.tiling.count > 1

    def network_scale(self, frame_wh: tuple[int, int]) -> float:
        if self.tiled:
            x0, y0, x1, y1 = tile_windows(frame_wh, self.tiling)[0]
            frame_wh = (int(x1 - x0), int(y1 - y0))
        return network_size(frame_wh, self.input_wh)[1]

    def _time(self, stage: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stages_ms[stage] = self.stages_ms.get(stage, 0.0) + (t1 - t0) * 1000.0
        return t1

    def detect_raw(self, frame_bgr: np.ndarray) -> RawDetections:
        return self._detect_tiles(frame_bgr) if self.tiled else self._detect_whole(frame_bgr)

    def _detect_whole(self, frame_bgr: np.ndarray) -> RawDetections:
        t = time.perf_counter()
        x, scale_xy = prepare_input(frame_bgr, self.input_wh, self.input_dtype)
        t = self._time("prepare", t)
        feats, seg, *reg = self.detector.run(None, {"image": x})  # R only where the box generator reads it
        t = self._time("detector", t)
        boxes_map, scores = generate_boxes(seg[0, 0], reg[0][0] if reg else None, self.post.box)
        t = self._time("boxes", t)
        if self.refiner is not None:
            boxes_map, scores = split_proposals(boxes_map, scores, self.post.refiner.split)
            if len(boxes_map):
                image = x if x.dtype == np.float32 else x * np.float32(1.0 / 255.0)
                out = self.refiner.run(None, {"features": feats, "seg_prob": seg, "image": image,
                                              "boxes": (boxes_map * self.stride).astype(np.float32)})
                refined = (out[0] / self.stride).astype(np.float32)
                iou = out[1].astype(np.float32) if self.refiner_score else None
                boxes_map, scores = rescore(self.post.refiner, self.hypotheses, refined, np.repeat(scores, self.hypotheses), iou)
            self._time("refiner", t)
        h, w = frame_bgr.shape[:2]
        return RawDetections(boxes_map, scores, feats, self.stride, scale_xy, (w, h))

    def _detect_tiles(self, frame_bgr: np.ndarray) -> RawDetections:
        check_frame(frame_bgr)
        h, w = frame_bgr.shape[:2]
        windows = tile_windows((w, h), self.tiling)
        parts = [self._detect_whole(frame_bgr[y0:y1, x0:x1]) for x0, y0, x1, y1 in windows]
        return merged_tiles(parts, windows, (w, h), self.tiling.nms_iou, np.concatenate)

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        self.stages_ms = {}
        return self.track(frame_bgr, self.detect_raw(frame_bgr))

    def track(self, frame_bgr: np.ndarray, raw: RawDetections) -> Detections:
        """The people of a frame from its detector stage's ``raw`` (``detect_raw``, or other boxes on
        its features): for a joint model the tracker, ActivityNet and the confidence NMS."""
        if self.runtime is None:
            return Detections(raw.to_frame(), np.clip(raw.scores, 0, 1).astype(np.float32))
        t = time.perf_counter()
        boxes_in = np.asarray(raw.boxes_map, np.float32).reshape(-1, 4) * raw.stride
        shift_xy = None
        if self.runtime.ego_motion:
            shift_xy = self.shift(frame_bgr) * np.asarray(raw.scale_xy)
        t = self._time("egomotion", t)
        act = self.runtime(raw.features, boxes_in, raw.scores, shift_xy, raw.tile, raw.tile_origin)
        xyxy = map_boxes_to_frame(act.xyxy / raw.stride, raw.stride, raw.scale_xy, raw.frame_wh)
        self._time("activity", t)
        return Detections(xyxy, act.conf, act.track, act.primary_p, act.secondary_p)


class ActivityRuntime:
    """Per-video state of a joint model (activity.ActivityRuntime without torch): the tracker, each
    track's recurrent state (h, c, step) and last box; the activity graph does the per-box work."""

    def __init__(self, sess, activity: dict, config: RuntimeConfig):
        self.sess = sess
        self.config = config
        self.hidden = int(activity["hidden"])
        self.ego_motion = bool(activity["ego_motion"])
        self.n_cls = (int(activity["n_primary"]), int(activity["n_secondary"]))
        self.tracker = Tracker(config.tracker)
        self.states: dict[int, tuple[np.ndarray, np.ndarray, int]] = {}
        self.last_xyxy: dict[int, np.ndarray] = {}

    def reset(self) -> None:
        self.tracker.reset()
        self.states.clear()
        self.last_xyxy.clear()

    def __call__(self, features: np.ndarray, xyxy: np.ndarray, det_scores: np.ndarray, shift_xy=None, tile=None, tile_origin=None):
        boxes = np.asarray(xyxy, dtype=np.float32).reshape(-1, 4)
        scores = np.asarray(det_scores, dtype=np.float32).reshape(-1)
        tile = np.zeros(len(boxes), np.int64) if tile is None else np.asarray(tile, np.int64).reshape(-1)
        origin = np.zeros((len(features), 2), np.float32) if tile_origin is None else np.asarray(tile_origin, np.float32).reshape(-1, 2)
        if len(boxes) > self.config.max_boxes:
            top = np.argsort(-scores, kind="stable")[: self.config.max_boxes]
            boxes, scores, tile = boxes[top], scores[top], tile[top]
        upd = self.tracker.update(boxes, shift_xy)
        for k in upd.died:
            self.states.pop(k, None)
            self.last_xyxy.pop(k, None)
        if upd.dropped.any():
            own = ~upd.dropped
            boxes, scores, tile = boxes[own], scores[own], tile[own]
            upd = TrackUpdate(upd.track[own], upd.key[own], upd.died, upd.dropped[own])
        if self.ego_motion and shift_xy is not None:
            move = np.tile(np.asarray(shift_xy, np.float64).reshape(2), 2)
            self.last_xyxy = {k: b + move for k, b in self.last_xyxy.items()}
        if len(boxes) == 0:
            return FrameActions(boxes, np.zeros((0,), np.float32), np.zeros(0, np.int64),
                                np.zeros((0, self.n_cls[0]), np.float32), np.zeros((0, self.n_cls[1]), np.float32))
        keys = upd.key.tolist()
        prev = np.stack([self.last_xyxy.get(k, b) for k, b in zip(keys, boxes.astype(np.float64))])
        self.last_xyxy.update(zip(keys, boxes.astype(np.float64)))
        zero = np.zeros(self.hidden, np.float32)
        rows = [self.states.get(k, (zero, zero, 0)) for k in keys]
        shift = np.tile(origin[tile], 2)
        h_out, c_out, primary, secondary, conf = self.sess.run(None, {
            "features": features, "boxes": (boxes - shift).astype(np.float32), "tile": tile,
            "prev": (prev - shift).astype(np.float32), "h": np.stack([r[0] for r in rows]),
            "c": np.stack([r[1] for r in rows]), "step": np.array([r[2] for r in rows], np.int64)})
        for k, hk, ck, r in zip(keys, h_out, c_out, rows):
            self.states[k] = (hk, ck, r[2] + 1)
        w = self.config.det_weight
        if w:
            conf = conf ** (1.0 - w) * np.clip(scores, 0.0, 1.0) ** w
        keep = nms(boxes, conf, self.config.nms_iou, self.config.min_conf)
        return FrameActions(boxes[keep], conf[keep].astype(np.float32), upd.track[keep],
                            primary[keep].astype(np.float32), secondary[keep].astype(np.float32))
