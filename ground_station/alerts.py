"""Alert rules: objects with ``trigger(state, now_ms) -> list[Alert]``, de-duplicated by onset.

A rule names the conditions that hold in a ``FleetSnapshot`` (``conditions``: condition key ->
the Alert to raise). ``trigger`` raises an alert only for a condition that was not already
active (one alert per onset); a condition that has stopped holding for the rule's
``end_after_ms`` is forgotten, so its next onset raises again (a person whose action or position
flickers across the line for a moment is not raised again). A new condition within the rule's
``merge_m`` of an active one of its kind is that one (the fused person behind it got a new id).
``seed`` restores the active conditions after a restart (from the store), so a condition that
still holds is not raised twice (a seeded condition gets a grace period to be seen again before
it counts as ended).

Rules: ``LyingRule`` (a person lying for N s: possible casualty), ``ZoneRule`` (a located person
seen inside a polygon zone for 1 s), ``UavLostRule`` (the UAV's liveliness token was deleted),
``UavStaleRule`` (a UAV not lost but with no report for N s), ``RouterOutageRule`` (the ground
station's own router link is down: one alert for the outage, not one per drone; while it lasts,
and for ``LINK_GRACE_MS`` after it, no UAV is called lost or stale, since the liveliness and
reports of every drone go with the link), ``RefusedUavRule`` (messages of UAV ids not admitted,
by the roster or the cap on new ids: one alert).

Alert ids are key chunks (``fleet/alerts/<id>``): a type prefix and a hash of condition and
onset time, e.g. ``cas-3f2a9c01be77``.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from common.actions import PRIMARY
from common.errors import ConfigError
from common.report import Alert, AlertAck
from ground_station.fleet import LYING, FleetSnapshot, PersonView

CASUALTY = "possible_casualty"
ZONE = "zone_entry"
UAV_LOST = "uav_lost"
UAV_STALE = "uav_stale"
ROUTER_OUTAGE = "router_outage"
UAV_REFUSED = "uav_refused"
LINK_GRACE_MS = 3000  # after the router link is back: time for liveliness and reports to come again
OUTAGE_AFTER_MS = 2000  # a router link down this long is an outage (not a start-up or a blink)
_M_PER_DEG = 111_320.0  # metres per degree of latitude (and of longitude at the equator)
LOST_CONFIRM_MS = 1500  # with a known router link: liveliness gone this long (the link is looked at every 0.5 s)


def _link_quiet(state: FleetSnapshot, now_ms: int) -> bool:
    """True while the ground station's router link is down, or came back less than LINK_GRACE_MS ago."""
    if state.router_link is None:
        return False
    if state.router_link is False:
        return True
    since = state.router_link_since_ms
    return since is not None and now_ms - since < LINK_GRACE_MS


