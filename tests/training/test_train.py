"""Detector training: a tiny overfit, the train command's checkpoints, resume and curve."""

import numpy as np
import pytest
import torch

from drone_agent.cli import main as cli_main
from drone_agent.perception.pipeline import Perception, read_checkpoint
from drone_agent.perception.poinet import POINet, POINetConfig
from drone_agent.training.base import curve_png_path, lr_at
from drone_agent.training.detector_stage import strip_training_state
from drone_agent.training.losses import poinet_loss
from drone_agent.training.targets import encode_targets

torch.set_num_threads(1)


def blob_frame(rng: np.random.Generator, wh=(96, 64), n=3):
    """A bright noisy frame with n dark person-like blobs and their boxes."""
    w, h = wh
    img = np.clip(rng.normal(170, 12, (h, w, 3)), 0, 255).astype(np.uint8)
    boxes = []
    for _ in range(n):
        bw, bh = int(rng.integers(5, 9)), int(rng.integers(12, 20))
        x0, y0 = int(rng.integers(0, w - bw)), int(rng.integers(0, h - bh))
        img[y0:y0 + bh, x0:x0 + bw] = (40, 30, 60)
        boxes.append([x0, y0, x0 + bw, y0 + bh])
    return img, np.array(boxes, np.float32)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    """A data set in the Okutama-Action layout: one train video, one test video."""
    import cv2

    from drone_agent.data.okutama import make_label, write_label_file

    root = tmp_path_factory.mktemp("tiny")
    rng = np.random.default_rng(0)
    for video, frames in (("1.1.1", 4), ("1.1.8", 1)):  # 1.1.8 is in the official test split
        labels = []
        for f in range(frames):
            img, boxes = blob_frame(rng)
            (root / "Frames" / video).mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(root / "Frames" / video / f"{f}.jpg"), img)
            labels += [make_label(t, tuple(b), f, ("Standing",)) for t, b in enumerate(boxes)]
        write_label_file(root / "Labels" / "MultiActionLabels" / "96x64" / f"{video}.txt", labels)
    return root


def test_tiny_overfit_reduces_the_loss():
    torch.manual_seed(0)
    rng = np.random.default_rng(1)
    net = POINet(POINetConfig(width=0.5, lateral_channels=8, head_channels=8)).train()
    imgs, segs, regs = [], [], []
    for _ in range(2):
        img, boxes = blob_frame(rng, (64, 64))
        seg, reg = encode_targets(boxes, (16, 16), 4)
        imgs.append(torch.from_numpy(img[:, :, ::-1].copy()).permute(2, 0, 1).float() / 255)
        segs.append(torch.from_numpy(seg)[None])
        regs.append(torch.from_numpy(reg))
    x, seg, reg = torch.stack(imgs), torch.stack(segs), torch.stack(regs)
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    losses = []
    for _ in range(25):
        loss = poinet_loss(net(x), seg, reg)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.7 * losses[0], losses


@pytest.mark.parametrize(
    "step, progress, expected",
    [(0, 0.0, 1e-4), (50, 0.0, 5.5e-4), (100, 0.0, 1e-3), (100, 1.0, 5e-5), (100, 0.5, 5.25e-4)],
)
def test_lr_schedule(step, progress, expected, capsys):
    assert lr_at(progress, step, 1e-3, 100, 0.05) == pytest.approx(expected)


def _train(data, out, *extra):
    detector = "--stage" not in extra or extra[list(extra).index("--stage") + 1] == "detector"
    crops = ["--size", "64", "--workers", "0"] if detector else []  # options of the detector stage only
    return cli_main(["train", "--data", str(data), "--out", str(out), "--batch", "2", *crops,
                     "--threads", "1", "--log-every", "1", "--no-progress", *extra])


def _refused(capsys, code, match, *args):
    """The train command refuses: exit ``code``, one line on stderr naming the fault."""
    capsys.readouterr()
    assert _train(*args) == code
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drone-agent train: ") and match in err[0], err


