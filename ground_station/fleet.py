"""Fleet state of the ground station: pure, no clocks, no network.

``FleetState`` takes decoded messages (``apply_report``, ``apply_status``, ``set_alive``) with the
receive time ``now_ms`` and answers ``snapshot(now_ms)``: a frozen ``FleetSnapshot`` of plain
data (UAVs and people) that the alert rules read. A person fusion step (several UAVs seeing the
same person) sits between the two: it maps ``snapshot.people`` to fused people of the same
``PersonView`` type (``FleetSnapshot.with_people``), so the rules never know whether it ran.

Sequence numbers (per UAV): a seq above the highest seen so far counts the gap as lost; a
missing seq that arrives late (within ``REORDER_WINDOW``) is taken back from the lost count and
counted as reordered; a seq at or below the highest with a capture stamp *newer* than the newest
report means the agent restarted (seq starts again), anything else is a duplicate. Only the
newest report (by capture stamp) updates the UAV's pose and people.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field, replace

from common.actions import PRIMARY
from common.report import Report, Status

REORDER_WINDOW = 1024  # missing seqs remembered for late arrival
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

    @property
    def primary_for_ms(self) -> int:
        """How long the current primary action has held, in capture time (0 if unknown)."""
        return 0 if self.primary_since_ms is None else self.last_seen_ms - self.primary_since_ms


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


@dataclass(frozen=True, slots=True)
class FleetSnapshot:
    now_ms: int
    uavs: tuple[UavView, ...]
    people: tuple[PersonView, ...]

    def with_people(self, people: Sequence[PersonView]) -> FleetSnapshot:
        return replace(self, people=tuple(people))

    def uav(self, uav: str) -> UavView | None:
        return next((u for u in self.uavs if u.uav == uav), None)


@dataclass(frozen=True, slots=True)
class ReportOutcome:
    kind: str  # "new", "late" (a missing seq arrived), "duplicate", "restart" (new, after an agent restart)
    gap: int = 0  # seqs newly counted lost by this report

    @property
    def applied(self) -> bool:
        return self.kind in ("new", "restart")


@dataclass(slots=True)
class _Uav:
    uav: str
    first_seen_ms: int
    alive: bool | None = None
    alive_changed_ms: int | None = None
    last_report: Report | None = None
    last_report_rx_ms: int | None = None
    max_seq: int | None = None
    missing: dict[int, None] = field(default_factory=dict)  # ordered: oldest first
    reports: int = 0
    lost: int = 0
    duplicates: int = 0
    reordered: int = 0
    restarts: int = 0
    rx_times: deque = field(default_factory=deque)
    status: Status | None = None
    status_rx_ms: int | None = None


class FleetState:
    """Per-UAV and per-person state, fed decoded messages with their receive time ``now_ms``."""

    def __init__(self, person_timeout_ms: int = 10_000):
        self.person_timeout_ms = person_timeout_ms
        self._uavs: dict[str, _Uav] = {}
        self._people: dict[tuple[str, int], PersonView] = {}

    def _uav(self, uav: str, now_ms: int) -> _Uav:
        u = self._uavs.get(uav)
        if u is None:
            u = self._uavs[uav] = _Uav(uav=uav, first_seen_ms=now_ms)
        return u

    # -- inputs ---------------------------------------------------------------------------

    def apply_report(self, report: Report, now_ms: int) -> ReportOutcome:
        u = self._uav(report.uav, now_ms)
        outcome = self._sequence(u, report)
        if outcome.kind == "duplicate":
            u.duplicates += 1
            return outcome
        if outcome.kind == "late":
            u.reordered += 1
            return outcome
        u.reports += 1
        u.rx_times.append(now_ms)
        while u.rx_times and u.rx_times[0] < now_ms - RATE_WINDOW_MS:
            u.rx_times.popleft()
        if outcome.kind == "restart":
            u.restarts += 1
            for key in [k for k in self._people if k[0] == report.uav]:  # its track ids start again too
                del self._people[key]
        u.last_report, u.last_report_rx_ms = report, now_ms
        for p in report.people:
            self._update_person(report, p, now_ms)
        return outcome

    def _sequence(self, u: _Uav, r: Report) -> ReportOutcome:
        if u.max_seq is None:
            u.max_seq = r.seq
            return ReportOutcome("new")
        if r.seq > u.max_seq:
            gap = r.seq - u.max_seq - 1
            for s in range(max(u.max_seq + 1, r.seq - REORDER_WINDOW), r.seq):
                u.missing[s] = None
            while len(u.missing) > REORDER_WINDOW:
                del u.missing[next(iter(u.missing))]
            u.lost += gap
            u.max_seq = r.seq
            return ReportOutcome("new", gap)
        if r.seq in u.missing:
            del u.missing[r.seq]
            u.lost -= 1
            return ReportOutcome("late")
        newest = u.last_report.stamp_ms if u.last_report is not None else -1
        if r.stamp_ms > newest:  # time went on while seq went back: the agent started again
            u.max_seq = r.seq
            u.missing.clear()
            return ReportOutcome("restart")
        return ReportOutcome("duplicate")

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
        if u.status is None or status.stamp_ms >= u.status.stamp_ms:
            u.status, u.status_rx_ms = status, now_ms

    def set_alive(self, uav: str, alive: bool, now_ms: int) -> bool:
        """Record a liveliness PUT (True) / DELETE (False); True if it changed the state."""
        u = self._uav(uav, now_ms)
        if u.alive is alive:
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
            gps_fix=bool(r and r.gps_fix), n_people=len(r.people) if r else 0, reports=u.reports, lost=u.lost,
            duplicates=u.duplicates, reordered=u.reordered, restarts=u.restarts,
            report_hz=len(recent) * 1000.0 / span_ms if recent else 0.0,
            latency_ms=(u.last_report_rx_ms - r.stamp_ms) if r else None,
            status=u.status, status_rx_ms=u.status_rx_ms,
        )

    def totals(self) -> dict[str, int]:
        """Fleet-wide counters: reports, lost, duplicates, reordered, restarts."""
        names = ("reports", "lost", "duplicates", "reordered", "restarts")
        return {n: sum(getattr(u, n) for u in self._uavs.values()) for n in names}


class FusionHook:
    """Adapts a person fusion step (``ground_station.fusion.Fusion``: ``update(observations,
    now_ms) -> fused people``) to the hook between fleet state and the rules: located people go
    through the fusion and come back as one ``PersonView`` per fused person (key ``fused-<id>``,
    ``sources`` = its (uav, track) members, the running action's start = the earliest among the
    members that agree with the fused action); people without a position pass through as they are.

    The fusion runs at most every ``every_ms`` (it costs far more than the rest of the ground
    station); in between, the fused people of the last run are returned again (the rules then see
    them up to ``every_ms`` late), the unlocated people always fresh. With ``background=True`` it
    runs in one worker thread, so the loop keeps decoding reports meanwhile (it then returns the
    last finished run; ``close()`` stops the worker).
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
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fusion") if background else None
        self._pending: Future | None = None

    def __call__(self, people: Sequence[PersonView], now_ms: int) -> list[PersonView]:
        unlocated = [p for p in people if p.lat_deg is None or p.lon_deg is None]
        if self._pending is not None and self._pending.done():
            self._fused, self._pending = self._pending.result(), None
            self.runs += 1
        due = self._started_ms is None or not 0 <= now_ms - self._started_ms < self.every_ms
        if due and self._pending is None:
            self._started_ms = now_ms
            if self._pool is None:
                self._fused = self._fuse(people, now_ms)
                self.runs += 1
            else:
                self._pending = self._pool.submit(self._fuse, tuple(people), now_ms)
        return unlocated + self._fused

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)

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
            ))
        return out
