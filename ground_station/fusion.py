"""One picture from many drones: fuse the people several UAVs see into one list (pure).

    fusion = Fusion(gate_m=3.0, window_ms=3000)
    people = fusion.update(observations, now_ms)        # -> list[FusedPerson], sorted by id

Each ``update`` adds the given observations to the live set (the newest one per (uav, track)
wins; observations without a usable position are counted in ``rejected``) and drops those older
than ``window_ms``. Pass each report's observations as it arrives, or all current ones: both
give the same picture. A track that a drone no longer reports stays (briefly occluded people do
not flicker) unless a newer observation of the same drone gates with it: then the drone's
tracker renumbered that person, and the old track is dropped so it is not counted twice. Then:

- Gating: two estimates A and B (observations or clusters) may be the same person when their
  ground distance d <= clamp(sqrt(chi2_gate * (s_A^2 + s_B^2)), gate_m, max_gate_m), where s is
  the per-axis sigma: an observation's err_m is a 1-sigma radial error, so s^2 = err_m^2 / 2,
  grown by ``person_speed_mps`` times its age (people walk). gate_m is the minimum gate in
  metres, max_gate_m the maximum (a very uncertain sighting must not swallow a crowd).
- A cluster never holds two observations of the same UAV: one drone's tracker already keeps
  its people apart, so two of its tracks are two people.
- Agglomerative: the admissible pair with the smallest Mahalanobis distance merges first, until
  none is left; a cluster's position is the inverse-variance mean of its members.
- Registration (``register_iterations`` rounds, 2 by default): one drone's errors in a frame are
  mostly common to all its people (GPS, heading, attitude biases), so each UAV's median offset
  against the others in shared clusters (at least ``min_shared``) is removed and the clustering
  redone. In bench_geo.py's 3-drone simulation this takes the exact-count share for 20 people
  from about 0.5 to 0.9. chi2_gate defaults to 13.8 (99.9 % for 2 degrees of freedom): a
  missed merge counts a person twice, as bad as a wrong one.
- Stable ids: the new clusters are matched to the previous update's people (Hungarian, scipy's
  linear_sum_assignment) by shared (uav, track) members first, then by gated distance; the
  unmatched get fresh ids from the instance's own counter.

Actions: the most common primary / secondary among the members; ties go to the most certain
(smallest err_m) member.

Scale: no merge spans more than ``max_gate_m``, so the clustering runs per connected component
of the graph of observations within ``max_gate_m`` of each other (scipy's cKDTree finds the
pairs), and the id matching per component of the gated cluster-to-person pairs: thousands of
people spread over a field cost about as much per person as a few dozen.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

_WGS84_A = 6_378_137.0
_WGS84_E2 = 6.69437999014e-3


def _radii(lat0_deg: float) -> tuple[float, float]:
    """Metres per radian north (meridional) and east (prime vertical x cos) at a latitude."""
    phi = math.radians(lat0_deg)
    w = 1.0 - _WGS84_E2 * math.sin(phi) ** 2
    return _WGS84_A * (1.0 - _WGS84_E2) / w ** 1.5, _WGS84_A / math.sqrt(w) * math.cos(phi)


def latlon_to_en(lat0_deg: float, lon0_deg: float, lat_deg, lon_deg) -> np.ndarray:
    """Local east/north metres (N, 2) of lat/lon points around an origin: a tangent-plane
    projection with the origin's radii of curvature, vectorised (the fusion's own frame; over
    a field of a few km it differs from the geodesic by well under a metre, and the way back,
    ``en_to_latlon``, is its exact inverse)."""
    m_north, m_east = _radii(lat0_deg)
    lat = np.asarray(lat_deg, dtype=np.float64).reshape(-1)
    lon = np.asarray(lon_deg, dtype=np.float64).reshape(-1)
    dlon = (lon - lon0_deg + 180.0) % 360.0 - 180.0
    return np.stack([np.radians(dlon) * m_east, np.radians(lat - lat0_deg) * m_north], axis=1)


def en_to_latlon(lat0_deg: float, lon0_deg: float, en) -> tuple[np.ndarray, np.ndarray]:
    m_north, m_east = _radii(lat0_deg)
    en = np.asarray(en, dtype=np.float64).reshape(-1, 2)
    return lat0_deg + np.degrees(en[:, 1] / m_north), lon0_deg + np.degrees(en[:, 0] / max(m_east, 1e-9))

log = logging.getLogger(__name__)

_INFEASIBLE = 1e12
_SHARED_MEMBER_BONUS = 1e6


@dataclass(frozen=True, slots=True)
class PersonObservation:
    uav: str
    track: int
    lat_deg: float
    lon_deg: float
    err_m: float          # 1-sigma radial ground error
    stamp_ms: int         # capture time of the report
    primary: int | None = None
    secondary: int | None = None


@dataclass(frozen=True, slots=True)
class FusedPerson:
    id: int
    lat_deg: float
    lon_deg: float
    err_m: float
    members: frozenset[tuple[str, int]]   # (uav, track) seen as this person
    primary: int | None
    secondary: int | None
    last_seen_ms: int


def observations_from_report(report, default_err_m: float = 10.0) -> list[PersonObservation]:
    """PersonObservations of a decoded Report (common.report): people without a ground position
    are left out; a missing pos_err_m becomes default_err_m."""
    out = []
    for p in report.people:
        if p.lat_deg is None or p.lon_deg is None:
            continue
        err = getattr(p, "pos_err_m", None)
        out.append(PersonObservation(report.uav, int(p.track), float(p.lat_deg), float(p.lon_deg),
                                     float(err) if err is not None else default_err_m, int(report.stamp_ms),
                                     p.primary, p.secondary))
    return out


class Fusion:
    """Stateful fusion across updates; see the module docstring."""

    def __init__(self, gate_m: float = 3.0, window_ms: int = 3000, *, max_gate_m: float = 25.0,
                 chi2_gate: float = 13.8, person_speed_mps: float = 1.5, min_err_m: float = 0.5,
                 register_iterations: int = 2, min_shared: int = 2, first_id: int = 1) -> None:
        if not (0 < gate_m <= max_gate_m) or window_ms <= 0 or chi2_gate <= 0 or min_err_m <= 0:
            raise ValueError(f"expected 0 < gate_m <= max_gate_m, window_ms > 0, chi2_gate > 0, min_err_m > 0, "
                             f"got {gate_m}, {max_gate_m}, {window_ms}, {chi2_gate}, {min_err_m}")
        self.gate_m = float(gate_m)
        self.max_gate_m = float(max_gate_m)
        self.window_ms = int(window_ms)
        self.chi2_gate = float(chi2_gate)
        self.person_speed_mps = float(person_speed_mps)
        self.min_err_m = float(min_err_m)
        self.register_iterations = int(register_iterations)
        self.min_shared = int(min_shared)
        self._next_id = int(first_id)
        self._live: dict[tuple[str, int], PersonObservation] = {}
        self._people: list[FusedPerson] = []
        self.rejected = 0  # observations without a usable position or error

    @property
    def people(self) -> list[FusedPerson]:
        """The result of the last update."""
        return list(self._people)

    def update(self, observations: Iterable[PersonObservation], now_ms: int) -> list[FusedPerson]:
        for ob in observations:
            if not self._usable(ob):
                self.rejected += 1
                log.debug("fusion: rejected %s", ob)
                continue
            key = (ob.uav, ob.track)
            old = self._live.get(key)
            if old is None or ob.stamp_ms >= old.stamp_ms:
                self._live[key] = ob
        cutoff = now_ms - self.window_ms
        self._live = {k: o for k, o in self._live.items() if o.stamp_ms >= cutoff}
        obs = sorted(self._live.values(), key=lambda o: (o.uav, -o.stamp_ms, o.track))
        if not obs:
            self._people = []
            return []
        ref = (obs[0].lat_deg, obs[0].lon_deg)
        xy = latlon_to_en(ref[0], ref[1], [o.lat_deg for o in obs], [o.lon_deg for o in obs])
        var = np.array([self._sigma2(o, now_ms) for o in obs])
        keep = self._not_superseded(obs, xy, var)
        for o, k in zip(obs, keep):
            if not k:
                del self._live[(o.uav, o.track)]
        obs = [o for o, k in zip(obs, keep) if k]
        xy, var = xy[keep], var[keep]
        clusters = self._cluster(obs, xy, var)
        for _ in range(self.register_iterations):
            shift = self._uav_shifts(obs, xy, var, clusters)
            if shift is None:
                break
            xy = xy - shift
            clusters = self._cluster(obs, xy, var)
        self._people = self._assign_ids(obs, xy, var, clusters, ref)
        return list(self._people)

    # -- internals ---------------------------------------------------------------------------
    def _usable(self, ob: PersonObservation) -> bool:
        return (math.isfinite(ob.lat_deg) and math.isfinite(ob.lon_deg) and -90.0 <= ob.lat_deg <= 90.0
                and -180.0 <= ob.lon_deg <= 180.0 and math.isfinite(ob.err_m) and ob.err_m >= 0)

    def _sigma2(self, ob: PersonObservation, now_ms: int) -> float:
        """Per-axis variance (m^2) of an observation now."""
        age_s = max(0.0, (now_ms - ob.stamp_ms) / 1000.0)
        return max(ob.err_m, self.min_err_m) ** 2 / 2.0 + (self.person_speed_mps * age_s) ** 2 / 2.0

    def _not_superseded(self, obs: list[PersonObservation], xy: np.ndarray, var: np.ndarray) -> np.ndarray:
        """False for an observation that a newer one of the same UAV gates with (obs sorted by uav,
        newest first): the drone's tracker renumbered the person, or it is the same person later."""
        keep = np.ones(len(obs), dtype=bool)
        uavs = [o.uav for o in obs]
        stamps = np.array([o.stamp_ms for o in obs], dtype=np.int64)
        start = 0
        while start < len(obs):
            end = start
            while end < len(obs) and uavs[end] == uavs[start]:
                end += 1
            if end - start > 1:
                p, v, st = xy[start:end], var[start:end], stamps[start:end]
                pairs = cKDTree(p).query_pairs(self.max_gate_m, output_type="ndarray")
                if len(pairs):
                    a, b = pairs.min(axis=1), pairs.max(axis=1)  # a newer-or-equal (sorted newest first)
                    d2 = np.sum((p[a] - p[b]) ** 2, axis=1)
                    hit = (st[a] > st[b]) & (d2 <= self._gate2(v[a] + v[b]))
                    local = np.ones(end - start, dtype=bool)
                    order = np.argsort(b[hit], kind="stable")
                    for i, j in zip(b[hit][order], a[hit][order]):  # in order: j's own fate is settled first
                        if local[j]:
                            local[i] = False
                    keep[start:end] = local
            start = end
        return keep

    def _uav_shifts(self, obs, xy: np.ndarray, var: np.ndarray, clusters: list[list[int]]) -> np.ndarray | None:
        """Per-observation shift (N, 2) removing each UAV's common offset from the others, or None.

        A drone's errors in one frame are mostly shared by all its people (GPS, heading and
        attitude biases), so the median of its members' residuals against the other members of
        their clusters estimates that offset; it needs >= min_shared shared people. The offsets
        are taken relative to their mean over all UAVs, so the picture as a whole does not move.
        """
        residuals: dict[str, list[np.ndarray]] = {}
        for c in clusters:
            if len(c) < 2:
                continue
            w = 1.0 / var[c]
            total = (xy[c] * w[:, None]).sum(axis=0)
            for k, i in enumerate(c):
                others = (total - xy[i] * w[k]) / (w.sum() - w[k])
                residuals.setdefault(obs[i].uav, []).append(xy[i] - others)
        uavs = sorted({o.uav for o in obs})
        offset = {u: np.median(residuals[u], axis=0) if len(residuals.get(u, ())) >= self.min_shared else np.zeros(2)
                  for u in uavs}
        if all(not v.any() for v in offset.values()):
            return None
        mean = np.mean([offset[u] for u in uavs], axis=0)
        return np.array([offset[o.uav] - mean for o in obs])

    def _gate2(self, var_sum: np.ndarray) -> np.ndarray:
        """Squared gate distance (m^2) for a summed per-axis variance."""
        return np.clip(self.chi2_gate * var_sum, self.gate_m ** 2, self.max_gate_m ** 2)

    def _components(self, xy: np.ndarray, radius: float) -> list[np.ndarray]:
        """Index arrays of the connected components of the graph of points within ``radius``."""
        n = len(xy)
        if n == 0:
            return []
        pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
        graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])) if len(pairs) else ([], ([], [])),
                           shape=(n, n))
        _, labels = connected_components(graph, directed=False)
        order = np.argsort(labels, kind="stable")
        cuts = np.flatnonzero(np.diff(labels[order])) + 1
        return np.split(order, cuts)

    def _cluster(self, obs: list[PersonObservation], xy: np.ndarray, var: np.ndarray) -> list[list[int]]:
        """Agglomerative clustering under the gate and the one-observation-per-UAV rule, per
        component of the max-gate graph (no merge reaches further)."""
        out = []
        for comp in self._components(xy, self.max_gate_m):
            if len(comp) == 1:
                out.append([int(comp[0])])
                continue
            for c in self._cluster_dense([obs[i] for i in comp], xy[comp], var[comp]):
                out.append(sorted(int(comp[k]) for k in c))
        return sorted(out)

    def _cluster_dense(self, obs: list[PersonObservation], xy: np.ndarray, var: np.ndarray) -> list[list[int]]:
        uavs = sorted({o.uav for o in obs})
        col = {u: i for i, u in enumerate(uavs)}
        n = len(obs)
        members = [[i] for i in range(n)]
        pos = xy.copy()
        cvar = var.copy()
        has = np.zeros((n, len(uavs)), dtype=bool)
        has[np.arange(n), [col[o.uav] for o in obs]] = True
        alive = np.ones(n, dtype=bool)
        while True:
            d2 = np.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=2)
            vs = cvar[:, None] + cvar[None, :]
            ok = (d2 <= self._gate2(vs)) & ~((has.astype(np.int32) @ has.T.astype(np.int32)) > 0)
            ok &= alive[:, None] & alive[None, :]
            np.fill_diagonal(ok, False)
            if not ok.any():
                break
            m2 = np.where(ok, d2 / vs, np.inf)
            i, j = np.unravel_index(int(np.argmin(m2)), m2.shape)
            i, j = min(i, j), max(i, j)
            wi, wj = 1.0 / cvar[i], 1.0 / cvar[j]
            pos[i] = (pos[i] * wi + pos[j] * wj) / (wi + wj)
            cvar[i] = 1.0 / (wi + wj)
            has[i] |= has[j]
            members[i].extend(members[j])
            alive[j] = False
        return [sorted(members[i]) for i in range(n) if alive[i]]

    def _assign_ids(self, obs, xy, var, clusters, ref) -> list[FusedPerson]:
        est = []
        for c in clusters:
            w = 1.0 / var[c]
            est.append(((xy[c] * w[:, None]).sum(axis=0) / w.sum(), 1.0 / w.sum()))
        prev = self._people
        ids: list[int | None] = [None] * len(clusters)
        if prev and clusters:
            for a, b in self._match(obs, clusters, est, prev, ref):
                ids[a] = prev[b].id
        people = []
        lats, lons = en_to_latlon(ref[0], ref[1], np.array([e[0] for e in est]).reshape(-1, 2))
        for a, c in enumerate(clusters):
            if ids[a] is None:
                ids[a] = self._next_id
                self._next_id += 1
            v = est[a][1]
            lat, lon = lats[a:a + 1], lons[a:a + 1]
            ranked = sorted((obs[k] for k in c), key=lambda o: o.err_m)
            people.append(FusedPerson(
                id=ids[a], lat_deg=float(lat[0]), lon_deg=float(lon[0]), err_m=math.sqrt(2.0 * v),
                members=frozenset((o.uav, o.track) for o in ranked),
                primary=_vote([o.primary for o in ranked]), secondary=_vote([o.secondary for o in ranked]),
                last_seen_ms=max(o.stamp_ms for o in ranked)))
        return sorted(people, key=lambda p: p.id)


    def _match(self, obs, clusters, est, prev, ref) -> list[tuple[int, int]]:
        """(cluster, previous person) pairs: shared members first, then gated distance, by a
        Hungarian assignment per component of the candidate pairs."""
        cxy = np.array([e[0] for e in est])
        cv = np.array([e[1] for e in est])
        pxy = latlon_to_en(ref[0], ref[1], [p.lat_deg for p in prev], [p.lon_deg for p in prev])
        pv = np.array([p.err_m ** 2 / 2.0 for p in prev])
        owner = {m: b for b, p in enumerate(prev) for m in p.members}
        shared: dict[tuple[int, int], int] = {}
        for a, c in enumerate(clusters):
            for k in c:
                b = owner.get((obs[k].uav, obs[k].track))
                if b is not None:
                    shared[(a, b)] = shared.get((a, b), 0) + 1
        near = cKDTree(cxy).sparse_distance_matrix(cKDTree(pxy), self.max_gate_m, output_type="ndarray")
        cand: dict[tuple[int, int], float] = {}
        for a, b, _ in near.tolist() if len(near) else []:
            a, b = int(a), int(b)
            d2 = float(np.sum((cxy[a] - pxy[b]) ** 2))
            vs = cv[a] + pv[b]
            if d2 <= float(self._gate2(np.array(vs))):
                cand[(a, b)] = d2 / vs
        for (a, b), n in shared.items():
            d2 = float(np.sum((cxy[a] - pxy[b]) ** 2))
            cand[(a, b)] = d2 / (cv[a] + pv[b]) - _SHARED_MEMBER_BONUS * n
        if not cand:
            return []
        na = len(clusters)
        keys = list(cand)
        rows = np.array([a for a, _ in keys])
        cols = np.array([na + b for _, b in keys])
        graph = coo_matrix((np.ones(len(keys)), (rows, cols)), shape=(na + len(prev), na + len(prev)))
        _, labels = connected_components(graph, directed=False)
        groups: dict[int, list[tuple[int, int]]] = {}
        for a, b in keys:
            groups.setdefault(int(labels[a]), []).append((a, b))
        out = []
        for pairs in groups.values():
            ra = sorted({a for a, _ in pairs})
            rb = sorted({b for _, b in pairs})
            ia, ib = {a: i for i, a in enumerate(ra)}, {b: i for i, b in enumerate(rb)}
            cost = np.full((len(ra), len(rb)), _INFEASIBLE)
            for a, b in pairs:
                cost[ia[a], ib[b]] = cand[(a, b)]
            r, c = linear_sum_assignment(cost)
            out += [(ra[i], rb[j]) for i, j in zip(r, c) if cost[i, j] < _INFEASIBLE]
        return out


def _vote(values: list[int | None]) -> int | None:
    """Most common non-None value; ties go to the earliest (most certain) one."""
    counts = Counter(v for v in values if v is not None)
    if not counts:
        return None
    best = max(counts.values())
    return next(v for v in values if v is not None and counts[v] == best)
