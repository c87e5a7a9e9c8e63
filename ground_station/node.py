"""The ground station's Zenoh side (the only Zenoh code of the ground station) and its loop.

``FleetLink`` owns the session: subscribers on ``fleet/*/report``, ``fleet/*/status``, the
liveliness of ``fleet/*/alive`` (with history, so UAVs already up are seen) and optionally
``fleet/alerts/*``. Callbacks only copy the sample into a bounded inbox (drops are counted);
``publish_alert`` puts an Alert on ``fleet/alerts/<id>``. The session opens in the link's own
thread and keeps trying until a router answers, so the ground station starts (and keeps running)
whether the router is up yet or not, and through a router that goes away and comes back.

``GroundStation`` is the one owned loop: it takes messages from the inbox, decodes them
(malformed payloads are logged rate-limited, counted per key, dropped), updates the fleet
state, stores every report/status, and every ``tick_ms`` runs fusion (optional) and the alert
rules, stores then publishes new alerts (an alert the router could not take is published again
once the link is back). It works on anything with ``get(timeout_s)`` and
``publish_alert(alert)`` (tests use a plain queue); a link with ``link_ok`` also gives the ground
station its own router link (``router_link``: ok or down, and since when), which the rules read
(one router-outage alert, no UAV called lost while it lasts).

Reports are judged by the fleet state (bounded trust, ground_station/sequence.py), stored by
(uav, boot, seq) exactly once, late ones marked so; refused ones are counted, never stored. On
start, each UAV's latest run in the store (the last ``RESEED_MS``) is taken back, so the lost
count goes on across a restart of the ground station.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Protocol

from common import keys
from common.errors import ConfigError, KeyExprError, ReportDecodeError
from common.report import Alert, AlertAck, decode_ack, decode_report, decode_status, encode_ack, encode_alert
from common.zenoh_config import CONNECT_RETRY_JSON5, open_until_router, zenoh_message
from ground_station.alerts import AlertEngine, same_event
from ground_station.fleet import FleetSnapshot, FleetState, PersonView
from ground_station.store import Store

log = logging.getLogger("ground_station")

MAX_MALFORMED_KEYS = 256  # distinct keys counted; the rest are counted under "other"
RESEED_MS = 3_600_000  # runs stored this recently are taken back on start
STOP_DRAIN_S = 1.0  # after stop: time for what already arrived to be stored (SIGTERM is honoured within 2 s)
UNPUBLISHED_KEPT = 200  # alerts kept for publishing again once the router link is back


@dataclass(frozen=True, slots=True)
class RouterLink:
    """The ground station's own router link: ok (None: the link cannot tell) since ``since_ms``."""

    ok: bool | None
    since_ms: int | None


def wall_ms() -> int:
    return time.time_ns() // 1_000_000


def precise_wall_ms() -> float:
    """Wall clock in ms with sub-ms resolution (latency of reports is measured with it)."""
    return time.time_ns() / 1e6


@dataclass(frozen=True, slots=True)
class Inbound:
    kind: str  # "report", "status", "alive", "alert", "ack"
    key: str
    payload: bytes
    rx_ms: int
    alive: bool | None = None  # liveliness: True on PUT (token appeared), False on DELETE


OPEN_ATTEMPT_MS = 1000  # one zenoh.open attempt; the link retries until a router answers or it is closed
LINK_CHECK_S = 0.5  # how often the link thread looks at the router connection (to say it was lost / back)


def connect_endpoints(config) -> list[str]:
    """The connect endpoints of a built ``zenoh.Config`` (mode-specific values resolved)."""
    value = json.loads(config.get_json("connect/endpoints"))
    if isinstance(value, dict):
        value = value.get(json.loads(config.get_json("mode")) or "peer", [])
    return list(value or [])


