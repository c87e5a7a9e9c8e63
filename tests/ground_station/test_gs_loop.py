"""The ground station loop over a queue-backed link: decode, store, malformed, alerts, stats."""

from __future__ import annotations

import json
import threading

from common import keys
from common.report import encode_report
from ground_station.alerts import AlertEngine, default_rules
from ground_station.fleet import LYING, FleetState
from ground_station.node import GroundStation, Inbound, NodeConfig
from ground_station.store import Store
from tests.ground_station.doubles_link import T0_MS, QueueLink, alive_msg, person, report, report_msg, status, status_msg


class Clock:
    def __init__(self, t_ms: int):
        self.t_ms = t_ms

    def __call__(self) -> int:
        return self.t_ms


def make_gs(tmp_path, link=None, clock=None, **cfg) -> GroundStation:
    return GroundStation(link or QueueLink(), Store(tmp_path / "gs.db"), FleetState(), AlertEngine(default_rules(lying_s=2, stale_s=5)),
                         clock_ms=clock or Clock(T0_MS), config=NodeConfig(**cfg))


def test_reports_stored_and_counted(tmp_path) -> None:
    gs = make_gs(tmp_path)
    for seq in (0, 1, 3):
        gs.handle(report_msg(report(seq=seq, stamp_ms=T0_MS - 40)))
    gs.handle(status_msg(status()))
    gs.handle(alive_msg("u1", True, T0_MS))
    gs.tick()
    stats = gs.stats()
    assert (stats["reports"], stats["lost"], stats["statuses"], stats["alive_events"]) == (3, 1, 1, 1)
    assert stats["latency_ms"] == {"n": 3, "median": 40, "p99": 40, "max": 40}
    assert gs.store.report_seqs("u1") == [0, 1, 3] and gs.store.count("statuses") == 1
    assert stats["uavs"]["u1"]["alive"] is True


def test_malformed_counted_per_key_and_the_loop_goes_on(tmp_path, caplog) -> None:
    gs = make_gs(tmp_path)
    bad = [
        Inbound("report", "fleet/u1/report", b"\xc1garbage", T0_MS),
        Inbound("report", "fleet/u1/report", b"", T0_MS),
        Inbound("status", "fleet/u2/status", encode_report(report("u2")), T0_MS),  # a report on a status key
        Inbound("report", "fleet/u3/report", encode_report(report("u4")), T0_MS),  # key and payload disagree
        Inbound("report", "fleet/UPPER/report", encode_report(report("u1")), T0_MS),  # bad uav id in key
        Inbound("alive", "fleet/u*/alive", b"", T0_MS, True),
        Inbound("mystery", "fleet/u1/x", b"", T0_MS),
    ]
    for msg in bad:
        gs.handle(msg)
    gs.handle(report_msg(report(seq=0)))
    stats = gs.stats()
    assert stats["malformed"] == {"fleet/u1/report": 2, "fleet/u2/status": 1, "fleet/u3/report": 1,
                                  "fleet/UPPER/report": 1, "fleet/u*/alive": 1, "fleet/u1/x": 1}
    assert stats["malformed_total"] == 7 and stats["reports"] == 1
    assert sum("dropped malformed" in r.message for r in caplog.records) == 6  # rate-limited per key


def test_alerts_stored_published_once(tmp_path) -> None:
    link, clock = QueueLink(), Clock(T0_MS)
    gs = make_gs(tmp_path, link, clock)
    for i in range(6):  # lying for 2.5 s
        gs.handle(report_msg(report(seq=i, stamp_ms=T0_MS + 500 * i, people=[person(9, primary=LYING)])))
        clock.t_ms = T0_MS + 500 * i
        gs.tick()
    gs.handle(alive_msg("u1", False, clock.t_ms))
    gs.tick()
    gs.tick()
    types = [a.type for a in link.published]
    assert types == ["possible_casualty", "uav_lost"]
    assert [a.id for a in gs.store.alerts()][::-1] == [a.id for a in link.published]
    assert gs.stats()["alerts"] == 2


def test_restart_does_not_duplicate_alerts(tmp_path) -> None:
    link, clock = QueueLink(), Clock(T0_MS)
    gs = make_gs(tmp_path, link, clock)
    gs.handle(alive_msg("u1", False, T0_MS))
    gs.tick()
    assert [a.type for a in link.published] == ["uav_lost"]
    gs.store.close()
    link2 = QueueLink()
    gs2 = make_gs(tmp_path, link2, Clock(T0_MS + 1000))
    assert [a.type for a in gs2.recent_alerts] == ["uav_lost"]
    gs2.handle(alive_msg("u1", False, T0_MS + 1000))  # the router tells the new GS the UAV is still gone
    gs2.tick()
    assert link2.published == [] and gs2.store.count("alerts") == 1


