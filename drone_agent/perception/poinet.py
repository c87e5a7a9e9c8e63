"""POINet: backbone features brought to one stride and concatenated into F_t, two small heads.

``forward(x)`` returns ``{"features": F_t, "seg_logits": S logits, "reg": R}`` (CONTRACTS.md):
each backbone stage (strides 4, 8, 16, 32, or up to ``max_stride``) goes through a 1x1 conv + BN +
ReLU to ``lateral_channels`` channels, is resized to ``stride`` (bilinear up / average-pool down)
and the maps are concatenated: F_t has ``feat_channels = stages x lateral_channels`` channels.
The backbone is ``backbone``: MobileNetV2 with a width multiplier (backbone.py) or EfficientNet-Lite0
(efficientnet.py, fixed width: ``width`` must be 1.0); each brings its input normalisation, applied
inside the model, so callers pass RGB in [0, 1] whichever it is. The heads
are depthwise-separable: 3x3 depthwise + 1x1 to ``head_channels`` + ReLU + 1x1 to the output
(S: 1 channel of logits; R: 2 channels through a sigmoid, so r0, r1 lie in [0, 1]).
``box_refiner = True`` adds ``BoxRefiner`` (refine.py), which corrects each decoded box from
crops of F_t, S and the input image; ``Perception`` runs it after the box generator, with the
checkpoint's post-processing settings (postprocess.RefinerPost).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import torch
import torch.fx
import torch.nn.functional as F
from torch import Tensor, nn

from common.errors import WeightsError
from drone_agent.perception import efficientnet
from drone_agent.perception.backbone import NAME as MOBILENETV2
from drone_agent.perception.backbone import STRIDES, MobileNetV2Backbone
from drone_agent.perception.efficientnet import EfficientNetLite0Backbone
from drone_agent.perception.refine import BoxRefiner
from drone_agent.perception.settings import retired_settings

SEG_PRIOR = 0.01  # initial foreground probability of the S head (focal-loss style bias)
BACKBONES = (MOBILENETV2, efficientnet.NAME)  # values of POINetConfig.backbone
# settings of removed modes and the value that meant "off" (perception/settings.py); the refiner's
# post-processing keys (refiner_split, refiner_nms_iou, ...) are read by postprocess.PostConfig
RETIRED = {"neck": "concat", "refiner_passes": 1}


def checked_input(x: Tensor) -> Tensor:
    """x, after checking it is (B, 3, H, W) with H, W multiples of 32. A leaf for FX tracing
    (``torch.fx.wrap``): the int8 network (quantize.py) keeps the check."""
    if x.dim() != 4 or x.shape[1] != 3 or x.shape[2] % 32 or x.shape[3] % 32:
        raise ValueError(f"expected input (B, 3, H, W) with H, W multiples of 32, got {tuple(x.shape)}")
    return x


torch.fx.wrap("checked_input")


@dataclass(frozen=True, slots=True)
class POINetConfig:
    width: float = 0.5  # MobileNetV2 width multiplier (EfficientNet-Lite0 has a fixed width: 1.0)
    stride: int = 4  # output stride of F_t, S and R
    lateral_channels: int = 16  # channels each backbone stage contributes to F_t
    head_channels: int = 32  # hidden channels of the S and R heads
    box_refiner: bool = False  # a second look at each decoded box (perception/refine.py; not in the paper)
    refiner_score: bool = False  # the refiner also predicts each box's IoU, which then ranks the boxes
    refiner_hidden: int = 128  # width of the refiner's MLPs
    refiner_image_crop: int = 16  # side of the refiner's image crops (8, 16, 32 or 64)
    refiner_hypotheses: int = 1  # boxes the refiner predicts from each box (2: a pair of touching people)
    backbone: str = MOBILENETV2  # one of BACKBONES; a checkpoint without the key is a MobileNetV2 one
    max_stride: int = 32  # the backbone's last stage: 16 leaves out its stride-32 blocks

    @property
    def strides(self) -> tuple[int, ...]:  # the backbone stages F_t is made of
        return tuple(s for s in STRIDES if s <= self.max_stride)

    @property
    def feat_channels(self) -> int:  # channels of F_t
        return len(self.strides) * self.lateral_channels

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> POINetConfig:
        """From a checkpoint's config; keys of other parts (post-processing, ActivityNet) are ignored.
        WeightsError for settings this version cannot build."""
        try:
            return cls(**retired_settings(d, RETIRED, {f.name for f in fields(cls)}, "detector"))
        except ValueError as exc:
            raise WeightsError(f"expected detector settings this version builds, got: {exc}") from None

    def __post_init__(self) -> None:
        if self.stride not in STRIDES:
            raise ValueError(f"expected stride in {STRIDES}, got {self.stride}")
        if self.backbone not in BACKBONES:
            raise ValueError(f"expected backbone in {BACKBONES}, got {self.backbone!r}")
        if self.max_stride not in STRIDES or self.max_stride < self.stride:
            raise ValueError(f"expected max_stride in {STRIDES} and >= stride {self.stride}, got {self.max_stride}")
        if self.backbone == efficientnet.NAME and self.width != 1.0:
            raise ValueError(f"expected width 1.0 for {efficientnet.NAME} (its width is fixed), got {self.width}")


def make_backbone(config: POINetConfig) -> nn.Module:
    """The feature extractor ``config`` names; it has ``channels`` ({stride: channels}),
    ``INPUT_MEAN`` / ``INPUT_STD`` (its RGB normalisation) and ``load_imagenet(state)``."""
    if config.backbone == efficientnet.NAME:
        return EfficientNetLite0Backbone(config.max_stride)
    return MobileNetV2Backbone(config.width, config.max_stride)


def conv_bn_relu(c_in: int, c_out: int, kernel: int = 1, groups: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, 1, kernel // 2, groups=groups, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class Head(nn.Sequential):
    """3x3 depthwise + 1x1 pointwise (BN, ReLU) then a 1x1 conv with bias to ``c_out``."""

    def __init__(self, c_in: int, hidden: int, c_out: int, bias_init: float = 0.0):
        super().__init__(
            conv_bn_relu(c_in, c_in, kernel=3, groups=c_in),
            conv_bn_relu(c_in, hidden),
            nn.Conv2d(hidden, c_out, 1),
        )
        nn.init.normal_(self[-1].weight, std=0.01)
        nn.init.constant_(self[-1].bias, bias_init)


class MultiScaleNeck(nn.Module):
    """Backbone stages -> 1x1 lateral convs -> one stride -> concatenation (F_t)."""

    def __init__(self, in_channels: dict[int, int], lateral: int, stride: int):
        super().__init__()
        self.stride = stride
        self.laterals = nn.ModuleDict({str(s): conv_bn_relu(c, lateral) for s, c in sorted(in_channels.items())})

    def forward(self, feats: dict[int, Tensor]) -> Tensor:
        target = feats[self.stride].shape[-2:]
        maps = []
        for key, lateral in self.laterals.items():
            s = int(key)
            m = lateral(feats[s])
            if s > self.stride:
                m = F.interpolate(m, size=target, mode="bilinear", align_corners=False)
            elif s < self.stride:
                m = F.avg_pool2d(m, self.stride // s)
            maps.append(m)
        return torch.cat(maps, dim=1)


class Trunk(nn.Module):
    """What both detectors share: the backbone and neck (-> F_t), input normalisation, and the
    optional box refiner (used after the box generator by Perception, not in forward: it needs
    the boxes). Subclasses add their heads and ``forward``."""

    def __init__(self, config: POINetConfig):
        super().__init__()
        self.config = config
        self.backbone = make_backbone(config)
        self.neck = MultiScaleNeck(self.backbone.channels, config.lateral_channels, config.stride)
        self.box_refiner = (BoxRefiner(config.feat_channels, config.refiner_hidden, config.refiner_score,
                                       config.refiner_image_crop, config.refiner_hypotheses)
                            if config.box_refiner else None)
        # the backbone's input normalisation, applied here so callers pass RGB in [0, 1]
        self.register_buffer("mean", torch.tensor(self.backbone.INPUT_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(self.backbone.INPUT_STD).view(1, 3, 1, 1), persistent=False)

    def features(self, x: Tensor) -> Tensor:
        """F_t of x (B, 3, H, W) RGB in [0, 1], H and W multiples of 32."""
        x = checked_input(x)
        return self.neck(self.backbone((x - self.mean) / self.std))


class POINet(Trunk):
    KIND = "poinet"  # checkpoint model name; also picks the decoder (pipeline.decode_detector)
    OUTPUTS = ("features", "seg_logits", "reg")  # forward()'s keys, in ONNX output order
    PERSON_LOGITS = "seg_logits"  # the person map the box refiner crops (S)

    def __init__(self, config: POINetConfig = POINetConfig()):
        super().__init__(config)
        c = config.feat_channels
        self.seg_head = Head(c, config.head_channels, 1, bias_init=-math.log((1 - SEG_PRIOR) / SEG_PRIOR))
        self.reg_head = Head(c, config.head_channels, 2)

    def forward(self, x: Tensor) -> dict[str, Tensor]:
        f_t = self.features(x)
        return {
            "features": f_t,
            "seg_logits": self.seg_head(f_t),
            "reg": torch.sigmoid(self.reg_head(f_t)),
        }