def ground_distance_m(lat_deg: float, lon_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Metres between two nearby points (equirectangular: fine within a few km)."""
    north = (lat_deg - lat2_deg) * _M_PER_DEG
    east = (lon_deg - lon2_deg) * _M_PER_DEG * math.cos(math.radians(lat_deg))
    return math.hypot(north, east)


ACK_MATCH_M = 10.0  # another station's acknowledged alert this close, same type: the same event


def same_event(ack: AlertAck, candidates: Iterable[Alert]) -> Alert | None:
    """This station's alert that another station's acknowledgement ``ack`` is about (alert ids
    differ between stations: each raises its own), or None: of the same type, about the same UAV
    (a UAV alert) or the nearest within ACK_MATCH_M (a person alert). Station-wide alerts
    (router_outage, uav_refused) are each station's own and never match."""
    if not ack.type:
        return None
    best, best_d = None, ACK_MATCH_M
    for a in candidates:
        if a.type != ack.type or a.id == ack.alert_id:
            continue
        if ack.lat_deg is not None and ack.lon_deg is not None:
            if a.lat_deg is not None and a.lon_deg is not None:
                d = ground_distance_m(ack.lat_deg, ack.lon_deg, a.lat_deg, a.lon_deg)
                if d <= best_d:
                    best, best_d = a, d
        elif ack.uav is not None and a.uav == ack.uav and a.type in (UAV_LOST, UAV_STALE):
            return a
    return best


def alert_id(prefix: str, condition: str, onset_ms: int) -> str:
    digest = hashlib.blake2b(f"{condition}@{onset_ms}".encode(), digest_size=6).hexdigest()
    return f"{prefix}-{digest}"


class Rule:
    """Base of the rules: subclasses implement ``conditions``; ``trigger`` de-duplicates."""

    type: str = ""
    prefix: str = ""
    seed_grace_ms: int = 5000  # a seeded condition is kept this long before it may end
    end_after_ms: int = 0  # an active condition ends once it has failed this long
    # a new condition this close (m) to an active one of its kind (the key up to its last ":") is
    # that one under a new name (the fused person's id changed): no new alert (0: off)
    merge_m: float = 0.0

    def __init__(self) -> None:
        self._active: dict[str, str] = {}  # condition key -> id of the alert raised at its onset
        self._grace_until: dict[str, int] = {}  # seeded keys -> time before which they cannot end
        self._failing_since: dict[str, int] = {}  # active keys that do not hold now -> since when
        self._where: dict[str, tuple[float, float]] = {}  # active keys -> last (lat_deg, lon_deg), for merge_m
        self._origin: dict[str, str] = {}  # alert id -> the condition key it was raised for
        self._ended: list[str] = []

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        """Condition key -> Alert fields (uav, message, lat_deg, lon_deg, track, extra)."""
        raise NotImplementedError

    def trigger(self, state: FleetSnapshot, now_ms: int) -> list[Alert]:
        current = self.conditions(state, now_ms)
        for k in current:
            self._failing_since.pop(k, None)
        ended = [k for k in self._active if k not in current
                 and now_ms - self._failing_since.setdefault(k, now_ms) >= self.end_after_ms
                 and self._grace_until.get(k, 0) <= now_ms]
        for k in ended:
            aid = self._active.pop(k)
            for d in (self._grace_until, self._failing_since, self._where):
                d.pop(k, None)
            if aid not in self._active.values():  # no twin carries the alert on
                self._ended.append(self._origin.pop(aid, k))
        alerts = []
        for key, fields in current.items():
            if key not in self._active and (twin := self._twin(key, fields)) is not None:
                self._active[key] = self._active[twin]
            if self.merge_m > 0 and fields.get("lat_deg") is not None and fields.get("lon_deg") is not None:
                self._where[key] = (fields["lat_deg"], fields["lon_deg"])
            if key in self._active:
                continue
            alert = Alert(id=alert_id(self.prefix, key, now_ms), type=self.type, stamp_ms=now_ms,
                          extra={"condition": key, **fields.pop("extra", {})}, **fields)
            self._active[key] = alert.id
            self._origin[alert.id] = key
            alerts.append(alert)
        return alerts

    def _twin(self, key: str, fields: dict) -> str | None:
        """The active condition of the same kind within merge_m of this new one, if any."""
        lat, lon = fields.get("lat_deg"), fields.get("lon_deg")
        if self.merge_m <= 0 or lat is None or lon is None:
            return None
        kind = key.rpartition(":")[0]
        for other, (lat2, lon2) in self._where.items():
            if other.rpartition(":")[0] == kind and other in self._active:
                if ground_distance_m(lat, lon, lat2, lon2) <= self.merge_m:
                    return other
        return None

    def seed(self, active: dict[str, str], now_ms: int) -> None:
        """Conditions already raised (condition key -> alert id), e.g. reloaded from the store
        after a restart. They are kept ``seed_grace_ms`` even if they do not hold yet (the state
        is rebuilt from scratch: a person must lie ``lying_s`` again before the rule sees it)."""
        self._active.update(active)
        for k, aid in active.items():
            self._grace_until[k] = now_ms + self.seed_grace_ms
            self._origin[aid] = k

    def pop_ended(self) -> list[str]:
        """Condition keys (as their alerts were raised for) that stopped holding since the last call."""
        ended, self._ended = self._ended, []
        return ended

    @property
    def active(self) -> dict[str, str]:
        return dict(self._active)


def _person_fields(p: PersonView, message: str, **extra) -> dict:
    return dict(uav=p.uav, message=message, lat_deg=p.lat_deg, lon_deg=p.lon_deg, track=p.track,
                extra={"person": p.key, "n_uavs": len({u for u, _ in p.sources}) or 1, **extra})


class LyingRule(Rule):
    """A person seen Lying for at least ``lying_s`` (capture time) by one of its drones (a fused
    person's vote may swing between drones that disagree). Once raised it holds while the person
    is seen lying, and ends when no drone has seen it lying for ``end_after_ms``: a report or two
    that call a lying person sitting do not restart the clock and raise it again."""

    type, prefix = CASUALTY, "cas"
    end_after_ms = 5000
    merge_m = 3.0

    def __init__(self, lying_s: float = 30.0):
        super().__init__()
        if not lying_s >= 0:
            raise ConfigError(f"expected lying_s >= 0, got {lying_s}")
        self.lying_ms = round(lying_s * 1000)
        self.seed_grace_ms = self.lying_ms + 10_000

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        out = {}
        for p in state.people:
            key, held = f"lying:{p.key}", p.held_ms(LYING)
            if held >= self.lying_ms or (key in self._active and p.says(LYING)):
                s = held / 1000
                out[key] = _person_fields(
                    p, f"possible casualty: person {p.key} {PRIMARY[LYING].lower()} for {s:.0f} s", lying_s=round(s, 1))
        return out


@dataclass(frozen=True, slots=True)
class Zone:
    name: str
    polygon: tuple[tuple[float, float], ...]  # (lat_deg, lon_deg) vertices, not closed

    def contains(self, lat_deg: float, lon_deg: float) -> bool:
        """Even-odd ray casting in (lon, lat): fine for zones a few km across, away from the poles."""
        inside = False
        pts = self.polygon
        for (lat0, lon0), (lat1, lon1) in zip(pts, pts[1:] + pts[:1]):
            if (lat0 > lat_deg) != (lat1 > lat_deg):
                cross_lon = lon0 + (lat_deg - lat0) * (lon1 - lon0) / (lat1 - lat0)
                if lon_deg < cross_lon:
                    inside = not inside
        return inside


def _check_zone(obj: object, where: str) -> Zone:
    if not isinstance(obj, dict) or not isinstance(obj.get("name"), str) or not 1 <= len(obj["name"]) <= 32:
        raise ConfigError(f"expected {where} as {{'name': str (1-32 chars), 'polygon': [[lat, lon], ...]}}, got {obj!r:.80}")
    pts = obj.get("polygon")
    if not isinstance(pts, list) or len(pts) < 3:
        raise ConfigError(f"expected {where}.polygon of at least 3 [lat, lon] points, got {pts!r:.80}")
    out = []
    for i, pt in enumerate(pts):
        ok = isinstance(pt, (list, tuple)) and len(pt) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in pt)
        if not ok or not (-90 <= pt[0] <= 90 and -180 <= pt[1] <= 180):
            raise ConfigError(f"expected {where}.polygon[{i}] as [lat_deg, lon_deg] in range, got {pt!r}")
        out.append((float(pt[0]), float(pt[1])))
    return Zone(obj["name"], tuple(out))


