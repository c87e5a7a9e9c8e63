"""Fixtures of the integration tests: real processes (router, agents, ground station) over a
loopback router on a free port, every one stopped by PID at the end of its test."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from ground_station.fleet_sim import Child, module_cmd, start_router

FAKE = "tests.doubles:FakePerception"
# a static pose for folder sources: 30 m above a point, looking straight down
STATIC_POSE = ["--lat", "35.7890", "--lon", "139.0950", "--alt-agl", "30", "--pitch", "90", "--hfov", "70"]


def wait_for(cond: Callable[[], object], timeout_s: float, what: str, poll_s: float = 0.05):
    """cond()'s first truthy value within timeout_s, else AssertionError naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")
        time.sleep(poll_s)


class Procs:
    """The children of one test; ``stop_all`` stops every one still running (by PID)."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.children: list[Child] = []

    def start(self, name: str, cmd: list[str], *, stdout_pipe: bool = False) -> Child:
        child = Child.start(name, cmd, self.log_dir, stdout_pipe=stdout_pipe)
        self.children.append(child)
        return child

    def router(self, port: int | None = None) -> tuple[Child, str]:
        child, endpoint = start_router(self.log_dir, port)
        self.children.append(child)
        return child, endpoint

    def agent(self, uav: str, endpoint: str, source: str, *extra: str, duration_s: float = 120.0) -> Child:
        cmd = module_cmd("drone_agent.cli", "run", "--uav-id", uav, "--source", source, "--connect", endpoint,
                         "--threads", "1", "--duration", str(duration_s), "--status-period", "0.5", *extra)
        return self.start(uav, cmd)

    def ground_station(self, endpoint: str, db: Path, stats: Path, *extra: str, name: str = "ground-station") -> Child:
        cmd = module_cmd("ground_station.cli", "--connect", endpoint, "--db", str(db), "--stats-json", str(stats),
                         "--json-log", *extra)
        return self.start(name, cmd)

    def stop_all(self) -> None:
        for child in reversed(self.children):
            child.stop(grace_s=3.0)

    def log(self, name: str) -> str:
        path = self.log_dir / f"{name}.log"
        return path.read_text("utf-8", "replace") if path.exists() else ""


@pytest.fixture
def procs(tmp_path):
    log_dir = tmp_path / "logs"
    log_dir.mkdir()
    group = Procs(log_dir)
    try:
        yield group
    finally:
        group.stop_all()
        for child in group.children:  # every child gone, whatever the test did
            assert child.proc.poll() is not None, f"{child.name} (pid {child.pid}) still running"


@pytest.fixture(scope="session")
def image_folder(tmp_path_factory) -> Path:
    """A few small frames for cheap folder sources (looped)."""
    folder = tmp_path_factory.mktemp("frames")
    for i in range(5):
        img = np.full((240, 320, 3), 60 + 20 * i, np.uint8)
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    return folder


def read_stats(path: Path) -> dict:
    """The ground station's --stats-json (rewritten atomically every second); {} before the first."""
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}
