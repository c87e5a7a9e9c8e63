"""The int8 detector network (onnxruntime static QDQ): close to the float one, picked at start-up only
where it can be faster, and said once."""

from __future__ import annotations

import logging

import numpy as np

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