def test_training_flushes_subnormal_floats(tiny_data, tmp_path):
    if not torch.set_flush_denormal(False):  # other tests' training runs set it
        pytest.skip("this CPU cannot flush subnormal floats")
    try:
        tiny = torch.tensor([1e-40])
        assert float(tiny * 1.0) > 0  # a subnormal float, kept
        assert _train(tiny_data, tmp_path / "w.pt", "--max-steps", "1") == 0
        assert float(tiny * 1.0) == 0.0  # flushed to zero by the training run
    finally:
        torch.set_flush_denormal(False)  # the default, for the other tests


def test_person_balanced_s_loss_trains_and_is_recorded(tiny_data, tmp_path):
    out = tmp_path / "w.pt"
    assert _train(tiny_data, out, "--max-steps", "2", "--seg-loss", "balanced") == 0
    ckpt, _ = read_checkpoint(out)
    assert ckpt["meta"]["seg_loss"] == "balanced" and np.isfinite([c["loss"] for c in ckpt["train"]["curve"]]).all()


def test_extra_data_joins_the_training_frames(tiny_data, tmp_path):
    out = tmp_path / "w.pt"
    assert _train(tiny_data, out, "--max-steps", "1", "--extra-data", str(tiny_data), "--extra-repeat", "3") == 0
    meta = read_checkpoint(out)[0]["meta"]["data"]
    assert meta["frames"] == 4 and [(e["frames"], e["repeat"]) for e in meta["extra"]] == [(4, 3)]


def test_extra_data_belongs_to_the_detector_stage(tiny_data, tmp_path, capsys):
    _refused(capsys, 2, "--extra-data", tiny_data, tmp_path / "a.pt", "--stage", "activity",
             "--init", str(tmp_path / "none.pt"), "--extra-data", str(tiny_data))


def test_train_checkpoint_resume_and_curve(tiny_data, tmp_path):
    out = tmp_path / "w.pt"
    assert _train(tiny_data, out, "--max-steps", "2", "--lr", "1e-3") == 0
    ckpt, _ = read_checkpoint(out)
    assert ckpt["model"] == "poinet" and ckpt["config"]["width"] == 0.5 and ckpt["config"]["stride"] == 4
    assert ckpt["classes"]["primary"][0] == "Standing" and ckpt["classes"]["secondary"][-1] == "none"
    meta = ckpt["meta"]
    assert meta["steps"] == 2 and meta["data"]["frames"] == 4 and meta["data"]["videos"] == 1
    assert meta["command"].startswith("drone-agent") and meta["wall_s"] > 0 and meta["device"] == "cpu"
    assert ckpt["train"]["step"] == 2 and curve_png_path(out).is_file()
    assert _train(tiny_data, out, "--max-steps", "4", "--resume", "--lr", "1e-3") == 0
    resumed, _ = read_checkpoint(out)
    steps = [c["step"] for c in resumed["train"]["curve"]]
    assert resumed["meta"]["steps"] == 4 and steps == sorted(steps) and steps[0] == 1 and steps[-1] == 4
    assert resumed["train"]["optimizer"]["state"]  # Adam moments carried over
    shipped = tmp_path / "ship.pt"
    strip_training_state(out, shipped)
    assert "train" not in read_checkpoint(shipped)[0] and shipped.stat().st_size < out.stat().st_size
    det = Perception.load(shipped, threads=1)(np.zeros((64, 96, 3), np.uint8))
    assert det.xyxy.shape[1] == 4


def test_dense_baseline_trains_and_runs(tiny_data, tmp_path):
    out = tmp_path / "b.pt"
    assert _train(tiny_data, out, "--max-steps", "2", "--model", "dense-baseline") == 0
    p = Perception.load(out, threads=1)
    assert p.model_id.startswith("dense-baseline-w0.5-")
    det = p(np.full((64, 96, 3), 128, np.uint8))
    assert det.xyxy.shape == (len(det), 4)


