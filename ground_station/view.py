"""Operator views of the ground station (text only; pure rendering + three small printers).

- ``render(snapshot, stats, alerts)``: the screen as lines (UAV table, people, latest alerts);
  the header line ends with ``NO ROUTER (waiting for it)`` while ``stats["link_ok"]`` is False.
- ``TtyView``: redraws the screen a few times a second (ANSI clear + home).
- ``PlainView``: for a pipe or a log file: one line per new alert / UAV change, a summary line
  every ``summary_every_s``.
- ``JsonLogView``: the same events as JSON lines (``--json-log``).
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Sequence
from typing import TextIO

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.report import Alert
from ground_station.fleet import FleetSnapshot, UavView


def action_name(names: Sequence[str], index: int | None) -> str | None:
    return None if index is None or not 0 <= index < len(names) else names[index]


def _age(now_ms: int, t_ms: int | None) -> str:
    return "-" if t_ms is None else f"{(now_ms - t_ms) / 1000:.1f}s"


def _uav_state(u: UavView) -> str:
    return {True: "up", False: "LOST", None: "?"}[u.alive]


STATUS_FRESH_MS = 3000  # a UAV's 1 Hz status older than this is not shown as its health now


def render(snapshot: FleetSnapshot, stats: dict, alerts: Sequence[Alert], max_people: int = 12) -> list[str]:
    now = snapshot.now_ms
    lines = [
        f"ground station  {time.strftime('%H:%M:%S', time.localtime(now / 1000))}  "
        f"uavs {len(snapshot.uavs)}  people {len(snapshot.people)}  reports {stats.get('reports', 0)}  "
        f"lost {stats.get('lost', 0)}  malformed {stats.get('malformed_total', 0)}  "
        f"drops {stats.get('inbox_drops', 0)}  alerts {stats.get('alerts', 0)}"
        + ("  NO ROUTER (waiting for it)" if stats.get("link_ok") is False else ""),
        "",
        f"{'uav':<16} {'state':<5} {'seen':>6} {'rep/s':>6} {'fps':>5} {'lat_ms':>6} {'lost':>5} "
        f"{'ppl':>4} {'position':<22} {'alt_m':>6} {'gps':<4} {'cam':<4}",
    ]
    for u in snapshot.uavs:
        pos = f"{u.lat_deg:.6f},{u.lon_deg:.6f}" if u.lat_deg is not None else "-"
        # health only from a fresh status: a UAV that stopped or went silent shows no "last fps" as now
        st = u.status if u.alive is not False and u.status_rx_ms is not None and now - u.status_rx_ms <= STATUS_FRESH_MS else None
        lines.append(
            f"{u.uav:<16} {_uav_state(u):<5} {_age(now, u.last_report_rx_ms):>6} {u.report_hz:>6.1f} "
            f"{(f'{st.fps:.1f}' if st else '-'):>5} {(u.latency_ms if u.latency_ms is not None else '-'):>6} "
            f"{u.lost:>5} {u.n_people:>4} {pos:<22} {(f'{u.alt_m:.1f}' if u.alt_m is not None else '-'):>6} "
            f"{('fix' if u.gps_fix else 'no'):<4} {(('ok' if st.camera_ok else 'BAD') if st else '-'):<4}"
        )
    if snapshot.people:
        lines += ["", f"{'person':<14} {'uav':<10} {'action':<18} {'for_s':>6} {'conf':>5} {'position':<22} {'err_m':>6}"]
        for p in sorted(snapshot.people, key=lambda p: -p.last_seen_ms)[:max_people]:
            act = "/".join(a for a in (action_name(PRIMARY, p.primary), action_name(SECONDARY_WITH_NONE, p.secondary)) if a)
            pos = f"{p.lat_deg:.6f},{p.lon_deg:.6f}" if p.lat_deg is not None else "-"
            err = f"{p.pos_err_m:.1f}" if p.pos_err_m is not None else "-"
            lines.append(f"{p.key:<14} {p.uav:<10} {act or '?':<18} {p.primary_for_ms / 1000:>6.1f} {p.conf:>5.2f} {pos:<22} {err:>6}")
        if len(snapshot.people) > max_people:
            lines.append(f"... {len(snapshot.people) - max_people} more")
    lines += ["", "latest alerts:"]
    lines += [alert_line(a) for a in list(alerts)[-8:][::-1]] or ["  (none)"]
    return lines


def alert_line(a: Alert) -> str:
    when = time.strftime("%H:%M:%S", time.localtime(a.stamp_ms / 1000))
    pos = f" @{a.lat_deg:.6f},{a.lon_deg:.6f}" if a.lat_deg is not None else ""
    return f"  {when} {a.type:<18} {a.uav or '-':<12} {a.message}{pos}"


def alert_json(a: Alert) -> dict:
    return {"kind": "alert", "id": a.id, "type": a.type, "uav": a.uav, "stamp_ms": a.stamp_ms, "message": a.message,
            "lat_deg": a.lat_deg, "lon_deg": a.lon_deg, "track": a.track, "extra": dict(a.extra)}


class _Events:
    """Tracks what changed since the last call: new alerts and UAV liveliness changes."""

    def __init__(self) -> None:
        self._alerts_seen = 0
        self._alive: dict[str, bool | None] = {}

    def changes(self, snapshot: FleetSnapshot, alerts: Sequence[Alert], n_alerts: int) -> tuple[list[Alert], list[UavView]]:
        new = list(alerts)[len(alerts) - min(len(alerts), n_alerts - self._alerts_seen):] if n_alerts > self._alerts_seen else []
        self._alerts_seen = n_alerts
        changed = [u for u in snapshot.uavs if u.alive is not None and self._alive.get(u.uav) != u.alive]
        self._alive.update({u.uav: u.alive for u in snapshot.uavs})
        return new, changed


class TtyView:
    def __init__(self, out: TextIO = sys.stdout, refresh_s: float = 0.25):
        self.out, self.refresh_s = out, refresh_s
        self._next = 0.0

    def update(self, snapshot: FleetSnapshot, stats: dict, alerts: Sequence[Alert], final: bool = False) -> None:
        now = time.monotonic()
        if now < self._next and not final:
            return
        self._next = now + self.refresh_s
        self.out.write("\x1b[H\x1b[2J" + "\n".join(render(snapshot, stats, alerts)) + "\n")
        self.out.flush()


class _EventView:
    """A line per drone change and per new alert, and a summary every ``summary_every_s``."""

    def __init__(self, out: TextIO = sys.stdout, summary_every_s: float = 5.0):
        self.out, self.summary_every_s = out, summary_every_s
        self._events = _Events()
        self._next = time.monotonic() + summary_every_s

    def update(self, snapshot: FleetSnapshot, stats: dict, alerts: Sequence[Alert], final: bool = False) -> None:
        new, changed = self._events.changes(snapshot, alerts, stats.get("alerts", 0))
        for u in changed:
            self._uav(u, snapshot)
        for a in new:
            self._alert(a)
        now = time.monotonic()
        if final or now >= self._next:
            self._next = now + self.summary_every_s
            self._summary(snapshot, stats)
        self.out.flush()


class PlainView(_EventView):
    def _uav(self, u, snapshot: FleetSnapshot) -> None:
        self.out.write(f"uav {u.uav} {_uav_state(u)}\n")

    def _alert(self, a: Alert) -> None:
        self.out.write("ALERT" + alert_line(a) + "\n")

    def _summary(self, snapshot: FleetSnapshot, stats: dict) -> None:
        self.out.write(render(snapshot, stats, ())[0] + "\n")


class JsonLogView(_EventView):
    def _uav(self, u, snapshot: FleetSnapshot) -> None:
        self._write({"kind": "uav", "uav": u.uav, "alive": u.alive, "stamp_ms": snapshot.now_ms})

    def _alert(self, a: Alert) -> None:
        self._write(alert_json(a))

    def _summary(self, snapshot: FleetSnapshot, stats: dict) -> None:
        self._write({"kind": "stats", "stamp_ms": snapshot.now_ms, **stats})

    def _write(self, obj: dict) -> None:
        self.out.write(json.dumps(obj, sort_keys=True) + "\n")
