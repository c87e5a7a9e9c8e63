import numpy as np
import pytest
import torch

from common.errors import ConfigError
from drone_agent.data.okutama import OKUTAMA_TEST_VIDEOS
from drone_agent.perception.activity import ActivityConfig, ActivityNet
from drone_agent.training.activity_stage import ActivityCache, sample_windows, train_activity, window_loss
from drone_agent.training.joint import JointLossConfig
from tests.training.test_joint import _args, _tiny_dataset, _tiny_detector_checkpoint

torch.set_num_threads(1)


def _cache(seq_lens, channels=3, m=4, seed=0):
    rng = np.random.default_rng(seed)
    n = int(sum(seq_lens))
    xyxy = np.tile([10.0, 10.0, 20.0, 30.0], (n, 1)).astype(np.float32) + rng.normal(0, 1, (n, 4)).astype(np.float32)
    lens = np.asarray(seq_lens, np.int64)
    return ActivityCache(
        crops=torch.from_numpy(rng.normal(0, 1, (n, channels, m, m))).half(),
        xyxy=torch.from_numpy(xyxy), prev=torch.from_numpy(xyxy - 1.0),
        conf=torch.from_numpy((rng.random(n) > 0.5).astype(np.float32)),
        primary=torch.from_numpy(rng.integers(-1, 5, n)), secondary=torch.from_numpy(rng.integers(-1, 8, n)),
        seq_start=np.concatenate([[0], np.cumsum(lens)[:-1]]), seq_len=lens,
    )


def test_windows_stay_inside_one_sequence_longest_first():
    cache = _cache([2, 10, 1, 5])
    idx = sample_windows(cache, 200, 4, np.random.default_rng(1))
    assert idx.shape == (200, 4)
    lens = (idx >= 0).sum(1)
    assert (np.diff(lens) <= 0).all() and set(lens.tolist()) <= {1, 2, 4}
    seq_of = np.repeat(np.arange(4), cache.seq_len)
    for row, n in zip(idx, lens):
        live = row[:n]
        assert (np.diff(live) == 1).all() and len(set(seq_of[live].tolist())) == 1
    starts_in_long = {int(r[0]) for r in idx if seq_of[r[0]] == 1}
    assert starts_in_long == set(range(2, 9))  # all 7 windows of the 10-step sequence are drawn


def _primary_losses(net, cache, steps):
    """Adam steps on windows of the cache; the primary-action loss of each."""
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    rng = np.random.default_rng(0)
    losses = []
    for _ in range(steps):
        loss, parts = window_loss(net, cache, sample_windows(cache, 32, 4, rng), JointLossConfig())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(parts["primary"])
    return losses


def test_window_loss_learns_a_separable_action():
    """Primary = 1 where the crop's mean is positive, 0 where negative: the loss must fall."""
    torch.manual_seed(0)
    cache = _cache([6] * 40, channels=4, m=4)  # 3 feature channels + the attention channel (unused here)
    sign = cache.crops[:, :3].float().mean((1, 2, 3)) > 0
    cache = ActivityCache(**{**cache.__dict__, "primary": sign.long(), "conf": sign.float()})
    net = ActivityNet(ActivityConfig(feat_channels=3, crop_size=4, attention=False, hidden=8, enc_channels=4, max_steps=4))
    losses = _primary_losses(net, cache, 60)
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:5])


