"""One shared synthetic world seen by several drones, with scripted events (the fleet demo).

``SharedWorld(seed, view)`` is a ``SceneStream`` whose terrain and people come from ``seed``
alone, so every view of the same seed renders the same people at the same time; only the camera
differs: view k circles the world's centre (``view_pose``), and neighbouring views' footprints
overlap, so the ground station sees the same person from two drones and must count it once.
The people are simulated around a fixed overhead "world camera" (``WORLD_POSE``): they spawn in
its field and leave when they walk out of it, whichever drone looks at them.

Scripted events, the same in every view, within the first minute (times in scene seconds):

- ``casualty``: a person walks a few metres, lies down at ``LIE_DOWN_S`` and stays lying;
- ``zone``: a person walks from outside into ``ZONE_EN`` (a polygon in east/north metres of
  the scene origin; fleet-sim gives it to the ground station as a zone) at about ``ZONE_ENTRY_S``.

(A drone that goes silent is fleet-sim's to script: it stops that agent's process.)

It uses the scene generator's people simulation as it is (``SceneStream._sim_step``) and only
adds the scripted people on top, after each simulation step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geo import CameraPose
from drone_agent.data.synth import SIM_DT_S, SceneStream

WORLD_ALT_M = 45.0
WORLD_HFOV_DEG = 85.0
VIEW_RADIUS_M = 7.0  # views circle the centre at this radius (plus 4 m per ring of three)
VIEW_ALT_M = 30.0
VIEW_PITCH_DEG = 80.0  # below the horizon, looking ahead
VIEW_HFOV_DEG = 72.0
VIEW_PERIOD_S = 180.0  # one turn around the centre
LIE_DOWN_S = 6.0
ZONE_ENTRY_S = 24.0
ZONE_EN: tuple[tuple[float, float], ...] = ((-14.0, 4.0), (-6.0, 4.0), (-6.0, 12.0), (-14.0, 12.0))
MAX_VIEWS = 16


@dataclass(frozen=True, slots=True)
class _Scripted:
    name: str
    start_en: tuple[float, float]
    end_en: tuple[float, float]
    walk_s: tuple[float, float]  # walking from start to end between these scene times
    after: str  # primary action once there ("Lying", "Standing")


SCRIPT = (
    _Scripted("casualty", (7.0, -9.0), (4.0, -4.0), (0.0, LIE_DOWN_S), "Lying"),
    # walks at 1.2 m/s and crosses the zone's east edge (x = -6) at ZONE_ENTRY_S
    _Scripted("zone", (14.0, 8.0), (-10.0, 8.0), (ZONE_ENTRY_S - 20.0 / 1.2, ZONE_ENTRY_S + 4.0 / 1.2), "Standing"),
)


def view_pose(view: int, t_s: float, size: tuple[int, int]) -> CameraPose:
    """Camera pose of view ``view`` at scene time ``t_s``: on a circle around the centre,
    heading along it, looking ahead and down at ``VIEW_PITCH_DEG``."""
    ring, slot = divmod(view, 3)
    radius = VIEW_RADIUS_M + 4.0 * ring
    angle = 2 * math.pi * (slot / 3 + ring / 7 + t_s / VIEW_PERIOD_S)  # counter-clockwise from east
    east, north = radius * math.cos(angle), radius * math.sin(angle)
    heading = (90.0 - math.degrees(angle + math.pi / 2)) % 360.0  # the tangent, as a compass heading
    # look back towards the centre a little: aim the camera ahead and inwards
    heading = (heading - 35.0) % 360.0
    return CameraPose(east, north, VIEW_ALT_M + 2.0 * slot + 3.0 * ring, heading, VIEW_PITCH_DEG, VIEW_HFOV_DEG, size[0], size[1])


class SharedWorld(SceneStream):
    """View ``view`` (0, 1, ...) of the shared world of ``seed``; the rest as SceneStream."""

    def __init__(self, seed: int, view: int, size: tuple[int, int] = (960, 544), **kwargs):
        if not 0 <= int(view) < MAX_VIEWS:
            raise ValueError(f"expected a view in [0, {MAX_VIEWS}), got {view}")
        self.view = int(view)
        self._simulating = False
        self._scripted: dict[str, object] = {}
        super().__init__(seed, size, **kwargs)
        self._script_rng = np.random.default_rng([int(seed), 0x5C417])

    def camera_pose(self, t_s: float) -> CameraPose:
        if self._simulating:  # the people live around the world camera, not around this view
            return CameraPose(0.0, 0.0, WORLD_ALT_M, 0.0, 90.0, WORLD_HFOV_DEG, self.size[0], self.size[1])
        return view_pose(self.view, t_s, self.size)

    def _sim_step(self, t_s: float) -> None:
        self._simulating = True
        try:
            super()._sim_step(t_s)
        finally:
            self._simulating = False
        self._play_script(t_s)

    def _play_script(self, t_s: float) -> None:
        for s in SCRIPT:
            p = self._scripted.get(s.name)
            if p is None or p not in self._people:
                rng, self._rng = self._rng, self._script_rng  # scripted people draw their looks from their own generator
                try:
                    p = self._new_person(s.start_en[0], s.start_en[1], t_s)
                finally:
                    self._rng = rng
                self._people.append(p)
                self._scripted[s.name] = p
            t0, t1 = s.walk_s
            f = min(max((t_s - t0) / (t1 - t0), 0.0), 1.0)
            de, dn = s.end_en[0] - s.start_en[0], s.end_en[1] - s.start_en[1]
            p.east_m, p.north_m = s.start_en[0] + f * de, s.start_en[1] + f * dn
            p.partner = None
            p.next_change_s = math.inf  # the script, not the simulation, decides what it does
            if t0 <= t_s < t1:
                p.primary, p.secondary = "Walking", None
                p.speed_mps = math.hypot(de, dn) / (t1 - t0)
                p.heading_rad = math.atan2(de, dn)
                p.turn_rate = 0.0
                p.phase += 2 * math.pi * 1.8 * SIM_DT_S
            else:
                p.primary, p.secondary = (s.after if t_s >= t1 else "Standing"), None
                p.speed_mps = 0.0

    def scripted_track(self, name: str) -> int | None:
        """The track id (in this stream's labels) of scripted person ``name``, once it exists."""
        p = self._scripted.get(name)
        return None if p is None else p.track