def test_bad_arguments(tiny_data, tmp_path, capsys):
    _refused(capsys, 2, "multiple of 32", tiny_data, tmp_path / "x.pt", "--size", "50")
    _refused(capsys, 3, "resume", tiny_data, tmp_path / "none.pt", "--resume")


def test_device_that_is_not_there_is_refused_before_any_work(tiny_data, tmp_path, capsys):
    _refused(capsys, 2, "cpu, cuda or cuda:N", tiny_data, tmp_path / "x.pt", "--device", "tpu")
    _refused(capsys, 2, "only the detector and box-refiner stages", tiny_data, tmp_path / "x.pt", "--stage", "activity", "--device", "cuda")
    if not torch.cuda.is_available():
        for stage in ("detector", "box-refiner"):
            _refused(capsys, 2, "no CUDA", tiny_data, tmp_path / "x.pt", "--stage", stage, "--device", "cuda", "--init", "unread.pt")
    else:
        _refused(capsys, 2, "among the", tiny_data, tmp_path / "x.pt", "--device", f"cuda:{torch.cuda.device_count()}")
    assert not (tmp_path / "x.pt").exists()


def test_init_run_records_its_start_and_scale_range(tiny_data, tmp_path, capsys):
    first = tmp_path / "first.pt"
    assert _train(tiny_data, first, "--max-steps", "2") == 0
    out = tmp_path / "ft.pt"
    assert _train(tiny_data, out, "--max-steps", "2", "--init", str(first), "--scale-range", "0.8", "2.0") == 0
    meta = read_checkpoint(out)[0]["meta"]
    assert meta["scale_range"] == [0.8, 2.0]
    assert meta["init"]["path"] == str(first.resolve()) and meta["init"]["steps"] == 2
    assert meta["init"]["wall_s"] == read_checkpoint(first)[0]["meta"]["wall_s"]  # the start's own training time
    assert _train(tiny_data, out, "--max-steps", "3", "--resume") == 0
    assert read_checkpoint(out)[0]["meta"]["init"]["sha256"] == meta["init"]["sha256"]  # carried through resumes
    _refused(capsys, 2, "scale range", tiny_data, tmp_path / "x.pt", "--scale-range", "2.0", "1.0")


def test_scale_jitter_is_log_uniform_in_range():
    from drone_agent.training.augment import AugmentConfig, random_crop_boxes

    cfg = AugmentConfig(crop_wh=(224, 224), scale_range=(0.5, 2.0), hflip_p=0.0, focus_p=0.0)  # holds the whole frame
    image = np.zeros((100, 100, 3), np.uint8)
    box = np.array([[40.0, 40.0, 60.0, 60.0]])  # 20 px: its side after scaling is 20 x the factor
    rng = np.random.default_rng(0)
    sides = []
    for _ in range(400):
        _, out = random_crop_boxes(image, box, rng, cfg)
        sides.append((out[0, 3] - out[0, 1]) / 20.0)
    s = np.log(np.asarray(sides))
    assert np.log(0.5) - 0.02 <= s.min() and s.max() <= np.log(2.0) + 0.02
    assert abs(np.median(s)) < 0.1  # log-uniform: the median factor is about 1 (uniform would give 1.25, log 0.22)