def test_train_activity_writes_a_joint_checkpoint_that_runs(tmp_path):
    from drone_agent.perception.pipeline import JointPerception, Perception, read_checkpoint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")
    args = _args(tmp_path, chunk=4, batch=4)
    args.out, args.max_steps = str(tmp_path / "act.pt"), 3
    assert train_activity(args) == 0
    ckpt, _ = read_checkpoint(tmp_path / "act.pt")
    det = torch.load(tmp_path / "det.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(ckpt["state_dict"]["poinet." + k], v) for k, v in det.items())  # POINet untouched
    meta = ckpt["meta"]
    assert meta["stage"] == "activity" and meta["steps"] == 3 and meta["observations"] > 0 and meta["frames"] == 8
    assert (tmp_path / "act_curve.png").is_file()
    p = Perception.load(tmp_path / "act.pt", threads=1)
    assert isinstance(p, JointPerception)
    assert p(np.zeros((64, 96, 3), np.uint8)).primary_p is not None
    ckpt = read_checkpoint(tmp_path / "act.pt")[0]
    ckpt["config"]["post"]["runtime"]["det_weight"] = 0.3  # a tuned setting
    torch.save(ckpt, tmp_path / "tuned.pt")
    args.init = str(tmp_path / "tuned.pt")  # a joint checkpoint can start the joint stage
    from drone_agent.training.joint import train_joint

    args.out = str(tmp_path / "joint.pt")
    args.max_steps = 1
    assert train_joint(args) == 0
    assert read_checkpoint(tmp_path / "joint.pt")[0]["config"]["post"]["runtime"]["det_weight"] == 0.3  # kept from --init


def test_activity_stage_on_the_dense_detector_gives_a_joint_model_that_runs_and_exports(tmp_path):
    import json

    from drone_agent.cli import main as cli_main
    from drone_agent.perception.pipeline import Perception, read_checkpoint
    from drone_agent.training.joint import train_joint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt", kind="dense-baseline")
    args = _args(tmp_path, chunk=4, batch=4)
    args.out, args.max_steps = str(tmp_path / "act.pt"), 2
    assert train_activity(args) == 0
    ckpt, _ = read_checkpoint(tmp_path / "act.pt")
    assert ckpt["model"] == "joint" and ckpt["config"]["detector"] == "dense-baseline"
    det = torch.load(tmp_path / "det.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(ckpt["state_dict"]["poinet." + k], v) for k, v in det.items())  # the detector untouched
    p = Perception.load(tmp_path / "act.pt", threads=1)
    assert p.model.KIND == "dense-baseline"
    assert p(np.random.default_rng(0).integers(0, 255, (64, 96, 3), np.uint8)).primary_p is not None
    args.init, args.out, args.max_steps = str(tmp_path / "act.pt"), str(tmp_path / "joint.pt"), 1
    with pytest.raises(ConfigError, match="POINet detector"):  # the joint stage's losses are POINet's
        train_joint(args)
    assert cli_main(["export", "--weights", str(tmp_path / "act.pt"), "--out", str(tmp_path / "a.onnx")]) == 0
    side = json.loads((tmp_path / "a.onnx.json").read_text())
    assert side["outputs"] == ["features", "obj_logits", "ctr_logits", "ltrb"] and side["max_abs_diff"] < 1e-3


def test_train_activity_bad_arguments(tmp_path):
    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")
    with pytest.raises(ConfigError, match="resume"):
        train_activity(_args(tmp_path, resume=True))
    with pytest.raises(ConfigError, match="time-budget"):
        train_activity(_args(tmp_path))
    args = _args(tmp_path, chunk=1)
    args.max_steps = 1
    with pytest.raises(ConfigError, match="chunk"):
        train_activity(args)
    _tiny_dataset(tmp_path / "t", name=sorted(OKUTAMA_TEST_VIDEOS)[0])
    args = _args(tmp_path, data=tmp_path / "t")
    args.max_steps = 1
    with pytest.raises(ConfigError, match="train split"):
        train_activity(args)


def test_activity_stage_from_the_command_line(tmp_path):
    from drone_agent.cli import main as cli_main
    from drone_agent.perception.pipeline import read_checkpoint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")
    out = tmp_path / "a.pt"
    assert cli_main(["train", "--stage", "activity", "--data", str(tmp_path / "d"), "--out", str(out), "--init",
                     str(tmp_path / "det.pt"), "--max-steps", "2", "--batch", "4", "--chunk", "4", "--max-frames", "6",
                     "--clip-len", "3", "--hidden", "8", "--enc-channels", "4", "--threads", "1", "--no-progress"]) == 0
    meta = read_checkpoint(out)[0]["meta"]
    assert meta["steps"] == 2 and meta["frames"] == 6 and meta["clip_len"] == 3


def test_input_size_sets_the_cached_detector_runs_and_the_model_input(tmp_path, capsys):
    from drone_agent.cli import main as cli_main
    from drone_agent.perception.pipeline import read_checkpoint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")

    def run(out: str, size: str) -> int:
        return cli_main(["train", "--stage", "activity", "--data", str(tmp_path / "d"), "--out", str(tmp_path / out),
                         "--init", str(tmp_path / "det.pt"), "--max-steps", "1", "--batch", "4", "--chunk", "4",
                         "--max-frames", "6", "--clip-len", "3", "--hidden", "8", "--enc-channels", "4", "--threads", "1",
                         "--no-progress", "--input-size", size])

    assert run("a.pt", "64x32") == 0
    assert read_checkpoint(tmp_path / "a.pt")[0]["config"]["input_wh"] == [64, 32]
    assert run("b.pt", "60x32") == 2  # not multiples of 32: one line
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "multiples of 32" in err[0]
    assert cli_main(["train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "c.pt"), "--input-size", "64x32"]) == 2
    assert "--input-size" in capsys.readouterr().err  # an activity-stage option, refused by the detector stage


def test_runs_with_another_seed_share_a_cache_through_cache_seed(tmp_path, capsys):
    from drone_agent.cli import main as cli_main
    from drone_agent.perception.pipeline import read_checkpoint

    _tiny_dataset(tmp_path / "d")
    _tiny_detector_checkpoint(tmp_path / "det.pt")
    cache = tmp_path / "cache.pt"

    def run(out: str, *extra: str) -> int:
        return cli_main(["train", "--stage", "activity", "--data", str(tmp_path / "d"), "--out", str(tmp_path / out),
                         "--init", str(tmp_path / "det.pt"), "--max-steps", "1", "--batch", "4", "--chunk", "4",
                         "--clip-len", "3", "--hidden", "8", "--enc-channels", "4", "--threads", "1", "--no-progress",
                         "--cache", str(cache), *extra])

    assert run("a.pt") == 0
    built = cache.stat().st_mtime_ns
    assert run("b.pt", "--seed", "1", "--cache-seed", "0") == 0
    assert cache.stat().st_mtime_ns == built  # loaded, not rebuilt
    meta = read_checkpoint(tmp_path / "b.pt")[0]["meta"]
    assert meta["seed"] == 1 and meta["cache_seed"] == 0
    assert run("c.pt", "--seed", "1") == 2  # another seed's jitter: a different cache, refused in one line
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drone-agent train: expected the activity cache")
