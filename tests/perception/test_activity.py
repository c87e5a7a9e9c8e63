import numpy as np
import pytest
import torch

from common.errors import ConfigError, WeightsError
from drone_agent.perception.activity import MOTION_DIMS, MOTION_SCALE, ActivityConfig, ActivityNet, ActivityRuntime, motion_features
from drone_agent.perception.postprocess import RuntimeConfig
from drone_agent.perception.tracking import TrackerConfig

torch.set_num_threads(1)


@pytest.mark.parametrize("attention, motion", [(True, True), (False, True), (True, False)])
def test_encode_and_step_shapes(attention, motion):
    torch.manual_seed(0)
    cfg = ActivityConfig(feat_channels=6, attention=attention, motion=motion, hidden=16, enc_channels=8)
    net = ActivityNet(cfg)
    assert net.encoder[0][0].in_channels == 6 + int(attention)
    feats = torch.randn(2, 6, 20, 30)
    boxes = torch.tensor([[10.0, 10.0, 20.0, 30.0], [50.0, 20.0, 60.0, 40.0], [0.0, 0.0, 8.0, 8.0]])
    z = net.encode(feats, boxes, torch.tensor([0, 1, 1]), boxes + 2.0)
    assert z.shape == (3, 8 * 16 + (MOTION_DIMS if motion else 0))
    h, c, out = net.step(z, torch.zeros(3, 16), torch.zeros(3, 16), torch.zeros(3, dtype=torch.long))
    assert out["primary"].shape == (3, 5) and out["secondary"].shape == (3, 8) and out["conf"].shape == (3,)
    assert net.encode(feats, torch.zeros(0, 4), torch.zeros(0, dtype=torch.long)).shape == (0, z.shape[1])


def test_motion_features():
    prev = torch.tensor([[0.0, 0.0, 10.0, 20.0]])
    cur = torch.tensor([[10.0, 4.0, 20.0, 24.0]])
    np.testing.assert_allclose(motion_features(cur, prev)[0].numpy(), np.array([0.5, 0.2, np.log(0.5), 0.0]) * MOTION_SCALE, atol=1e-5)
    np.testing.assert_allclose(motion_features(prev, prev)[0, [0, 1, 3]].numpy(), 0.0)


def test_bottleneck():
    boxes = np.array([[0.0, 0.0, 5.0, 10.0], [0.0, 0.0, 5.0, 20.0], [0.0, 0.0, 5.0, 40.0]])
    torch.manual_seed(0)
    net = ActivityNet(ActivityConfig(feat_channels=4, hidden=8, enc_channels=4, embed_dims=6))
    feats = torch.randn(1, 4, 16, 16)
    box = torch.tensor(boxes[:2], dtype=torch.float32)
    z = net.encode(feats, box, torch.zeros(2, dtype=torch.long), box)
    assert z.shape == (2, 6 + MOTION_DIMS) and net.lstm.input_size == z.shape[1]
    rt = ActivityRuntime(net.eval(), RuntimeConfig(min_conf=0.0))
    out = rt(feats, boxes, np.ones(3))
    assert len(out.xyxy) == 3 and out.primary_p.shape == (3, 5)
    with pytest.raises(ConfigError):
        ActivityConfig(feat_channels=4, embed_dims=-1)


def test_retired_context_setting_loads_only_when_off():
    cfg = ActivityConfig(feat_channels=4).to_dict()
    assert ActivityConfig.from_dict({**cfg, "context": False}) == ActivityConfig.from_dict(cfg)
    with pytest.raises(WeightsError, match="context"):
        ActivityConfig.from_dict({**cfg, "context": True})


def test_config_roundtrip_and_errors():
    cfg = ActivityConfig(feat_channels=4, sigma_scale=(0.3, 0.7), attention=False, embed_dims=8)
    assert ActivityConfig.from_dict(cfg.to_dict()) == cfg and cfg.ego_motion
    old = {k: v for k, v in cfg.to_dict().items() if k != "ego_motion"}
    assert ActivityConfig.from_dict(old).ego_motion is False  # checkpoints from before the option
    with pytest.raises(WeightsError):
        ActivityConfig.from_dict({**cfg.to_dict(), "bogus": 1})
    for bad in ({"crop_size": 7}, {"alpha_e": 0.5}, {"feat_channels": 0}):
        with pytest.raises(ConfigError):
            ActivityConfig(**{"feat_channels": 4, **bad})


def _runtime(**kw):
    torch.manual_seed(0)
    net = ActivityNet(ActivityConfig(feat_channels=4, hidden=8, enc_channels=4))
    return ActivityRuntime(net, RuntimeConfig(tracker=TrackerConfig(min_hits=2, max_misses=2), min_conf=0.0, **kw))


