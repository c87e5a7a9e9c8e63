"""scripts/bench_backbones.py runs end to end (tiny sizes, one round): every variant timed under
onnxruntime and traced torch at every size, and a training step of each."""

from __future__ import annotations

import json

from tests.scripts import load_script


def test_bench_backbones_times_every_variant(tmp_path):
    out = tmp_path / "bb.json"
    bench = load_script("bench_backbones")
    assert bench.main(["--threads", "1", "--sizes", "128x96", "64x64", "--rounds", "1", "--runs", "1", "--warmup", "0",
                       "--train-batch", "2", "--train-crop", "64", "--train-runs", "1", "--torch", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    names = ("mobilenetv2-w0.5", "efficientnet-lite0-s32", "efficientnet-lite0-s16")
    assert sorted(res["onnxruntime_fp32"]) == sorted(f"{n} {s}" for n in names for s in ("128x96", "64x64"))
    assert sorted(res["torch_traced_fp32"]) == sorted(res["onnxruntime_fp32"])
    for part in ("onnxruntime_fp32", "torch_traced_fp32"):
        assert all(v["runs"] == 1 and v["median_ms"] > 0 for v in res[part].values()), part
    assert sorted(res["train_step_batch2_crop64"]) == sorted(names)
    assert res["params"]["efficientnet-lite0-s16"] < res["params"]["efficientnet-lite0-s32"]