def test_crop_is_the_scaled_frame_cut_where_the_boxes_say():
    """The crop is resampled from the frame directly; it must match resizing the whole frame, then
    cutting, and the boxes must follow it. A frame painted with one grey level per box checks both."""
    import cv2

    from drone_agent.training.augment import AugmentConfig, random_crop_boxes

    cfg = AugmentConfig(crop_wh=(96, 96), scale_range=(0.6, 2.0), hflip_p=0.0, brightness=0, contrast=0,
                        saturation=0, blur_p=0.0, focus_p=1.0)
    image = np.full((120, 160, 3), 20, np.uint8)
    boxes = np.array([[30, 20, 70, 90], [100, 40, 150, 110]], np.float32)
    for (x0, y0, x1, y1), v in zip(boxes.astype(int), (120, 240)):
        image[y0:y1, x0:x1] = v
    for seed in range(30):
        crop, out = random_crop_boxes(image, boxes, np.random.default_rng(seed), cfg)
        assert crop.shape == (96, 96, 3) and len(out) >= 1
        for b in out:
            x0, y0, x1, y1 = b
            inner = crop[int(np.ceil(y0)) + 2:int(y1) - 2, int(np.ceil(x0)) + 2:int(x1) - 2, 0]
            if inner.size:  # a box's inside holds its own grey level
                assert np.ptp(inner) == 0 and inner[0, 0] in (120, 240)
        s = float(np.exp(np.random.default_rng(seed).uniform(np.log(0.6), np.log(2.0))))
        ref = cv2.resize(image, (round(160 * s), round(120 * s)), interpolation=cv2.INTER_LINEAR)
        # find where the crop sits in the reference: the top-left corner of its content
        hits = [(oy, ox) for oy in range(max(ref.shape[0] - 96, 0) + 1) for ox in range(max(ref.shape[1] - 96, 0) + 1)
                if np.abs(ref[oy:oy + 96, ox:ox + 96].astype(int) - crop[:ref.shape[0] - oy, :ref.shape[1] - ox].astype(int)).max() <= 2]
        assert hits, f"seed {seed}: the crop is no cut of the scaled frame"


def test_weight_average_is_what_the_checkpoint_holds_and_resume_keeps_both(tiny_data, tmp_path, capsys):
    from drone_agent.training.detector_stage import WeightAverage

    net = torch.nn.Linear(2, 1)
    avg = WeightAverage(net, decay=0.5)
    with torch.no_grad():
        net.weight.fill_(1.0)
    before = avg.model.weight.clone()
    avg.update(step=100)  # decay min(0.5, 101 / 110) = 0.5
    assert torch.allclose(avg.model.weight, 0.5 * before + 0.5)
    out = tmp_path / "ema.pt"
    assert _train(tiny_data, out, "--max-steps", "3", "--lr", "1e-2", "--ema", "0.9") == 0
    ckpt, _ = read_checkpoint(out)
    raw = ckpt["train"]["raw_state_dict"]
    key = "seg_head.2.weight"
    assert ckpt["meta"]["ema"] == 0.9 and not torch.equal(raw[key], ckpt["state_dict"][key])
    assert _train(tiny_data, out, "--max-steps", "4", "--resume", "--lr", "1e-2", "--ema", "0.9") == 0
    resumed, _ = read_checkpoint(out)
    assert resumed["meta"]["steps"] == 4 and not torch.equal(resumed["state_dict"][key], ckpt["state_dict"][key])
    _refused(capsys, 2, "--ema", tiny_data, tmp_path / "x.pt", "--ema", "1.0")


def test_recalibrate_bn_sets_the_plain_average_over_the_batches():
    from drone_agent.training.detector_stage import recalibrate_bn

    net = torch.nn.Sequential(torch.nn.Conv2d(3, 2, 1), torch.nn.BatchNorm2d(2)).eval()
    net[1].running_mean.fill_(5.0)  # stale statistics, as an average of weights leaves them
    batches = [torch.randn(4, 3, 8, 8) + k for k in range(3)]
    recalibrate_bn(net, batches)
    with torch.no_grad():
        means = torch.stack([net[0](x).mean(dim=(0, 2, 3)) for x in batches])
    assert torch.allclose(net[1].running_mean, means.mean(0), atol=1e-5)
    assert not net.training and net[1].momentum == 0.1  # left as it was found