def test_runtime_tracks_states_and_nms():
    rt = _runtime()
    feats = torch.randn(1, 4, 32, 32)
    person = np.array([20.0, 20.0, 30.0, 40.0])
    dup = person + 1.0  # IoU ~0.8 with person: NMS keeps one of the two
    other = np.array([80.0, 80.0, 90.0, 100.0])
    out = rt(feats, np.stack([person, dup, other]), np.array([0.9, 0.8, 0.7]))
    assert len(out.xyxy) == 2 and out.track.tolist() == [-1, -1]
    assert out.primary_p.shape == (2, 5) and np.allclose(out.primary_p.sum(1), 1.0, atol=1e-5)
    assert out.secondary_p.shape == (2, 8) and np.all((out.conf >= 0) & (out.conf <= 1))
    assert len(rt.states) == 3  # every box has a recurrent state, kept or not
    out = rt(feats, np.stack([person, dup, other]), np.array([0.9, 0.8, 0.7]))
    assert np.all(out.track >= 0) and len(rt.states) == 3
    assert {s[2] for s in rt.states.states.values()} == {2}
    rt(feats, np.stack([other]), np.array([0.9]))  # person and dup missed once: still alive
    rt(feats, np.stack([other]), np.array([0.9]))  # second miss: their states are dropped
    assert len(rt.states) == 1
    empty = rt(feats, np.zeros((0, 4)), np.zeros(0))
    assert len(empty.xyxy) == 0 and empty.primary_p.shape == (0, 5)
    rt.reset()
    assert len(rt.states) == 0


def test_runtime_drops_second_boxes_on_tracked_people():
    torch.manual_seed(0)
    net = ActivityNet(ActivityConfig(feat_channels=4, hidden=8, enc_channels=4))
    feats = torch.randn(1, 4, 32, 32)
    person, upper, other = np.array([20.0, 20.0, 30.0, 40.0]), np.array([21.0, 20.0, 29.0, 28.0]), np.array([80.0, 80.0, 90.0, 100.0])
    for ios, want in ((0.0, 3), (0.7, 2)):
        rt = ActivityRuntime(net, RuntimeConfig(tracker=TrackerConfig(min_hits=1, duplicate_ios=ios), min_conf=0.0, nms_iou=1.0))
        rt(feats, np.stack([person, other]), np.array([0.9, 0.8]))
        out = rt(feats, np.stack([person, upper, other]), np.array([0.9, 0.8, 0.7]))
        assert len(out.xyxy) == want and len(rt.states) == want and out.primary_p.shape == (want, 5)
        assert sorted(out.track.tolist()) == list(range(want))



def test_runtime_blends_the_detector_score_into_conf():
    feats = torch.randn(1, 4, 32, 32)
    boxes = np.array([[20.0, 20.0, 30.0, 40.0], [80.0, 80.0, 90.0, 100.0]])
    scores = np.array([0.9, 0.2])
    head = _runtime()(feats, boxes, scores).conf
    np.testing.assert_allclose(_runtime(det_weight=1.0)(feats, boxes, scores).conf, scores, rtol=1e-6)
    np.testing.assert_allclose(_runtime(det_weight=0.5)(feats, boxes, scores).conf, np.sqrt(head * scores), rtol=1e-5)
    with pytest.raises(ConfigError):
        RuntimeConfig(det_weight=1.5)


def test_runtime_caps_candidates_checks_lengths_and_restores_threads():
    rt = _runtime(max_boxes=2)
    feats = torch.randn(1, 4, 32, 32)
    boxes = np.array([[0, 0, 10, 10], [40, 40, 50, 50], [80, 80, 90, 90]], dtype=np.float32)
    torch.set_num_threads(2)
    try:
        rt(feats, boxes, np.array([0.1, 0.9, 0.8]))
        assert torch.get_num_threads() == 2
        assert len(rt.states) == 2
        with pytest.raises(ConfigError):
            rt(feats, boxes, np.zeros(2))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(1)


# --------------------------------------------------------------------------- the joint pipeline


def _joint_checkpoint(path, **activity_kw):
    from drone_agent.perception.pipeline import checkpoint_dict
    from drone_agent.perception.poinet import POINet, POINetConfig

    torch.manual_seed(0)
    pcfg = POINetConfig(width=0.25, lateral_channels=4, head_channels=8)
    poinet = POINet(pcfg)
    act = ActivityNet(ActivityConfig(feat_channels=pcfg.feat_channels, hidden=8, enc_channels=4, **activity_kw))
    state = {**{f"poinet.{k}": v for k, v in poinet.state_dict().items()}, **{f"activity.{k}": v for k, v in act.state_dict().items()}}
    config = {**pcfg.to_dict(), "input_wh": [96, 64], "activity": act.config.to_dict(),
              "runtime": {"tracker": {"min_hits": 2}, "min_conf": 0.0}}
    torch.save(checkpoint_dict("joint", config, state, {}), path)
    return config, state


