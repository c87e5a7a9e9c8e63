"""The agent's Zenoh side: the only module of drone_agent that opens a Zenoh session.

A client session (or a peer where no router exists; multicast scouting off, via common/zenoh_config.py) that
- puts encoded reports on ``fleet/<uav>/report`` and statuses on ``fleet/<uav>/status``,
- holds the liveliness token ``fleet/<uav>/alive`` (the ground station learns of a lost drone
  from its DELETE),
- answers queries on ``fleet/<uav>/latest`` with the latest encoded report,
- answers queries on ``fleet/<uav>/crop?track=<n>`` with a JPEG crop of that tracked person from
  the agent's recent frames (``set_crop_source``; the only image that leaves the drone, and only
  when asked), in a thread of its own so a crop never holds up a latest-report query.

A Zenoh client cannot open a session without a router, so the session opens in the node's
thread, retrying until a router answers; the agent's loop never waits for it. While no router is
connected (not yet, or lost), or no subscriber matches the reports (a Zenoh publisher sends
nothing then: the ground station is away, or an access rule keeps its subscription from the
drone), reports go to the store-and-forward ``Outbox`` (drone_agent/outbox.py; counted in
``dropped_offline``) and a forwarder thread sends them oldest first at the outbox's catch-up
rate once both are back; statuses are skipped. An open client
retries its connect endpoints by itself (``CONNECT_RETRY_JSON5``) and, once a router is back,
re-declares its token and queryable there. Queries are handed by Zenoh to a FIFO channel and
answered by one small thread of this module (no work in Zenoh callbacks).
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, replace

import zenoh

from common import keys
from common.errors import ConfigError
from common.zenoh_config import CONNECT_RETRY_JSON5, ZenohSettings, build_config, open_until_router
from drone_agent.outbox import Outbox

log = logging.getLogger(__name__)

OPEN_ATTEMPT_MS = 1000  # one zenoh.open attempt; the agent retries until the router is up or it stops
RESEND_MARGIN_S = 1.0  # reports sent within the link's lease + this before it went are sent again


@dataclass(frozen=True, slots=True)
class LinkCounters:
    link_ok: bool
    reports_sent: int
    statuses_sent: int
    dropped_offline: int  # reports not sent at once (no router, or no subscriber matched): queued
    queries_answered: int
    reconnects: int  # times the link came back after being lost
    open_attempts: int  # zenoh.open attempts before the session opened
    matched: bool = False  # a subscriber matches the reports now
    backlog: int = 0  # reports waiting in the outbox
    forwarded: int = 0  # reports sent from the outbox
    outbox_dropped: int = 0  # reports that fell off the outbox's bound
    resent: int = 0  # reports sent again because the link or the subscriber went just after


class AgentNode:
    """One UAV's Zenoh presence. ``open()`` returns at once: the session opens in the node's
    thread as soon as a router answers (until then every put is dropped and counted), then the
    same thread answers latest-report queries. ``close()`` or a ``with`` block ends it."""

    def __init__(self, uav_id: str, settings: ZenohSettings, outbox: Outbox | None = None):
        """``settings``: a client (or peer) session's ZenohSettings, e.g. from the zenoh flags of
        common/zenoh_config.py; the connect timeout is set here (one open attempt). ``outbox``:
        where reports wait for the link (default: one in memory with the default bounds)."""
        self.uav_id = keys.validate_uav_id(uav_id)
        if settings.mode == "router":
            raise ConfigError(f"expected a client or peer session for an agent, got mode {settings.mode!r}")
        self._settings = replace(settings, connect_timeout_ms=OPEN_ATTEMPT_MS)
        self._config = None
        self._session = None
        self._report_pub = None
        self._status_pub = None
        self._token = None
        self._queryable = None
        self._crop_queryable = None
        self._crop_source = None
        self._crop_thread: threading.Thread | None = None
        self._crops_answered = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._opened = threading.Event()
        self._lock = threading.Lock()
        self._latest: bytes | None = None
        self._link_ok = False
        self._ever_linked = False
        self._reports_sent = 0
        self._statuses_sent = 0
        self._dropped_offline = 0
        self._queries_answered = 0
        self._reconnects = 0
        self._open_attempts = 0
        self.outbox = outbox if outbox is not None else Outbox()
        self._matched = False
        self._matching_listener = None
        self._said_unmatched = False
        self._forwarder: threading.Thread | None = None
        self._recent: collections.deque = collections.deque(maxlen=4096)  # (monotonic s, stamp_ms, payload) sent live
        self._resend_s = (settings.lease_ms or 10_000) / 1000.0 + RESEND_MARGIN_S
        self._resent = 0

    def open(self) -> AgentNode:
        """Start connecting (ConfigError at once if the settings are invalid)."""
        if self._thread is not None:
            raise RuntimeError("AgentNode.open called twice")
        config = build_config(self._settings)
        config.insert_json5("connect/retry", CONNECT_RETRY_JSON5)
        self._config = config
        self._thread = threading.Thread(target=self._run, name=f"zenoh {self.uav_id}", daemon=True)
        self._thread.start()
        self._forwarder = threading.Thread(target=self._forward, name=f"outbox {self.uav_id}", daemon=True)
        self._forwarder.start()
        return self

    def _on_matching(self, status) -> None:  # a Zenoh callback: only a flag
        self._matched = bool(status.matching)

    def matched(self) -> bool:
        """Whether a subscriber matches this drone's reports now (says so once when none does)."""
        ok = self._matched
        if not ok and self._link_ok and not self._said_unmatched:
            self._said_unmatched = True
            log.warning("no subscriber matches %s: reports wait in the outbox (is the ground station up, "
                        "and may this drone see its subscription?)", keys.report_key(self.uav_id))
        elif ok and self._said_unmatched:
            self._said_unmatched = False
            log.info("a subscriber matches %s again", keys.report_key(self.uav_id))
        return ok

    def _forward(self) -> None:
        """Send the outbox, oldest first, at its catch-up rate while the link is up and matched."""
        period_s = 1.0 / self.outbox.config.catchup_hz
        was_matched = False
        while not self._stop.wait(period_s):
            matched = self._matched
            if was_matched and not matched:
                self._requeue_recent("no subscriber matches any more")
            was_matched = matched
            if not len(self.outbox) or not matched:
                continue
            item = self.outbox.oldest()
            if item is None:
                continue
            handle, payload = item
            if self._put("_report_pub", payload):
                self.outbox.done(handle)
                self._sent(time.time_ns() // 1_000_000, payload)  # (its age bound starts again)

    def wait_open(self, timeout_s: float) -> bool:
        """Wait until the session is open (a router answered once); False on timeout."""
        return self._opened.wait(timeout_s)

    def _open_session(self):
        def failed(attempt: int, exc: Exception) -> None:
            with self._lock:
                self._open_attempts = attempt
            if attempt == 1 or attempt % 30 == 0:
                log.warning("no router at %s yet (attempt %d): %s", list(self._settings.connect), attempt, exc)

        session = open_until_router(self._config, self._stop, failed)
        with self._lock:
            self._open_attempts += session is not None  # the attempt that opened it
        return session

    def _declare(self, s) -> None:
        # reports block rather than drop when a queue on their way is full (a loaded router, a catch-up
        # burst): a dropped report would be sent, not requeued, and never arrive; statuses may drop
        self._report_pub = s.declare_publisher(keys.report_key(self.uav_id), congestion_control=zenoh.CongestionControl.BLOCK)
        self._matching_listener = self._report_pub.declare_matching_listener(self._on_matching)
        self._status_pub = s.declare_publisher(keys.status_key(self.uav_id), congestion_control=zenoh.CongestionControl.DROP)
        self._token = s.liveliness().declare_token(keys.alive_key(self.uav_id))
        self._queryable = s.declare_queryable(keys.latest_key(self.uav_id))  # default handler: a FIFO channel
        if self._crop_source is not None:
            self._crop_queryable = s.declare_queryable(keys.crop_key(self.uav_id))

    def _run(self) -> None:
        session = self._open_session()
        if session is None:
            return
        with self._lock:
            if self._stop.is_set():  # closed while the session was opening
                session.close()
                return
            self._session = session
            self._declare(session)
        self._opened.set()
        self.link_ok()
        log.info("zenoh client %s open, connect %s", session.zid(), list(self._settings.connect))
        if self._crop_queryable is not None:
            self._crop_thread = threading.Thread(
                target=self._serve, args=(self._crop_queryable, keys.crop_key(self.uav_id), self._answer_crop, "_crops_answered", "crop"),
                name=f"crops {self.uav_id}", daemon=True)
            self._crop_thread.start()
        self._serve(self._queryable, keys.latest_key(self.uav_id), self._answer_latest, "_queries_answered", "latest-report")

    def link_ok(self) -> bool:
        """Whether a router is connected now (refreshes the cached state; ~50 us)."""
        with self._lock:
            session = self._session
        try:
            ok = session is not None and bool(session.info.routers_zid() or session.info.peers_zid())
        except zenoh.ZError:  # closed meanwhile
            ok = False
        with self._lock:
            if ok and not self._link_ok:
                if self._ever_linked:
                    self._reconnects += 1
                    log.info("router link back (reconnect %d)", self._reconnects)
                self._ever_linked = True
            elif not ok and self._link_ok:
                log.warning("router link lost; reports wait in the outbox until it is back")
            lost = not ok and self._link_ok
            self._link_ok = ok
        if lost:
            self._requeue_recent("the router link went")
        return ok

    def _sent(self, stamp_ms: int, payload: bytes) -> None:
        now = time.monotonic()
        with self._lock:
            self._recent.append((now, stamp_ms, payload))
            while self._recent and self._recent[0][0] < now - self._resend_s:
                self._recent.popleft()

    def _requeue_recent(self, why: str) -> None:
        """Put what was sent in the last lease + RESEND_MARGIN_S back in the outbox: a link that
        dies takes the reports still on their way with it, unseen by the sender, and a link that
        falls silent (a radio drop) is only known gone once its lease ran out (the ground station
        keeps each (uav, boot, seq) once, so a copy that did arrive is only counted a duplicate)."""
        cutoff = time.monotonic() - self._resend_s
        with self._lock:
            again = [(st, p) for t, st, p in self._recent if t >= cutoff]
            self._recent.clear()
        for stamp_ms, payload in again:
            self.outbox.put(stamp_ms, payload)
        if again:
            with self._lock:
                self._resent += len(again)
            log.info("%s: the last %d report(s) sent go again from the outbox", why, len(again))

    def _put(self, which: str, payload: bytes) -> bool:
        if self.link_ok():
            with self._lock:
                pub = getattr(self, which)
            if pub is not None:
                try:
                    pub.put(payload)
                    return True
                except zenoh.ZError as exc:
                    log.debug("put failed: %s", exc)
        return False

    def put_report(self, payload: bytes, stamp_ms: int | None = None) -> bool:
        """Put an encoded report; False when it went to the outbox instead (no router connected,
        or no subscriber matched). ``stamp_ms``: its capture stamp (the outbox's age bound)."""
        stamp_ms = time.time_ns() // 1_000_000 if stamp_ms is None else stamp_ms
        sent = self.matched() and self._put("_report_pub", payload)
        if sent:
            self._sent(stamp_ms, payload)
        else:
            self.outbox.put(stamp_ms, payload)
        with self._lock:
            if sent:
                self._reports_sent += 1
            else:
                self._dropped_offline += 1
        return sent

    def put_status(self, payload: bytes) -> bool:
        """Put an encoded status; False when no router is connected."""
        sent = self._put("_status_pub", payload)
        if sent:
            with self._lock:
                self._statuses_sent += 1
        return sent

    def set_latest(self, payload: bytes) -> None:
        """The encoded report the latest-report queryable answers with."""
        with self._lock:
            self._latest = payload

    def set_crop_source(self, answer) -> None:
        """Answer ``fleet/<uav>/crop`` queries with ``answer(parameters) -> (jpeg, None) | (None, why)``
        (drone_agent/crops.py's ``FrameRing.answer``); call it before ``open()``."""
        if self._thread is not None:
            raise RuntimeError("AgentNode.set_crop_source called after open")
        self._crop_source = answer

    @property
    def crops_answered(self) -> int:
        with self._lock:
            return self._crops_answered

    def _answer_crop(self, query) -> tuple[bytes | None, str | None]:
        try:
            data, why = self._crop_source(str(query.parameters))
        except Exception as exc:  # noqa: BLE001 - the query gets the reason, the node goes on
            return None, f"cannot cut the crop: {exc}"
        return data, why or "no crop"

    def _answer_latest(self, query) -> tuple[bytes | None, str | None]:
        with self._lock:
            latest = self._latest
        return latest, f"expected a report of {self.uav_id}, got none yet"

    def _serve(self, queryable, key: str, answer, counter: str, what: str) -> None:
        """Answer each query of ``queryable`` with ``answer(query) -> (payload, why)`` (payload None:
        an error reply saying why), counting the answers in ``self.<counter>``; ends when it is undeclared."""
        try:
            for query in queryable:
                try:
                    data, why = answer(query)
                    if data is None:
                        query.reply_err(why)
                    else:
                        query.reply(key, data)
                        with self._lock:
                            setattr(self, counter, getattr(self, counter) + 1)
                except zenoh.ZError as exc:
                    log.warning("cannot answer a %s query: %s", what, exc)
                finally:
                    query.drop()
        except zenoh.ZError as exc:
            log.debug("%s queryable closed: %s", what, exc)

    def counters(self) -> LinkCounters:
        with self._lock:
            return LinkCounters(self._link_ok, self._reports_sent, self._statuses_sent, self._dropped_offline,
                                self._queries_answered, self._reconnects, self._open_attempts, self._matched,
                                len(self.outbox), self.outbox.sent, self.outbox.dropped, self._resent)

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        self._stop.set()
        with self._lock:
            session, self._session = self._session, None
            handles = [self._matching_listener, self._token, self._queryable, self._crop_queryable, self._report_pub,
                       self._status_pub]
            self._token = self._queryable = self._crop_queryable = self._report_pub = self._status_pub = None
            self._matching_listener = None
            self._link_ok = False
        for obj in handles:
            if obj is not None:
                try:
                    obj.undeclare()
                except zenoh.ZError as exc:
                    log.debug("undeclare: %s", exc)
        if self._forwarder is not None:
            self._forwarder.join(2.0)
            self._forwarder = None
        if len(self.outbox):
            log.warning("%d report(s) still in the outbox at exit%s", len(self.outbox),
                        "" if self.outbox.config.path is None else f" (kept in {self.outbox.config.path})")
        self.outbox.close()
        if self._thread is not None:
            self._thread.join(OPEN_ATTEMPT_MS / 1000.0 + 2.0)
            if self._thread.is_alive():
                log.warning("zenoh thread of %s did not stop", self.uav_id)
            self._thread = None
        if self._crop_thread is not None:
            self._crop_thread.join(2.0)
            self._crop_thread = None
        if session is not None:
            session.close()

    def __enter__(self) -> AgentNode:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()
