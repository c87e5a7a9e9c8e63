"""SQLite store: schema version, reports/statuses/alerts, restart keeps alerts."""

from __future__ import annotations

import sqlite3

import pytest

from common.errors import ConfigError
from common.report import Alert, encode_report, encode_status
from ground_station.store import SCHEMA_VERSION, Store
from tests.ground_station.doubles_link import T0_MS, person, report, status


def alert(i: int, condition: str = "lost:u1") -> Alert:
    return Alert(id=f"lost-{i:04d}", type="uav_lost", uav="u1", stamp_ms=T0_MS + i, message=f"alert {i}",
                 extra={"condition": condition})


def test_empty_store(tmp_path) -> None:
    with Store(tmp_path / "gs.db") as store:
        assert (store.count("reports"), store.count("statuses"), store.count("alerts")) == (0, 0, 0)
        assert store.alerts() == [] and store.active_alerts() == []
    db = sqlite3.connect(tmp_path / "gs.db")
    assert db.execute("SELECT version FROM schema_version").fetchall() == [(SCHEMA_VERSION,)]
    assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_reports_and_statuses(tmp_path) -> None:
    r = report(seq=3, people=[person(1), person(2)])
    s = status(seq=1)
    with Store(tmp_path / "gs.db") as store:
        store.add_report(r, encode_report(r), T0_MS + 5)
        store.add_status(s, encode_status(s), T0_MS + 6)
    db = sqlite3.connect(tmp_path / "gs.db")
    row = db.execute("SELECT uav, seq, stamp_ms, rx_ms, n_people, lat_deg, outcome, raw FROM reports").fetchone()
    assert row == ("u1", 3, T0_MS, T0_MS + 5, 2, 35.0, "new", encode_report(r))
    assert db.execute("SELECT uav, seq, fps, model_id FROM statuses").fetchone() == ("u1", 1, 5.0, "test")


def test_restart_keeps_alerts_and_active_state(tmp_path) -> None:
    path = tmp_path / "gs.db"
    store = Store(path)
    assert store.add_alert(alert(1, "lost:u1"))
    assert store.add_alert(alert(2, "stale:u2"))
    assert not store.add_alert(alert(1))  # same id twice: stored once
    store.end_conditions(["stale:u2"], T0_MS + 100)
    store.db.close()  # no close(): alerts are committed when added
    with Store(path) as again:
        assert [a.id for a in again.alerts()] == ["lost-0002", "lost-0001"]
        assert [a.id for a in again.active_alerts()] == ["lost-0001"]
        assert again.alerts(limit=1)[0] == alert(2, "stale:u2")


def test_wrong_schema_version(tmp_path) -> None:
    path = tmp_path / "gs.db"
    Store(path).close()
    db = sqlite3.connect(path)
    db.execute("UPDATE schema_version SET version = 99")
    db.commit()
    db.close()
    with pytest.raises(ConfigError, match="schema version 1, got 99"):
        Store(path)


def test_not_a_database(tmp_path) -> None:
    path = tmp_path / "gs.db"
    path.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(ConfigError, match="SQLite"):
        Store(path)


def test_reports_with_a_boot_are_stored_once(tmp_path) -> None:
    with Store(tmp_path / "gs.db") as store:
        for boot, seq in ((7, 1), (7, 2), (7, 1), (8, 1), (None, 1), (None, 1)):
            r = report(seq=seq, boot=boot)
            store.add_report(r, encode_report(r), T0_MS)
        assert store.count("reports") == 5  # (7, 1) once; reports without a boot are not keyed
        assert store.has_report("u1", 7, 2) and not store.has_report("u1", 7, 3) and not store.has_report("u2", 7, 1)
        [row] = store.recent_streams(T0_MS - 1)
        assert row == dict(uav="u1", boot=8, first_seq=1, max_seq=1, first_stamp_ms=T0_MS, max_stamp_ms=T0_MS,
                           received=1, seen={1})
        assert store.recent_streams(T0_MS + 1) == []


def test_a_database_made_before_the_boot_column_gets_it(tmp_path) -> None:
    path = tmp_path / "old.db"
    db = sqlite3.connect(path)
    from ground_station import store as store_module

    db.executescript(store_module._SCHEMA.replace(", boot INTEGER", ""))
    db.execute("INSERT INTO schema_version (version) VALUES (?)", (SCHEMA_VERSION,))
    db.execute("INSERT INTO reports (uav, seq, stamp_ms, rx_ms, gps_fix, n_people, outcome, raw)"
               " VALUES ('u1', 1, 0, 0, 1, 0, 'new', x'00')")
    db.commit()
    db.close()
    with Store(path) as store:
        r = report(seq=1, boot=3)
        assert store.add_report(r, encode_report(r), T0_MS) and not store.add_report(r, encode_report(r), T0_MS)
        assert store.count("reports") == 2
