"""The on-board pipeline (onnxruntime) against the torch one: the same people, boxes, tracks and
actions frame by frame, and det AP50 / action mAPs within 0.01 on a synthetic set made here; the
shipped model file is the export of the shipped weights."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from drone_agent import cli
from drone_agent.onboard.loader import load
from drone_agent.onboard.model_file import DEFAULT_MODEL, SETTINGS, read_model
from drone_agent.perception.frames import file_sha256
from drone_agent.perception.pipeline import DEFAULT_WEIGHTS, Perception


@pytest.fixture(scope="module")
def synth_set(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "set"
    assert cli.main(["synth", "--out", str(root), "--videos", "3", "--frames", "12", "--seed", "7", "--split", "test"]) == 0
    return root


@pytest.fixture(scope="module")
def pipelines():
    return load(None, threads=1, int8=False), Perception.load(None, threads=1, int8=False)


def test_shipped_model_file_is_the_export_of_the_shipped_weights():
    model = read_model(DEFAULT_MODEL)
    assert model.settings["source"]["sha256"] == file_sha256(DEFAULT_WEIGHTS), \
        "drone_agent/weights/default.onnx.zip is stale: drone-agent export --out drone_agent/weights/default.onnx.zip"
    assert model.settings["kind"] == "joint" and {"detector", "detector_int8", "activity"} <= set(model.graphs)


def test_frame_by_frame_the_same_people(pipelines):
    from drone_agent.data.synth import SceneStream

    ort_p, torch_p = pipelines
    ort_p.reset()
    torch_p.reset()
    stream = SceneStream(3)
    people = 0
    for i in range(8):
        img = stream.advance_to(0.1 * i).image
        a, b = ort_p(img), torch_p(img)
        assert len(a) == len(b)
        people += len(a)
        np.testing.assert_allclose(a.xyxy, b.xyxy, atol=0.05)
        np.testing.assert_allclose(a.conf, b.conf, atol=1e-3)
        np.testing.assert_array_equal(a.track, b.track)
        np.testing.assert_allclose(a.primary_p, b.primary_p, atol=1e-3)
        np.testing.assert_allclose(a.secondary_p, b.secondary_p, atol=1e-3)
    assert people > 0


def test_scores_within_a_hundredth_of_torch(pipelines, synth_set):
    from drone_agent.training.evaluate import evaluate_model

    ort_p, torch_p = pipelines
    a = evaluate_model(synth_set, ort_p, progress=False)
    b = evaluate_model(synth_set, torch_p, progress=False)
    assert b["det_ap50"] > 0.1  # people were found: the comparison means something
    for key in ("det_ap50", "primary_map", "secondary_map"):
        assert abs(a[key] - b[key]) <= 0.01, (key, a[key], b[key])


def test_a_corrupt_model_file_is_one_clear_error(tmp_path):
    from common.errors import WeightsError

    bad = tmp_path / "bad.onnx.zip"
    with zipfile.ZipFile(bad, "w") as z:
        z.writestr(SETTINGS, json.dumps({"format": "something-else/9"}))
    with pytest.raises(WeightsError, match="expected a model file of format"):
        load(str(bad))
    with pytest.raises(WeightsError, match="missing path"):
        load(str(tmp_path / "none.onnx.zip"))


def test_a_provider_this_onnxruntime_lacks_is_one_clear_error():
    import onnxruntime as ort

    from common.errors import ConfigError

    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime has CUDA")
    with pytest.raises(ConfigError, match="expected onnxruntime with CUDAExecutionProvider for --provider cuda"):
        load(None, provider="cuda")
