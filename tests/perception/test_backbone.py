"""MobileNetV2 backbone: torchvision key names and shapes, widths, output strides, weight loading."""

import pytest
import torch

from common.errors import WeightsError
from drone_agent.perception.backbone import MobileNetV2Backbone, load_imagenet_state_dict, make_divisible

torch.set_num_threads(1)


def torchvision_mobilenet_v2_shapes() -> dict[str, tuple[int, ...]]:
    """Keys and shapes of torchvision's mobilenet_v2(width_mult=1.0).state_dict(), written out
    from torchvision's architecture definition (Conv2dNormActivation = conv, bn, relu6)."""
    shapes: dict[str, tuple[int, ...]] = {}

    def bn(prefix, c):
        for k in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"{prefix}.{k}"] = (c,)
        shapes[f"{prefix}.num_batches_tracked"] = ()

    def conv_bn(prefix, c_in, c_out, k, groups=1):
        shapes[f"{prefix}.0.weight"] = (c_out, c_in // groups, k, k)
        bn(f"{prefix}.1", c_out)

    conv_bn("features.0", 3, 32, 3)
    idx, c_in = 1, 32
    for t, c, n, _ in [(1, 16, 1, 1), (6, 24, 2, 2), (6, 32, 3, 2), (6, 64, 4, 2), (6, 96, 3, 1), (6, 160, 3, 2), (6, 320, 1, 1)]:
        for _ in range(n):
            p, hidden, j = f"features.{idx}.conv", c_in * t, 0
            if t != 1:
                conv_bn(f"{p}.0", c_in, hidden, 1)
                j = 1
            conv_bn(f"{p}.{j}", hidden, hidden, 3, groups=hidden)
            shapes[f"{p}.{j + 1}.weight"] = (c, hidden, 1, 1)
            bn(f"{p}.{j + 2}", c)
            idx, c_in = idx + 1, c
    conv_bn("features.18", 320, 1280, 1)
    shapes["classifier.1.weight"] = (1000, 1280)
    shapes["classifier.1.bias"] = (1000,)
    return shapes


def test_torchvision_layout_has_the_known_anchor_shapes():
    s = torchvision_mobilenet_v2_shapes()
    assert len(s) == 314  # torchvision's mobilenet_v2 state dict has 314 entries
    assert s["features.1.conv.0.0.weight"] == (32, 1, 3, 3)
    assert s["features.1.conv.1.weight"] == (16, 32, 1, 1)
    assert s["features.2.conv.0.0.weight"] == (96, 16, 1, 1)
    assert s["features.17.conv.2.weight"] == (320, 960, 1, 1)


def test_width_1_state_dict_matches_torchvision_names_and_shapes():
    tv = torchvision_mobilenet_v2_shapes()
    own = {k: tuple(v.shape) for k, v in MobileNetV2Backbone(1.0).state_dict().items()}
    expected = {k: v for k, v in tv.items() if not k.startswith(("features.18.", "classifier."))}
    assert own == expected


def test_torchvision_state_dict_loads_strictly_and_values_arrive():
    state = {k: torch.randn(v) if v else torch.tensor(7) for k, v in torchvision_mobilenet_v2_shapes().items()}
    net = MobileNetV2Backbone(1.0)
    load_imagenet_state_dict(net, state)
    assert torch.equal(net.state_dict()["features.5.conv.1.0.weight"], state["features.5.conv.1.0.weight"])


def test_load_from_file_and_bad_inputs(tmp_path):
    state = {k: torch.zeros(v) for k, v in torchvision_mobilenet_v2_shapes().items()}
    path = tmp_path / "mobilenet_v2.pth"
    torch.save(state, path)
    load_imagenet_state_dict(MobileNetV2Backbone(1.0), path)
    with pytest.raises(WeightsError, match="shapes"):
        load_imagenet_state_dict(MobileNetV2Backbone(0.5), path)
    with pytest.raises(WeightsError, match="missing"):
        load_imagenet_state_dict(MobileNetV2Backbone(1.0), {k: v for k, v in state.items() if "features.3." not in k})
    with pytest.raises(WeightsError, match="missing path"):
        load_imagenet_state_dict(MobileNetV2Backbone(1.0), tmp_path / "nope.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="unreadable"):
        load_imagenet_state_dict(MobileNetV2Backbone(1.0), tmp_path / "junk.pth")


@pytest.mark.parametrize(
    "width, c4, c8, c16, c32",
    [
        (1.0, 24, 32, 96, 320),
        (0.75, 24, 24, 72, 240),
        (0.5, 16, 16, 48, 160),
    ],
)
def test_widths_and_strides(width, c4, c8, c16, c32):
    net = MobileNetV2Backbone(width).eval()
    assert net.channels == {4: c4, 8: c8, 16: c16, 32: c32}
    with torch.inference_mode():
        out = net(torch.rand(1, 3, 64, 96))
    assert {s: tuple(t.shape) for s, t in out.items()} == {
        4: (1, c4, 16, 24), 8: (1, c8, 8, 12), 16: (1, c16, 4, 6), 32: (1, c32, 2, 3)}


@pytest.mark.parametrize("v, expected", [(32 * 0.5, 16), (24 * 0.5, 16), (24 * 0.75, 24), (96 * 0.75, 72), (1, 8)])
def test_make_divisible_like_torchvision(v, expected):
    assert make_divisible(v) == expected


def test_bad_width():
    with pytest.raises(ValueError, match="positive"):
        MobileNetV2Backbone(0.0)
