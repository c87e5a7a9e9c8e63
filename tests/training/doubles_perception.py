"""Test double of ``drone_agent.perception.pipeline.Perception``: an oracle that knows the labels.

It recognises each frame by the hash of its pixels (so it also checks that the evaluator passes
the frames it claims), and returns the visible ground-truth boxes with controlled noise,
misses, false positives, action probabilities and track ids.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from drone_agent.data.okutama import read_frame
from drone_agent.perception.types import Detections


@dataclass(frozen=True, slots=True)
class OracleConfig:
    jitter_px: float = 0.0          # std of Gaussian noise on each coordinate
    miss_rate: float = 0.0          # probability a visible person is not returned
    false_per_frame: int = 0        # random boxes added per frame, scored below the true ones
    action_accuracy: float = 1.0    # probability the top action is the true one
    actions: bool = True            # False: a detector without an action head
    tracks: bool = True             # False: track -1 everywhere
    relabel_every: int = 0          # > 0: predicted ids change every N frames of a video (id switches)
    seed: int = 0


def _key(frame: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(frame).tobytes()).hexdigest()


class OraclePerception:
    """Same surface as Perception: ``model_id``, ``reset()``, ``__call__(frame) -> Detections``."""

    def __init__(self, labels_by_frame: dict[str, tuple], config: OracleConfig = OracleConfig(), model_id: str = "oracle"):
        self._labels = labels_by_frame
        self.config = config
        self.model_id = model_id
        self._rng = np.random.default_rng(config.seed)
        self.resets = 0
        self._since_reset = 0
        self.calls: list[str] = []   # frame keys in call order

    @classmethod
    def from_dataset(cls, dataset, config: OracleConfig = OracleConfig(), model_id: str = "oracle") -> OraclePerception:
        labels = {}
        for video in dataset.videos:
            for f, path in enumerate(video.frame_paths):
                labels[_key(read_frame(path))] = tuple(lb for lb in video.labels.get(f, ()) if not lb.lost)
        return cls(labels, config, model_id)

    def reset(self) -> None:
        self.resets += 1
        self._since_reset = 0

    def _probs(self, true_index: int | None, k: int) -> np.ndarray:
        rng, cfg = self._rng, self.config
        top = true_index if true_index is not None and rng.random() < cfg.action_accuracy else int(rng.integers(k))
        p = rng.random(k) * 0.2
        p[top] += 1.0
        return p / p.sum()

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        key = _key(frame_bgr)
        if key not in self._labels:
            raise KeyError("oracle: a frame that is not in the data set")
        self.calls.append(key)
        cfg, rng = self.config, self._rng
        epoch = self._since_reset // cfg.relabel_every if cfg.relabel_every > 0 else 0
        self._since_reset += 1
        h, w = frame_bgr.shape[:2]
        keep = [lb for lb in self._labels[key] if rng.random() >= cfg.miss_rate]
        xyxy = [np.asarray(lb.xyxy) + rng.normal(0.0, cfg.jitter_px, 4) for lb in keep]
        conf = [0.6 + 0.4 * rng.random() for _ in keep]
        track = [lb.track_id + 1000 * epoch if cfg.tracks else -1 for lb in keep]
        pri = [self._probs(lb.primary, len(PRIMARY)) for lb in keep]
        sec = [self._probs(lb.secondary, len(SECONDARY_WITH_NONE)) for lb in keep]
        for _ in range(cfg.false_per_frame):
            x0, y0 = rng.random() * (w - 8), rng.random() * (h - 8)
            xyxy.append(np.array([x0, y0, x0 + 4 + 4 * rng.random(), y0 + 4 + 4 * rng.random()]))
            conf.append(0.5 * rng.random())
            track.append(-1)
            pri.append(self._probs(None, len(PRIMARY)))
            sec.append(self._probs(None, len(SECONDARY_WITH_NONE)))
        n = len(xyxy)
        boxes = np.asarray(xyxy, np.float32).reshape(n, 4)
        boxes[:, 2:] = np.maximum(boxes[:, 2:], boxes[:, :2])
        return Detections(
            boxes,
            np.asarray(conf, np.float32).reshape(n),
            np.asarray(track, np.int64).reshape(n),
            np.asarray(pri, np.float32).reshape(n, len(PRIMARY)) if cfg.actions else None,
            np.asarray(sec, np.float32).reshape(n, len(SECONDARY_WITH_NONE)) if cfg.actions else None,
        )


class FolderOracle:
    """Test double of ``Perception`` for a COCO folder: it recognises each image by the hash of its
    pixels and returns the boxes it was given for it (frame pixels), optionally without the first
    one and with one false positive scored above the rest. ``network_scale`` is a fixed number,
    like a pipeline that sees every image at that scale."""

    def __init__(self, boxes_by_frame: dict[str, np.ndarray], scale: float = 0.5, miss_first: bool = False,
                 false_positive: bool = False, model_id: str = "folder-oracle"):
        self._boxes = boxes_by_frame
        self.scale = scale
        self.miss_first = miss_first
        self.false_positive = false_positive
        self.model_id = model_id
        self.calls = 0
        self.resets = 0

    @classmethod
    def from_files(cls, boxes_by_path: dict, **kw) -> FolderOracle:
        return cls({_key(read_frame(p)): np.asarray(b, np.float32).reshape(-1, 4) for p, b in boxes_by_path.items()}, **kw)

    def reset(self) -> None:
        self.resets += 1

    def network_scale(self, frame_wh) -> float:
        return self.scale

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        self.calls += 1
        boxes = self._boxes[_key(frame_bgr)]
        if self.miss_first:
            boxes = boxes[1:]
        conf = np.linspace(0.9, 0.6, len(boxes)).astype(np.float32)
        if self.false_positive:  # in the bottom-right corner
            h, w = frame_bgr.shape[:2]
            boxes = np.concatenate([np.array([[w - 14, h - 34, w - 4, h - 4]], np.float32), boxes])
            conf = np.concatenate([np.array([0.95], np.float32), conf])
        return Detections(boxes.astype(np.float32), conf)
