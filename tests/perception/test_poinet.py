"""POINet forward contract: F_t, S logits and R at the configured stride."""

import pytest
import torch

from common.errors import WeightsError
from drone_agent.perception.poinet import POINet, POINetConfig

torch.set_num_threads(1)


@pytest.mark.parametrize(
    "cfg, hw",
    [
        (POINetConfig(), (64, 96)),
        (POINetConfig(width=0.75, stride=8, lateral_channels=8), (96, 64)),
        (POINetConfig(width=1.0, stride=4, lateral_channels=8, head_channels=16), (32, 32)),
    ],
)
def test_output_shapes(cfg, hw):
    net = POINet(cfg).eval()
    with torch.inference_mode():
        out = net(torch.rand(2, 3, *hw))
    h, w = hw[0] // cfg.stride, hw[1] // cfg.stride
    assert set(out) == {"features", "seg_logits", "reg"}
    assert tuple(out["features"].shape) == (2, cfg.feat_channels, h, w)
    assert tuple(out["seg_logits"].shape) == (2, 1, h, w)
    assert tuple(out["reg"].shape) == (2, 2, h, w)
    assert float(out["reg"].min()) >= 0.0 and float(out["reg"].max()) <= 1.0
    # the S head starts near the foreground prior, not at 0.5
    assert float(torch.sigmoid(out["seg_logits"]).mean()) < 0.1


@pytest.mark.parametrize("shape", [(1, 3, 60, 96), (1, 1, 64, 64), (3, 64, 64)])
def test_rejects_bad_input(shape):
    with pytest.raises(ValueError, match="multiples of 32"):
        POINet(POINetConfig(lateral_channels=4, head_channels=4))(torch.rand(*shape))


def test_config_round_trip_and_bad_stride():
    cfg = POINetConfig(width=0.75, stride=8)
    assert POINetConfig.from_dict({**cfg.to_dict(), "input_wh": [960, 544]}) == cfg
    assert cfg.feat_channels == 4 * cfg.lateral_channels
    with pytest.raises(ValueError, match="stride"):
        POINetConfig(stride=2)


def test_retired_settings_load_only_at_their_off_value():
    assert POINetConfig.from_dict({"neck": "concat", "refiner_passes": 1, "refiner_nms_iou": 0.5}) == POINetConfig()
    for bad in ({"neck": "fpn"}, {"refiner_passes": 2}):
        with pytest.raises(WeightsError, match=next(iter(bad))):
            POINetConfig.from_dict(bad)
