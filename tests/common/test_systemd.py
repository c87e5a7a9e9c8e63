"""deploy/systemd: each unit's ExecStart, with its example environment file, parses and starts
(router, ground station and a drone with the deploy/make-fleet kit, on loopback)."""

from __future__ import annotations

import json
import os
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common.router import READY_PREFIX, free_tcp_endpoint

ROOT = Path(__file__).resolve().parents[2]
SYSTEMD = ROOT / "deploy" / "systemd"
MODULES = {"drone-agent": "drone_agent.cli", "field-router": "common.router", "ground-station": "ground_station.cli"}
UNITS = {"field-router.service": "field-router.env", "ground-station.service": "ground-station.env",
         "drone-agent@.service": "agent-uav-1.env"}


def unit_values(text: str, key: str) -> list[str]:
    return [line.split("=", 1)[1] for line in text.splitlines() if line.startswith(key + "=")]


def env_file(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            k, _, v = line.partition("=")
            out[k.strip()] = v.strip()
    return out


def exec_argv(unit: str, instance: str = "uav-1") -> list[str]:
    """The unit's ExecStart as systemd expands it: %i, ${VAR} (one word) and $VAR (split on spaces),
    Environment= lines first, then the example EnvironmentFile."""
    text = (SYSTEMD / unit).read_text()
    env = {}
    for value in unit_values(text, "Environment"):
        k, _, v = value.partition("=")
        env[k] = v
    env.update(env_file(SYSTEMD / "examples" / UNITS[unit]))
    [line] = unit_values(text, "ExecStart")
    argv = []
    for word in shlex.split(line.replace("%i", instance)):
        if word.startswith("${") and word.endswith("}"):
            argv.append(env[word[2:-1]])
        elif word.startswith("$"):
            argv += env[word[1:]].split()
        else:
            argv.append(word)
    return argv


@pytest.mark.parametrize("unit", sorted(UNITS))
def test_exec_start_runs_an_installed_command(unit: str) -> None:
    argv = exec_argv(unit)
    assert argv[0].startswith("/opt/drone-fleet/.venv/bin/") and Path(argv[0]).name in MODULES
    assert all("$" not in a and "%" not in a for a in argv)
    if unit.startswith("drone-agent"):
        assert argv[argv.index("--source") + 1].isdigit()  # a camera index the agent takes


def local(argv: list[str], etc: Path, var: Path, port: int) -> list[str]:
    """The unit's command on this machine: paths into the test's folders, the router on loopback,
    and no flight controller (--mavlink and --baud dropped: there is none here)."""
    out, skip = [], 0
    for i, word in enumerate(argv):
        if skip:
            skip -= 1
            continue
        if word in ("--mavlink", "--baud"):
            skip = 1
            continue
        if i == 0:
            out += [sys.executable, "-m", MODULES[Path(word).name]]
            continue
        for host in ("0.0.0.0:7448", "fieldlaptop.local:7448", "localhost:7448"):
            word = word.replace(host, f"127.0.0.1:{port}")
        out.append(word.replace("/etc/drone-fleet", str(etc)).replace("/var/lib/drone-fleet", str(var)))
    return out


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_the_units_start_and_stop_cleanly(tmp_path: Path) -> None:
    etc, var = tmp_path / "etc", tmp_path / "var"
    var.mkdir()
    made = subprocess.run([sys.executable, str(ROOT / "deploy" / "make-fleet"), str(etc), "--uavs", "uav-1",
                           "--ground-stations", "gs-1"], capture_output=True, text=True, timeout=120)
    assert made.returncode == 0, made.stderr
    (etc / "roster.txt").write_text("uav-1\n")
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    stats = var / "gs-stats.json"
    procs: dict[str, subprocess.Popen] = {}

    def start(unit: str, *extra: str) -> subprocess.Popen:
        procs[unit] = subprocess.Popen([*local(exec_argv(unit), etc, var, port), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                                       stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        return procs[unit]

    def wait(cond, what: str, timeout_s: float = 40.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if cond():
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}")

    def read_stats() -> dict:
        try:
            return json.loads(stats.read_text())
        except (OSError, ValueError):
            return {}

    try:
        router = start("field-router.service")
        assert router.stdout.readline().startswith(READY_PREFIX)
        start("ground-station.service")
        wait(lambda: read_stats().get("link_ok") is True, "the ground station on the router")
        start("drone-agent@.service", "--perception-factory", "tests.doubles:FakePerception")  # no model load here
        wait(lambda: read_stats().get("uavs", {}).get("uav-1", {}).get("alive") is True, "drone-agent@uav-1 alive")
        assert (var / "outbox-uav-1.db").exists()  # its queue in the StateDirectory
    finally:
        codes = {}
        for unit in ("drone-agent@.service", "ground-station.service", "field-router.service"):
            proc = procs.get(unit)
            if proc is None:
                continue
            proc.send_signal(signal.SIGTERM)  # KillSignal=SIGTERM, within TimeoutStopSec
            try:
                proc.communicate(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.communicate()
            codes[unit] = proc.returncode
    assert codes == {u: 0 for u in UNITS}, codes