def load_zones(path: str | Path) -> tuple[Zone, ...]:
    """Zones from JSON: ``{"zones": [{"name": "river", "polygon": [[lat, lon], ...]}, ...]}``
    (or the bare list). ConfigError if the file is missing or malformed."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise ConfigError(f"expected a readable JSON zone file, got {str(path)!r}: {exc}") from None
    zones = data.get("zones") if isinstance(data, dict) else data
    if not isinstance(zones, list):
        raise ConfigError(f"expected a list of zones in {str(path)!r}, got {type(zones).__name__}")
    out = tuple(_check_zone(z, f"zones[{i}]") for i, z in enumerate(zones))
    if len({z.name for z in out}) != len(out):
        raise ConfigError(f"expected distinct zone names in {str(path)!r}, got {[z.name for z in out]}")
    return out


class ZoneRule(Rule):
    """A located person seen inside one of ``zones`` for ``confirm_s`` (capture time, every snapshot
    in between): a detection that flickers into a zone for a frame or two (a bin or a shadow taken
    for a person) raises nothing. Ends once outside (or unlocated) for ``end_after_ms``."""

    type, prefix = ZONE, "zon"
    end_after_ms = 3000
    merge_m = 3.0

    def __init__(self, zones: Sequence[Zone], confirm_s: float = 1.0):
        super().__init__()
        if not confirm_s >= 0:
            raise ConfigError(f"expected confirm_s >= 0, got {confirm_s}")
        self.zones = tuple(zones)
        self.confirm_ms = round(confirm_s * 1000)
        self._inside_since: dict[str, int] = {}  # condition key -> capture stamp it was first seen inside (this run)

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        out, inside = {}, {}
        for p in state.people:
            if p.lat_deg is None or p.lon_deg is None:
                continue
            for z in self.zones:
                if z.contains(p.lat_deg, p.lon_deg):
                    key = f"zone:{z.name}:{p.key}"
                    since = inside[key] = self._inside_since.get(key, p.last_seen_ms)
                    if key in self._active or p.last_seen_ms - since >= self.confirm_ms:
                        out[key] = _person_fields(p, f"person {p.key} inside zone {z.name}", zone=z.name)
        self._inside_since = inside
        return out


class UavLostRule(Rule):
    """A UAV whose liveliness token was deleted (agent gone or link lost)."""

    type, prefix = UAV_LOST, "lost"

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        if _link_quiet(state, now_ms):  # it is the router that went, not the drones
            return {k: {} for k in self._active}  # what was lost before stays so, raised once
        # a router that just went takes every token with it a moment before the link is seen down
        confirm = 0 if state.router_link is None else LOST_CONFIRM_MS
        return {
            f"lost:{u.uav}": dict(uav=u.uav, message=f"UAV {u.uav} lost (liveliness gone)",
                                  lat_deg=u.lat_deg, lon_deg=u.lon_deg,
                                  extra={"last_seq": u.seq, "last_report_rx_ms": u.last_report_rx_ms})
            for u in state.uavs
            if u.alive is False and (f"lost:{u.uav}" in self._active or u.alive_changed_ms is None
                                     or now_ms - u.alive_changed_ms >= confirm)
        }


class UavStaleRule(Rule):
    """A UAV not known lost that sent no report for ``stale_s`` (since its last report, its
    first message, or its liveliness coming back, whichever is latest)."""

    type, prefix = UAV_STALE, "stale"

    def __init__(self, stale_s: float = 10.0):
        super().__init__()
        if not stale_s > 0:
            raise ConfigError(f"expected stale_s > 0, got {stale_s}")
        self.stale_ms = round(stale_s * 1000)
        self.seed_grace_ms = self.stale_ms + 5000

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        if _link_quiet(state, now_ms):
            return {k: {} for k in self._active}
        out = {}
        link_back = state.router_link_since_ms if state.router_link else None
        for u in state.uavs:
            if u.alive is False:
                continue
            marks = (u.first_seen_ms, u.last_report_rx_ms, u.alive_changed_ms if u.alive else None, link_back)
            since = max(m for m in marks if m is not None)  # a UAV that came back gets a fresh start
            silent_ms = now_ms - since
            if silent_ms >= self.stale_ms:
                out[f"stale:{u.uav}"] = dict(uav=u.uav, message=f"UAV {u.uav}: no report for {silent_ms / 1000:.0f} s",
                                             lat_deg=u.lat_deg, lon_deg=u.lon_deg,
                                             extra={"silent_s": round(silent_ms / 1000, 1)})
        return out


class RouterOutageRule(Rule):
    """The ground station's own router link is down (one alert per outage)."""

    type, prefix = ROUTER_OUTAGE, "router"

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        if state.router_link is not False:
            return {}
        since = state.router_link_since_ms
        down_ms = 0 if since is None else now_ms - since
        if down_ms < OUTAGE_AFTER_MS:
            return {}
        down_s = down_ms / 1000
        return {"router:down": dict(uav=None, message=f"router link down for {down_s:.0f} s: no drone can be heard",
                                    extra={"since_ms": since})}


