"""README's "on the field" commands, as written: they parse and start on loopback (router, ground
station, one drone), with the paths into the test's folder and no flight controller attached."""

from __future__ import annotations

import json
import os
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from common.router import READY_PREFIX, free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[2]
MODULES = {"drone-agent": "drone_agent.cli", "field-router": "common.router", "ground-station": "ground_station.cli"}


def field_commands() -> list[list[str]]:
    """The commands of README's bash block that starts ``# laptop``."""
    text = (ROOT / "README.md").read_text()
    block = next(b for b in re.findall(r"```bash\n(.*?)```", text, re.S) if b.startswith("# laptop"))
    lines = block.replace("\\\n", " ").splitlines()
    return [shlex.split(line) for line in lines if line.strip() and not line.startswith("#")]


def local(argv: list[str], tmp: Path, port: int) -> list[str]:
    out, skip = [sys.executable, "-m", MODULES[argv[0]]], False
    for word in argv[1:]:
        if skip:
            skip = False
            continue
        if word == "--mavlink":  # no flight controller here
            skip = True
            continue
        word = word.replace("0.0.0.0:7447", f"127.0.0.1:{port}").replace("127.0.0.1:7447", f"127.0.0.1:{port}")
        out.append(word.replace("<laptop-ip>:7447", f"127.0.0.1:{port}").replace("runs/", f"{tmp}/"))
    return out


def test_the_field_commands_start(tmp_path: Path) -> None:
    cmds = field_commands()
    assert [c[0] for c in cmds] == ["field-router", "ground-station", "drone-agent"]
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    stats = tmp_path / "stats.json"
    extra = {"ground-station": ["--stats-json", str(stats)], "drone-agent": ["--perception-factory", "tests.doubles:FakePerception"]}
    procs = []
    try:
        for cmd in cmds:
            procs.append(subprocess.Popen([*local(cmd, tmp_path, port), *extra.get(cmd[0], [])], cwd=ROOT,
                                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                          env={**os.environ, "PYTHONUNBUFFERED": "1"}))
            if cmd[0] == "field-router":
                assert procs[0].stdout.readline().startswith(READY_PREFIX)
        deadline = time.monotonic() + 60
        seen = {}
        while time.monotonic() < deadline and not seen.get("uav-1", {}).get("alive"):
            time.sleep(0.2)
            try:
                seen = json.loads(stats.read_text()).get("uavs", {})
            except (OSError, ValueError):
                pass
        assert seen.get("uav-1", {}).get("alive") is True, "the drone never showed up at the ground station"
        assert (tmp_path / "field.db").exists()
    finally:
        codes = []
        for proc in reversed(procs):
            proc.send_signal(signal.SIGTERM)
            try:
                proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
            codes.append(proc.returncode)
    assert codes == [0, 0, 0]