def test_box_refiner_stage_keeps_the_rest_of_the_checkpoint(tiny_data, tmp_path, capsys):
    det = tmp_path / "det.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    out = tmp_path / "ref.pt"
    assert _train(tiny_data, out, "--stage", "box-refiner", "--init", str(det), "--max-steps", "3", "--max-frames", "4") == 0
    before, after = read_checkpoint(det)[0], read_checkpoint(out)[0]
    assert after["config"]["box_refiner"] is True and after["meta"]["box_refiner"]["steps"] == 3
    assert after["meta"]["box_refiner"]["device"] == "cpu"
    assert after["meta"]["box_refiner"]["examples"] >= 3  # a jittered copy of every person at least
    for k, v in before["state_dict"].items():  # the detector is frozen
        assert torch.equal(v, after["state_dict"][k]), k
    assert any(k.startswith("box_refiner.") for k in after["state_dict"])
    det_out = Perception.load(out, threads=1)(np.zeros((64, 96, 3), np.uint8))
    assert det_out.xyxy.shape[1] == 4
    _refused(capsys, 2, "--init", tiny_data, tmp_path / "x.pt", "--stage", "box-refiner")


def test_detector_stage_can_start_from_a_checkpoint_with_a_refiner(tiny_data, tmp_path):
    """A shipped poinet.pt holds a refiner: --stage detector --init takes its network and leaves the refiner out."""
    det, ref = tmp_path / "det.pt", tmp_path / "ref.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    assert _train(tiny_data, ref, "--stage", "box-refiner", "--init", str(det), "--max-steps", "1", "--max-frames", "4") == 0
    out = tmp_path / "ft.pt"
    assert _train(tiny_data, out, "--max-steps", "1", "--init", str(ref), "--lr", "0") == 0
    ft, start = read_checkpoint(out)[0], read_checkpoint(det)[0]
    assert not any(k.startswith("box_refiner.") for k in ft["state_dict"]) and not ft["config"].get("box_refiner")
    for k, v in start["state_dict"].items():  # lr 0: the network of --init, unchanged (BN buffers move with the step)
        if v.is_floating_point() and "running" not in k:
            assert torch.equal(v, ft["state_dict"][k]), k


def test_detector_stage_can_start_from_a_joint_checkpoint(tiny_data, tmp_path, capsys):
    """The shipped default is a joint checkpoint: --init takes its detector and leaves ActivityNet out."""
    from drone_agent.perception.activity import ActivityConfig, ActivityNet
    from drone_agent.perception.pipeline import checkpoint_dict

    det = tmp_path / "det.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    start = read_checkpoint(det)[0]
    act = ActivityNet(ActivityConfig(feat_channels=POINetConfig.from_dict(start["config"]).feat_channels, hidden=8, enc_channels=4))
    state = {**{f"poinet.{k}": v for k, v in start["state_dict"].items()}, **{f"activity.{k}": v for k, v in act.state_dict().items()}}
    joint = tmp_path / "joint.pt"
    torch.save(checkpoint_dict("joint", {**start["config"], "activity": act.config.to_dict()}, state, {}), joint)
    out = tmp_path / "ft.pt"
    assert _train(tiny_data, out, "--max-steps", "1", "--init", str(joint), "--lr", "0") == 0
    ft = read_checkpoint(out)[0]
    assert ft["model"] == "poinet" and not any(k.startswith(("activity.", "poinet.")) for k in ft["state_dict"])
    for k, v in start["state_dict"].items():  # lr 0: the detector of --init, unchanged
        if v.is_floating_point() and "running" not in k:
            assert torch.equal(v, ft["state_dict"][k]), k
    dense = tmp_path / "dense.pt"
    torch.save(checkpoint_dict("joint", {**start["config"], "detector": "dense-baseline"}, state, {}), dense)
    _refused(capsys, 3, "to hold a poinet detector, got dense-baseline", tiny_data, tmp_path / "x.pt", "--init", str(dense))


