"""scripts/bench_detector.py and scripts/bench_pipeline.py run end to end on the shipped weights (a few runs)."""

from __future__ import annotations

import json
import sys

from drone_agent.perception.pipeline import DEFAULT_WEIGHTS
from tests.scripts import load_script


def test_bench_detector_times_the_eager_fused_and_traced_network(tmp_path, monkeypatch):
    out = tmp_path / "det.json"
    monkeypatch.setattr(sys, "argv", ["bench_detector", "--weights", str(DEFAULT_WEIGHTS.parent / "poinet.pt"),
                                      "--threads", "1", "--runs", "2", "--warmup", "1", "--json", str(out)])
    assert load_script("bench_detector").main() == 0
    res = json.loads(out.read_text())
    for key in ("network_eager_inference_mode", "network_fused_channels_last", "network_traced", "perception_call"):
        assert res[key]["runs"] == 2 and res[key]["median_ms"] > 0, key
    assert res["input"] == [1, 3, 544, 960]


def test_bench_pipeline_eager_and_traced(tmp_path):
    bench = load_script("bench_pipeline")
    for flag, traced in ((["--eager"], False), ([], True)):
        out = tmp_path / f"pipe{traced}.json"
        assert bench.main(["--threads", "1", "--runs", "2", "--json", str(out)] + flag) == 0
        res = json.loads(out.read_text())
        assert res["traced"] is traced and res["full"]["runs"] == 2 and res["people_mean"] >= 8
        assert res["full"]["median_ms"] >= res["detector"]["median_ms"] > 0