class FleetLink:
    """One Zenoh session; subscriber callbacks only enqueue into a bounded inbox.

    The constructor returns at once: the session opens in the link's own thread, one attempt
    every ``OPEN_ATTEMPT_MS`` until a router answers (a client cannot open without one), then
    declares the subscribers; until then ``get`` just finds nothing and ``publish_alert`` returns
    False. An open client reconnects by itself when its router goes away and comes back (the
    subscribers and the liveliness subscriber are declared again there by zenoh). Each change is
    told once through ``on_event`` (one line: waiting for the router, connected, lost, back).
    """

    def __init__(self, config, *, reports: bool = True, statuses: bool = True, alive: bool = True,
                 alerts: bool = False, acks: bool = False, inbox_size: int = 8192, clock_ms: Callable[[], int] = wall_ms,
                 on_event: Callable[[str], None] | None = None, open_attempt_ms: int = OPEN_ATTEMPT_MS):
        import zenoh

        self._zenoh = zenoh
        self._clock_ms = clock_ms
        self.inbox: queue.Queue[Inbound] = queue.Queue(maxsize=inbox_size)
        self._lock = threading.Lock()  # the session and its subscribers
        self._drops_lock = threading.Lock()
        self.drops = 0
        self._wanted = dict(reports=reports, statuses=statuses, alerts=alerts, acks=acks, alive=alive)
        self._on_event = on_event or (lambda line: log.warning("%s", line))
        try:
            config.insert_json5("connect/timeout_ms", str(int(open_attempt_ms)))
            config.insert_json5("connect/retry", CONNECT_RETRY_JSON5)
        except (zenoh.ZError, ValueError) as exc:
            raise ConfigError(f"expected a zenoh config that takes a connect timeout, got {exc}") from None
        self._config = config
        self.mode = json.loads(config.get_json("mode")) or "peer"
        self.endpoints = connect_endpoints(config)
        self.session = None
        self.open_attempts = 0
        self.reconnects = 0
        self.error: str | None = None  # why the session could not be set up (other than no router yet)
        self._link_ok = False
        self._subs = []
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._thread = threading.Thread(target=self._run, name="zenoh link", daemon=True)
        self._thread.start()

    # -- the link thread ------------------------------------------------------------------

    def _open_session(self):
        def failed(attempt: int, exc: Exception) -> None:
            self.open_attempts = attempt
            if attempt == 1:
                self._on_event(f"waiting for the router at {' '.join(self.endpoints) or '(config)'} "
                               f"(no answer yet: {zenoh_message(exc)}); retrying every {OPEN_ATTEMPT_MS / 1000:g} s")
            else:
                log.debug("no router yet (attempt %d): %s", attempt, exc)

        session = open_until_router(self._config, self._stop, failed)
        self.open_attempts += session is not None  # the attempt that opened it
        return session

    def _declare(self, s) -> None:
        keys_wanted = self._wanted
        if keys_wanted["reports"]:
            self._subs.append(s.declare_subscriber(keys.ALL_REPORTS, self._callback("report")))
        if keys_wanted["statuses"]:
            self._subs.append(s.declare_subscriber(keys.ALL_STATUS, self._callback("status")))
        if keys_wanted["alerts"]:
            self._subs.append(s.declare_subscriber(keys.ALL_ALERTS, self._callback("alert")))
        if keys_wanted["acks"]:
            self._subs.append(s.declare_subscriber(keys.ALL_ACKS, self._callback("ack")))
        if keys_wanted["alive"]:
            self._subs.append(s.liveliness().declare_subscriber(keys.ALL_ALIVE, self._alive_callback, history=True))

    def _run(self) -> None:
        session = self._open_session()
        if session is None:
            return
        with self._lock:
            if self._stop.is_set():  # closed while the session was opening
                session.close()
                return
            self.session = session
            try:
                self._declare(session)
            except self._zenoh.ZError as exc:
                self.error = f"cannot subscribe: {zenoh_message(exc)}"
                self._on_event(self.error)
                return
        self._opened.set()
        self._link_ok = self._router_connected()
        if self.open_attempts > 1:
            self._on_event(f"connected to the router at {' '.join(self.endpoints)} after {self.open_attempts} attempts")
        log.info("zenoh %s %s open, connect %s", self.mode, session.zid(), self.endpoints)
        while not self._stop.wait(LINK_CHECK_S):
            ok = self._router_connected()
            if ok != self._link_ok:
                self._link_ok = ok
                if ok:
                    self.reconnects += 1
                    self._on_event(f"router link back (reconnect {self.reconnects})")
                else:
                    self._on_event(f"router link lost; waiting for the router at {' '.join(self.endpoints)} to come back")

    def _router_connected(self) -> bool:
        if self.mode != "client":
            return True  # a peer needs no router
        with self._lock:
            session = self.session
            try:
                return session is not None and not session.is_closed() and bool(session.info.routers_zid())
            except self._zenoh.ZError:
                return False

    # -- the caller's side ----------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        """Whether the session opened (a router answered once)."""
        return self._opened.is_set()

    @property
    def link_ok(self) -> bool:
        """Whether a router is connected now (as last looked at by the link thread)."""
        return self._opened.is_set() and self._link_ok

    def wait_open(self, timeout_s: float) -> bool:
        """Wait until the session is open; False on timeout."""
        return self._opened.wait(timeout_s)

    def _enqueue(self, msg: Inbound) -> None:
        try:
            self.inbox.put_nowait(msg)
        except queue.Full:
            with self._drops_lock:
                self.drops += 1

    def _callback(self, kind: str):
        def on_sample(sample) -> None:
            self._enqueue(Inbound(kind, str(sample.key_expr), sample.payload.to_bytes(), self._clock_ms()))
        return on_sample

    def _alive_callback(self, sample) -> None:
        alive = sample.kind == self._zenoh.SampleKind.PUT
        self._enqueue(Inbound("alive", str(sample.key_expr), b"", self._clock_ms(), alive))

    def get(self, timeout_s: float) -> Inbound | None:
        try:
            return self.inbox.get(timeout=timeout_s) if timeout_s > 0 else self.inbox.get_nowait()
        except queue.Empty:
            return None

    def publish_alert(self, alert: Alert) -> bool:
        """Put ``alert`` on ``fleet/alerts/<id>``; False (logged) if there is no session yet or it refused it."""
        return self._put(keys.alert_key(alert.id), encode_alert(alert), f"alert {alert.id}")

    def publish_ack(self, ack: AlertAck) -> bool:
        """Put ``ack`` on ``fleet/alerts/<id>/ack``; False (logged) without a session or if it was refused."""
        return self._put(keys.alert_ack_key(ack.alert_id), encode_ack(ack), f"the acknowledgement of {ack.alert_id}")

    def _put(self, key: str, payload: bytes, what: str) -> bool:
        session = self.session
        if session is None or not self._opened.is_set():
            log.warning("cannot publish %s: no router yet", what)
            return False
        try:
            session.put(key, payload)
        except self._zenoh.ZError as exc:
            log.warning("cannot publish %s: %s", what, exc)
            return False
        return True

    def query(self, key: str, parameters: str = "", timeout_s: float = 2.0) -> tuple[bytes | None, str | None]:
        """One Zenoh get on ``key`` (e.g. a UAV's crop queryable): ``(payload, None)`` from the first
        good reply, else ``(None, why)`` (no session, an error reply, no reply within ``timeout_s``).
        Blocking: call it off the ground station's loop."""
        session = self.session
        if session is None or not self._opened.is_set():
            return None, "no router yet"
        try:
            replies = session.get(f"{key}?{parameters}" if parameters else key, timeout=timeout_s)
            for reply in replies:
                if reply.ok is not None:
                    return reply.ok.payload.to_bytes(), None
                return None, reply.err.payload.to_string()
        except self._zenoh.ZError as exc:
            return None, zenoh_message(exc)
        return None, f"no reply within {timeout_s:g} s"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=OPEN_ATTEMPT_MS / 1000 + 5)
        with self._lock:
            for sub in self._subs:
                with contextlib.suppress(self._zenoh.ZError):
                    sub.undeclare()
            self._subs.clear()
            if self.session is not None and not self.session.is_closed():
                self.session.close()

    def __enter__(self) -> FleetLink:
        return self

    def __exit__(self, *_exc) -> None:
        self.close()