class RefusedUavRule(Rule):
    """Messages of UAV ids that are not admitted (not in the roster, or over the cap): one alert,
    naming the first ids."""

    type, prefix = UAV_REFUSED, "refused"

    def conditions(self, state: FleetSnapshot, now_ms: int) -> dict[str, dict]:
        if not state.refused_uavs:
            return {}
        ids = ", ".join(state.refused_uav_ids[:5])
        return {"refused": dict(uav=None, message=f"messages of UAV ids not admitted refused ({ids}...)"[:500],
                                extra={"first_ids": ids[:200]})}


@dataclass
class AlertEngine:
    """Runs the rules over a snapshot; remembers which rule owns each active condition."""

    rules: list[Rule] = field(default_factory=list)

    def run(self, state: FleetSnapshot, now_ms: int) -> list[Alert]:
        return [a for rule in self.rules for a in rule.trigger(state, now_ms)]

    def seed(self, alerts: Iterable[Alert], now_ms: int) -> int:
        """Restore the conditions of still-active alerts (e.g. from the store) to the rules of
        their type; how many were restored."""
        by_type = {rule.type: rule for rule in self.rules}
        n = 0
        for a in alerts:
            rule, condition = by_type.get(a.type), a.extra.get("condition")
            if rule is not None and isinstance(condition, str):
                rule.seed({condition: a.id}, now_ms)
                n += 1
        return n

    def pop_ended(self) -> list[str]:
        return [k for rule in self.rules for k in rule.pop_ended()]


def default_rules(lying_s: float = 30.0, stale_s: float = 10.0, zones: Iterable[Zone] = ()) -> list[Rule]:
    rules: list[Rule] = [LyingRule(lying_s), UavLostRule(), UavStaleRule(stale_s), RouterOutageRule(), RefusedUavRule()]
    zones = tuple(zones)
    if zones:
        rules.append(ZoneRule(zones))
    return rules
