"""Test doubles shared by the agent and integration tests.

``FakePerception`` has the interface of drone_agent.perception.pipeline.Perception and returns a
few deterministic boxes that move from frame to frame, with tracks and actions, at no CPU cost:
``drone-agent run --perception-factory tests.doubles:FakePerception`` (from the repository root).
Person 1 lies still (so a ground station's "lying still" rule can fire), person 2 walks
carrying something, person 3 runs.

``FakeNode`` has drone_agent.node.AgentNode's interface and records puts (no Zenoh session).

``FakeTelemetry`` answers ``pose_at`` with one fixed VehiclePose (or None), like
drone_agent.telemetry.Telemetry.
"""

from __future__ import annotations

import numpy as np

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from drone_agent.node import LinkCounters
from drone_agent.perception.types import Detections

# (primary, secondary, x speed px/frame) per fake person; wire indices of common/actions.py
_FAKE_PEOPLE = (
    (PRIMARY.index("Lying"), SECONDARY_WITH_NONE.index("none"), 0.0),
    (PRIMARY.index("Walking"), SECONDARY_WITH_NONE.index("Carrying"), 2.0),
    (PRIMARY.index("Running"), SECONDARY_WITH_NONE.index("none"), 6.0),
)
_BOX_WH = (16.0, 40.0)


class FakePerception:
    """Called like ``Perception.load(weights, threads=...)``; ``weights`` and ``threads`` are ignored."""

    model_id = "fake-perception"

    def __init__(self, weights=None, threads: int = 2):
        self.frames = 0

    @classmethod
    def load(cls, weights=None, threads: int = 2) -> FakePerception:
        return cls(weights, threads)

    def reset(self) -> None:
        self.frames = 0

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        h, w = frame_bgr.shape[:2]
        k = self.frames
        self.frames += 1
        n = len(_FAKE_PEOPLE)
        xyxy = np.zeros((n, 4), np.float32)
        primary_p = np.full((n, len(PRIMARY)), 0.02, np.float32)
        secondary_p = np.full((n, len(SECONDARY_WITH_NONE)), 0.02, np.float32)
        span = max(1.0, w - _BOX_WH[0] - 1.0)
        for i, (primary, secondary, speed) in enumerate(_FAKE_PEOPLE):
            x0 = (0.2 * w + i * 0.25 * w + speed * k) % span
            y0 = min(h - _BOX_WH[1] - 1.0, (0.3 + 0.2 * i) * h)
            xyxy[i] = (x0, y0, x0 + _BOX_WH[0], y0 + _BOX_WH[1])
            primary_p[i, primary] = 0.9
            secondary_p[i, secondary] = 0.9
        conf = np.array([0.9, 0.8, 0.7], np.float32)
        track = np.arange(1, n + 1, dtype=np.int64)
        return Detections(xyxy, conf, track, primary_p, secondary_p)


class FakeTelemetry:
    """``pose_at`` returns ``pose`` whatever the stamp (records the stamps asked for)."""

    def __init__(self, pose=None):
        self.pose = pose
        self.asked: list[float] = []

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def pose_at(self, stamp_s: float):
        self.asked.append(stamp_s)
        return self.pose

    def status(self) -> dict:
        return {"link_ok": self.pose is not None, "gps_fix": bool(self.pose and self.pose.gps_fix)}


class FakeNode:
    """AgentNode's interface without Zenoh: records what the agent puts."""

    def __init__(self, link_ok: bool = True):
        self._link_ok = link_ok
        self.reports: list[bytes] = []
        self.statuses: list[bytes] = []
        self.latest: bytes | None = None
        self.dropped_offline = 0
        self.opened = self.closed = False

    def open(self):
        self.opened = True
        return self

    def close(self) -> None:
        self.closed = True

    def link_ok(self) -> bool:
        return self._link_ok

    def set_latest(self, payload: bytes) -> None:
        self.latest = payload

    def put_report(self, payload: bytes, stamp_ms: int | None = None) -> bool:
        if not self._link_ok:
            self.dropped_offline += 1
            return False
        self.reports.append(payload)
        return True

    def put_status(self, payload: bytes) -> bool:
        if self._link_ok:
            self.statuses.append(payload)
        return self._link_ok

    def counters(self) -> LinkCounters:
        return LinkCounters(self._link_ok, len(self.reports), len(self.statuses), self.dropped_offline, 0, 0, 1,
                            self._link_ok, self.dropped_offline)


class NoWeightsPerception:
    """A perception factory that fails like Perception.load without weights (WeightsError)."""

    def __init__(self, weights=None, threads: int = 2):
        from common.errors import WeightsError

        raise WeightsError(f"expected a checkpoint file, got missing path {weights}")
