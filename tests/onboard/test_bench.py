"""`drone-agent bench`: the on-board pipeline and a compare graph, interleaved, in the JSON keys the issue names."""

from __future__ import annotations

import json

from drone_agent import cli
from tests.onboard.test_yolo import yolo_graph


def test_bench_writes_pipeline_compare_cpu_and_stages(tmp_path, capsys):
    graph = yolo_graph(tmp_path / "tiny.onnx")
    out = tmp_path / "b.json"
    assert cli.main(["bench", "--json", str(out), "--threads", "1", "--rounds", "3", "--warmup", "1", "--frames", "2",
                     "--compare", str(graph)]) == 0
    res = json.loads(out.read_text())
    assert res["pipeline_ms_median"] > 0 and set(res["compare"]) == {"tiny.onnx"} and res["compare"]["tiny.onnx"] > 0
    assert res["ratio"]["tiny.onnx"] > 0 and res["ratio_per_round_median"]["tiny.onnx"] > 0 and res["cpu"] and res["compare_input_wh"] == {"tiny.onnx": [96, 64]}
    assert {"prepare", "detector", "boxes", "activity", "report"} <= set(res["stages"])  # the shipped model has no refiner
    assert sum(res["stages"].values()) <= res["pipeline_ms_median"] * 3  # stages are parts of the pipeline
    assert res["people_mean"] > 0 and res["report_bytes_mean"] > 0
    assert "pipeline" in capsys.readouterr().out


def test_bench_refuses_a_missing_compare_graph(tmp_path, capsys):
    assert cli.main(["bench", "--json", str(tmp_path / "b.json"), "--compare", str(tmp_path / "none.onnx")]) == 2
    assert "compare graph" in capsys.readouterr().err


def test_sessions_spin_only_while_they_run(tmp_path):
    """Intra-op threads spin between the ops of a run (waking a sleeping thread for each small op costs
    more than the op) and stop when it ends: idle threads that spin take the cores from the next
    session (the pipeline's graphs and the bench's compare graphs share the CPU)."""
    from drone_agent.onboard import sessions

    opts = sessions.session(yolo_graph(tmp_path / "tiny.onnx").read_bytes(), threads=2).get_session_options()
    assert opts.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert opts.get_session_config_entry("session.force_spinning_stop") == "1"
