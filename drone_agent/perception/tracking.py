"""Frame-to-frame association of boxes (DESIGN §4): constant velocity, IoU cost, Hungarian.

Each ``Tracker`` owns its id counter (no global state). Every track gets a key when it is
created; the key is reported as the track id once the track is confirmed (``min_hits``
consecutive-frame matches, tentative until then: id -1). A tentative track dies on its first
miss, a confirmed one after ``max_misses`` consecutive misses. ``update`` returns, per
detection, its track id and key, and the keys of the tracks that died this frame, so their
recurrent state can be dropped.

Prediction: the centre moves by the track's velocity (pixels per frame, an exponential average
of the observed centre displacement); width and height stay at the last observed values. Given
the camera's global image shift since the last frame (``update(..., shift_xy)``, ``ego_motion``
on), every track first moves with the ground, so the velocity is the person's own and a drone
that pans or drifts does not pull its boxes away from their tracks.

With ``duplicate_ios`` > 0, a box that no track took and that overlaps the box a confirmed track
took this frame (intersection over the smaller area at least ``duplicate_ios``) is a second box on
a tracked person: it starts no track and is dropped, so a person does not hold two tracks.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from common.errors import ConfigError
from drone_agent.perception.box_ops import ios_matrix, iou_matrix


@dataclass(frozen=True, slots=True)
class TrackerConfig:
    iou_gate: float = 0.2       # a match needs IoU >= iou_gate with the predicted box
    min_hits: int = 2           # k: matches (creation included) before a track is confirmed
    max_misses: int = 3         # m: consecutive misses that end a confirmed track
    velocity_gain: float = 0.6  # weight of the newest displacement in the velocity average
    ego_motion: bool = True     # move the tracks by the image shift given to update() before matching
    duplicate_ios: float = 0.0  # > 0: an unmatched box overlapping a confirmed track's box of this frame by at least
    #                             this (intersection over the smaller area) is a duplicate: no track, dropped (0 = off)

    def __post_init__(self) -> None:
        if not 0.0 < self.iou_gate <= 1.0:
            raise ConfigError(f"expected iou_gate in (0, 1], got {self.iou_gate}")
        if self.min_hits < 1 or self.max_misses < 1:
            raise ConfigError(f"expected min_hits >= 1 and max_misses >= 1, got {self.min_hits}, {self.max_misses}")
        if not 0.0 < self.velocity_gain <= 1.0:
            raise ConfigError(f"expected velocity_gain in (0, 1], got {self.velocity_gain}")
        if not 0.0 <= self.duplicate_ios <= 1.0:
            raise ConfigError(f"expected duplicate_ios in [0, 1], got {self.duplicate_ios}")


@dataclass(slots=True)
class _Track:
    key: int
    xyxy: np.ndarray                  # last observed box
    velocity_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    hits: int = 1
    misses: int = 0                   # consecutive frames without a match
    confirmed: bool = False

    def predicted(self) -> np.ndarray:
        shift = self.velocity_xy * (self.misses + 1)
        return self.xyxy + np.concatenate([shift, shift])


@dataclass(frozen=True)
class TrackUpdate:
    track: np.ndarray        # (N,) int64 per detection: track id, -1 while tentative
    key: np.ndarray          # (N,) int64 per detection: the track's key (>= 0; -1 when dropped)
    died: tuple[int, ...]    # keys of the tracks that ended this frame
    dropped: np.ndarray      # (N,) bool: no track, key -1, not to be reported: a second box on a tracked person
    #                          (``duplicate_ios``)


class Tracker:
    def __init__(self, config: TrackerConfig = TrackerConfig()) -> None:
        self.config = config
        self._tracks: list[_Track] = []
        self._next_key = 0

    def reset(self) -> tuple[int, ...]:
        """Forget every track; returns the keys that died."""
        died = tuple(t.key for t in self._tracks)
        self._tracks = []
        return died

    @property
    def live_keys(self) -> tuple[int, ...]:
        return tuple(t.key for t in self._tracks)

    def update(self, xyxy: np.ndarray, shift_xy: np.ndarray | None = None) -> TrackUpdate:
        """Associate this frame's boxes (N, 4) with the live tracks. shift_xy: the global image
        shift (dx, dy) since the previous frame (a static ground point at p is now at p + shift)."""
        boxes = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
        if shift_xy is not None and self.config.ego_motion:
            move = np.tile(np.asarray(shift_xy, np.float64).reshape(2), 2)
            for trk in self._tracks:
                trk.xyxy = trk.xyxy + move
        n = len(boxes)
        det_track = np.zeros(n, dtype=np.int64)
        matched_det = np.zeros(n, dtype=bool)
        matched_trk = np.zeros(len(self._tracks), dtype=bool)
        held = np.zeros(n, dtype=bool)  # matched to a confirmed track
        if n and self._tracks:
            iou = iou_matrix(np.stack([t.predicted() for t in self._tracks]), boxes)
            from scipy.optimize import linear_sum_assignment  # here: importing scipy.optimize takes a second or two at start-up

            for t, d in zip(*linear_sum_assignment(-iou)):
                if iou[t, d] < self.config.iou_gate:
                    continue
                trk = self._tracks[t]
                self._observe(trk, boxes[d])
                det_track[d] = trk.key
                matched_det[d] = matched_trk[t] = True
                held[d] = trk.confirmed
        died = []
        survivors = []
        for trk, hit in zip(self._tracks, matched_trk):
            if not hit:
                trk.misses += 1
                if not trk.confirmed or trk.misses >= self.config.max_misses:
                    died.append(trk.key)
                    continue
            survivors.append(trk)
        dropped = np.zeros(n, dtype=bool)
        free = np.flatnonzero(~matched_det)
        if self.config.duplicate_ios > 0 and len(free) and held.any():
            dropped[free] = ios_matrix(boxes[free], boxes[held]).max(axis=1) >= self.config.duplicate_ios
        det_track[dropped] = -1
        for c in np.flatnonzero(~matched_det & ~dropped):
            trk = _Track(key=self._next_key, xyxy=boxes[c].copy())
            trk.confirmed = self.config.min_hits <= 1
            self._next_key += 1
            survivors.append(trk)
            det_track[c] = trk.key
        self._tracks = survivors
        confirmed = {t.key for t in self._tracks if t.confirmed}
        public = np.array([k if k in confirmed else -1 for k in det_track], dtype=np.int64)
        return TrackUpdate(track=public, key=det_track, died=tuple(died), dropped=dropped)

    def _observe(self, trk: _Track, box: np.ndarray) -> None:
        dt = trk.misses + 1
        shift = (_centre(box) - _centre(trk.xyxy)) / dt
        gain = 1.0 if trk.hits == 1 else self.config.velocity_gain
        trk.velocity_xy = gain * shift + (1.0 - gain) * trk.velocity_xy
        trk.xyxy = box.copy()
        trk.hits += 1
        trk.misses = 0
        trk.confirmed = trk.confirmed or trk.hits >= self.config.min_hits


def _centre(xyxy: np.ndarray) -> np.ndarray:
    return np.array([(xyxy[0] + xyxy[2]) * 0.5, (xyxy[1] + xyxy[3]) * 0.5])
