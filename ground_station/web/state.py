"""What the operator's page shows, as plain JSON-ready data (pure: no network, no clocks).

``PageState`` turns the ground station's frozen ``FleetSnapshot``, its recent alerts and their
acknowledgements into the JSON of ``/api/state`` (keys ``uavs``, ``people``, ``alerts``, plus
``now_ms`` and ``ground_station``) and keeps what a snapshot does not: each UAV's trail.
``geojson`` and ``kml`` export the people and alerts of such a state.

Conventions: positions as ``lat_deg`` / ``lon_deg`` (WGS84), headings in degrees clockwise from
north, times in ms since the epoch. The camera footprint is the one the UAV's status gives (its
camera's frame corners on the ground, as (forward, right) offsets placed at the newest report's
position and heading); without one, a nominal one: a nadir camera of ``FOOTPRINT_HFOV_DEG``
horizontal field of view at the UAV's altitude, turned to its heading, with a 16:9 frame
(``footprint_nominal`` says which).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from xml.sax.saxutils import escape

import numpy as np

from common.actions import PRIMARY, SECONDARY_WITH_NONE
from common.geo import en_to_latlon, latlon_to_en
from common.report import Alert, AlertAck
from ground_station.fleet import FleetSnapshot, PersonView, UavView

TRAIL_POINTS = 300  # per UAV
TRAIL_MIN_STEP_M = 0.5  # a new trail point only when the UAV moved this far
STALE_MS = 3000  # a UAV (or its status) silent this long is shown stale: its fps is no longer "now"
FOOTPRINT_HFOV_DEG = 70.0
DEFAULT_ASPECT = 9 / 16  # frame height / width when no report says it


def action_name(index: int | None, names: Sequence[str]) -> str | None:
    return names[index] if index is not None and 0 <= index < len(names) else None


def router_link(link, snap: FleetSnapshot | None = None) -> str:
    """The ground station's own router link as the page shows it: "ok", "down" or "waiting"
    (no router answered yet). The one place that decides it: the ground station's own view in
    its snapshot (``router_link``, as its rules see it) once the session is open, else the link."""
    if not getattr(link, "is_open", True):
        return "waiting"
    ok = getattr(snap, "router_link", None)
    if ok is None:
        ok = getattr(link, "link_ok", None)
    return "ok" if ok or ok is None else "down"


def place_footprint(lat_deg: float, lon_deg: float, heading_deg: float | None,
                    corners_fr: Sequence[tuple[float, float]]) -> list[list[float]]:
    """(forward, right) corner offsets in metres -> [lat, lon] corners around a position and heading."""
    yaw = math.radians(heading_deg or 0.0)
    en = [(f * math.sin(yaw) + r * math.cos(yaw), f * math.cos(yaw) - r * math.sin(yaw)) for f, r in corners_fr]
    lat, lon = en_to_latlon(lat_deg, lon_deg, np.array(en, np.float64))
    return [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lat, lon)]


def footprint(lat_deg: float, lon_deg: float, alt_m: float | None, heading_deg: float | None,
              aspect: float = DEFAULT_ASPECT, hfov_deg: float = FOOTPRINT_HFOV_DEG) -> list[list[float]] | None:
    """The nominal ground footprint as 4 [lat, lon] corners (front-left, front-right, back-right,
    back-left), or None without an altitude above ground."""
    if alt_m is None or not alt_m > 0:
        return None
    half_w = alt_m * math.tan(math.radians(hfov_deg) / 2)
    half_h = half_w * aspect
    return place_footprint(lat_deg, lon_deg, heading_deg, [(f * half_h, r * half_w) for f, r in ((1, -1), (1, 1), (-1, 1), (-1, -1))])


def _uav_json(u: UavView, now_ms: int, trail: Iterable[tuple[float, float]], aspect: float) -> dict:
    s = u.status
    status_fresh = s is not None and u.status_rx_ms is not None and now_ms - u.status_rx_ms <= STALE_MS
    report_age = None if u.last_report_rx_ms is None else now_ms - u.last_report_rx_ms
    if u.alive is False:
        state = "lost"
    elif report_age is None:
        state = "waiting"
    elif report_age > STALE_MS:
        state = "stale"
    else:
        state = "ok"
    located = u.lat_deg is not None and u.lon_deg is not None
    return {
        "id": u.uav, "state": state, "alive": u.alive,
        "lat_deg": u.lat_deg, "lon_deg": u.lon_deg, "alt_m": u.alt_m, "heading_deg": u.heading_deg,
        "gps_fix": u.gps_fix, "n_people": u.n_people, "reports": u.reports, "lost": u.lost,
        "report_hz": round(u.report_hz, 2), "latency_ms": u.latency_ms,
        "last_stamp_ms": u.last_stamp_ms, "last_rx_ms": u.last_report_rx_ms, "report_age_ms": report_age,
        # health from the 1 Hz status; null once it is stale or the UAV is lost (no "last fps" shown as now)
        "fps": round(s.fps, 1) if status_fresh and state != "lost" else None,
        "link_ok": s.link_ok if status_fresh and state != "lost" else None,
        "camera_ok": s.camera_ok if status_fresh and state != "lost" else None,
        "battery_pct": getattr(s, "battery_pct", None) if status_fresh else None,
        "model_id": s.model_id if s is not None else None,
        **_footprint_json(u, s if status_fresh else None, located, aspect),
        "trail": [[a, b] for a, b in trail],
    }


def _footprint_json(u: UavView, status, located: bool, aspect: float) -> dict:
    if not located:
        return {"footprint": None, "footprint_nominal": None}
    corners = getattr(status, "footprint_m", None)
    if corners is not None:
        return {"footprint": place_footprint(u.lat_deg, u.lon_deg, u.heading_deg, corners), "footprint_nominal": False}
    fp = footprint(u.lat_deg, u.lon_deg, u.alt_m, u.heading_deg, aspect)
    return {"footprint": fp, "footprint_nominal": None if fp is None else True}


def _person_json(p: PersonView, now_ms: int) -> dict:
    return {
        "id": p.key, "uav": p.uav, "track": p.track, "lat_deg": p.lat_deg, "lon_deg": p.lon_deg,
        "err_m": None if p.pos_err_m is None else round(p.pos_err_m, 2),
        "primary": action_name(p.primary, PRIMARY), "secondary": action_name(p.secondary, SECONDARY_WITH_NONE),
        "conf": round(p.conf, 3), "primary_for_s": round(p.primary_for_ms / 1000, 1),
        "n_uavs": len({s[0] for s in p.sources}) or 1, "sources": [[s[0], s[1]] for s in p.sources] or [[p.uav, p.track]],
        "last_seen_ms": p.last_seen_ms, "age_ms": now_ms - p.rx_ms,
    }


def alert_json(a: Alert, ack: AlertAck | None) -> dict:
    return {
        "id": a.id, "type": a.type, "uav": a.uav, "stamp_ms": a.stamp_ms, "message": a.message,
        "lat_deg": a.lat_deg, "lon_deg": a.lon_deg, "track": a.track,
        "person": a.extra.get("person") if isinstance(a.extra.get("person"), str) else None,
        "acked": ack is not None, "acked_ms": ack.stamp_ms if ack else None, "acked_by": ack.by if ack else None,
    }


class PageState:
    """Builds the page's state from snapshots; keeps each UAV's trail between them."""

    def __init__(self, trail_points: int = TRAIL_POINTS):
        self.trail_points = trail_points
        self._trails: dict[str, deque[tuple[float, float]]] = {}

    def _trail(self, u: UavView) -> deque:
        trail = self._trails.setdefault(u.uav, deque(maxlen=self.trail_points))
        if u.lat_deg is not None and u.lon_deg is not None:
            point = (round(u.lat_deg, 7), round(u.lon_deg, 7))
            if not trail:
                trail.append(point)
            else:
                en = latlon_to_en(trail[-1][0], trail[-1][1], np.array([point[0]]), np.array([point[1]]))
                if math.hypot(float(en[0, 0]), float(en[0, 1])) >= TRAIL_MIN_STEP_M:
                    trail.append(point)
        return trail

    def build(self, snap: FleetSnapshot, alerts: Sequence[Alert], acks: Mapping[str, AlertAck], link: str,
              extra: Mapping | None = None) -> dict:
        """The JSON of ``/api/state``; alerts newest first."""
        return {
            "now_ms": snap.now_ms,
            "ground_station": {"router_link": link, **(extra or {})},
            "uavs": [_uav_json(u, snap.now_ms, self._trail(u), DEFAULT_ASPECT) for u in snap.uavs],
            "people": [_person_json(p, snap.now_ms) for p in snap.people],
            "alerts": [alert_json(a, acks.get(a.id)) for a in sorted(alerts, key=lambda a: (-a.stamp_ms, a.id))],
        }


# ----------------------------------------------------------------------------- exports


def _located(items: Iterable[dict]) -> list[dict]:
    return [i for i in items if i.get("lat_deg") is not None and i.get("lon_deg") is not None]


def geojson(state: Mapping) -> dict:
    """People and alerts of a page state as a GeoJSON FeatureCollection (points, [lon, lat])."""
    features = []
    for p in _located(state.get("people", ())):
        props = {k: p[k] for k in ("id", "uav", "track", "primary", "secondary", "conf", "err_m", "n_uavs", "last_seen_ms")}
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [p["lon_deg"], p["lat_deg"]]},
                         "properties": {"kind": "person", **props}})
    for a in _located(state.get("alerts", ())):
        props = {k: a[k] for k in ("id", "type", "uav", "stamp_ms", "message", "acked", "acked_ms", "acked_by")}
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [a["lon_deg"], a["lat_deg"]]},
                         "properties": {"kind": "alert", **props}})
    return {"type": "FeatureCollection", "features": features}


def kml(state: Mapping, name: str = "drone fleet") -> str:
    """People and alerts of a page state as a KML 2.2 document (two folders of placemarks)."""
    def placemark(title: str, text: str, lat: float, lon: float, style: str) -> str:
        return (f"<Placemark><name>{escape(title)}</name><description>{escape(text)}</description>"
                f"<styleUrl>#{style}</styleUrl><Point><coordinates>{lon:.7f},{lat:.7f},0</coordinates></Point></Placemark>")

    people = [placemark(f"person {p['id']}", f"{p['primary'] or 'unknown'} / {p['secondary'] or 'unknown'}, "
                        f"confidence {p['conf']:.2f}, seen by {p['n_uavs']} UAV(s)", p["lat_deg"], p["lon_deg"], "person")
              for p in _located(state.get("people", ()))]
    alerts = [placemark(f"{a['type']} {a['id']}", a["message"] + (" (acknowledged)" if a["acked"] else ""),
                        a["lat_deg"], a["lon_deg"], "alert") for a in _located(state.get("alerts", ()))]
    return ('<?xml version="1.0" encoding="UTF-8"?>\n<kml xmlns="http://www.opengis.net/kml/2.2"><Document>'
            f"<name>{escape(name)}</name>"
            '<Style id="person"><IconStyle><color>ff00c8ff</color></IconStyle></Style>'
            '<Style id="alert"><IconStyle><color>ff0000ff</color><scale>1.3</scale></IconStyle></Style>'
            f"<Folder><name>people</name>{''.join(people)}</Folder>"
            f"<Folder><name>alerts</name>{''.join(alerts)}</Folder></Document></kml>\n")
