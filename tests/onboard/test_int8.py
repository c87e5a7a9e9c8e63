"""The int8 detector network (onnxruntime static QDQ): close to the float one, picked at start-up only
where it can be faster, and said once."""

from __future__ import annotations

import logging

import numpy as np
import onnx
import torch

from drone_agent.onboard import pipeline
from drone_agent.onboard.model_file import DEFAULT_MODEL, read_model
from drone_agent.perception.box_ops import iou_matrix


def test_without_int8_dot_products_float_runs_untimed(monkeypatch, caplog):
    monkeypatch.setattr(pipeline, "cpu_flags", lambda: {"sse2", "avx2", "fma"})
    timed = []
    monkeypatch.setattr(pipeline, "_forward_ms", lambda *a: timed.append(1) or 1.0)
    with caplog.at_level(logging.INFO, logger="drone_agent.onboard.pipeline"):
        _, pick = pipeline.choose_network(read_model(DEFAULT_MODEL), 1, "cpu", (320, 192), True)
    assert pick == "float" and timed == []
    assert [r.message for r in caplog.records if "detector network" in r.message][0].startswith(
        "detector network: float (") and "no int8 dot-product" in caplog.text


def test_with_vnni_the_faster_one_is_picked_and_said_once(monkeypatch, caplog):
    monkeypatch.setattr(pipeline, "cpu_flags", lambda: {"avx512_vnni"})
    with caplog.at_level(logging.INFO, logger="drone_agent.onboard.pipeline"):
        per = pipeline.OnnxPerception(read_model(DEFAULT_MODEL), threads=1, input_wh=(320, 192))
        for _ in range(3):
            per(np.zeros((192, 320, 3), np.uint8))
    said = [r.message for r in caplog.records if "detector network" in r.message]
    assert len(said) == 1 and per.network in said[0] and "int8" in said[0] and "float" in said[0]
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert pipeline.int8_can_win(set())  # unknown CPU: timed


def test_int8_finds_the_people_float_finds():
    from drone_agent.data.synth import SceneStream

    model = read_model(DEFAULT_MODEL)
    f, q = pipeline.OnnxPerception(model, threads=1, int8=False), pipeline.OnnxPerception(model, threads=1)
    q.detector = pipeline.sessions.session(model.graphs["detector_int8"], 1)  # int8 whatever this CPU prefers
    stream = SceneStream(9)
    found = total = 0
    for i in range(4):
        img = stream.advance_to(0.5 * i).image
        a, b = f.detect_raw(img), q.detect_raw(img)
        ref = a.boxes_map[a.scores >= 0.5]
        total += len(ref)
        if len(ref) and len(b.boxes_map):
            found += int((iou_matrix(ref, b.boxes_map).max(axis=1) >= 0.5).sum())
    assert total >= 5 and found >= 0.8 * total, (found, total)


class _Normalised(torch.nn.Module):
    """A network test double: an input normalisation, then two convolutions (as a detector's stem)."""

    def __init__(self, mean, std):
        super().__init__()
        torch.manual_seed(0)
        self.register_buffer("mean", torch.tensor(mean).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std).view(1, 3, 1, 1))
        self.stem = torch.nn.Conv2d(3, 8, 3, stride=2, padding=1)
        self.head = torch.nn.Conv2d(8, 2, 1)

    def forward(self, image):
        return self.head(torch.nn.functional.relu6(self.stem((image - self.mean) / self.std)))


def _quantized(mean, std) -> tuple[bytes, bytes, list[np.ndarray]]:
    from drone_agent.training.onboard_export import _to_onnx, quantize_detector

    graph = _to_onnx(_Normalised(mean, std).eval(), (torch.rand(1, 3, 32, 64),), ["image"], ["out"],
                     {"image": {2: "H", 3: "W"}, "out": {2: "h", 3: "w"}})
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (1, 3, 32, 64)).astype(np.uint8) for _ in range(8)]
    return graph, quantize_detector(graph, [f.astype(np.float32) / 255.0 for f in frames]), frames


def test_an_8_bit_normalisation_lets_the_int8_graph_take_the_frame_bytes():
    from drone_agent.training.onboard_export import uint8_input

    graph, qgraph, frames = _quantized([127 / 255] * 3, [128 / 255] * 3)  # EfficientNet-Lite0's (255 x - 127) / 128
    u8 = uint8_input(qgraph)
    assert u8 is not None
    f, q, b = (pipeline.sessions.session(g, 1) for g in (graph, qgraph, u8))
    assert pipeline.input_dtype(b) == np.uint8 and pipeline.input_dtype(q) == np.float32
    nodes = onnx.load_from_string(u8).graph.node
    assert {n.op_type for n in nodes if "image" in n.input} == {"DequantizeLinear"} and not {"Sub", "Div"} & {n.op_type for n in nodes}
    for p in frames:
        ref = f.run(None, {"image": p.astype(np.float32) / 255.0})[0]
        got, calibrated = b.run(None, {"image": p})[0], q.run(None, {"image": p.astype(np.float32) / 255.0})[0]
        step = np.ptp(ref) / 255.0  # one quantisation step of the output
        assert np.abs(got - ref).max() <= 4 * step and np.abs(got - calibrated).max() <= 4 * step
    # ImageNet's mean and std are not whole bytes: that graph keeps its float input
    assert uint8_input(_quantized([0.485, 0.456, 0.406], [0.229, 0.224, 0.225])[1]) is None


def test_the_shipped_int8_network_takes_the_frame_bytes():
    model = read_model(DEFAULT_MODEL)
    assert pipeline.input_dtype(pipeline.sessions.session(model.graphs["detector_int8"], 1)) == np.uint8
    assert model.settings["export"]["int8_calibration"]["input"] == "uint8"
