"""The int8 detector network: `drone-agent quantize`, loading, and the fallbacks to the float network."""

import logging

import numpy as np
import pytest
import torch

from common.errors import WeightsError
from drone_agent.cli import main as cli_main
from drone_agent.perception.pipeline import Perception, read_checkpoint
from tests.perception.test_activity import _joint_checkpoint
from tests.perception.test_pipeline import write_ckpt
from tests.training.test_joint import _tiny_dataset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def quantised(tmp_path_factory):
    """(float checkpoint, its int8 copy, a 4-frame data set) of a small POINet."""
    root = tmp_path_factory.mktemp("q")
    data = _tiny_dataset(root / "d", n_frames=4, wh=(128, 96))
    src = write_ckpt(root / "w.pt", seg_bias=1.0)
    assert cli_main(["quantize", "--weights", str(src), "--data", str(data), "--out", str(root / "w8.pt"),
                     "--frames", "4", "--threads", "1"]) == 0
    return src, root / "w8.pt", data


def _frame(seed=0):
    return np.random.default_rng(seed).integers(0, 255, (96, 128, 3), dtype=np.uint8)


def test_quantize_writes_an_int8_copy_that_runs_near_the_float_network(quantised):
    src, out, _ = quantised
    ckpt = read_checkpoint(out)[0]
    entry = ckpt["int8"]
    assert entry["backend"] == "x86" and entry["calibration"]["frames"] == 4
    assert ckpt["state_dict"].keys() == read_checkpoint(src)[0]["state_dict"].keys()  # float weights kept
    p8, p32 = Perception.load(out, threads=1), Perception.load(out, threads=1, int8=False)
    assert p8.int8 is not None and p32.int8 is None
    x, _ = p8.prepare(_frame())
    assert x.is_contiguous() and p32.prepare(_frame())[0].is_contiguous(memory_format=torch.channels_last)
    a, b = p8.network(x), p32.network(x)
    assert p8._traced[tuple(x.shape)] is not None  # the int8 graph traced, and the trace matched it
    assert any(t.dtype == torch.qint8 for t in entry["state_dict"].values() if isinstance(t, torch.Tensor))
    for k in ("features", "seg_logits", "reg"):
        assert a[k].dtype == torch.float32 and a[k].shape == b[k].shape
        err = float((a[k] - b[k]).abs().mean())
        assert 0 < err < 0.1 * float(b[k].abs().mean()) + 1e-3, k  # quantised, and close
    assert len(p8(_frame(1))) > 0  # S is near 1 everywhere (seg_bias): the int8 network finds boxes too


def test_int8_network_falls_back_to_float_when_it_cannot_run(quantised, tmp_path, caplog):
    _, out, _ = quantised
    ckpt = read_checkpoint(out)[0]
    ckpt["state_dict"]["backbone.features.0.0.weight"] += 0.01  # float weights edited after quantising
    torch.save(ckpt, tmp_path / "edited.pt")
    with caplog.at_level(logging.WARNING):
        assert Perception.load(tmp_path / "edited.pt", threads=1).int8 is None
    assert "other float weights" in caplog.text
    ckpt = read_checkpoint(out)[0]
    ckpt["int8"]["backend"] = "no-such-engine"
    torch.save(ckpt, tmp_path / "engine.pt")
    with caplog.at_level(logging.WARNING):
        p = Perception.load(tmp_path / "engine.pt", threads=1)
    assert p.int8 is None and "quantised engine" in caplog.text
    x, _ = p.prepare(_frame())
    assert p.network(x)["features"].shape[1] == p.model.config.feat_channels  # the float network runs


def test_malformed_int8_entries_are_clear_errors(quantised, tmp_path):
    _, out, _ = quantised
    ckpt = read_checkpoint(out)[0]
    ckpt["int8"] = {"backend": "x86"}
    torch.save(ckpt, tmp_path / "no_state.pt")
    with pytest.raises(WeightsError, match="int8 entry"):
        Perception.load(tmp_path / "no_state.pt")
    ckpt = read_checkpoint(out)[0]
    ckpt["int8"]["state_dict"].pop(next(iter(ckpt["int8"]["state_dict"])))
    torch.save(ckpt, tmp_path / "short.pt")
    with pytest.raises(WeightsError, match="int8 state"):
        Perception.load(tmp_path / "short.pt")


