"""`drone-agent export --out FILE.onnx.zip`: the model file, loadable by run / detect, the same people as the shipped one."""

from __future__ import annotations

import numpy as np

from drone_agent import cli
from drone_agent.onboard.loader import load
from drone_agent.onboard.model_file import read_model


def test_export_writes_a_model_file_that_loads(tmp_path, capsys):
    out = tmp_path / "m.onnx.zip"
    assert cli.main(["export", "--out", str(out), "--no-int8"]) == 0
    assert "max |onnx - torch|" in capsys.readouterr().out
    model = read_model(out)
    assert set(model.graphs) == {"detector", "refiner", "activity"}
    assert all(d <= 1e-3 for d in model.settings["export"]["max_abs_diff"].values())
    from drone_agent.data.synth import SceneStream

    img = SceneStream(11).advance_to(1.0).image
    a, b = load(str(out), threads=1)(img), load(None, threads=1, int8=False)(img)
    np.testing.assert_allclose(a.xyxy, b.xyxy, atol=1e-3)


def test_export_refuses_size_for_a_model_file(tmp_path, capsys):
    assert cli.main(["export", "--out", str(tmp_path / "m.onnx.zip"), "--size", "640x352"]) == 2
    assert "expected no --size for a model file" in capsys.readouterr().err
