"""Perception: checkpoint loading and errors, odd frame sizes, fused network = eager, detect CLI."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from common.errors import WeightsError
from drone_agent.cli import main as cli_main
from drone_agent.perception import pipeline as pipeline_module
from drone_agent.perception.box_ops import iou_matrix
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.pipeline import (
    DEFAULT_INPUT_WH,
    DEFAULT_WEIGHTS,
    Perception,
    build_detector,
    checkpoint_dict,
    network_size,
    read_checkpoint,
)
from drone_agent.perception.poinet import POINetConfig
from drone_agent.perception.refine import BoxRefiner, refine_boxes

torch.set_num_threads(1)
SMALL = POINetConfig(width=0.5, lateral_channels=4, head_channels=4)


def write_ckpt(path, seg_bias: float = 0.0, input_wh=(128, 96), kind="poinet"):
    config = {**SMALL.to_dict(), "input_wh": list(input_wh), "box": BoxConfig().to_dict()}
    torch.manual_seed(0)
    net = build_detector(kind, config)
    if kind == "poinet":
        with torch.no_grad():  # a constant "everything is a person" S map: boxes everywhere
            net.seg_head[-1].bias.fill_(seg_bias)
    torch.save(checkpoint_dict(kind, config, net.state_dict(), {"note": "test"}), path)
    return path


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    return write_ckpt(tmp_path_factory.mktemp("w") / "w.pt", seg_bias=5.0)


def test_missing_and_invalid_checkpoints(tmp_path):
    with pytest.raises(WeightsError, match="missing path"):
        Perception.load(tmp_path / "none.pt")
    (tmp_path / "junk.pt").write_bytes(b"junk")
    with pytest.raises(WeightsError, match="unreadable"):
        Perception.load(tmp_path / "junk.pt")
    torch.save({"format": "other"}, tmp_path / "other.pt")
    with pytest.raises(WeightsError, match="format"):
        Perception.load(tmp_path / "other.pt")
    torch.save({"format": "drone-fleet-ckpt/1", "model": "yolo", "config": {}, "state_dict": {}}, tmp_path / "k.pt")
    with pytest.raises(WeightsError, match="model in"):
        Perception.load(tmp_path / "k.pt")
    good = read_checkpoint(write_ckpt(tmp_path / "g.pt"))[0]
    good["state_dict"].pop("backbone.features.0.0.weight")
    torch.save(good, tmp_path / "bad_sd.pt")
    with pytest.raises(WeightsError, match="fit"):
        Perception.load(tmp_path / "bad_sd.pt")


@pytest.mark.parametrize(
    "frame_wh, expected",
    [((960, 544), ((960, 544), 1.0)), ((1920, 1080), ((960, 540), 0.5)), ((100, 544), ((176, 960), 960 / 544)), ((1436, 1959), ((544, 742), 544 / 1436)),
     ((480, 272), ((960, 544), 2.0))],
)
def test_network_size_keeps_aspect(frame_wh, expected):
    assert network_size(frame_wh, DEFAULT_INPUT_WH) == expected


@pytest.mark.parametrize("hw", [(96, 128), (37, 61), (200, 90), (1, 1)])
def test_any_frame_size(ckpt, hw):
    p = Perception.load(ckpt, threads=1)
    assert p.model_id.startswith("poinet-w0.5-") and len(p.model_id.split("-")[-1]) == 8
    frame = np.random.default_rng(0).integers(0, 255, (*hw, 3), dtype=np.uint8)
    x, scale = p.prepare(frame)
    assert x.shape[2] % 32 == 0 and x.shape[3] % 32 == 0
    det = p(frame)
    assert len(det) > 0  # S is everywhere 1: the whole frame is one "person"
    assert (det.xyxy[:, [0, 2]] >= 0).all() and (det.xyxy[:, [0, 2]] <= hw[1] + 1e-3).all()
    assert (det.xyxy[:, [1, 3]] >= 0).all() and (det.xyxy[:, [1, 3]] <= hw[0] + 1e-3).all()
    assert ((det.conf >= 0) & (det.conf <= 1)).all()


def test_bad_frames(ckpt):
    p = Perception.load(ckpt, threads=1)
    for bad in (np.zeros((10, 10), np.uint8), np.zeros((10, 10, 4), np.uint8), "frame"):
        with pytest.raises(ValueError, match="BGR"):
            p(bad)


def test_fused_channels_last_equals_eager(ckpt):
    fast = Perception.load(ckpt, threads=1)
    ck = read_checkpoint(ckpt)[0]
    eager = build_detector("poinet", ck["config"])
    eager.load_state_dict(ck["state_dict"])
    eager.eval()
    frame = np.random.default_rng(1).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    x, _ = fast.prepare(frame)
    with torch.inference_mode():
        a, b = fast.model(x), eager(x.contiguous())
    traced = fast.network(x)  # TorchScript, frozen and optimised for inference
    assert list(fast._traced) == [tuple(x.shape)] and fast._traced[tuple(x.shape)] is not None
    for k in ("features", "seg_logits", "reg"):
        assert torch.allclose(a[k], b[k], atol=1e-4), k
        assert torch.allclose(traced[k], b[k], atol=1e-4), k


def test_traced_networks_are_kept_for_a_bounded_number_of_shapes(ckpt, monkeypatch):
    monkeypatch.setattr(pipeline_module, "MAX_TRACED_SHAPES", 2)
    p = Perception.load(ckpt, threads=1)
    shapes = []
    for h in (64, 96, 128):
        frame = np.zeros((h, 128, 3), np.uint8)
        p(frame)
        shapes.append(tuple(p.prepare(frame)[0].shape))
        assert len(p._traced) <= 2 and shapes[-1] in p._traced
    assert len(set(shapes)) == 3


def test_a_traced_network_that_differs_from_the_eager_one_is_not_used(ckpt, monkeypatch, caplog):
    real = torch.jit.optimize_for_inference
    monkeypatch.setattr(torch.jit, "optimize_for_inference", lambda m: (lambda x: tuple(t + 1.0 for t in real(m)(x))))
    p = Perception.load(ckpt, threads=1)
    x, _ = p.prepare(np.zeros((96, 128, 3), np.uint8))
    with caplog.at_level("WARNING"):
        out = p.network(x)
    assert p._traced[tuple(x.shape)] is None and any("differ from the eager" in r.getMessage() for r in caplog.records)
    with torch.inference_mode():
        assert torch.equal(out["reg"], p.model(x)["reg"])


def test_a_network_that_cannot_be_traced_runs_eagerly(ckpt, monkeypatch, caplog):
    def fail(*args, **kwargs):
        raise RuntimeError("no tracing here")

    monkeypatch.setattr(torch.jit, "trace", fail)
    p = Perception.load(ckpt, threads=1)
    frame = np.random.default_rng(2).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    with caplog.at_level("WARNING"):
        det = p(frame)
        p(frame)
    assert sum("tracing it failed (no tracing here)" in r.getMessage() for r in caplog.records) == 1  # once per shape
    x, _ = p.prepare(frame)
    with torch.inference_mode():
        want = p.model(x)
    assert torch.equal(p.network(x)["seg_logits"], want["seg_logits"]) and len(det.xyxy) == len(p(frame).xyxy)


def test_detect_raw_gives_features_for_the_action_stage(ckpt):
    p = Perception.load(ckpt, threads=1)
    raw = p.detect_raw(np.zeros((96, 128, 3), np.uint8))
    assert raw.features.shape[1] == SMALL.feat_channels and raw.stride == 4
    assert raw.to_frame().shape == (len(raw.boxes_map), 4)


def test_detect_cli_folder(tmp_path, ckpt):
    src = tmp_path / "frames"
    src.mkdir()
    for i, wh in enumerate([(128, 96), (61, 37)]):
        cv2.imwrite(str(src / f"{i}.jpg"), np.full((wh[1], wh[0], 3), 90, np.uint8))
    (src / "broken.jpg").write_bytes(b"not a jpeg")
    out = tmp_path / "out"
    assert cli_main(["detect", "--source", str(src), "--weights", str(ckpt), "--out", str(out), "--min-conf", "0"]) == 0
    lines = [json.loads(s) for s in (out / "detections.jsonl").read_text().splitlines()]
    assert [d["frame"] for d in lines] == [0, 1]
    assert [d["source"] for d in lines] == ["0.jpg", "1.jpg"]
    for d in lines:
        assert (out / d["image"]).is_file()
        assert d["people"] and set(d["people"][0]) >= {"xyxy", "conf"}
        assert all(0 <= p["xyxy"][2] <= d["frame_wh"][0] for p in d["people"])


@pytest.mark.parametrize("source", ["missing_dir/nothing.mp4", "empty_dir"])
def test_detect_cli_bad_source_exits_2(tmp_path, ckpt, source, capsys):
    (tmp_path / "empty_dir").mkdir()
    rc = cli_main(["detect", "--source", str(tmp_path / source), "--weights", str(ckpt), "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "expected" in capsys.readouterr().err
    assert not (tmp_path / "o" / "detections.jsonl").exists()


def test_export_onnx_matches_torch(tmp_path, ckpt):
    out = tmp_path / "m.onnx"
    assert cli_main(["export", "--weights", str(ckpt), "--out", str(out), "--size", "90x60"]) == 0
    side = json.loads((tmp_path / "m.onnx.json").read_text())
    assert side["input_wh"] == [96, 64] and side["max_abs_diff"] < 1e-3 and out.stat().st_size > 0
    assert cli_main(["export", "--weights", str(tmp_path / "none.pt"), "--out", str(out)]) == 3  # no weights
    assert cli_main(["export", "--weights", str(ckpt), "--out", str(out), "--size", "big"]) == 2


def test_export_of_the_shipped_joint_weights_takes_its_detector(tmp_path):
    out = tmp_path / "d.onnx"
    assert cli_main(["export", "--out", str(out), "--size", "128x96"]) == 0  # default weights: joint
    side = json.loads((tmp_path / "d.onnx.json").read_text())
    assert side["model_id"].startswith("joint-") and side["max_abs_diff"] < 1e-3


@pytest.mark.parametrize("hypotheses", [1, 2])
def test_export_with_a_scoring_refiner_gives_the_same_boxes_through_onnxruntime(tmp_path, hypotheses):
    import onnxruntime as ort

    from drone_agent.perception.boxes import generate_boxes
    from drone_agent.perception.refine import rescore

    config = {**SMALL.to_dict(), "box_refiner": True, "refiner_score": True, "refiner_nms_iou": 0.5,
              "refiner_hypotheses": hypotheses,
              "input_wh": [128, 96], "box": BoxConfig(decoder="moments", moment_threshold=0.5).to_dict()}
    torch.manual_seed(0)
    net = build_detector("poinet", {**config, "refiner_hypotheses": 1})  # the same draws for S either way
    net.box_refiner = BoxRefiner(net.config.feat_channels, score=True, hypotheses=hypotheses)
    with torch.no_grad():  # blobs of S, and a refiner that moves boxes (it starts as the identity)
        net.seg_head[-1].bias.fill_(0.0)
        net.seg_head[-1].weight.normal_(0, 3e4)  # a random net's S is flat: make it vary
        net.box_refiner.mlp[-1].weight.normal_(0, 0.05)
    torch.save(checkpoint_dict("poinet", config, net.state_dict(), {}), tmp_path / "r.pt")
    out = tmp_path / "r.onnx"
    assert cli_main(["export", "--weights", str(tmp_path / "r.pt"), "--out", str(out)]) == 0
    side = json.loads((tmp_path / "r.onnx.json").read_text())["box_refiner"]
    assert side["file"] == "r.refiner.onnx" and side["outputs"] == ["refined", "iou"] and side["max_abs_diff"] < 1e-3
    assert side["hypotheses"] == hypotheses

    frame = np.random.default_rng(3).integers(0, 255, (96, 128, 3), np.uint8)
    per = Perception.load(tmp_path / "r.pt", threads=1)
    raw = per.detect_raw(frame)
    x, _ = per.prepare(frame)
    image = x.contiguous().numpy()
    features, seg_logits, reg = ort.InferenceSession(str(out)).run(None, {"image": image})
    seg = 1.0 / (1.0 + np.exp(-seg_logits))
    boxes, scores = generate_boxes(seg[0, 0], reg[0], per.post.box)
    assert len(boxes) >= 2
    refined, iou = ort.InferenceSession(str(tmp_path / side["file"])).run(
        None, {"features": features, "seg_prob": seg, "image": image, "boxes": boxes * per.stride})
    assert refined.shape == (hypotheses * len(boxes), 4) and iou.shape == (hypotheses * len(boxes),)
    assert not np.allclose(refined[::hypotheses] / per.stride, boxes, atol=1e-3)  # the refiner did move them
    want, want_iou = refine_boxes(per.model.box_refiner, torch.from_numpy(features), seg[0, 0], x, boxes, per.stride)
    np.testing.assert_allclose(refined / per.stride, want, atol=1e-3)
    np.testing.assert_allclose(iou, want_iou, atol=1e-3)
    if hypotheses == 1:  # (two random hypotheses make near-duplicates that NMS may keep or drop on a rounding)
        got, got_scores = rescore(per.post.refiner, hypotheses, refined / per.stride, scores, iou)
        np.testing.assert_allclose(got, raw.boxes_map, atol=1e-3)
        np.testing.assert_allclose(got_scores, raw.scores, atol=1e-3)


def test_export_of_a_dense_detector_with_its_refiner(tmp_path):
    config = {**SMALL.to_dict(), "box_refiner": True, "refiner_score": True, "input_wh": [128, 96]}
    torch.manual_seed(0)
    torch.save(checkpoint_dict("dense-baseline", config, build_detector("dense-baseline", config).state_dict(), {}),
               tmp_path / "d.pt")
    assert cli_main(["export", "--weights", str(tmp_path / "d.pt"), "--out", str(tmp_path / "d.onnx")]) == 0
    side = json.loads((tmp_path / "d.onnx.json").read_text())
    assert side["outputs"] == ["features", "obj_logits", "ctr_logits", "ltrb"] and side["max_abs_diff"] < 1e-3
    assert side["box_refiner"]["outputs"] == ["refined", "iou"] and side["box_refiner"]["max_abs_diff"] < 1e-3


def test_shipped_poinet_detector_refines_with_two_hypotheses_and_finds_people():
    """drone_agent/weights/poinet.pt: POINet with a two-hypothesis refiner and set NMS (model card)."""
    path = DEFAULT_WEIGHTS.parent / "poinet.pt"
    assert path.stat().st_size < 10 * 2**20
    ckpt, _ = read_checkpoint(path)
    assert ckpt["model"] == "poinet" and ckpt["config"]["refiner_hypotheses"] == 2
    per = Perception.load(path, threads=1)
    assert per.post.refiner.set_nms and per.post.refiner.nms_iou == 0.5 and per.post.box.decoder == "moments"
    assert per.model.box_refiner.hypotheses == 2 and per.int8 is not None  # shipped with an int8 network
    frame = cv2.imread(str(Path(__file__).resolve().parents[2] / "docs" / "synth_sample.jpg"), cv2.IMREAD_COLOR)
    det = per(frame)
    assert (det.conf > 0.5).sum() >= 10 and np.all((det.conf >= 0) & (det.conf <= 1))
    strong = det.xyxy[det.conf > 0.3]
    iou = iou_matrix(strong, strong)
    np.fill_diagonal(iou, 0)
    assert iou.max() <= 0.5  # set NMS keeps no confident duplicates


def test_shipped_dense_detector_loads_refines_and_finds_a_person():
    """drone_agent/weights/dense.pt: the dense baseline at POINet's step budget with its box refiner (model card)."""
    path = DEFAULT_WEIGHTS.parent / "dense.pt"
    assert path.stat().st_size < 10 * 2**20
    ckpt, _ = read_checkpoint(path)
    assert ckpt["model"] == "dense-baseline" and ckpt["config"]["box_refiner"] and "train" not in ckpt
    per = Perception.load(path, threads=1)
    assert per.model.box_refiner is not None and per.model_id.startswith("dense-baseline-w0.5-")
    frame = cv2.imread(str(Path(__file__).resolve().parents[2] / "docs" / "synth_sample.jpg"), cv2.IMREAD_COLOR)
    det = per(frame)
    h, w = frame.shape[:2]
    assert (det.conf > 0.5).sum() >= 10 and np.all((det.conf >= 0) & (det.conf <= 1))  # 20 on this sample scene
    assert np.all(det.xyxy[:, 2] <= w + 1) and np.all(det.xyxy[:, 3] <= h + 1)
    x, _ = per.prepare(frame)
    assert per.int8 is not None and per._traced[tuple(x.shape)] is not None  # its int8 network runs, traced
    assert ckpt["int8"]["relu6"] == "fused"  # quantised with ReLU6 fused
    with torch.inference_mode():
        eager = per._eager(x)
    assert all(torch.allclose(v, eager[k], atol=1e-4, rtol=1e-4) for k, v in per.network(x).items())
    per = Perception.load(path, threads=1, int8=False)  # the float dense network traces too
    with torch.inference_mode():
        eager = per.model(x)
    assert all(torch.allclose(v, eager[k], atol=1e-4, rtol=1e-4) for k, v in per.network(x).items())
    assert (per(frame).conf > 0.5).sum() >= 10


