"""Training clips for the joint model: T consecutive frames of one video with their people.

A clip is cut from a video at a start frame; every frame of it is resized to fit ``input_wh``
(the detector's input, as ``Perception.prepare`` does) and cropped to one window of ``window_wh`` pixels (the same
window for the whole clip, placed around a person of the middle frame, random in training,
central otherwise). Boxes are shifted into the window; a box keeps at least ``min_visible`` of
its area inside the window or is dropped. Augmentation (training): one horizontal flip and one
brightness / contrast change per clip.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from common.errors import ConfigError, DataSetError
from drone_agent.data.okutama import read_frame
from drone_agent.perception.pipeline import network_size, resize_to


@dataclass(frozen=True, slots=True)
class ClipConfig:
    length: int = 6                 # T frames per clip
    step: int = 3                   # frames between the starts of two clips of a video
    window_wh: tuple[int, int] = (384, 288)  # training window, multiples of 32
    input_wh: tuple[int, int] = (960, 544)   # frames are first resized to fit this, keeping aspect (as Perception does)
    min_visible: float = 0.5        # fraction of a box's area inside the window to keep it
    augment: bool = True

    def __post_init__(self) -> None:
        if self.length < 1 or self.step < 1:
            raise ConfigError(f"expected length >= 1 and step >= 1, got {self.length}, {self.step}")
        if any(v <= 0 or v % 32 for v in self.window_wh):
            raise ConfigError(f"expected a window of positive multiples of 32, got {self.window_wh}")
        if min(self.input_wh) <= 0:
            raise ConfigError(f"expected a positive input size, got {self.input_wh}")


@dataclass(frozen=True, slots=True)
class ClipRef:
    video: int               # index in DataSet.videos
    frames: tuple[int, ...]  # consecutive frame numbers


@dataclass(frozen=True)
class FrameTruth:
    """Visible people of one clip frame, boxes in window pixels."""

    xyxy: np.ndarray       # (n, 4) float32
    track: np.ndarray      # (n,) int64
    primary: np.ndarray    # (n,) int64, -1 where no primary action is given
    secondary: np.ndarray  # (n,) int64, index in SECONDARY_WITH_NONE

    @classmethod
    def empty(cls) -> FrameTruth:
        return cls(np.zeros((0, 4), np.float32), *(np.zeros(0, np.int64) for _ in range(3)))


@dataclass(frozen=True)
class Clip:
    images: Tensor                    # (T, 3, H, W) float RGB in [0, 1]
    truth: tuple[FrameTruth, ...]     # T frames


def _visible(labels) -> list:
    return [lb for lb in labels if not lb.lost]


def index_clips(dataset, config: ClipConfig) -> list[ClipRef]:
    """Every window of ``length`` consecutive frames (starts ``step`` apart) whose middle frame
    shows at least one person."""
    refs = []
    for v, video in enumerate(dataset.videos):
        n = len(video.frame_paths)
        for start in range(0, n - config.length + 1, config.step):
            frames = tuple(range(start, start + config.length))
            if _visible(video.labels.get(frames[len(frames) // 2], ())):
                refs.append(ClipRef(v, frames))
    return refs


def _truth(labels, scale: float, offset_xy: np.ndarray, window_wh: tuple[int, int], min_visible: float, flip: bool) -> FrameTruth:
    rows = _visible(labels)
    if not rows:
        return FrameTruth.empty()
    xyxy = np.array([lb.xyxy for lb in rows], np.float64) * scale
    xyxy -= np.concatenate([offset_xy, offset_xy])
    area = np.clip(xyxy[:, 2] - xyxy[:, 0], 0, None) * np.clip(xyxy[:, 3] - xyxy[:, 1], 0, None)
    w, h = window_wh
    clipped = np.stack([np.clip(xyxy[:, 0], 0, w), np.clip(xyxy[:, 1], 0, h), np.clip(xyxy[:, 2], 0, w), np.clip(xyxy[:, 3], 0, h)], 1)
    inside = np.clip(clipped[:, 2] - clipped[:, 0], 0, None) * np.clip(clipped[:, 3] - clipped[:, 1], 0, None)
    keep = (area > 0) & (inside >= min_visible * np.maximum(area, 1e-9))
    clipped = clipped[keep]
    if flip:
        clipped = np.stack([w - clipped[:, 2], clipped[:, 1], w - clipped[:, 0], clipped[:, 3]], 1)
    pick = lambda f: np.array([f(lb) for lb, k in zip(rows, keep) if k], np.int64).reshape(-1)  # noqa: E731
    return FrameTruth(
        clipped.astype(np.float32).reshape(-1, 4),
        pick(lambda lb: lb.track_id),
        pick(lambda lb: -1 if lb.primary is None else lb.primary),
        pick(lambda lb: lb.secondary),
    )


def _window_origin(labels, scale: float, image_wh: tuple[int, int], window_wh: tuple[int, int],
                   rng: np.random.Generator | None) -> np.ndarray:
    """Top-left corner (x, y) of the window: around a person of ``labels`` (random one and
    random placement with rng, else the first person, centred), inside the image where it fits."""
    (iw, ih), (w, h) = image_wh, window_wh
    rows = _visible(labels)
    if rows:
        lb = rows[int(rng.integers(len(rows)))] if rng is not None else rows[0]
        x0, y0, x1, y1 = (np.array(lb.xyxy) * scale).tolist()
        if rng is not None:
            ox = rng.uniform(x1 - w, x0) if x1 - x0 < w else x0
            oy = rng.uniform(y1 - h, y0) if y1 - y0 < h else y0
        else:
            ox, oy = (x0 + x1 - w) / 2, (y0 + y1 - h) / 2
    else:
        ox, oy = (iw - w) / 2, (ih - h) / 2
    ox = min(max(ox, 0.0), max(iw - w, 0))
    oy = min(max(oy, 0.0), max(ih - h, 0))
    return np.array([round(ox), round(oy)], np.float64)


class ClipDataset(torch.utils.data.Dataset):
    """Clips of a DataSet as tensors. With ``config.augment`` each item draws its window and
    augmentation from ``seed``, the item index and ``epoch`` (set it with ``set_epoch``)."""

    def __init__(self, dataset, config: ClipConfig, refs: list[ClipRef] | None = None, seed: int = 0):
        self.dataset, self.config, self.seed, self.epoch = dataset, config, seed, 0
        self.refs = index_clips(dataset, config) if refs is None else list(refs)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> Clip:
        cfg = self.config
        ref = self.refs[i]
        video = self.dataset.videos[ref.video]
        rng = np.random.default_rng([self.seed, self.epoch, i]) if cfg.augment else None
        image_wh, s = network_size(video.frame_wh, cfg.input_wh)
        mid = video.labels.get(ref.frames[len(ref.frames) // 2], ())
        origin = _window_origin(mid, s, image_wh, cfg.window_wh, rng)
        flip = bool(rng is not None and rng.random() < 0.5)
        gain, bias = (rng.uniform(0.75, 1.25), rng.uniform(-0.08, 0.08)) if rng is not None else (1.0, 0.0)
        w, h = cfg.window_wh
        images = np.zeros((len(ref.frames), h, w, 3), np.float32)
        truth = []
        for k, f in enumerate(ref.frames):
            if f >= len(video.frame_paths):
                raise DataSetError(f"expected frame {f} in video {video.name}, got {len(video.frame_paths)} frames")
            img = read_frame(video.frame_paths[f])
            img = resize_to(img, image_wh, s)
            ox, oy = int(origin[0]), int(origin[1])
            part = img[oy : oy + h, ox : ox + w, ::-1]  # BGR -> RGB
            images[k, : part.shape[0], : part.shape[1]] = part.astype(np.float32) / 255.0
            truth.append(_truth(video.labels.get(f, ()), s, origin, cfg.window_wh, cfg.min_visible, flip))
        if flip:
            images = images[:, :, ::-1]
        images = np.clip(images * gain + bias, 0.0, 1.0) if rng is not None else images
        return Clip(torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2))), tuple(truth))


def collate_clips(clips: list[Clip]) -> tuple[Tensor, list[tuple[FrameTruth, ...]]]:
    """(images (B, T, 3, H, W), truth per clip)."""
    return torch.stack([c.images for c in clips]), [c.truth for c in clips]
