"""MobileNetV2 feature extractor with a width multiplier, laid out like torchvision's.

Module and parameter names match ``torchvision.models.mobilenet_v2`` (``features.0.0.weight``,
``features.1.conv.0.0.weight``, ...) so an ImageNet state dict saved from torchvision loads from a
local file (:func:`load_imagenet_state_dict`). torchvision itself is not used. The final 1x1
conv (``features.18``) and the classifier are not part of this extractor: their keys in a
torchvision state dict are dropped on load, and so are those of the blocks past ``max_stride``;
every other key must match exactly.

``forward`` returns the features at strides 4, 8, 16 and 32 (up to ``max_stride``). The weights'
input is torchvision's: RGB normalised by :data:`INPUT_MEAN` and :data:`INPUT_STD` (ImageNet's
statistics), which the detector trunk applies to its RGB [0, 1] input.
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
NAME = "mobilenetv2"
# torchvision's input normalisation (ImageNet's mean and std), for RGB in [0, 1]
INPUT_MEAN = (0.485, 0.456, 0.406)
INPUT_STD = (0.229, 0.224, 0.225)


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
    """``features.0`` .. ``features.17`` of MobileNetV2 (up to the last block at ``max_stride``);
    returns {stride: feature map}."""

    INPUT_MEAN = INPUT_MEAN
    INPUT_STD = INPUT_STD

    def __init__(self, width: float = 1.0, max_stride: int = 32):
        super().__init__()
        if width <= 0:
            raise ValueError(f"expected a positive width multiplier, got {width}")
        if max_stride not in STRIDES:
            raise ValueError(f"expected max_stride in {STRIDES}, got {max_stride}")
        self.width = width
        self.max_stride = max_stride
        self.stage_ends = {s: i for s, i in STAGE_ENDS.items() if s <= max_stride}
        c_in = make_divisible(32 * width)
        layers: list[nn.Module] = [ConvBNReLU(3, c_in, stride=2)]
        for t, c, n, s in INVERTED_RESIDUAL_SETTING:
            c_out = make_divisible(c * width)
            for i in range(n):
                layers.append(InvertedResidual(c_in, c_out, s if i == 0 else 1, t))
                c_in = c_out
        self.features = nn.Sequential(*layers[: self.stage_ends[max_stride] + 1])
        self.channels: dict[int, int] = {
            stride: self._out_channels(self.features[idx]) for stride, idx in self.stage_ends.items()
        }
        init_weights(self)

    @staticmethod
    def _out_channels(block: nn.Module) -> int:
        return block.out_channels if isinstance(block, InvertedResidual) else block[0].out_channels

    def forward(self, x: Tensor) -> dict[int, Tensor]:
        out: dict[int, Tensor] = {}
        ends = {idx: stride for stride, idx in self.stage_ends.items()}
        for idx, layer in enumerate(self.features):
            x = layer(x)
            if idx in ends:
                out[ends[idx]] = x
        return out

    def load_imagenet(self, state: dict[str, Tensor] | str | Path) -> None:
        load_imagenet_state_dict(self, state)


def init_weights(module: nn.Module) -> None:
    """torchvision's MobileNetV2 initialisation (He fan-out convs, zero biases, unit BN); the
    EfficientNet-Lite0 backbone uses it too."""
    for m in module.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.kaiming_normal_(m.weight, mode="fan_out")
            if m.bias is not None:
                nn.init.zeros_(m.bias)
        elif isinstance(m, nn.BatchNorm2d):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)


def read_state_dict(state: dict[str, Tensor] | str | Path) -> dict[str, Tensor]:
    """``state``, or the state dict in the file it names (also one under a "state_dict" key);
    WeightsError for a missing or unreadable file, or anything but a dict."""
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
    return state


def load_imagenet_state_dict(backbone: MobileNetV2Backbone, state: dict[str, Tensor] | str | Path) -> None:
    """Load a torchvision mobilenet_v2 state dict (or a file holding one) into ``backbone``.

    Keys under ``features.18.`` and ``classifier.`` are dropped, and so are those of the blocks past
    the backbone's ``max_stride``; all others must match the backbone's names and shapes exactly
    (strict), else WeightsError says what differs.
    """
    state = read_state_dict(state)
    cut = tuple(f"features.{i}." for i in range(len(backbone.features), STAGE_ENDS[32] + 1))
    load_by_name(backbone, state, DROPPED_PREFIXES + cut, f"torchvision mobilenet_v2 keys for width {backbone.width}")


def load_by_name(module: nn.Module, state: dict[str, Tensor], dropped: tuple[str, ...], layout: str) -> None:
    """Load ``state`` into ``module`` strictly by name, leaving out keys that start with ``dropped``;
    WeightsError says which keys or shapes differ from ``layout`` (the expected naming)."""
    kept = {k: v for k, v in state.items() if not k.startswith(dropped)}
    own = module.state_dict()
    missing = sorted(set(own) - set(kept))
    unexpected = sorted(set(kept) - set(own))
    if missing or unexpected:
        raise WeightsError(
            f"expected {layout}, got "
            f"{len(missing)} missing (e.g. {missing[:3]}) and {len(unexpected)} unexpected (e.g. {unexpected[:3]})"
        )
    bad = [(k, tuple(v.shape), tuple(own[k].shape)) for k, v in kept.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        k, got, want = bad[0]
        raise WeightsError(f"expected the shapes of {layout}, got {len(bad)} mismatches, e.g. {k}: {got} vs {want}")
    module.load_state_dict(kept, strict=True)