def test_joint_perception_tracks_and_actions_in_frame_pixels(tmp_path, monkeypatch):
    from drone_agent.perception.pipeline import JointPerception, Perception, RawDetections

    _joint_checkpoint(tmp_path / "joint.pt")
    perception = Perception.load(tmp_path / "joint.pt", threads=1)
    assert isinstance(perception, JointPerception) and perception.model_id.startswith("joint-w0.25-")
    real = perception.detect_raw
    boxes_map = np.array([[2, 2, 4, 6], [14, 8, 17, 14]], np.float32)  # map cells (stride 4)

    def fixed_boxes(frame):
        raw = real(frame)
        return RawDetections(boxes_map, np.array([0.9, 0.8], np.float32), raw.features, raw.stride, raw.scale_xy, raw.frame_wh)

    monkeypatch.setattr(perception, "detect_raw", fixed_boxes)
    frame = np.random.default_rng(0).integers(0, 255, (128, 192, 3), dtype=np.uint8)  # 2x the network input
    first = perception(frame)
    order = np.argsort(first.xyxy[:, 0])
    np.testing.assert_allclose(first.xyxy[order], boxes_map * 4 * 2, atol=1e-4)
    assert first.track.tolist() == [-1, -1]
    assert first.primary_p.shape == (2, 5) and first.secondary_p.shape == (2, 8)
    assert np.all((first.conf >= 0) & (first.conf <= 1))
    second = perception(frame)
    assert sorted(second.track.tolist()) == [0, 1]
    perception.reset()
    assert perception(frame).track.tolist() == [-1, -1]


def test_joint_checkpoint_errors(tmp_path):
    from drone_agent.perception.pipeline import Perception, checkpoint_dict

    config, state = _joint_checkpoint(tmp_path / "ok.pt")
    bad_cases = {
        "no_activity.pt": ({k: v for k, v in config.items() if k != "activity"}, state),
        "bad_key.pt": (config, {**state, "extra": torch.zeros(1)}),
        "wrong_shapes.pt": ({**config, "activity": {**config["activity"], "hidden": 9}}, state),
    }
    for name, (cfg, sd) in bad_cases.items():
        torch.save(checkpoint_dict("joint", cfg, sd, {}), tmp_path / name)
        with pytest.raises(WeightsError):
            Perception.load(tmp_path / name, threads=1)


def _texture(h=300, w=500, seed=0):
    import cv2

    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 3)


@pytest.mark.parametrize("dx, dy", [(0, 0), (-12, 7), (5, -3), (20, 0)])
def test_global_shift_recovers_the_camera_translation(dx, dy):
    from drone_agent.perception.activity import GlobalShift

    big = _texture()
    g = GlobalShift()  # 400 px wide: phase correlation at 200 px
    a = big[40:240, 40:440]
    b = big[40 - dy:240 - dy, 40 - dx:440 - dx]  # content moves by (dx, dy)
    assert g(a).tolist() == [0.0, 0.0]  # first frame
    np.testing.assert_allclose(g(b), [dx, dy], atol=1.0)
    assert g(a[:100]).tolist() == [0.0, 0.0]  # size change: no reference
    g.reset()
    assert g(a).tolist() == [0.0, 0.0]


def test_runtime_takes_the_camera_shift_out_of_the_motion(monkeypatch):
    rt = _runtime()
    seen = []
    real = rt.net.encode
    monkeypatch.setattr(rt.net, "encode", lambda f, b, i, p: seen.append(p.numpy().copy()) or real(f, b, i, p))
    feats = torch.randn(1, 4, 32, 32)
    box = np.array([[20.0, 20.0, 30.0, 40.0]])
    rt(feats, box, np.ones(1), np.zeros(2))
    rt(feats, box + [4, 2, 4, 2], np.ones(1), np.array([4.0, 2.0]))  # the person moved with the camera
    rt(feats, np.zeros((0, 4)), np.zeros(0), np.array([1.0, 0.0]))   # missed, camera moves on
    rt(feats, box + [5, 2, 5, 2], np.ones(1), np.array([0.0, 0.0]))
    np.testing.assert_allclose(seen[0], box)
    np.testing.assert_allclose(seen[1], box + [4, 2, 4, 2])          # previous box moved by the shift: no own motion
    np.testing.assert_allclose(seen[2], box + [5, 2, 5, 2])          # the shift during the miss is kept too
