"""scripts/soak_field.py, bounded: 3 UAVs x 5 Hz x 9 s through one router kill, no report lost."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "soak_field.py"


def test_short_soak_through_a_router_kill_loses_nothing(tmp_path) -> None:
    out = tmp_path / "soak.json"
    proc = subprocess.run([sys.executable, str(SCRIPT), "--uavs", "3", "--rate", "5", "--duration", "9", "--kills", "1",
                           "--down", "3", "--drain", "30", "--json", str(out),
                           "--work", str(tmp_path / "work")], capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout + proc.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["produced"] >= 3 * 5 * 7 and r["stored"] == r["produced"] and r["lost"] == 0 and r["gs_lost"] == 0
    assert r["duplicate_rows"] == 0 and r["queued"] > 0 and r["forwarded"] == r["queued"] and r["fell_off"] == 0
    assert len(r["kills"]) == 1 and r["alerts"].count("router_outage") == 1
    assert 0 < r["gs_cpu_percent"] < 100 and r["latency_ms_live"]["n"] > 0