class Link(Protocol):
    drops: int

    def get(self, timeout_s: float) -> Inbound | None: ...

    def publish_alert(self, alert: Alert) -> bool: ...


# A fusion step: people of several UAVs -> fused people (same type), given the time.
Fusion = Callable[[Sequence[PersonView], int], Sequence[PersonView]]


@dataclass(frozen=True, slots=True)
class NodeConfig:
    tick_ms: int = 200  # rules, commit, view refresh
    stats_path: Path | None = None  # JSON counters written every stats_every_ms (atomically)
    stats_every_ms: int = 1000
    malformed_log_every_ms: int = 10_000  # per key
    latency_samples: int = 20_000


@dataclass
class Counters:
    reports: int = 0  # decoded reports (any sequence outcome)
    statuses: int = 0
    alive_events: int = 0
    malformed: dict[str, int] = field(default_factory=dict)  # key -> count
    alerts: int = 0  # raised (stored) alerts
    publish_errors: int = 0
    republished: int = 0  # alerts published once the router link was back
    ticks: int = 0


class GroundStation:
    """The owned loop: decode, update state, store, run rules, publish alerts."""

    def __init__(self, link: Link, store: Store, fleet: FleetState, engine: AlertEngine, *,
                 clock_ms: Callable[[], float] = precise_wall_ms, fusion: Fusion | None = None,
                 config: NodeConfig = NodeConfig(), on_alert: Callable[[Alert], None] | None = None):
        self.link, self.store, self.fleet, self.engine = link, store, fleet, engine
        self.clock_ms = clock_ms
        self.fusion = fusion
        self.config = config
        self.on_alert = on_alert
        self.counters = Counters()
        self.latencies_ms: deque[float] = deque(maxlen=config.latency_samples)
        self.recent_alerts: deque[Alert] = deque(store.alerts(limit=50)[::-1], maxlen=50)
        self.acks: dict[str, AlertAck] = store.acks()  # alert id -> its acknowledgement
        self.calls: queue.Queue[Callable[[GroundStation], None]] = queue.Queue()  # run by the loop (see submit)
        self.snapshot: FleetSnapshot = fleet.snapshot(int(clock_ms()))
        self._last_malformed_log: dict[str, int] = {}
        self._router = RouterLink(None, None)
        self._unpublished: deque[Alert] = deque(maxlen=UNPUBLISHED_KEPT)
        now = int(clock_ms())
        seeded = engine.seed(store.active_alerts(), now)
        if seeded:
            log.info("restored %d active alert condition(s) from %s", seeded, store.path)
        streams = 0
        for row in store.recent_streams(now - RESEED_MS):
            streams += fleet.seed_stream(now_ms=now, **row)
        if streams:
            log.info("took back %d UAV run(s) from %s", streams, store.path)

    @property
    def router_link(self) -> RouterLink:
        """The ground station's own router link as the last tick saw it."""
        return self._router

    def _update_router_link(self, now_ms: int) -> None:
        ok = getattr(self.link, "link_ok", None)
        if ok is None:
            return
        ok = bool(ok)
        if ok != self._router.ok:
            if self._router.ok is not None:
                log.warning("router link %s", "back" if ok else "down")
            self._router = RouterLink(ok, now_ms)

    # -- one message ----------------------------------------------------------------------

    def handle(self, msg: Inbound) -> None:
        try:
            if msg.kind == "report":
                self._handle_report(msg)
            elif msg.kind == "status":
                status = decode_status(msg.payload)
                self._check_key_uav(msg.key, status.uav)
                self.fleet.apply_status(status, msg.rx_ms)
                self.store.add_status(status, msg.payload, msg.rx_ms)
                self.counters.statuses += 1
            elif msg.kind == "alive":
                uav = keys.parse_uav(msg.key)
                self.counters.alive_events += 1
                if self.fleet.set_alive(uav, bool(msg.alive), msg.rx_ms):
                    log.info("uav %s %s", uav, "alive" if msg.alive else "lost")
            elif msg.kind == "ack":  # this station's own or another's
                ack = decode_ack(msg.payload)
                if keys.parse_ack_alert_id(msg.key) != ack.alert_id:
                    raise ReportDecodeError(f"expected alert id {keys.parse_ack_alert_id(msg.key)!r} as in key {msg.key!r}, "
                                            f"got {ack.alert_id!r} in the payload")
                if self.store.add_ack(ack):
                    self.acks[ack.alert_id] = ack
                    self._ack_same_event(ack)
            else:
                raise ReportDecodeError(f"expected a report, status, alive or ack message, got {msg.kind!r}")
        except (ReportDecodeError, KeyExprError) as exc:
            self._malformed(msg, exc)

    def _handle_report(self, msg: Inbound) -> None:
        report = decode_report(msg.payload)
        self._check_key_uav(msg.key, report.uav)
        outcome = self.fleet.apply_report(report, msg.rx_ms, known=self.store.has_report)
        if outcome.applied:  # capture -> decoded here, of live reports (not replayed history)
            self.latencies_ms.append(self.clock_ms() - report.stamp_ms)
        if outcome.stored:
            self.store.add_report(report, msg.payload, msg.rx_ms, outcome.kind)
        self.counters.reports += 1

    @staticmethod
    def _check_key_uav(key: str, uav: str) -> None:
        key_uav = keys.parse_uav(key)
        if key_uav != uav:
            raise ReportDecodeError(f"expected uav {key_uav!r} as in key {key!r}, got {uav!r} in the payload")

    def _malformed(self, msg: Inbound, exc: Exception) -> None:
        counts = self.counters.malformed
        key = msg.key if msg.key in counts or len(counts) < MAX_MALFORMED_KEYS else "other"
        counts[key] = counts.get(key, 0) + 1
        last = self._last_malformed_log.get(key)
        if last is None or msg.rx_ms - last >= self.config.malformed_log_every_ms:
            self._last_malformed_log[key] = msg.rx_ms
            log.warning("dropped malformed %s on %s (%d so far): %s", msg.kind, key, counts[key], exc)

    # -- operator actions (from another thread, e.g. the web page) --------------------------

    def submit(self, call: Callable[[GroundStation], None]) -> None:
        """Run ``call(self)`` in the loop's thread at its next tick (the store is the loop's alone)."""
        self.calls.put(call)

    def _ack_same_event(self, ack: AlertAck) -> None:
        """Another station's acknowledgement of an event this station raised under its own id
        (``alerts.same_event``) acknowledges this station's alert too (stored, not published)."""
        own = same_event(ack, [a for a in self.store.active_alerts() if a.id not in self.acks])
        if own is not None:
            mine = AlertAck(own.id, ack.stamp_ms, ack.by, own.type, own.uav, own.lat_deg, own.lon_deg)
            self.store.add_ack(mine)
            self.acks[own.id] = mine
            log.info("alert %s acknowledged by %s (as its alert %s)", own.id, ack.by, ack.alert_id)

    def acknowledge(self, alert_id: str, by: str, now_ms: int | None = None) -> AlertAck | None:
        """Acknowledge a stored alert: stored, then published on ``fleet/alerts/<id>/ack`` with what
        the alert was about (so other stations acknowledge their alert of the same event); the
        first acknowledgement stays. None if no alert ``alert_id`` is stored. Loop thread only."""
        if alert_id in self.acks:
            return self.acks[alert_id]
        alert = self.store.alert(alert_id)
        if alert is None:
            return None
        ack = AlertAck(alert_id, int(self.clock_ms()) if now_ms is None else now_ms, by, alert.type, alert.uav,
                       alert.lat_deg, alert.lon_deg)
        self.store.add_ack(ack)
        self.acks[alert_id] = ack
        publish = getattr(self.link, "publish_ack", None)
        if publish is not None and not publish(ack):
            self.counters.publish_errors += 1
        return ack

    def _run_calls(self) -> None:
        for _ in range(1000):
            try:
                call = self.calls.get_nowait()
            except queue.Empty:
                return
            call(self)

    # -- periodic -------------------------------------------------------------------------

    def tick(self, now_ms: int | None = None) -> list[Alert]:
        """Rules over the current state; stores, publishes and returns the new alerts."""
        now_ms = int(self.clock_ms()) if now_ms is None else now_ms
        self._run_calls()
        self._update_router_link(now_ms)
        snap = self.fleet.snapshot(now_ms)
        snap = replace(snap, router_link=self._router.ok, router_link_since_ms=self._router.since_ms)
        if self.fusion is not None:
            snap = snap.with_people(self.fusion(snap.people, now_ms))
        self.snapshot = snap
        raised = []
        for alert in self.engine.run(snap, now_ms):
            if not self.store.add_alert(alert):
                continue
            raised.append(alert)
            self.counters.alerts += 1
            self.recent_alerts.append(alert)
            log.info("alert %s %s: %s", alert.id, alert.type, alert.message)
            if not self.link.publish_alert(alert):  # it is stored all the same
                self.counters.publish_errors += 1
                self._unpublished.append(alert)
            if self.on_alert is not None:
                self.on_alert(alert)
        while self._unpublished and self._router.ok and self.link.publish_alert(self._unpublished[0]):
            self._unpublished.popleft()
            self.counters.republished += 1
        self.store.end_conditions(self.engine.pop_ended(), now_ms)
        self.store.commit()
        self.counters.ticks += 1
        return raised

    def stats(self, with_latency: bool = True) -> dict:
        """Counters; ``with_latency`` adds capture->decode latency percentiles (sorts the samples)."""
        c = self.counters
        lat = [round(v, 3) for v in sorted(self.latencies_ms)] if with_latency else []
        totals = self.fleet.totals()
        return {
            "reports": c.reports,
            "reports_new": totals["reports"],
            "lost": totals["lost"],
            "duplicates": totals["duplicates"],
            "reordered": totals["reordered"],
            "late": totals["late"],
            "refused": totals["refused"],
            "refused_uavs": totals["refused_uavs"],
            "restarts": totals["restarts"],
            "statuses": c.statuses,
            "alive_events": c.alive_events,
            "malformed": dict(c.malformed),
            "malformed_total": sum(c.malformed.values()),
            "inbox_drops": self.link.drops,
            "link_ok": getattr(self.link, "link_ok", None),  # a router connected now (None: not a Zenoh link)
            "router_link": {"ok": self._router.ok, "since_ms": self._router.since_ms},
            "alerts": c.alerts,
            "publish_errors": c.publish_errors,
            "republished": c.republished,
            "latency_ms": None if not with_latency else {
                "n": len(lat),
                "median": lat[len(lat) // 2] if lat else None,
                "p99": lat[min(len(lat) - 1, (99 * len(lat)) // 100)] if lat else None,
                "max": lat[-1] if lat else None,
            },
            "uavs": {
                u.uav: {"alive": u.alive, "reports": u.reports, "lost": u.lost, "duplicates": u.duplicates,
                        "restarts": u.restarts, "seq": u.seq, "n_people": u.n_people, "boot": u.boot,
                        "late": u.late, "refused": u.refused}
                for u in self.snapshot.uavs
            },
            "people": len(self.snapshot.people),
        }

    def write_stats(self) -> None:
        path = self.config.stats_path
        if path is None:
            return
        tmp = Path(f"{path}.tmp")
        tmp.write_text(json.dumps(self.stats(), sort_keys=True) + "\n")
        os.replace(tmp, path)

    # -- the loop -------------------------------------------------------------------------

    def run(self, stop: threading.Event, duration_s: float | None = None,
            on_tick: Callable[[GroundStation], None] | None = None, max_batch: int = 512) -> None:
        """Process until ``stop`` is set or ``duration_s`` has passed; final tick and stats."""
        t0 = time.monotonic()
        end = None if duration_s is None else t0 + duration_s
        tick_s = self.config.tick_ms / 1000
        next_tick = t0 + tick_s
        next_stats = t0
        while not stop.is_set():
            now = time.monotonic()
            if end is not None and now >= end:
                break
            msg = self.link.get(max(0.0, min(next_tick, end or next_tick) - now))
            n = 0
            while msg is not None:
                self.handle(msg)
                n += 1
                msg = self.link.get(0) if n < max_batch else None
            now = time.monotonic()
            if now >= next_tick:
                self.tick()
                next_tick = now + tick_s
                if on_tick is not None:
                    on_tick(self)
                if now >= next_stats:
                    self.write_stats()
                    next_stats = now + self.config.stats_every_ms / 1000
        stop_runs = getattr(self.fusion, "stop_runs", None)
        if stop_runs is not None:  # no fusion run started now would be looked at
            stop_runs()
        drain_end = time.monotonic() + STOP_DRAIN_S  # what already arrived is still stored (bounded in time)
        while time.monotonic() < drain_end:
            if (msg := self.link.get(0)) is None:
                break
            self.handle(msg)
        self.tick()
        self.write_stats()