def test_shipped_dense_joint_model_tracks_and_labels_people():
    """drone_agent/weights/dense_joint.pt: ActivityNet on a dense-baseline detector (model card)."""
    path = DEFAULT_WEIGHTS.parent / "dense_joint.pt"
    assert path.stat().st_size < 10 * 2**20
    ckpt, _ = read_checkpoint(path)
    assert ckpt["model"] == "joint" and ckpt["config"]["detector"] == "dense-baseline" and "train" not in ckpt
    dense = read_checkpoint(DEFAULT_WEIGHTS.parent / "dense.pt")[0]["state_dict"]  # same detector shape, older weights
    assert all(ckpt["state_dict"]["poinet." + k].shape == v.shape for k, v in dense.items())
    per = Perception.load(path, threads=1)
    assert per.model.KIND == "dense-baseline" and per.model_id.startswith("joint-w0.5-")
    assert per.int8 is not None and ckpt["int8"]["relu6"] == "fused"  # an int8 network, ReLU6 fused
    frame = cv2.imread(str(Path(__file__).resolve().parents[2] / "docs" / "synth_sample.jpg"), cv2.IMREAD_COLOR)
    for _ in range(3):  # a track is born after min_hits frames
        det = per(frame)
    assert (det.track >= 0).sum() >= 10 and det.primary_p.shape == (len(det.xyxy), 5)
    np.testing.assert_allclose(det.primary_p.sum(1), 1.0, atol=1e-4)


def test_frames_shrink_by_area_beyond_two_times_and_bilinearly_below():
    import cv2

    from drone_agent.perception.frames import resize_to

    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (544, 960, 3), dtype=np.uint8)
    assert resize_to(img, (960, 544), 1.0) is img  # its own size: untouched
    np.testing.assert_array_equal(resize_to(img, (768, 435), 0.8), cv2.resize(img, (768, 435), interpolation=cv2.INTER_LINEAR))
    np.testing.assert_array_equal(resize_to(img, (320, 181), 1 / 3), cv2.resize(img, (320, 181), interpolation=cv2.INTER_AREA))