def test_box_refiner_stage_with_a_score_head_and_another_decoder(tiny_data, tmp_path):
    det = tmp_path / "det.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    out = tmp_path / "ref.pt"
    assert _train(tiny_data, out, "--stage", "box-refiner", "--init", str(det), "--max-steps", "3", "--max-frames", "4",
                  "--refiner-score", "--decoder", "both", "--refiner-split", "1.4") == 0
    ckpt = read_checkpoint(out)[0]
    assert ckpt["config"]["refiner_score"] is True and ckpt["config"]["post"]["refiner"]["split"] == 1.4
    # a new refiner is written with the NMS every shipped file uses, not POINetConfig's 1.0 (no NMS at all)
    assert ckpt["config"]["post"]["refiner"]["nms_iou"] == 0.5 and ckpt["config"]["post"]["refiner"]["score_weight"] == 1.0
    assert ckpt["meta"]["box_refiner"]["split"] == 1.4
    assert ckpt["config"]["post"]["box"] == read_checkpoint(det)[0]["config"]["post"]["box"]  # --decoder is for the training proposals
    assert ckpt["meta"]["box_refiner"]["score"] is True and ckpt["meta"]["box_refiner"]["decoder"] == "both"
    assert 0 < ckpt["meta"]["box_refiner"]["matched"] <= ckpt["meta"]["box_refiner"]["examples"]
    assert any(k.startswith("box_refiner.score.") for k in ckpt["state_dict"])
    per = Perception.load(out, threads=1)
    frame = np.zeros((64, 96, 3), np.uint8)
    frame[20:40, 30:36] = 200
    det_out = per(frame)
    assert det_out.xyxy.shape[1] == 4 and np.all((det_out.conf >= 0) & (det_out.conf <= 1))


def test_box_refiner_stage_with_two_hypotheses(tiny_data, tmp_path):
    det = tmp_path / "det.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    out = tmp_path / "ref2.pt"
    assert _train(tiny_data, out, "--stage", "box-refiner", "--init", str(det), "--max-steps", "3", "--max-frames", "4",
                  "--refiner-score", "--refiner-hypotheses", "2", "--refiner-set-nms") == 0
    ckpt = read_checkpoint(out)[0]
    assert ckpt["config"]["refiner_hypotheses"] == 2 and ckpt["meta"]["box_refiner"]["hypotheses"] == 2
    assert ckpt["config"]["post"]["refiner"]["set_nms"] is True
    assert ckpt["state_dict"]["box_refiner.mlp.2.weight"].shape[0] == 8
    per = Perception.load(out, threads=1)
    assert per.model.box_refiner.hypotheses == 2
    frame = np.zeros((64, 96, 3), np.uint8)
    frame[20:40, 30:36] = 200
    det_out = per(frame)
    assert det_out.xyxy.shape[1] == 4 and np.all((det_out.conf >= 0) & (det_out.conf <= 1))


def test_box_refiner_stage_continues_a_refiner(tiny_data, tmp_path, capsys):
    det = tmp_path / "det.pt"
    assert _train(tiny_data, det, "--max-steps", "2") == 0
    _refused(capsys, 2, "--refiner-continue", tiny_data, tmp_path / "x.pt", "--stage", "box-refiner", "--init", str(det), "--refiner-continue")
    first = tmp_path / "ref1.pt"
    assert _train(tiny_data, first, "--stage", "box-refiner", "--init", str(det), "--max-steps", "3", "--max-frames", "4",
                  "--refiner-score", "--refiner-hypotheses", "2") == 0
    # no steps: the refiner comes out as it went in, with its settings, whatever the other --refiner-* options say
    kept = tmp_path / "kept.pt"
    assert _train(tiny_data, kept, "--stage", "box-refiner", "--init", str(first), "--max-steps", "0", "--max-frames", "4",
                  "--refiner-continue", "--refiner-hypotheses", "1", "--refiner-nms-iou", "0.3") == 0
    a, b = read_checkpoint(first)[0], read_checkpoint(kept)[0]
    assert b["config"] == a["config"] and b["config"]["refiner_hypotheses"] == 2
    assert all(torch.equal(v, b["state_dict"][k]) for k, v in a["state_dict"].items())
    assert b["meta"]["box_refiner"]["continued"]["steps"] == 3 and b["meta"]["box_refiner"]["hypotheses"] == 2
    # a new refiner in the same run would not start from those weights
    fresh = tmp_path / "fresh.pt"
    assert _train(tiny_data, fresh, "--stage", "box-refiner", "--init", str(first), "--max-steps", "0", "--max-frames", "4",
                  "--refiner-score", "--refiner-hypotheses", "2") == 0
    c = read_checkpoint(fresh)[0]
    assert any(not torch.equal(v, c["state_dict"][k]) for k, v in a["state_dict"].items() if k.startswith("box_refiner."))
    assert "continued" not in c["meta"]["box_refiner"]


