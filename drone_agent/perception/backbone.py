"""MobileNetV2 feature extractor with a width multiplier, laid out like torchvision's.

Module and parameter names match ``torchvision.models.mobilenet_v2`` (``features.0.0.weight``,
``features.1.conv.0.0.weight``, ...) so an ImageNet state dict saved from torchvision loads from a
local file (:func:`load_imagenet_state_dict`). torchvision itself is not used. The final 1x1
conv (``features.18``) and the classifier are not part of this extractor: their keys in a
torchvision state dict are dropped on load, every other key must match exactly.

``forward`` returns the features at strides 4, 8, 16 and 32.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from common.errors import WeightsError

# torchvision's inverted-residual settings: expand ratio t, channels c, repeats n, first stride s.
INVERTED_RESIDUAL_SETTING: tuple[tuple[int, int, int, int], ...] = (
    (1, 16, 1, 1),
    (6, 24, 2, 2),
    (6, 32, 3, 2),
    (6, 64, 4, 2),
    (6, 96, 3, 1),
    (6, 160, 3, 2),
    (6, 320, 1, 1),
)
# Index (in ``features``) of the last block at each output stride.
STAGE_ENDS: dict[int, int] = {4: 3, 8: 6, 16: 13, 32: 17}
STRIDES: tuple[int, ...] = (4, 8, 16, 32)
# Keys of a torchvision mobilenet_v2 state dict that this extractor does not have.
DROPPED_PREFIXES: tuple[str, ...] = ("features.18.", "classifier.")


def make_divisible(v: float, divisor: int = 8) -> int:
    """torchvision's channel rounding (``_make_divisible``)."""
    new_v = max(divisor, int(v + divisor / 2) // divisor * divisor)
    if new_v < 0.9 * v:
        new_v += divisor
    return new_v


class ConvBNReLU(nn.Sequential):
    """Conv2d + BatchNorm2d + ReLU6 (torchvision's Conv2dNormActivation: children 0, 1, 2)."""

    def __init__(self, c_in: int, c_out: int, kernel: int = 3, stride: int = 1, groups: int = 1):
        super().__init__(
            nn.Conv2d(c_in, c_out, kernel, stride, (kernel - 1) // 2, groups=groups, bias=False),
            nn.BatchNorm2d(c_out),
            nn.ReLU6(inplace=True),
        )


class InvertedResidual(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int, expand_ratio: int):
        super().__init__()
        hidden = int(round(c_in * expand_ratio))
        self.use_res_connect = stride == 1 and c_in == c_out
        layers: list[nn.Module] = []
        if expand_ratio != 1:
            layers.append(ConvBNReLU(c_in, hidden, kernel=1))
        layers += [
            ConvBNReLU(hidden, hidden, stride=stride, groups=hidden),
            nn.Conv2d(hidden, c_out, 1, 1, 0, bias=False),
            nn.BatchNorm2d(c_out),
        ]
        self.conv = nn.Sequential(*layers)
        self.out_channels = c_out

    def forward(self, x: Tensor) -> Tensor:
        if self.use_res_connect:
            return x + self.conv(x)
        return self.conv(x)


class MobileNetV2Backbone(nn.Module):
    """``features.0`` .. ``features.17`` of MobileNetV2; returns {stride: feature map}."""

    def __init__(self, width: float = 1.0):
        super().__init__()
        if width <= 0:
            raise ValueError(f"expected a positive width multiplier, got {width}")
        self.width = width
        c_in = make_divisible(32 * width)
        layers: list[nn.Module] = [ConvBNReLU(3, c_in, stride=2)]
        for t, c, n, s in INVERTED_RESIDUAL_SETTING:
            c_out = make_divisible(c * width)
            for i in range(n):
                layers.append(InvertedResidual(c_in, c_out, s if i == 0 else 1, t))
                c_in = c_out
        self.features = nn.Sequential(*layers)
        self.channels: dict[int, int] = {
            stride: self._out_channels(self.features[idx]) for stride, idx in STAGE_ENDS.items()
        }
        _init_weights(self)

    @staticmethod
    def _out_channels(block: nn.Module) -> int:
        return block.out_channels if isinstance(block, InvertedResidual) else block[0].out_channels

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        out: dict[int, Tensor] = {}
        ends = {idx: stride for stride, idx in STAGE_ENDS.items()}
        for idx, layer in enumerate(self.features):
            x = layer(x)
            if idx in ends:
                out[ends[idx]] = x
        return out


def _init_weights(module: nn.Module) -> None:
    """torchvision's MobileNetV2 initialisation."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def load_imagenet_state_dict(backbone: MobileNetV2Backbone, state: dict[str, Tensor] | str | Path) -> None:
    """Load a torchvision mobilenet_v2 state dict (or a file holding one) into ``backbone``.

    Keys under ``features.18.`` and ``classifier.`` are dropped; all others must match the
    backbone's names and shapes exactly (strict), else WeightsError says what differs.
    """
    if isinstance(state, (str, Path)):
        path = Path(state)
        if not path.is_file():
            raise WeightsError(f"expected a backbone weights file, got missing path {path}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for a bad file
            raise WeightsError(f"expected a torch state dict in {path}, got an unreadable file ({exc})") from exc
        if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
            state = state["state_dict"]
    if not isinstance(state, dict):
        raise WeightsError(f"expected a state dict, got {type(state).__name__}")
    kept = {k: v for k, v in state.items() if not k.startswith(DROPPED_PREFIXES)}
    own = backbone.state_dict()
    missing = sorted(set(own) - set(kept))
    unexpected = sorted(set(kept) - set(own))
    if missing or unexpected:
        raise WeightsError(
            f"expected torchvision mobilenet_v2 keys for width {backbone.width}, got "
            f"{len(missing)} missing (e.g. {missing[:3]}) and {len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    bad = [(k, tuple(v.shape), tuple(own[k].shape)) for k, v in kept.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        k, got, want = bad[0]
        raise WeightsError(
            f"expected shapes of a width-{backbone.width} mobilenet_v2, got {len(bad)} mismatches, e.g. {k}: {got} vs {want}"
        )
    backbone.load_state_dict(kept, strict=True)
