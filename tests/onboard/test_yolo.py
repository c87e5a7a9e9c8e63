"""--yolo: an Ultralytics-format graph (output0 1 x (4 + classes) x N, centre-size boxes in input
pixels) built here with the onnx helper, through detect and the agent with a person class index."""

from __future__ import annotations

import json
import threading

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from common.report import decode_report
from common.zenoh_config import ZenohSettings
from drone_agent import cli
from drone_agent.config import AgentConfig
from drone_agent.onboard.loader import load
from drone_agent.run import NO_TRACK, run_agent
from tests.doubles import FakeNode

IN_W, IN_H = 96, 64
FRAME_WH = (192, 160)  # scale 0.4 into 96 x 64: 77 x 64, 9 px of padding left
# candidates (cx, cy, w, h, class 0 score, class 1 score): a person, its duplicate, a class-0 thing
CANDIDATES = [(48, 32, 20, 30, 0.1, 0.9), (49, 32, 20, 30, 0.1, 0.8), (20, 20, 10, 10, 0.95, 0.01)]
EXPECTED = ((48 - 10 - 9) / 0.4, (32 - 15) / 0.4, (48 + 10 - 9) / 0.4, (32 + 15) / 0.4)


def yolo_graph(path, candidates=CANDIDATES):
    """images (1, 3, 64, 96) -> output0 (1, 6, N): the candidates, plus 0 x the image mean (so the graph reads its input)."""
    import onnx
    from onnx import TensorProto, helper

    table = np.array(candidates, np.float32).T[None]  # (1, 6, N)
    nodes = [
        helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
        helper.make_node("Constant", [], ["zero"], value=helper.make_tensor("z", TensorProto.FLOAT, [], [0.0])),
        helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
        helper.make_node("Constant", [], ["table"], value=onnx.numpy_helper.from_array(table, "t")),
        helper.make_node("Add", ["table", "nothing"], ["output0"]),
    ]
    graph = helper.make_graph(nodes, "tiny-yolo", [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, IN_H, IN_W])],
                              [helper.make_tensor_value_info("output0", TensorProto.FLOAT, [1, 6, len(candidates)])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))
    return path


@pytest.fixture()
def graph(tmp_path):
    return yolo_graph(tmp_path / "tiny.onnx")


def test_people_of_the_person_class_in_frame_pixels_then_tracked(graph):
    per = load(yolo=str(graph), threads=1, person_class=1)
    frame = np.zeros((FRAME_WH[1], FRAME_WH[0], 3), np.uint8)
    first, second = per(frame), per(frame)
    assert len(first) == 1 and first.primary_p is None  # the duplicate went to NMS, the class-0 thing is not a person
    np.testing.assert_allclose(first.xyxy[0], EXPECTED, atol=0.6)
    assert first.conf[0] == pytest.approx(0.9, abs=1e-6)
    assert first.track[0] == -1 and second.track[0] >= 0  # confirmed on its second frame
    people0 = load(yolo=str(graph), threads=1, person_class=0)(frame)
    assert len(people0) == 2 and people0.conf.tolist() == pytest.approx([0.95, 0.1], abs=1e-6)  # by score, 0.1 >= MIN_SCORE


def test_a_person_class_the_model_lacks_is_one_clear_error(graph):
    with pytest.raises(ConfigError, match=r"expected --person-class in \[0, 1\]"):
        load(yolo=str(graph), person_class=2)
    with pytest.raises(ConfigError, match="fixed input"):
        load(yolo=str(graph), input_wh=(640, 640))


def test_detect_with_yolo(graph, tmp_path, capsys):
    img = tmp_path / "f.png"
    cv2.imwrite(str(img), np.zeros((FRAME_WH[1], FRAME_WH[0], 3), np.uint8))
    out = tmp_path / "out"
    assert cli.main(["detect", "--source", str(img), "--out", str(out), "--yolo", str(graph), "--person-class", "1"]) == 0
    line = json.loads((out / "detections.jsonl").read_text().splitlines()[0])
    assert len(line["people"]) == 1 and "primary" not in line["people"][0]
    np.testing.assert_allclose(line["people"][0]["xyxy"], EXPECTED, atol=0.6)
    assert cli.main(["detect", "--source", str(img), "--out", str(out), "--person-class", "1"]) == 2
    assert "expected --person-class only with --yolo" in capsys.readouterr().err


def test_agent_reports_yolo_people_with_tracks_and_ground_positions(graph, tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in range(6):
        cv2.imwrite(str(folder / f"{i:03d}.png"), np.full((FRAME_WH[1], FRAME_WH[0], 3), 10 * i, np.uint8))
    node = FakeNode()
    config = AgentConfig(uav_id="y1", source=str(folder), zenoh=ZenohSettings(connect=("tcp/127.0.0.1:7447",)),
                         source_fps=20.0, max_rate_hz=50.0, lat_deg=35.0, lon_deg=139.0, alt_agl_m=30.0,
                         duration_s=30.0, yolo=str(graph), person_class=1, threads=1)
    assert run_agent(config, threading.Event(), node=node) == 0
    reports = [decode_report(p) for p in node.reports]
    assert reports and all(len(r.people) == 1 for r in reports)
    people = [r.people[0] for r in reports]
    assert all(p.primary is None and p.lat_deg is not None for p in people)
    assert people[-1].track != NO_TRACK  # the tracker confirmed it
