"""SQLite history of the ground station: every report and status (raw bytes + decoded columns)
and every alert. WAL journal; the schema is versioned in ``schema_version``.

Writes are batched: ``add_*`` inserts, ``commit()`` makes them durable (the node commits once
per loop turn, a few times a second). An alert is committed at once (``add_alert``), so a
restart never loses one; ``active_alerts()`` gives the alerts whose condition has not been
marked ended, for the rules to re-seed after a restart.

Reports are kept by (uav, boot, seq) exactly once: a report with a boot id (common/report.py)
that is already stored is not stored again (``add_report`` returns False), whether it came
twice over the network or was replayed from the agent's queue; ``recent_streams`` gives each
UAV's latest run back after a restart, so its lost count goes on and what it holds stays a
duplicate. (The ``boot`` column and its unique index are added to a database made before
them; its older rows, without a boot, stay as they are.)
"""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

from common.errors import ConfigError
from common.report import Alert, AlertAck, Report, Status, decode_alert, encode_alert

SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS schema_version (version INTEGER NOT NULL);
CREATE TABLE IF NOT EXISTS reports (
    id INTEGER PRIMARY KEY,
    uav TEXT NOT NULL, seq INTEGER NOT NULL, stamp_ms INTEGER NOT NULL, rx_ms INTEGER NOT NULL,
    lat_deg REAL, lon_deg REAL, alt_m REAL, heading_deg REAL, gps_fix INTEGER NOT NULL,
    n_people INTEGER NOT NULL, outcome TEXT NOT NULL, raw BLOB NOT NULL, boot INTEGER
);
CREATE INDEX IF NOT EXISTS reports_uav_stamp ON reports (uav, stamp_ms);
CREATE TABLE IF NOT EXISTS statuses (
    id INTEGER PRIMARY KEY,
    uav TEXT NOT NULL, seq INTEGER NOT NULL, stamp_ms INTEGER NOT NULL, rx_ms INTEGER NOT NULL,
    fps REAL NOT NULL, frames_dropped INTEGER NOT NULL, camera_ok INTEGER NOT NULL,
    gps_fix INTEGER NOT NULL, link_ok INTEGER NOT NULL, model_id TEXT NOT NULL,
    queue_depth INTEGER NOT NULL, raw BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS alerts (
    id TEXT PRIMARY KEY,
    type TEXT NOT NULL, uav TEXT, stamp_ms INTEGER NOT NULL, condition TEXT, message TEXT NOT NULL,
    lat_deg REAL, lon_deg REAL, track INTEGER, extra TEXT NOT NULL, raw BLOB NOT NULL,
    ended_ms INTEGER
);
CREATE INDEX IF NOT EXISTS alerts_active ON alerts (ended_ms);
"""
# added to version 1 (an older file gets it on open): acknowledgements, from this station or another
_ACKS = "CREATE TABLE IF NOT EXISTS alert_acks (alert_id TEXT PRIMARY KEY, stamp_ms INTEGER NOT NULL, by TEXT NOT NULL)"
_REPORTS_ONCE = ("CREATE UNIQUE INDEX IF NOT EXISTS reports_once ON reports (uav, boot, seq)"
                 " WHERE boot IS NOT NULL")


class Store:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        try:
            self.db = sqlite3.connect(str(self.path), isolation_level="DEFERRED")
            self.db.execute("PRAGMA journal_mode=WAL")
            self.db.execute("PRAGMA synchronous=NORMAL")
            version = self._version()
            if version is None:
                self.db.executescript(_SCHEMA)
                self.db.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
                self.db.commit()
            elif version != SCHEMA_VERSION:
                raise ConfigError(f"expected store schema version {SCHEMA_VERSION}, got {version} in {str(self.path)!r}")
            self.db.execute(_ACKS)
            self.db.commit()
            self._add_boot_column()
        except sqlite3.DatabaseError as exc:
            raise ConfigError(f"expected a ground-station SQLite database at {str(self.path)!r}, got {exc}") from None

    def _add_boot_column(self) -> None:
        columns = {row[1] for row in self.db.execute("PRAGMA table_info(reports)")}
        if "boot" not in columns:
            self.db.execute("ALTER TABLE reports ADD COLUMN boot INTEGER")
        self.db.execute(_REPORTS_ONCE)
        self.db.commit()

    def _version(self) -> int | None:
        has = self.db.execute("SELECT 1 FROM sqlite_master WHERE type='table' AND name='schema_version'").fetchone()
        if not has:
            return None
        row = self.db.execute("SELECT version FROM schema_version").fetchone()
        return row[0] if row else None

    def add_report(self, report: Report, raw: bytes, rx_ms: int, outcome: str = "new") -> bool:
        """Insert ``report``; False if one of its (uav, boot, seq) is already stored."""
        r = report
        cur = self.db.execute(
            "INSERT OR IGNORE INTO reports (uav, seq, stamp_ms, rx_ms, lat_deg, lon_deg, alt_m, heading_deg, gps_fix,"
            " n_people, outcome, raw, boot) VALUES (?,?,?,?,?,?,?,?,?,?,?,?,?)",
            (r.uav, r.seq, r.stamp_ms, rx_ms, r.lat_deg, r.lon_deg, r.alt_m, r.heading_deg, int(r.gps_fix),
             len(r.people), outcome, bytes(raw), r.boot),
        )
        return cur.rowcount == 1

    def has_report(self, uav: str, boot: int, seq: int) -> bool:
        return self.db.execute("SELECT 1 FROM reports WHERE uav = ? AND boot = ? AND seq = ?",
                               (uav, boot, seq)).fetchone() is not None

    def recent_streams(self, since_stamp_ms: int, seen: int = 4096) -> list[dict]:
        """Per UAV, its latest run (boot) with a report stamped at or after ``since_stamp_ms``:
        ``uav, boot, first_seq, max_seq, first_stamp_ms, max_stamp_ms, received`` and ``seen``
        (its highest ``seen`` seqs)."""
        rows = self.db.execute(
            "SELECT uav, boot, MIN(seq), MAX(seq), COUNT(*), MAX(stamp_ms) FROM reports"
            " WHERE boot IS NOT NULL GROUP BY uav, boot HAVING MAX(stamp_ms) >= ? ORDER BY uav, MAX(stamp_ms)",
            (since_stamp_ms,)).fetchall()
        latest = {row[0]: row for row in rows}  # the last of each uav: its newest run
        out = []
        for uav, boot, lo, hi, n, max_stamp in latest.values():
            first_stamp = self.db.execute("SELECT stamp_ms FROM reports WHERE uav = ? AND boot = ? AND seq = ?",
                                          (uav, boot, lo)).fetchone()[0]
            top = self.db.execute("SELECT seq FROM reports WHERE uav = ? AND boot = ? ORDER BY seq DESC LIMIT ?",
                                  (uav, boot, seen)).fetchall()
            out.append(dict(uav=uav, boot=boot, first_seq=lo, max_seq=hi, first_stamp_ms=first_stamp,
                            max_stamp_ms=max_stamp, received=n, seen={q for (q,) in top}))
        return out

    def add_status(self, status: Status, raw: bytes, rx_ms: int) -> None:
        s = status
        self.db.execute(
            "INSERT INTO statuses (uav, seq, stamp_ms, rx_ms, fps, frames_dropped, camera_ok, gps_fix, link_ok,"
            " model_id, queue_depth, raw) VALUES (?,?,?,?,?,?,?,?,?,?,?,?)",
            (s.uav, s.seq, s.stamp_ms, rx_ms, s.fps, s.frames_dropped, int(s.camera_ok), int(s.gps_fix),
             int(s.link_ok), s.model_id, s.queue_depth, bytes(raw)),
        )

    def add_alert(self, alert: Alert) -> bool:
        """Store and commit ``alert``; False if an alert with its id is already stored."""
        a = alert
        cur = self.db.execute(
            "INSERT OR IGNORE INTO alerts (id, type, uav, stamp_ms, condition, message, lat_deg, lon_deg, track,"
            " extra, raw) VALUES (?,?,?,?,?,?,?,?,?,?,?)",
            (a.id, a.type, a.uav, a.stamp_ms, a.extra.get("condition"), a.message, a.lat_deg, a.lon_deg, a.track,
             json.dumps(dict(a.extra), sort_keys=True), encode_alert(a)),
        )
        self.db.commit()
        return cur.rowcount == 1

    def end_conditions(self, conditions: list[str], now_ms: int) -> None:
        """Mark the active alerts of ``conditions`` as ended (their condition stopped holding)."""
        if conditions:
            self.db.executemany("UPDATE alerts SET ended_ms = ? WHERE condition = ? AND ended_ms IS NULL",
                                [(now_ms, c) for c in conditions])
            self.db.commit()

    def alerts(self, limit: int | None = None, active_only: bool = False) -> list[Alert]:
        """Stored alerts, newest first."""
        sql = "SELECT raw FROM alerts" + (" WHERE ended_ms IS NULL" if active_only else "")
        sql += " ORDER BY stamp_ms DESC, id"
        params: tuple = ()
        if limit is not None:
            sql += " LIMIT ?"
            params = (limit,)
        return [decode_alert(row[0]) for row in self.db.execute(sql, params)]

    def active_alerts(self) -> list[Alert]:
        return self.alerts(active_only=True)

    def add_ack(self, ack: AlertAck) -> bool:
        """Store and commit an acknowledgement; False if alert ``ack.alert_id`` was already acknowledged
        (the first one stays)."""
        cur = self.db.execute("INSERT OR IGNORE INTO alert_acks (alert_id, stamp_ms, by) VALUES (?,?,?)",
                              (ack.alert_id, ack.stamp_ms, ack.by))
        self.db.commit()
        return cur.rowcount == 1

    def acks(self) -> dict[str, AlertAck]:
        """Every stored acknowledgement by alert id."""
        return {row[0]: AlertAck(row[0], row[1], row[2]) for row in self.db.execute("SELECT alert_id, stamp_ms, by FROM alert_acks")}

    def alert(self, alert_id: str) -> Alert | None:
        """The stored alert ``alert_id``, or None."""
        row = self.db.execute("SELECT raw FROM alerts WHERE id = ?", (alert_id,)).fetchone()
        return None if row is None else decode_alert(row[0])

    def count(self, table: str) -> int:
        if table not in ("reports", "statuses", "alerts"):
            raise ValueError(f"expected table reports, statuses or alerts, got {table!r}")
        return self.db.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0]

    def report_seqs(self, uav: str) -> list[int]:
        return [row[0] for row in self.db.execute("SELECT seq FROM reports WHERE uav = ? ORDER BY id", (uav,))]

    def commit(self) -> None:
        self.db.commit()

    def close(self) -> None:
        self.db.commit()
        self.db.close()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()
