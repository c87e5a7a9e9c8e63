import numpy as np
import pytest
import torch

from common.errors import ConfigError
from drone_agent.perception.crops import crop_features, expand_square

torch.set_num_threads(1)


@pytest.mark.parametrize(
    "box, alpha_e, expected",
    [
        ((10, 10, 20, 40), 1.5, (-7.5, 2.5, 37.5, 47.5)),   # side ceil(1.5 * 30) = 45
        ((0, 0, 10, 4), 1.0, (0, -3, 10, 7)),              # wide box: side = w
        ((0, 0, 3.2, 3.2), 1.0, (-0.4, -0.4, 3.6, 3.6)),   # side ceil(3.2) = 4
    ],
)
def test_expand_square(box, alpha_e, expected):
    got = expand_square(torch.tensor([box], dtype=torch.float32), alpha_e)
    np.testing.assert_allclose(got.numpy()[0], expected, atol=1e-5)


def test_expand_square_empty_and_bad_alpha():
    assert expand_square(torch.zeros((0, 4)), 1.5).shape == (0, 4)
    with pytest.raises(ConfigError):
        expand_square(torch.zeros((1, 4)), 0.9)


def _ramp(h, w, stride):
    """Channel 0 = x, channel 1 = y of each cell centre in input pixels, channel 2 = 3."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32), indexing="ij")
    return torch.stack([(xs + 0.5) * stride, (ys + 0.5) * stride, torch.full_like(xs, 3.0)])[None]


def test_ramp_and_constant_values():
    stride, m = 4, 4
    feats = _ramp(20, 30, stride)
    box = torch.tensor([[30.0, 20.0, 46.0, 36.0]])  # inside the map (120 x 80 input px)
    crop = crop_features(feats, box, torch.tensor([0]), stride, m)
    assert crop.shape == (1, 3, m, m)
    centres = 30.0 + (torch.arange(m) + 0.5) * 16.0 / m  # cell centres in input pixels
    np.testing.assert_allclose(crop[0, 0].numpy(), centres[None, :].expand(m, m).numpy(), atol=1e-4)
    np.testing.assert_allclose(crop[0, 1].numpy(), (centres - 10.0)[:, None].expand(m, m).numpy(), atol=1e-4)
    np.testing.assert_allclose(crop[0, 2].numpy(), 3.0, atol=1e-5)


def test_batch_index_picks_the_right_image_and_outside_is_zero():
    feats = torch.stack([torch.full((2, 8, 8), 1.0), torch.full((2, 8, 8), 2.0)])
    boxes = torch.tensor([[4.0, 4.0, 12.0, 12.0], [4.0, 4.0, 12.0, 12.0], [200.0, 200.0, 240.0, 240.0]])
    crop = crop_features(feats, boxes, torch.tensor([1, 0, 1]), 4, 2)
    assert crop[0].eq(2.0).all() and crop[1].eq(1.0).all()
    assert crop[2].abs().max() == 0.0


def test_empty_boxes_and_bad_shapes():
    feats = torch.zeros((1, 5, 4, 4))
    assert crop_features(feats, torch.zeros((0, 4)), torch.zeros(0, dtype=torch.long), 4, 8).shape == (0, 5, 8, 8)
    with pytest.raises(ConfigError):
        crop_features(feats[0], torch.zeros((1, 4)), torch.zeros(1, dtype=torch.long), 4, 8)
    with pytest.raises(ConfigError):
        crop_features(feats, torch.zeros((1, 3)), torch.zeros(1, dtype=torch.long), 4, 8)


def test_gradient_flows_only_near_the_box():
    feats = torch.randn(1, 2, 16, 16, requires_grad=True)
    crop = crop_features(feats, torch.tensor([[8.0, 8.0, 24.0, 24.0]]), torch.tensor([0]), 4, 4)
    crop.sum().backward()
    g = feats.grad.abs().sum(1)[0]
    assert g[1:7, 1:7].sum() > 0
    assert g[10:, :].sum() == 0 and g[:, 10:].sum() == 0


class _CropModule(torch.nn.Module):
    def forward(self, feats, boxes, batch_idx):
        return crop_features(feats, expand_square(boxes, 1.5), batch_idx, 4, 8)


def test_onnx_export_matches_torch(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    feats = torch.randn(2, 6, 17, 23)
    boxes = torch.tensor([[10.0, 12.0, 30.0, 50.0], [40.0, 5.0, 60.0, 20.0], [-5.0, 60.0, 8.0, 75.0]])
    batch_idx = torch.tensor([0, 1, 1])
    path = tmp_path / "crops.onnx"
    torch.onnx.export(
        _CropModule(), (feats, boxes, batch_idx), str(path), opset_version=17, dynamo=False,
        input_names=["feats", "boxes", "batch_idx"], output_names=["crops"],
        dynamic_axes={"boxes": {0: "n"}, "batch_idx": {0: "n"}, "crops": {0: "n"}},
    )
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (got,) = sess.run(None, {"feats": feats.numpy(), "boxes": boxes.numpy(), "batch_idx": batch_idx.numpy()})
    want = _CropModule()(feats, boxes, batch_idx).numpy()
    np.testing.assert_allclose(got, want, atol=1e-4)
    (got1,) = sess.run(None, {"feats": feats.numpy(), "boxes": boxes[:1].numpy(), "batch_idx": batch_idx[:1].numpy()})
    np.testing.assert_allclose(got1, want[:1], atol=1e-4)
