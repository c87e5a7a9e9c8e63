"""Pure camera geometry: pinhole camera over flat ground, in a local east-north-up frame.

Conventions (shared by the synthetic renderer, geolocation and the tests; do not change):
- Local frame ENU in metres: x east, y north, z up; the ground is the plane z = 0.
- ``heading_deg``: azimuth of the optical axis, clockwise from north (90 = looking east).
- ``pitch_deg``: depression of the optical axis below the horizon (90 = nadir, 0 = horizon).
- ``roll_deg``: rotation about the optical axis; positive tilts the image's right side down.
- Pixels: continuous coordinates, (0, 0) is the top-left corner of the top-left pixel, the
  principal point is the image centre (W/2, H/2), square pixels, fx = (W/2) / tan(HFOV/2).
- At nadir the image's "up" points along the heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.errors import GeoError


@dataclass(frozen=True, slots=True)
class CameraPose:
    east_m: float
    north_m: float
    alt_m: float  # height of the camera above the (flat) ground
    heading_deg: float
    pitch_deg: float
    hfov_deg: float
    width: int
    height: int
    roll_deg: float = 0.0

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)


def camera_axes(pose: CameraPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (forward, right, up) of the camera in ENU."""
    h = math.radians(pose.heading_deg)
    p = math.radians(pose.pitch_deg)
    fwd = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), -math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    up = np.cross(right, fwd)
    if pose.roll_deg:
        c, s = math.cos(math.radians(pose.roll_deg)), math.sin(math.radians(pose.roll_deg))
        right, up = right * c - up * s, up * c + right * s
    return fwd, right, up


def pixel_rays(pose: CameraPose, uv: np.ndarray) -> np.ndarray:
    """Ray directions (N, 3) in ENU (not normalised) through pixels uv (N, 2)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    fwd, right, up = camera_axes(pose)
    f = pose.focal_px
    x = (uv[:, 0:1] - pose.width / 2.0) / f
    y = (uv[:, 1:2] - pose.height / 2.0) / f
    return fwd[None, :] + x * right[None, :] - y * up[None, :]


def pixel_to_ground(pose: CameraPose, uv: np.ndarray) -> np.ndarray:
    """Ground points (N, 2) east/north in metres hit by the rays through pixels uv (N, 2).

    Raises GeoError if any ray does not point below the horizon.
    """
    rays = pixel_rays(pose, uv)
    dz = rays[:, 2]
    if np.any(dz >= -1e-9):
        raise GeoError(f"expected rays below the horizon, got {int(np.sum(dz >= -1e-9))} at or above it")
    t = pose.alt_m / -dz
    east = pose.east_m + t * rays[:, 0]
    north = pose.north_m + t * rays[:, 1]
    return np.stack([east, north], axis=1)


def world_to_pixel(pose: CameraPose, enu: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ENU points (N, 3) (z = height above ground) to pixels.

    Returns (uv (N, 2), depth (N,)); depth <= 0 means the point is behind the camera.
    """
    pts = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
    fwd, right, up = camera_axes(pose)
    v = pts - np.array([pose.east_m, pose.north_m, pose.alt_m])[None, :]
    depth = v @ fwd
    safe = np.where(np.abs(depth) < 1e-9, 1e-9, depth)
    f = pose.focal_px
    u = pose.width / 2.0 + f * (v @ right) / safe
    w = pose.height / 2.0 - f * (v @ up) / safe
    return np.stack([u, w], axis=1), depth


def ground_to_pixel(pose: CameraPose, en: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project ground points (N, 2) east/north to pixels; see world_to_pixel."""
    en = np.asarray(en, dtype=np.float64).reshape(-1, 2)
    return world_to_pixel(pose, np.concatenate([en, np.zeros((len(en), 1))], axis=1))
