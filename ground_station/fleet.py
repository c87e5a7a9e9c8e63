"""Fleet state of the ground station: pure, no clocks, no network.

``FleetState`` takes decoded messages (``apply_report``, ``apply_status``, ``set_alive``) with the
receive time ``now_ms`` and answers ``snapshot(now_ms)``: a frozen ``FleetSnapshot`` of plain
data (UAVs and people) that the alert rules read. A person fusion step (several UAVs seeing the
same person) sits between the two: it maps ``snapshot.people`` to fused people of the same
``PersonView`` type (``FleetSnapshot.with_people``), so the rules never know whether it ran.

Sequence numbers and stamps are trusted only within bounds (ground_station/sequence.py): per
UAV and agent run (``boot``), what never arrived counts as lost, what arrives late or replayed
from the agent's queue is kept as "late" and taken back out of the lost count, a stamp beyond
the clock-skew window or a seq jump its stamp cannot explain is refused (counted, never
applied). Only the newest report (by capture stamp), when it is no older than ``late_ms``,
updates the UAV's pose and people: replayed history is stored but raises no alert.

Which UAVs are admitted: those of ``roster`` when one is given, else the first ``max_uavs``
ids heard; messages of any other id are refused and counted (``refused_uavs``).
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

from common.actions import PRIMARY
from common.report import Report, Status
from ground_station.sequence import DEFAULT_MAX_REPORT_HZ, DEFAULT_SKEW_MS, Sequencer

DEFAULT_MAX_UAVS = 64  # UAV ids admitted without a roster
MAX_REFUSED_IDS = 32  # refused ids remembered by name (all are counted)
RATE_WINDOW_MS = 5000  # report rate measured over this window of receive times
LYING = PRIMARY.index("Lying")


@dataclass(frozen=True, slots=True)
class PersonView:
    """One person as the rules see it (one UAV's track, or a fused person)."""

    key: str  # "uav/track" for a single-UAV person; a fusion step gives fused people their own key
    uav: str  # the UAV that saw it (for a fused person: the one with the latest sighting)
    track: int
    xyxy: tuple[int, int, int, int]  # in that UAV's latest frame
    primary: int | None
    secondary: int | None
    conf: float
    lat_deg: float | None
    lon_deg: float | None
    pos_err_m: float | None
    first_seen_ms: int  # capture stamps
    last_seen_ms: int
    primary_since_ms: int | None  # capture stamp since which `primary` holds (unknown frames don't break it)
    rx_ms: int  # receive time of the latest sighting
    sources: tuple[tuple[str, int], ...] = ()  # (uav, track) pairs behind this person
    # a fused person: (primary, primary_since_ms, last_seen_ms) of each member track
    member_actions: tuple[tuple[int | None, int | None, int], ...] = ()

    @property
    def primary_for_ms(self) -> int:
        """How long the current primary action has held, in capture time (0 if unknown)."""
        return 0 if self.primary_since_ms is None else self.last_seen_ms - self.primary_since_ms

    def _spans(self) -> tuple[tuple[int | None, int | None, int], ...]:
        return self.member_actions or ((self.primary, self.primary_since_ms, self.last_seen_ms),)

    def says(self, primary: int) -> bool:
        """True when the person, or one of a fused person's members, is seen doing ``primary`` now."""
        return any(pr == primary for pr, _, _ in self._spans())

    def held_ms(self, primary: int) -> int:
        """How long ``primary`` has held in the longest-agreeing source (capture time; 0: none says
        so): a fused person's members may disagree, and one drone's steady view is enough."""
        return max((last - since for pr, since, last in self._spans() if pr == primary and since is not None), default=0)


@dataclass(frozen=True, slots=True)
class UavView:
    uav: str
    alive: bool | None  # None: no liveliness news yet
    alive_changed_ms: int | None
    first_seen_ms: int  # receive time of the first message of any kind
    last_report_rx_ms: int | None
    last_stamp_ms: int | None  # capture stamp of the newest report
    seq: int | None  # of the newest report
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None
    heading_deg: float | None
    gps_fix: bool
    n_people: int  # in the newest report
    reports: int  # accepted (new) reports
    lost: int  # seq gaps not filled (yet)
    duplicates: int
    reordered: int
    restarts: int
    report_hz: float  # over the last RATE_WINDOW_MS of receive times
    latency_ms: int | None  # receive time - capture stamp of the newest report
    status: Status | None
    status_rx_ms: int | None
    boot: int | None = None  # the current run's boot id (None: not sent, or no report yet)
    late: int = 0  # stored reports that came late (replayed, reordered, or older than late_ms)
    refused: int = 0  # reports refused: stamp beyond the skew window, or an implausible seq jump


@dataclass(frozen=True, slots=True)
class FleetSnapshot:
    now_ms: int
    uavs: tuple[UavView, ...]
    people: tuple[PersonView, ...]
    refused_uavs: int = 0  # messages of UAV ids not admitted (roster, or the cap on new ids)
    refused_uav_ids: tuple[str, ...] = ()  # the first few of them
    router_link: bool | None = None  # the ground station's own router link (None: not known here)
    router_link_since_ms: int | None = None  # when it last changed

    def with_people(self, people: Sequence[PersonView]) -> FleetSnapshot:
        return replace(self, people=tuple(people))

    def uav(self, uav: str) -> UavView | None:
        return next((u for u in self.uavs if u.uav == uav), None)


@dataclass(frozen=True, slots=True)
class ReportOutcome:
    kind: str  # "new", "restart" (new, after an agent restart), "late" (stored, not applied), "duplicate",
    #            "future" / "jump" (refused: stamp or seq out of bounds), "refused_uav" (not admitted)
    gap: int = 0  # seqs newly counted lost by this report
    boot: int | None = None  # the stream it was counted in (negative: inferred, the report had no boot id)

    @property
    def applied(self) -> bool:
        return self.kind in ("new", "restart")

    @property
    def stored(self) -> bool:
        return self.kind in ("new", "restart", "late")


@dataclass(slots=True)
class _Uav:
    uav: str
    first_seen_ms: int
    alive: bool | None = None
    alive_changed_ms: int | None = None
    last_report: Report | None = None
    last_report_rx_ms: int | None = None
    seq: Sequencer = field(default_factory=Sequencer)
    reports: int = 0
    late: int = 0
    refused: int = 0
    duplicates: int = 0
    restarts: int = 0
    rx_times: deque = field(default_factory=deque)
    status: Status | None = None
    status_rx_ms: int | None = None


class FleetState:
    """Per-UAV and per-person state, fed decoded messages with their receive time ``now_ms``."""

    def __init__(self, person_timeout_ms: int = 10_000, *, roster=None, max_uavs: int = DEFAULT_MAX_UAVS,
                 skew_ms: int = DEFAULT_SKEW_MS, max_report_hz: float = DEFAULT_MAX_REPORT_HZ,
                 late_ms: int | None = None):
        self.person_timeout_ms = person_timeout_ms
        self.roster = None if roster is None else frozenset(roster)
        self.max_uavs = int(max_uavs)
        self.skew_ms = int(skew_ms)
        self.max_report_hz = float(max_report_hz)
        self.late_ms = self.skew_ms if late_ms is None else int(late_ms)
        self._uavs: dict[str, _Uav] = {}
        self._people: dict[tuple[str, int], PersonView] = {}
        self.refused_uavs = 0
        self.refused_uav_ids: dict[str, None] = {}

    def admits(self, uav: str) -> bool:
        """Whether messages of ``uav`` are taken (the roster, or room under the cap)."""
        if uav in self._uavs:
            return True
        return uav in self.roster if self.roster is not None else len(self._uavs) < self.max_uavs

    def _uav(self, uav: str, now_ms: int) -> _Uav | None:
        u = self._uavs.get(uav)
        if u is None:
            if not self.admits(uav):
                self.refused_uavs += 1
                if len(self.refused_uav_ids) < MAX_REFUSED_IDS:
                    self.refused_uav_ids[uav] = None
                return None
            u = self._uavs[uav] = _Uav(uav=uav, first_seen_ms=now_ms,
                                       seq=Sequencer(skew_ms=self.skew_ms, max_report_hz=self.max_report_hz))
        return u

    # -- inputs ---------------------------------------------------------------------------

    def apply_report(self, report: Report, now_ms: int, known=None) -> ReportOutcome:
        """Judge and apply ``report``. ``known(uav, boot, seq) -> bool`` (the store) answers for
        seqs older than the in-memory duplicate window."""
        u = self._uav(report.uav, now_ms)
        if u is None:
            return ReportOutcome("refused_uav")
        ask = None if known is None else (lambda boot, seq: boot >= 0 and known(report.uav, boot, seq))
        v = u.seq.judge(report.seq, report.stamp_ms, report.boot, now_ms, ask)
        if v.kind == "duplicate":
            u.duplicates += 1
            return ReportOutcome("duplicate", 0, v.boot)
        if not v.accepted:
            u.refused += 1
            return ReportOutcome(v.kind, 0, v.boot)
        kind = v.kind
        if kind != "late" and now_ms - report.stamp_ms > self.late_ms:
            kind = "late"  # history (e.g. replayed after an outage): stored, not shown as now
        if kind == "late":
            u.late += 1
            return ReportOutcome("late", v.gap, v.boot)
        u.reports += 1
        u.rx_times.append(now_ms)
        while u.rx_times and u.rx_times[0] < now_ms - RATE_WINDOW_MS:
            u.rx_times.popleft()
        if kind == "restart":
            u.restarts += 1
            for key in [k for k in self._people if k[0] == report.uav]:  # its track ids start again too
                del self._people[key]
        u.last_report, u.last_report_rx_ms = report, now_ms
        for p in report.people:
            self._update_person(report, p, now_ms)
        return ReportOutcome(kind, v.gap, v.boot)

    def seed_stream(self, uav: str, boot: int, first_seq: int, max_seq: int, first_stamp_ms: int,
                    max_stamp_ms: int, received: int, seen, now_ms: int) -> bool:
        """A UAV's stream as the store holds it, after a restart (``Sequencer.seed``); False if
        the UAV is not admitted."""
        u = self._uav(uav, now_ms)
        if u is None:
            return False
        u.seq.seed(boot, first_seq, max_seq, first_stamp_ms, max_stamp_ms, received, seen)
        return True

    def _update_person(self, r: Report, p, now_ms: int) -> None:
        key = (r.uav, p.track)
        old = self._people.get(key)
        if old is None:
            since = r.stamp_ms if p.primary is not None else None
            first = r.stamp_ms
        else:
            first = old.first_seen_ms
            prev = old
            if p.primary is None:  # unknown this frame: keep the running action
                since = prev.primary_since_ms
            elif p.primary == prev.primary and prev.primary_since_ms is not None:
                since = prev.primary_since_ms
            else:
                since = r.stamp_ms
        primary = p.primary if p.primary is not None else (old.primary if old else None)
        located = p.lat_deg is not None or old is None  # keep the last known position otherwise
        src = p if located else old
        self._people[key] = PersonView(
            key=f"{r.uav}/{p.track}", uav=r.uav, track=p.track, xyxy=p.xyxy, primary=primary,
            secondary=p.secondary, conf=p.conf,
            lat_deg=src.lat_deg, lon_deg=src.lon_deg, pos_err_m=src.pos_err_m,
            first_seen_ms=first, last_seen_ms=r.stamp_ms, primary_since_ms=since, rx_ms=now_ms,
            sources=(key,),
        )

    def apply_status(self, status: Status, now_ms: int) -> None:
        u = self._uav(status.uav, now_ms)
        if u is None:
            return
        if status.stamp_ms > now_ms + self.skew_ms:
            u.refused += 1
            return
        if u.status is None or status.stamp_ms >= u.status.stamp_ms:
            u.status, u.status_rx_ms = status, now_ms

    def set_alive(self, uav: str, alive: bool, now_ms: int) -> bool:
        """Record a liveliness PUT (True) / DELETE (False); True if it changed the state."""
        u = self._uav(uav, now_ms)
        if u is None or u.alive is alive:
            return False
        u.alive, u.alive_changed_ms = alive, now_ms
        return True

    def expire(self, now_ms: int) -> int:
        """Forget people not seen for ``person_timeout_ms`` (receive time); how many."""
        old = [k for k, p in self._people.items() if now_ms - p.rx_ms > self.person_timeout_ms]
        for k in old:
            del self._people[k]
        return len(old)

    # -- outputs --------------------------------------------------------------------------

    def snapshot(self, now_ms: int) -> FleetSnapshot:
        self.expire(now_ms)
        return FleetSnapshot(
            now_ms=now_ms,
            uavs=tuple(self._view(u, now_ms) for _, u in sorted(self._uavs.items())),
            people=tuple(p for _, p in sorted(self._people.items())),
            refused_uavs=self.refused_uavs,
            refused_uav_ids=tuple(self.refused_uav_ids),
        )

    @staticmethod
    def _view(u: _Uav, now_ms: int) -> UavView:
        r = u.last_report
        recent = [t for t in u.rx_times if t >= now_ms - RATE_WINDOW_MS]
        span_ms = max(now_ms - recent[0], 1000) if recent else RATE_WINDOW_MS
        return UavView(
            uav=u.uav, alive=u.alive, alive_changed_ms=u.alive_changed_ms, first_seen_ms=u.first_seen_ms,
            last_report_rx_ms=u.last_report_rx_ms, last_stamp_ms=r.stamp_ms if r else None,
            seq=r.seq if r else None, lat_deg=r.lat_deg if r else None, lon_deg=r.lon_deg if r else None,
            alt_m=r.alt_m if r else None, heading_deg=r.heading_deg if r else None,
            gps_fix=bool(r and r.gps_fix), n_people=len(r.people) if r else 0, reports=u.reports, lost=u.seq.lost,
            duplicates=u.duplicates, reordered=u.late, restarts=u.restarts,
            report_hz=len(recent) * 1000.0 / span_ms if recent else 0.0,
            latency_ms=(u.last_report_rx_ms - r.stamp_ms) if r else None,
            status=u.status, status_rx_ms=u.status_rx_ms, boot=r.boot if r else None, late=u.late,
            refused=u.refused,
        )

    def totals(self) -> dict[str, int]:
        """Fleet-wide counters: reports, lost, duplicates, reordered (= late), late, refused,
        restarts, refused_uavs."""
        names = ("reports", "duplicates", "late", "refused", "restarts")
        out = {n: sum(getattr(u, n) for u in self._uavs.values()) for n in names}
        out["lost"] = sum(u.seq.lost for u in self._uavs.values())
        out["reordered"] = out["late"]
        out["refused_uavs"] = self.refused_uavs
        return out


class _Run:
    """One fusion run in its own daemon thread (a process may exit while it runs)."""

    def __init__(self, fn, *args):
        self._result = None
        self._done = threading.Event()

        def work() -> None:
            try:
                self._result = fn(*args)
            except Exception:  # noqa: BLE001 - one failed run must not end the ground station
                logging.getLogger("ground_station").exception("fusion run failed; the last picture stays")
            finally:
                self._done.set()

        self.thread = threading.Thread(target=work, name="fusion", daemon=True)
        self.thread.start()

    def done(self) -> bool:
        return self._done.is_set()

    def result(self):
        """The fused people, or None if the run failed."""
        return self._result


class FusionHook:
    """Adapts a person fusion step (``ground_station.fusion.Fusion``: ``update(observations,
    now_ms) -> fused people``) to the hook between fleet state and the rules: located people go
    through the fusion and come back as one ``PersonView`` per fused person (key ``fused-<id>``,
    ``sources`` = its (uav, track) members, the running action's start = the earliest among the
    members that agree with the fused action); people without a position pass through as they are.

    The fusion runs at most every ``every_ms`` (it costs far more than the rest of the ground
    station); in between, the fused people of the last run are returned again (the rules then see
    them up to ``every_ms`` late), the unlocated people always fresh. With ``background=True`` it
    runs in a daemon worker thread, one run at a time, so the loop keeps decoding reports
    meanwhile (it then returns the last finished run); ``close()`` waits at most ``close_wait_s``
    for a run under way, so a stop is never held up by the fusion.
    """

    def __init__(self, fusion, default_err_m: float = 10.0, every_ms: int = 0, background: bool = False):
        from ground_station.fusion import PersonObservation  # the fusion step, pure

        self._observation = PersonObservation
        self.fusion = fusion
        self.default_err_m = default_err_m
        self.every_ms = every_ms
        self.runs = 0
        self._started_ms: int | None = None
        self._fused: list[PersonView] = []
        self.background = background
        self.close_wait_s = 0.2
        self._stopped = False  # no new run (the ground station is stopping)
        self._pending: _Run | None = None

    def __call__(self, people: Sequence[PersonView], now_ms: int) -> list[PersonView]:
        unlocated = [p for p in people if p.lat_deg is None or p.lon_deg is None]
        if self._pending is not None and self._pending.done():
            result, self._pending = self._pending.result(), None
            if result is not None:
                self._fused = result
            self.runs += 1
        due = self._started_ms is None or not 0 <= now_ms - self._started_ms < self.every_ms
        if due and self._pending is None and not self._stopped:
            self._started_ms = now_ms
            if not self.background:
                self._fused = self._fuse(people, now_ms)
                self.runs += 1
            else:
                self._pending = _Run(self._fuse, tuple(people), now_ms)
        return unlocated + self._fused

    def stop_runs(self) -> None:
        """Start no new run: what is returned from now on is the last finished one."""
        self._stopped = True

    def close(self) -> None:
        self._stopped = True
        if self._pending is not None:
            self._pending.thread.join(self.close_wait_s)

    def _fuse(self, people: Sequence[PersonView], now_ms: int) -> list[PersonView]:
        located = [p for p in people if p.lat_deg is not None and p.lon_deg is not None]
        by_source = {(p.uav, p.track): p for p in located}
        obs = [self._observation(p.uav, p.track, p.lat_deg, p.lon_deg,
                                 p.pos_err_m if p.pos_err_m is not None else self.default_err_m,
                                 p.last_seen_ms, p.primary, p.secondary) for p in located]
        out = []
        for f in self.fusion.update(obs, now_ms):
            members = [by_source[m] for m in sorted(f.members) if m in by_source]
            if not members:
                continue
            latest = max(members, key=lambda p: p.last_seen_ms)
            agree = [p.primary_since_ms for p in members if p.primary == f.primary and p.primary_since_ms is not None]
            out.append(PersonView(
                key=f"fused-{f.id}", uav=latest.uav, track=latest.track, xyxy=latest.xyxy, primary=f.primary,
                secondary=f.secondary, conf=max(p.conf for p in members), lat_deg=f.lat_deg, lon_deg=f.lon_deg,
                pos_err_m=f.err_m, first_seen_ms=min(p.first_seen_ms for p in members),
                last_seen_ms=max(p.last_seen_ms for p in members), primary_since_ms=min(agree) if agree else None,
                rx_ms=max(p.rx_ms for p in members), sources=tuple((p.uav, p.track) for p in members),
                member_actions=tuple((p.primary, p.primary_since_ms, p.last_seen_ms) for p in members),
            ))
        return out
