"""ActivityNet (DESIGN §4): per-person actions over time and a "real person" confidence.

For every box: crop F_t to M x M around the expanded square box, concatenate the attention
channel, encode with two small convolutions (optionally narrowed by a Linear bottleneck,
``ActivityConfig.embed_dims``), add the box's motion since the previous frame
(optional, see ``ActivityConfig.motion``; with ``ego_motion`` the camera's own motion, the
global image shift between the two frames by phase correlation, is taken out of it: in image
space the drone's drift is as fast as a walking person), step the track's BNLSTM, and read three heads:
primary action (5 classes), secondary action (7 + none) and a confidence logit.

``ActivityRuntime`` is the inference side for one video: tracker -> crops -> one batched BNLSTM
step for all live tracks -> heads -> confidence NMS.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from torch import Tensor, nn

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.errors import ConfigError
from drone_agent.perception.attention import attention_map
from drone_agent.perception.bnlstm import BNLSTMCell, TrackStates
from drone_agent.perception.box_ops import nms
from drone_agent.perception.crops import crop_features, expand_square
from drone_agent.perception.egomotion import GlobalShift  # noqa: F401 - its home before egomotion.py
from drone_agent.perception.postprocess import RuntimeConfig
from drone_agent.perception.settings import retired_settings
from drone_agent.perception.tracking import Tracker, TrackUpdate
from drone_agent.perception.types import FrameActions

MOTION_DIMS = 4  # dx / s, dy / s, log(w / h), log(s / s_prev) with s = max(w, h) of the previous box
# Per-frame displacements are ~0.1 s; scaled to order 1 like the other inputs (Adam's steps are
# per weight, so an input's scale sets how fast its weights move).
MOTION_SCALE = (10.0, 10.0, 1.0, 10.0)


@dataclass(frozen=True, slots=True)
class ActivityConfig:
    feat_channels: int                              # channels of F_t (POINetConfig.feat_channels)
    stride: int = 4                                 # input pixels per cell of F_t
    crop_size: int = 8                              # M
    alpha_e: float = 1.5                            # expansion of the square crop box (>= 1)
    attention: bool = True                          # False: the ablation without the attention map
    sigma_scale: tuple[float, float] = (0.5, 0.5)  # attention Gaussian sigma / (box w, box h)
    enc_channels: int = 32
    hidden: int = 64
    max_steps: int = 8                              # per-step BN statistics (clamped past it)
    motion: bool = True                             # feed the box displacement to the BNLSTM
    dropout: float = 0.0                            # training: dropout on the encoded crop (against memorising appearance)
    embed_dims: int = 0                             # > 0: the encoded crop goes through Linear + ReLU to this many dims
    ego_motion: bool = True                         # ... minus the global image shift (camera motion)
    n_primary: int = len(PRIMARY)
    n_secondary: int = len(SECONDARY_WITH_NONE)

    def __post_init__(self) -> None:
        if self.feat_channels < 1 or self.crop_size < 2 or self.crop_size % 2:
            raise ConfigError(f"expected feat_channels >= 1 and an even crop_size >= 2, got {self.feat_channels}, {self.crop_size}")
        if self.alpha_e < 1.0:
            raise ConfigError(f"expected alpha_e >= 1, got {self.alpha_e}")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"expected dropout in [0, 1), got {self.dropout}")
        if self.embed_dims < 0:
            raise ConfigError(f"expected embed_dims >= 0, got {self.embed_dims}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> ActivityConfig:
        d = retired_settings(d, {"context": False}, {f.name for f in fields(cls)}, "ActivityNet", strict=True)
        if "sigma_scale" in d:
            d["sigma_scale"] = tuple(float(v) for v in d["sigma_scale"])
        d.setdefault("ego_motion", False)  # checkpoints from before the option did not compensate
        return cls(**d)


def motion_features(xyxy: Tensor, prev_xyxy: Tensor) -> Tensor:
    """(N, MOTION_DIMS) box motion relative to the previous box's size (zeros for a new track),
    times MOTION_SCALE."""
    s_prev = torch.maximum(prev_xyxy[:, 2] - prev_xyxy[:, 0], prev_xyxy[:, 3] - prev_xyxy[:, 1]).clamp(min=1.0)
    w = (xyxy[:, 2] - xyxy[:, 0]).clamp(min=1.0)
    h = (xyxy[:, 3] - xyxy[:, 1]).clamp(min=1.0)
    dx = ((xyxy[:, 0] + xyxy[:, 2]) - (prev_xyxy[:, 0] + prev_xyxy[:, 2])) * 0.5 / s_prev
    dy = ((xyxy[:, 1] + xyxy[:, 3]) - (prev_xyxy[:, 1] + prev_xyxy[:, 3])) * 0.5 / s_prev
    feats = torch.stack([dx, dy, torch.log(w / h), torch.log(torch.maximum(w, h) / s_prev)], dim=1)
    return feats * feats.new_tensor(MOTION_SCALE)


def _conv_bn(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class ActivityNet(nn.Module):
    def __init__(self, config: ActivityConfig):
        super().__init__()
        self.config = config
        c_in = config.feat_channels + (1 if config.attention else 0)
        e = config.enc_channels
        enc_dims = e * (config.crop_size // 2) ** 2
        layers = [_conv_bn(c_in, e, 1), _conv_bn(e, e, 2), nn.Flatten(), nn.Dropout(config.dropout)]
        if config.embed_dims:
            layers += [nn.Linear(enc_dims, config.embed_dims), nn.ReLU(inplace=True)]
            enc_dims = config.embed_dims
        self.encoder = nn.Sequential(*layers)
        self.enc_dims = enc_dims
        self.lstm = BNLSTMCell(enc_dims + (MOTION_DIMS if config.motion else 0), config.hidden, config.max_steps)
        self.primary_head = nn.Linear(config.hidden, config.n_primary)
        self.secondary_head = nn.Linear(config.hidden, config.n_secondary)
        self.conf_head = nn.Linear(config.hidden, 1)

    def encode(self, features: Tensor, xyxy: Tensor, batch_idx: Tensor, prev_xyxy: Tensor | None = None) -> Tensor:
        """Per-box inputs (N, D) of the BNLSTM from F_t (B, C, h, w) and boxes in input pixels."""
        return self.encode_crops(self.crop(features, xyxy, batch_idx), xyxy, prev_xyxy)

    def crop(self, features: Tensor, xyxy: Tensor, batch_idx: Tensor) -> Tensor:
        """(N, C [+ 1 attention], M, M): the crops of F_t around the expanded square boxes."""
        cfg = self.config
        square = expand_square(xyxy, cfg.alpha_e)
        x = crop_features(features, square, batch_idx, cfg.stride, cfg.crop_size)
        if cfg.attention:
            x = torch.cat([x, attention_map(xyxy.to(x.dtype), square.to(x.dtype), cfg.crop_size, cfg.sigma_scale)], dim=1)
        return x

    def encode_crops(self, x: Tensor, xyxy: Tensor, prev_xyxy: Tensor | None = None) -> Tensor:
        """BNLSTM inputs (N, D) from ``crop``'s output and the boxes (previous box: no motion if None)."""
        z = self.encoder(x) if len(x) else x.new_zeros((0, self.enc_dims))
        if not self.config.motion:
            return z
        prev = xyxy if prev_xyxy is None else prev_xyxy
        return torch.cat([z, motion_features(xyxy.to(z.dtype), prev.to(z.dtype))], dim=1)

    def step(self, z: Tensor, h: Tensor, c: Tensor, step: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """One BNLSTM step for N tracks -> (h', c', {"primary", "secondary", "conf"} logits)."""
        h, c = self.lstm(z, h, c, step)
        out = {"primary": self.primary_head(h), "secondary": self.secondary_head(h), "conf": self.conf_head(h)[:, 0]}
        return h, c, out


class ActivityRuntime:
    """Per-video inference state: one tracker and one recurrent state per track."""

    def __init__(self, net: ActivityNet, config: RuntimeConfig = RuntimeConfig()):
        self.net = net.eval()
        self.config = config
        self.tracker = Tracker(config.tracker)
        self.states = TrackStates(net.config.hidden)
        self.last_xyxy: dict[int, np.ndarray] = {}  # track key -> last box, moved with the camera

    def reset(self) -> None:
        self.tracker.reset()
        self.states.clear()
        self.last_xyxy.clear()

    def __call__(self, features: Tensor, xyxy: np.ndarray, det_scores: np.ndarray, shift_xy: np.ndarray | None = None,
                 tile: np.ndarray | None = None, tile_origin: np.ndarray | None = None) -> FrameActions:
        """features (1, C, h, w) of this frame; candidate boxes (N, 4) in input pixels with scores (N,);
        shift_xy: the global image shift since the previous frame (input pixels), taken out of the
        box motion when the model was trained with ``ego_motion``.

        A tiled frame (perception/tiling.py) has one feature map per tile, features (T, C, h, w):
        ``tile`` (N,) says which one each box is cropped from and ``tile_origin`` (T, 2) where that
        tile starts in the pixels of the boxes (which are the whole frame's, for the tracker).

        Runs on one torch thread: its ops are tiny, and splitting them over a thread pool made
        them 20-40x slower on a busy 2-core CPU (measured: 64 boxes 272 ms on 2 threads, 7.6 ms on 1).
        """
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                return self._step(features, xyxy, det_scores, shift_xy, tile, tile_origin)
        finally:
            torch.set_num_threads(threads)

    def _step(self, features: Tensor, xyxy: np.ndarray, det_scores: np.ndarray, shift_xy: np.ndarray | None,
              tile: np.ndarray | None, tile_origin: np.ndarray | None) -> FrameActions:
        boxes = np.asarray(xyxy, dtype=np.float32).reshape(-1, 4)
        scores = np.asarray(det_scores, dtype=np.float32).reshape(-1)
        if len(boxes) != len(scores):
            raise ConfigError(f"expected one score per box, got {len(scores)} for {len(boxes)}")
        tile = np.zeros(len(boxes), np.int64) if tile is None else np.asarray(tile, np.int64).reshape(-1)
        origin = np.zeros((len(features), 2), np.float32) if tile_origin is None else \
            np.asarray(tile_origin, np.float32).reshape(-1, 2)
        if len(tile) != len(boxes) or len(origin) != len(features) or (len(tile) and not 0 <= tile.min() <= tile.max() < len(features)):
            raise ConfigError(f"expected a tile in [0, {len(features)}) per box and an origin per tile, "
                              f"got {len(tile)} tiles for {len(boxes)} boxes and {len(origin)} origins")
        if len(boxes) > self.config.max_boxes:
            top = np.argsort(-scores, kind="stable")[: self.config.max_boxes]
            boxes, scores, tile = boxes[top], scores[top], tile[top]
        upd = self.tracker.update(boxes, shift_xy)
        self.states.drop(upd.died)
        for k in upd.died:
            self.last_xyxy.pop(k, None)
        if upd.dropped.any():  # second boxes on tracked people: not reported
            own = ~upd.dropped
            boxes, scores, tile = boxes[own], scores[own], tile[own]
            upd = TrackUpdate(upd.track[own], upd.key[own], upd.died, upd.dropped[own])
        if self.net.config.ego_motion and shift_xy is not None:
            move = np.tile(np.asarray(shift_xy, np.float64).reshape(2), 2)
            self.last_xyxy = {k: b + move for k, b in self.last_xyxy.items()}
        n_cls = (self.net.config.n_primary, self.net.config.n_secondary)
        if len(boxes) == 0:
            z = np.zeros((0,), np.float32)
            return FrameActions(boxes, z, np.zeros(0, np.int64), np.zeros((0, n_cls[0]), np.float32), np.zeros((0, n_cls[1]), np.float32))
        keys = upd.key.tolist()
        prev = np.stack([self.last_xyxy.get(k, b) for k, b in zip(keys, boxes.astype(np.float64))])
        self.last_xyxy.update(zip(keys, boxes.astype(np.float64)))
        # each box is cropped from its tile's features, in that tile's pixels (the motion, from the
        # box and the previous one in the same pixels, does not depend on where they start)
        shift = np.tile(origin[tile], 2)
        box_t = torch.from_numpy(boxes - shift)
        zin = self.net.encode(features, box_t, torch.from_numpy(tile), torch.from_numpy((prev - shift).astype(np.float32)))
        h, c, step = self.states.gather(keys, zin)
        h, c, out = self.net.step(zin, h, c, step)
        self.states.scatter(keys, h, c, step)
        conf = torch.sigmoid(out["conf"]).numpy()
        w = self.config.det_weight
        if w:
            conf = conf ** (1.0 - w) * np.clip(scores, 0.0, 1.0) ** w
        keep = nms(boxes, conf, self.config.nms_iou, self.config.min_conf)
        return FrameActions(
            xyxy=boxes[keep],
            conf=conf[keep].astype(np.float32),
            track=upd.track[keep],
            primary_p=torch.softmax(out["primary"], 1).numpy()[keep].astype(np.float32),
            secondary_p=torch.softmax(out["secondary"], 1).numpy()[keep].astype(np.float32),
        )