def test_quantize_refuses_to_overwrite_its_input(quantised, capsys):
    src, _, data = quantised
    capsys.readouterr()
    assert cli_main(["quantize", "--weights", str(src), "--data", str(data), "--out", str(src), "--threads", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drone-agent quantize: ") and "differ" in err[0]


def test_joint_checkpoint_quantises_its_detector(quantised, tmp_path):
    from drone_agent.perception.pipeline import JointPerception

    _, _, data = quantised
    _joint_checkpoint(tmp_path / "joint.pt")
    assert cli_main(["quantize", "--weights", str(tmp_path / "joint.pt"), "--data", str(data),
                     "--out", str(tmp_path / "joint8.pt"), "--frames", "2", "--threads", "1"]) == 0
    p = Perception.load(tmp_path / "joint8.pt", threads=1)
    assert isinstance(p, JointPerception) and p.int8 is not None
    for seed in range(3):
        det = p(_frame(seed))
        assert det.xyxy.shape[1] == 4 and np.isfinite(det.xyxy).all()


def test_cpu_vnni_flag_is_read_from_cpuinfo(tmp_path):
    from drone_agent.perception.quantize import cpu_has_vnni

    (tmp_path / "vnni").write_text("processor : 0\nflags : fpu avx2 avx512f avx512_vnni\n")
    (tmp_path / "avx2").write_text("processor : 0\nflags : fpu avx2\n")
    (tmp_path / "arm").write_text("processor : 0\nFeatures : fp asimd\n")
    assert cpu_has_vnni(str(tmp_path / "vnni")) is True and cpu_has_vnni(str(tmp_path / "avx2")) is False
    assert cpu_has_vnni(str(tmp_path / "arm")) is None and cpu_has_vnni(str(tmp_path / "none")) is None


def _modules_of(graph_module, kind):
    return [graph_module.get_submodule(n.target) for n in graph_module.graph.nodes
            if n.op == "call_module" and type(graph_module.get_submodule(n.target)).__name__ == kind]


def test_relu6_runs_as_a_fused_conv_relu_capped_at_6(quantised):
    from drone_agent.perception.backbone import MobileNetV2Backbone
    from drone_agent.perception.quantize import relu6_as_relu

    backbone = MobileNetV2Backbone(0.5)
    n_relu6 = sum(isinstance(m, torch.nn.ReLU6) for m in backbone.modules())
    convs = relu6_as_relu(backbone)
    assert n_relu6 > 0 and len(convs) == n_relu6 and convs[0] == "features.0.0"
    assert not any(isinstance(m, torch.nn.ReLU6) for m in backbone.modules())
    assert all(isinstance(backbone.get_submodule(c), torch.nn.Conv2d) for c in convs)

    _, out, _ = quantised
    assert read_checkpoint(out)[0]["int8"]["relu6"] == "fused"
    net = Perception.load(out, threads=1).int8
    assert not _modules_of(net, "ReLU6")
    fused = _modules_of(net, "ConvReLU2d")
    assert len(fused) >= n_relu6
    # the capped outputs: zero point 0 and top code at most 6, so saturation is ReLU6's clamp
    capped = [m for m in fused if m.scale * 255 <= 6 + 1e-6 and m.zero_point == 0]
    assert len(capped) >= n_relu6


def test_older_int8_entries_keep_their_separate_relu6(quantised, tmp_path):
    """An entry without "relu6" was calibrated with an int8 ReLU6 after each conv: it loads as such."""
    from torch.ao.quantization.quantize_fx import convert_fx

    from drone_agent.perception.pipeline import build_detector, load_state
    from drone_agent.perception.quantize import _prepared

    src, out, _ = quantised
    ckpt = read_checkpoint(out)[0]
    net = build_detector(ckpt["model"], ckpt["config"])
    load_state(net, ckpt["state_dict"], "test")
    x, _ = Perception.load(src, threads=1).prepare(_frame())
    prepared = _prepared(net.eval(), x.contiguous(), fuse_relu6=False)
    with torch.no_grad():
        prepared(x.contiguous())
    legacy = convert_fx(prepared)
    ckpt["int8"]["state_dict"] = legacy.state_dict()
    del ckpt["int8"]["relu6"]
    torch.save(ckpt, tmp_path / "s17.pt")
    p = Perception.load(tmp_path / "s17.pt", threads=1)
    assert _modules_of(p.int8, "ReLU6")
    with torch.inference_mode():
        want = legacy(x.contiguous())
    got = p.network(x)
    for k, w in zip(("features", "seg_logits", "reg"), want):
        assert torch.equal(got[k], w), k
    ckpt["int8"]["relu6"] = "sometimes"
    torch.save(ckpt, tmp_path / "bad.pt")
    with pytest.raises(WeightsError, match="relu6"):
        Perception.load(tmp_path / "bad.pt")
