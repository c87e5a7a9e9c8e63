"""`drone-agent export --out FILE.onnx.zip`: the model file, loadable by run / detect, the same people as the shipped one."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from common.errors import WeightsError
from drone_agent import cli
from drone_agent.onboard.loader import load
from drone_agent.onboard.model_file import read_model, write_model


def test_export_writes_a_model_file_that_loads(tmp_path, capsys):
    out = tmp_path / "m.onnx.zip"
    assert cli.main(["export", "--out", str(out), "--no-int8", "--size", "640x350"]) == 0  # default input 640 x 352
    assert "max |onnx - torch|" in capsys.readouterr().out
    model = read_model(out)
    assert set(model.graphs) == {"detector", "activity"} and model.settings["input_wh"] == [640, 352]  # no refiner in it
    assert all(d <= 1e-3 for d in model.settings["export"]["max_abs_diff"].values())
    graph = onnx.load_from_string(model.graphs["detector"]).graph  # the moments decoder reads S only: no R, no R head
    assert [o.name for o in graph.output] == ["features", "seg_prob"] and not any("reg_head" in n.name for n in graph.node)
    from drone_agent.data.synth import SceneStream

    img = SceneStream(11).advance_to(1.0).image
    mine = load(str(out), threads=1)
    assert mine.input_wh == (640, 352)
    a, b = mine(img), load(None, threads=1, int8=False, input_wh=(640, 352))(img)
    assert len(a) == len(b)
    np.testing.assert_allclose(a.xyxy, b.xyxy, atol=1e-3)


def test_a_model_with_a_box_refiner_exports_it_and_gives_the_torch_people(tmp_path, capsys):
    from drone_agent.data.synth import SceneStream
    from drone_agent.perception.pipeline import Perception

    weights = "drone_agent/weights/poinet.pt"  # POINet + its two-box refiner
    out = tmp_path / "pn.onnx.zip"
    assert cli.main(["export", "--weights", weights, "--out", str(out), "--no-int8"]) == 0
    assert set(read_model(out).graphs) == {"detector", "refiner"}
    img = SceneStream(11).advance_to(1.0).image
    a, b = load(str(out), threads=1)(img), Perception.load(weights, threads=1, int8=False)(img)
    assert len(a) == len(b) > 0
    np.testing.assert_allclose(a.xyxy, b.xyxy, atol=1e-3)


def test_a_decoder_that_reads_r_on_a_graph_without_it_is_refused_at_load(tmp_path):
    out = tmp_path / "m.onnx.zip"
    assert cli.main(["export", "--out", str(out), "--no-int8", "--size", "256x160"]) == 0
    model = read_model(out)
    settings = {k: v for k, v in model.settings.items() if k not in ("format", "graphs")}
    settings["post"]["box"]["decoder"] = "corners"
    bad = tmp_path / "bad.onnx.zip"
    write_model(bad, settings, model.graphs)
    with pytest.raises(WeightsError, match="R output"):
        load(str(bad), threads=1)


def test_a_checkpoint_whose_decoder_reads_r_exports_it(tmp_path):
    import torch

    ckpt = torch.load("drone_agent/weights/poinet.pt", map_location="cpu", weights_only=True)
    ckpt["config"]["post"]["box"]["decoder"] = "corners"  # the paper's Alg. 2: corners from R
    torch.save(ckpt, tmp_path / "corners.pt")
    out = tmp_path / "c.onnx.zip"
    assert cli.main(["export", "--weights", str(tmp_path / "corners.pt"), "--out", str(out), "--no-int8", "--size", "256x160"]) == 0
    graph = onnx.load_from_string(read_model(out).graphs["detector"]).graph
    assert [o.name for o in graph.output] == ["features", "seg_prob", "reg"]
    assert load(str(out), threads=1)(np.full((160, 256, 3), 90, np.uint8)).xyxy.shape[1] == 4
