"""No torch on the drone: with torch (and the other training extras) made unimportable, `drone-agent
detect` and the agent run the shipped model, and the agent's first report comes within seconds."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
BLOCKED = ("torch", "torchvision", "tqdm", "matplotlib", "pycocotools", "onnx")
BLOCKER = textwrap.dedent(f"""
    import sys
    from importlib.abc import MetaPathFinder

    class _Blocked(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in {BLOCKED!r}:
                raise ModuleNotFoundError(f"No module named {{name!r}} (blocked: not on the drone)", name=name)
            return None

    sys.meta_path.insert(0, _Blocked())
""")


def _env(tmp_path: Path) -> dict:
    site = tmp_path / "blocker"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(BLOCKER)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), str(ROOT)]), "OMP_NUM_THREADS": "1"}


def test_the_blocker_blocks(tmp_path):
    out = subprocess.run([sys.executable, "-c", "import torch"], env=_env(tmp_path), capture_output=True, text=True, timeout=60)
    assert out.returncode != 0 and "blocked: not on the drone" in out.stderr


def test_detect_without_torch(tmp_path):
    out_dir = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "drone_agent.cli", "detect", "--source", "synthetic:3", "--max-frames", "3",
                           "--out", str(out_dir), "--threads", "1"], cwd=ROOT, env=_env(tmp_path), capture_output=True,
                          text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = [json.loads(x) for x in (out_dir / "detections.jsonl").read_text().splitlines()]
    assert len(lines) == 3 and sum(len(x["people"]) for x in lines) > 0
    assert any("primary" in p for x in lines for p in x["people"])  # ActivityNet ran too
    assert (out_dir / "synthetic_3.mp4").is_file()


AGENT = textwrap.dedent("""
    import sys, threading, time
    t_start = time.monotonic()
    from common.report import decode_report
    from common.zenoh_config import ZenohSettings
    from drone_agent.config import AgentConfig
    from drone_agent.run import run_agent
    from tests.doubles import FakeNode

    class Node(FakeNode):
        first_s = None
        def put_report(self, payload, *args, **kwargs):
            if Node.first_s is None:
                Node.first_s = time.monotonic() - t_start
            return super().put_report(payload, *args, **kwargs)

    node = Node()
    config = AgentConfig(uav_id="d1", source="synthetic:2", zenoh=ZenohSettings(connect=("tcp/127.0.0.1:7447",)),
                         duration_s=float(sys.argv[1]), threads=1)
    assert run_agent(config, threading.Event(), node=node) == 0
    reports = [decode_report(p) for p in node.reports]
    bad = sorted(m for m in sys.modules if m.split(".")[0] in ("torch", "tqdm", "matplotlib", "pycocotools", "onnx"))
    print(len(reports), sum(len(r.people) for r in reports), round(Node.first_s, 2), ",".join(bad) or "-")
""")


def test_agent_without_torch_reports_soon(tmp_path):
    proc = subprocess.run([sys.executable, "-c", AGENT, "4"], cwd=ROOT, env=_env(tmp_path), capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr[-2000:]
    reports, people, first_s, bad = proc.stdout.split()
    assert int(reports) > 0 and int(people) > 0 and bad == "-"
    # 5 s on an idle 2-core CPU (scripts/bench_first_report.py); generous here, beside a busy test suite
    assert float(first_s) < 30.0, f"first report after {first_s} s"