def test_box_refiner_stage_on_the_dense_baseline(tiny_data, tmp_path, monkeypatch):
    import drone_agent.perception.pipeline as pipeline

    det = tmp_path / "dense.pt"
    assert _train(tiny_data, det, "--model", "dense-baseline", "--max-steps", "2") == 0
    out = tmp_path / "dense_ref.pt"
    assert _train(tiny_data, out, "--stage", "box-refiner", "--init", str(det), "--max-steps", "3", "--max-frames", "4",
                  "--refiner-score") == 0
    before, after = read_checkpoint(det)[0], read_checkpoint(out)[0]
    assert after["model"] == "dense-baseline" and after["config"]["box_refiner"] is True
    assert after["meta"]["box_refiner"]["examples"] >= 3
    for k, v in before["state_dict"].items():  # the detector is frozen
        assert torch.equal(v, after["state_dict"][k]), k
    looks = []
    real = pipeline.second_look
    monkeypatch.setattr(pipeline, "second_look", lambda *a: looks.append(a[3].shape) or real(*a))
    frame = np.zeros((64, 96, 3), np.uint8)
    frame[20:40, 30:36] = 200
    per = Perception.load(out, threads=1)
    det_out = per(frame)
    assert det_out.xyxy.shape[1] == 4 and np.all((det_out.conf >= 0) & (det_out.conf <= 1))
    x, _ = per.prepare(frame)
    assert looks == [(x.shape[2] // 4, x.shape[3] // 4)]  # the refiner ran, on the stride-4 objectness map


def test_post_settings_are_written_with_the_checkpoint_and_checked_before_work(tiny_data, tmp_path, capsys):
    out = tmp_path / "w.pt"
    post = '{"box": {"decoder": "moments", "moment_k": 3.6}, "runtime": {"tracker": {"iou_gate": 0.1}, "det_weight": 0.6}}'
    assert _train(tiny_data, out, "--max-steps", "1", "--post", post) == 0
    cfg = read_checkpoint(out)[0]["config"]["post"]
    assert cfg["box"]["decoder"] == "moments" and cfg["box"]["moment_k"] == 3.6 and cfg["box"]["delta"] == 0.9
    assert cfg["runtime"]["tracker"]["iou_gate"] == 0.1 and cfg["runtime"]["tracker"]["min_hits"] == 2
    assert cfg["runtime"]["det_weight"] == 0.6
    for bad, match in (('{"box": {"decoder": "magic"}}', "decoder"), ('{"boxes": {}}', "unknown"),
                       ("not json", "expected --post as JSON"), ('{"box": {"nope": 1}}', "nope")):
        _refused(capsys, 2, match, tiny_data, tmp_path / "bad.pt", "--max-steps", "1", "--post", bad)
    assert not (tmp_path / "bad.pt").exists()


def test_options_of_another_stage_are_refused(tiny_data, tmp_path, capsys):
    _refused(capsys, 2, "--refiner-score", tiny_data, tmp_path / "x.pt", "--refiner-score")
    _refused(capsys, 2, "--ema", tiny_data, tmp_path / "x.pt", "--stage", "box-refiner", "--init", "none.pt", "--ema", "0.9")
    assert not (tmp_path / "x.pt").exists()
