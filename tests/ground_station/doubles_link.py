"""Test doubles for the ground station: a queue-backed link and report/status builders."""

from __future__ import annotations

import queue

from common import keys
from common.report import Alert, PersonReport, Report, Status, encode_report, encode_status
from ground_station.node import Inbound

T0_MS = 1_700_000_000_000


def person(track: int = 1, primary: int | None = 1, lat_deg: float | None = 35.0, lon_deg: float | None = 139.0,
           **kw) -> PersonReport:
    base = dict(track=track, xyxy=(10, 10, 20, 40), primary=primary, secondary=7, conf=0.9,
                lat_deg=lat_deg, lon_deg=None if lat_deg is None else lon_deg, pos_err_m=2.0)
    base.update(kw)
    return PersonReport(**base)


def report(uav: str = "u1", seq: int = 0, stamp_ms: int = T0_MS, people=(), **kw) -> Report:
    base = dict(uav=uav, seq=seq, stamp_ms=stamp_ms, frame_wh=(960, 544), lat_deg=35.0, lon_deg=139.0, alt_m=30.0,
                heading_deg=0.0, gps_fix=True, people=tuple(people))
    base.update(kw)
    return Report(**base)


def status(uav: str = "u1", seq: int = 0, stamp_ms: int = T0_MS) -> Status:
    return Status(uav=uav, seq=seq, stamp_ms=stamp_ms, fps=5.0, frames_dropped=0, camera_ok=True, gps_fix=True,
                  link_ok=True, model_id="test", queue_depth=0)


def report_msg(r: Report, rx_ms: int | None = None) -> Inbound:
    return Inbound("report", keys.report_key(r.uav), encode_report(r), r.stamp_ms if rx_ms is None else rx_ms)


def status_msg(s: Status, rx_ms: int | None = None) -> Inbound:
    return Inbound("status", keys.status_key(s.uav), encode_status(s), s.stamp_ms if rx_ms is None else rx_ms)


def alive_msg(uav: str, alive: bool, rx_ms: int) -> Inbound:
    return Inbound("alive", keys.alive_key(uav), b"", rx_ms, alive)


class QueueLink:
    """Stands in for node.FleetLink: an inbox the test fills, a list of published alerts."""

    def __init__(self, fail_publish: bool = False):
        self.inbox: queue.Queue[Inbound] = queue.Queue()
        self.published: list[Alert] = []
        self.drops = 0
        self.fail_publish = fail_publish

    def put(self, msg: Inbound) -> None:
        self.inbox.put(msg)

    def get(self, timeout_s: float) -> Inbound | None:
        try:
            return self.inbox.get(timeout=timeout_s) if timeout_s > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return None

    def publish_alert(self, alert: Alert) -> bool:
        if self.fail_publish:
            return False
        self.published.append(alert)
        return True
