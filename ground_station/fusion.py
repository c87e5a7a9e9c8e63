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
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from common.geo import en_to_latlon, latlon_to_en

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
        for i, o in enumerate(obs):
            for j in range(i - 1, -1, -1):
                k = obs[j]
                if k.uav != o.uav:
                    break
                if keep[j] and k.stamp_ms > o.stamp_ms and \
                        np.sum((xy[i] - xy[j]) ** 2) <= self._gate2(np.array(var[i] + var[j])):
                    keep[i] = False
                    break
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

    def _cluster(self, obs: list[PersonObservation], xy: np.ndarray, var: np.ndarray) -> list[list[int]]:
        """Agglomerative clustering under the gate and the one-observation-per-UAV rule."""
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
            pxy = latlon_to_en(ref[0], ref[1], [p.lat_deg for p in prev], [p.lon_deg for p in prev])
            cost = np.full((len(clusters), len(prev)), _INFEASIBLE)
            for a, c in enumerate(clusters):
                keys = {(obs[k].uav, obs[k].track) for k in c}
                for b, p in enumerate(prev):
                    d2 = float(np.sum((est[a][0] - pxy[b]) ** 2))
                    vs = est[a][1] + p.err_m ** 2 / 2.0
                    shared = len(keys & p.members)
                    if shared:
                        cost[a, b] = d2 / vs - _SHARED_MEMBER_BONUS * shared
                    elif d2 <= float(self._gate2(np.array(vs))):
                        cost[a, b] = d2 / vs
            rows, cols = linear_sum_assignment(cost)
            for a, b in zip(rows, cols):
                if cost[a, b] < _INFEASIBLE:
                    ids[a] = prev[b].id
        people = []
        for a, c in enumerate(clusters):
            if ids[a] is None:
                ids[a] = self._next_id
                self._next_id += 1
            (e, n), v = est[a]
            lat, lon = en_to_latlon(ref[0], ref[1], np.array([[e, n]]))
            ranked = sorted((obs[k] for k in c), key=lambda o: o.err_m)
            people.append(FusedPerson(
                id=ids[a], lat_deg=float(lat[0]), lon_deg=float(lon[0]), err_m=math.sqrt(2.0 * v),
                members=frozenset((o.uav, o.track) for o in ranked),
                primary=_vote([o.primary for o in ranked]), secondary=_vote([o.secondary for o in ranked]),
                last_seen_ms=max(o.stamp_ms for o in ranked)))
        return sorted(people, key=lambda p: p.id)


def _vote(values: list[int | None]) -> int | None:
    """Most common non-None value; ties go to the earliest (most certain) one."""
    counts = Counter(v for v in values if v is not None)
    if not counts:
        return None
    best = max(counts.values())
    return next(v for v in values if v is not None and counts[v] == best)