def test_publish_failure_is_counted_and_alert_kept(tmp_path) -> None:
    gs = make_gs(tmp_path, QueueLink(fail_publish=True))
    gs.handle(alive_msg("u1", False, T0_MS))
    assert len(gs.tick()) == 1
    assert gs.stats()["publish_errors"] == 1 and gs.store.count("alerts") == 1


def test_fusion_hook_sits_before_the_rules(tmp_path) -> None:
    seen = []

    def fusion(people, now_ms):
        seen.append((len(people), now_ms))
        return []  # fused away: the lying rule sees nobody

    gs = make_gs(tmp_path)
    gs.fusion = fusion
    for i in range(6):
        gs.handle(report_msg(report(seq=i, stamp_ms=T0_MS + 500 * i, people=[person(1, primary=LYING)])))
    assert gs.tick(T0_MS + 3000) == [] and seen == [(1, T0_MS + 3000)]


def test_run_loop_with_duration_writes_stats(tmp_path) -> None:
    link = QueueLink()
    for seq in range(20):
        link.put(report_msg(report(seq=seq)))
    stats_path = tmp_path / "stats.json"
    gs = GroundStation(link, Store(tmp_path / "gs.db"), FleetState(), AlertEngine(default_rules()),
                       config=NodeConfig(tick_ms=50, stats_path=stats_path))
    gs.run(threading.Event(), duration_s=0.3)
    stats = json.loads(stats_path.read_text())
    assert stats["reports"] == 20 and stats["lost"] == 0 and gs.counters.ticks >= 3
    assert gs.store.count("reports") == 20


def test_run_loop_stops_on_event(tmp_path) -> None:
    stop = threading.Event()
    gs = make_gs(tmp_path, tick_ms=20)
    timer = threading.Timer(0.2, stop.set)
    timer.start()
    gs.run(stop, duration_s=30)
    timer.join()
    assert stop.is_set() and gs.counters.ticks >= 1


def test_alert_key_of_every_raised_alert_is_valid(tmp_path) -> None:
    gs = make_gs(tmp_path)
    gs.handle(alive_msg("u-with-a-long-name-0123456789ab", False, T0_MS))
    [alert] = gs.tick()
    assert keys.parse_alert_id(keys.alert_key(alert.id)) == alert.id


def test_replayed_history_across_a_restart_is_stored_once_late_and_raises_nothing(tmp_path) -> None:
    lying = [person(3, primary=LYING)]
    clock = Clock(T0_MS)
    gs = make_gs(tmp_path, clock=clock)
    for seq in [*range(0, 10), *range(20, 30)]:  # 10..19 stayed in the agent's queue
        clock.t_ms = T0_MS + 200 * seq
        gs.handle(report_msg(report(seq=seq, stamp_ms=clock.t_ms, boot=5)))
    gs.tick()
    assert gs.stats()["lost"] == 10
    gs.store.close()
    clock.t_ms = T0_MS + 60_000  # the ground station restarts; the queue drains a minute later
    again = make_gs(tmp_path, clock=clock)
    assert again.stats()["lost"] == 10  # taken back from the store
    for seq in [*range(10, 20), 5, 25]:
        again.handle(report_msg(report(seq=seq, stamp_ms=T0_MS + 200 * seq, boot=5, people=lying), clock.t_ms))
    alerts = again.tick()
    stats = again.stats()
    assert (stats["lost"], stats["late"], stats["duplicates"]) == (0, 10, 2)
    assert again.store.count("reports") == 30 and alerts == []


class LinkWithState(QueueLink):
    link_ok = True


def test_router_link_is_told_and_alerts_go_out_once_it_is_back(tmp_path) -> None:
    link = LinkWithState(fail_publish=True)
    clock = Clock(T0_MS)
    gs = make_gs(tmp_path, link=link, clock=clock)
    gs.tick()
    assert gs.router_link.ok is True and gs.router_link.since_ms == T0_MS
    link.link_ok = False
    clock.t_ms = T0_MS + 1000
    gs.tick()
    assert (gs.router_link.ok, gs.router_link.since_ms) == (False, T0_MS + 1000)
    clock.t_ms = T0_MS + 3500
    [alert] = gs.tick()
    assert alert.type == "router_outage" and link.published == [] and gs.stats()["publish_errors"] == 1
    link.link_ok, link.fail_publish = True, False
    clock.t_ms = T0_MS + 5000
    gs.tick()
    assert [a.id for a in link.published] == [alert.id] and gs.stats()["republished"] == 1
    assert gs.stats()["router_link"] == {"ok": True, "since_ms": T0_MS + 5000}
