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

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from geographiclib.geodesic import Geodesic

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


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, broadcast: np.cross without its set-up, which cost more than the
    products on the few vectors of one frame."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def camera_axes(pose: CameraPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (forward, right, up) of the camera in ENU."""
    h = math.radians(pose.heading_deg)
    p = math.radians(pose.pitch_deg)
    fwd = np.array([math.sin(h) * math.cos(p), math.cos(h) * math.cos(p), -math.sin(p)])
    right = np.array([math.cos(h), -math.sin(h), 0.0])
    up = _cross(right, fwd)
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


# ---------------------------------------------------------------------------------------------
# Geolocation: vehicle attitude + camera mount -> CameraPose, pixels -> lat/lon with uncertainty.
#
# Vehicle attitude follows MAVLink ATTITUDE: aerospace Z-Y-X Euler angles of the body frame
# (x forward, y right, z down) relative to north-east-down; roll_deg > 0 = right wing down,
# pitch_deg > 0 = nose up, yaw_deg = heading clockwise from north.
#
# Camera mount, in the camera's own frame (x = optical axis, y = image right, z = image down):
#   R_body_cam = Rz(yaw_offset_deg) @ Ry(-pitch_deg) @ Rx(roll_deg)
# so pitch_deg is the depression of the optical axis below the body's x-y plane (90 = nadir,
# image "up" towards the nose), yaw_offset_deg turns it clockwise from the nose, roll_deg turns
# it about the optical axis (right side down), as in CameraPose.
#   stabilised=True  (a 2/3-axis gimbal): the gimbal cancels vehicle roll and pitch, only the
#                    vehicle yaw turns the camera:  R = Rz(yaw) @ R_body_cam.
#   stabilised=False (a fixed mount): R = Rz(yaw) @ Ry(pitch) @ Rx(roll) @ R_body_cam, so e.g. a
#                    nose-up pitch of the vehicle raises a forward camera (less depression).
# ---------------------------------------------------------------------------------------------

_HORIZON_EPS = 1e-9
_GEOD = Geodesic.WGS84
_DIRECT_MASK = Geodesic.LATITUDE | Geodesic.LONGITUDE
_INVERSE_MASK = Geodesic.DISTANCE | Geodesic.AZIMUTH


@dataclass(frozen=True, slots=True)
class VehiclePose:
    """A vehicle's state at one time (``drone_agent.telemetry`` fills it from MAVLink).

    ``alt_agl_m`` is the height above the ground the camera sees (MAVLink relative_alt, height
    above home, is the usual approximation). ``gps_fix`` False means lat/lon are not usable.
    """

    stamp_s: float
    lat_deg: float
    lon_deg: float
    alt_agl_m: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    gps_fix: bool
    satellites: int


@dataclass(frozen=True, slots=True)
class Intrinsics:
    """Calibrated pinhole intrinsics (pixels of a width x height image, (0, 0) = top-left corner)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise GeoError(f"expected fx, fy, width, height > 0, got {self.fx}, {self.fy}, {self.width}, {self.height}")

    def scaled(self, width: int, height: int) -> Intrinsics:
        """The same camera at another image size (a resized frame)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan((self.width / 2.0) / self.fx))


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read a calibration JSON file.

    Accepted forms: ``{"fx", "fy", "cx", "cy", "width", "height"}``, or OpenCV style
    ``{"camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "image_width", "image_height"}``.
    """
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise GeoError(f"expected a readable calibration JSON file, got {path}: {exc}") from exc
    try:
        if "camera_matrix" in doc:
            k = np.asarray(doc["camera_matrix"], dtype=np.float64).reshape(3, 3)
            return Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]),
                              int(doc["image_width"]), int(doc["image_height"]))
        return Intrinsics(float(doc["fx"]), float(doc["fy"]), float(doc["cx"]), float(doc["cy"]),
                          int(doc["width"]), int(doc["height"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise GeoError(f"expected fx, fy, cx, cy, width, height (or camera_matrix, image_width, image_height) in {path}, "
                       f"got {exc!r}") from exc


def intrinsics_to_pose_pixels(intrinsics: Intrinsics, pose: CameraPose, uv: np.ndarray) -> np.ndarray:
    """Map pixels of a calibrated camera to the pixels of ``pose``'s ideal centred pinhole.

    The result sees along the same rays, so the CameraPose functions (which assume a centred
    principal point and square pixels) can be used for a calibrated camera. ``intrinsics`` is
    rescaled to the pose's frame size first.
    """
    k = intrinsics.scaled(pose.width, pose.height)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    f = pose.focal_px
    return np.stack([pose.width / 2.0 + f * (uv[:, 0] - k.cx) / k.fx,
                     pose.height / 2.0 + f * (uv[:, 1] - k.cy) / k.fy], axis=1)


@dataclass(frozen=True, slots=True)
class CameraMount:
    """How the camera sits on the vehicle; see the conventions above."""

    pitch_deg: float = 90.0
    yaw_offset_deg: float = 0.0
    roll_deg: float = 0.0
    hfov_deg: float = 60.0
    stabilised: bool = True
    intrinsics: Intrinsics | None = None  # when set, its hfov replaces hfov_deg

    def hfov_for(self, width: int, height: int) -> float:
        return self.intrinsics.scaled(width, height).hfov_deg if self.intrinsics else self.hfov_deg


def _rot_x(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _ned_to_enu(v: np.ndarray) -> np.ndarray:
    return np.array([v[1], v[0], -v[2]])


def mount_rotation(mount: CameraMount) -> np.ndarray:
    """R_body_cam (3 x 3): columns = camera optical axis, image right, image down in body axes."""
    return _rot_z(mount.yaw_offset_deg) @ _rot_y(-mount.pitch_deg) @ _rot_x(mount.roll_deg)


def vehicle_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R_ned_body of MAVLink ATTITUDE angles (Z-Y-X)."""
    return _rot_z(yaw_deg) @ _rot_y(pitch_deg) @ _rot_x(roll_deg)


def euler_from_rotation(r_ned_body: np.ndarray) -> tuple[float, float, float]:
    """(roll_deg, pitch_deg, yaw_deg in [0, 360)) of a rotation, inverse of vehicle_rotation."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -float(r_ned_body[2, 0])))))
    roll = math.degrees(math.atan2(float(r_ned_body[2, 1]), float(r_ned_body[2, 2])))
    yaw = math.degrees(math.atan2(float(r_ned_body[1, 0]), float(r_ned_body[0, 0])))
    return roll, pitch, yaw % 360.0


def camera_rotation(vehicle: VehiclePose, mount: CameraMount) -> np.ndarray:
    """R_ned_cam of a vehicle attitude and a mount (stabilised: only the vehicle yaw counts)."""
    if mount.stabilised:
        r_nb = _rot_z(vehicle.yaw_deg)
    else:
        r_nb = vehicle_rotation(vehicle.roll_deg, vehicle.pitch_deg, vehicle.yaw_deg)
    return r_nb @ mount_rotation(mount)


def pose_angles_from_axes(fwd: np.ndarray, right: np.ndarray, up: np.ndarray) -> tuple[float, float, float]:
    """(heading_deg, pitch_deg, roll_deg) of CameraPose whose camera_axes are (fwd, right, up) in ENU.

    At nadir heading and roll turn about the same axis; there heading follows the image "up"
    and roll is 0.
    """
    fwd = np.asarray(fwd, dtype=np.float64)
    fwd = fwd / np.linalg.norm(fwd)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, -float(fwd[2])))))
    if math.hypot(float(fwd[0]), float(fwd[1])) < _HORIZON_EPS:
        return math.degrees(math.atan2(float(up[0]), float(up[1]))) % 360.0, pitch, 0.0
    heading = math.degrees(math.atan2(float(fwd[0]), float(fwd[1]))) % 360.0
    base = CameraPose(0.0, 0.0, 1.0, heading, pitch, 60.0, 2, 2)
    _, right0, up0 = camera_axes(base)
    roll = math.degrees(math.atan2(-float(np.dot(right, up0)), float(np.dot(right, right0))))
    return heading, pitch, roll


def camera_pose_from_vehicle(vehicle: VehiclePose, mount: CameraMount, width: int, height: int) -> CameraPose:
    """CameraPose at the vehicle (east = north = 0, alt = alt_agl_m) for geolocate_pixels with the
    vehicle's lat/lon as origin."""
    r = camera_rotation(vehicle, mount)
    fwd, right, down = (_ned_to_enu(r[:, i]) for i in range(3))
    heading, pitch, roll = pose_angles_from_axes(fwd, right, -down)
    return CameraPose(0.0, 0.0, float(vehicle.alt_agl_m), heading, pitch, mount.hfov_for(width, height),
                      int(width), int(height), roll)


def vehicle_attitude_for_camera(pose: CameraPose, mount: CameraMount) -> tuple[float, float, float]:
    """(roll_deg, pitch_deg, yaw_deg) that make camera_pose_from_vehicle reproduce pose's orientation.

    Exact for a fixed mount (any camera orientation). For a stabilised mount only the yaw is
    free: the camera's pitch and roll must equal the mount's (else GeoError).
    """
    fwd, right, up = camera_axes(pose)
    r_ned_cam = np.stack([_ned_to_enu(fwd), _ned_to_enu(right), _ned_to_enu(-up)], axis=1)  # ENU<->NED swap is its own inverse
    r_nb = r_ned_cam @ mount_rotation(mount).T
    roll, pitch, yaw = euler_from_rotation(r_nb)
    if mount.stabilised:
        if abs(roll) > 1e-6 or abs(pitch) > 1e-6:
            raise GeoError(f"expected a camera pitch/roll equal to the stabilised mount's "
                           f"({mount.pitch_deg}, {mount.roll_deg}), got {pose.pitch_deg}, {pose.roll_deg}")
        return 0.0, 0.0, yaw
    return roll, pitch, yaw


def feet_pixels(xyxy: np.ndarray) -> np.ndarray:
    """Bottom-centre (N, 2) of boxes (N, 4): where a standing person touches the ground."""
    b = np.asarray(xyxy, dtype=np.float64).reshape(-1, 4)
    return np.stack([(b[:, 0] + b[:, 2]) / 2.0, b[:, 3]], axis=1)


def en_to_latlon(origin_lat_deg: float, origin_lon_deg: float, en: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """East/north offsets (N, 2) in metres from an origin -> (lat_deg, lon_deg) on WGS84.

    Geodesic direct problem with azimuth atan2(east, north) and distance hypot(east, north).
    Non-finite rows give NaN.
    """
    en = np.asarray(en, dtype=np.float64).reshape(-1, 2)
    lat = np.full(len(en), np.nan)
    lon = np.full(len(en), np.nan)
    for i, (e, n) in enumerate(en):
        if math.isfinite(e) and math.isfinite(n):
            g = _GEOD.Direct(origin_lat_deg, origin_lon_deg, math.degrees(math.atan2(e, n)), math.hypot(e, n), _DIRECT_MASK)
            lat[i], lon[i] = g["lat2"], g["lon2"]
    return lat, lon


def latlon_to_en(origin_lat_deg: float, origin_lon_deg: float, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
    """Inverse of en_to_latlon: (N, 2) east/north metres of lat/lon points from an origin."""
    lat = np.asarray(lat_deg, dtype=np.float64).reshape(-1)
    lon = np.asarray(lon_deg, dtype=np.float64).reshape(-1)
    out = np.full((len(lat), 2), np.nan)
    for i, (la, lo) in enumerate(zip(lat, lon)):
        if math.isfinite(la) and math.isfinite(lo):
            g = _GEOD.Inverse(origin_lat_deg, origin_lon_deg, la, lo, _INVERSE_MASK)
            a = math.radians(g["azi1"])
            out[i] = (g["s12"] * math.sin(a), g["s12"] * math.cos(a))
    return out


def ground_points(pose: CameraPose, uv: np.ndarray, max_range_m: float = math.inf) -> np.ndarray:
    """Like pixel_to_ground, but rows whose ray misses the ground (at or above the horizon, NaN
    pixels, or farther than max_range_m from the point below the camera) are NaN instead of an
    exception."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    out = np.full((len(uv), 2), np.nan)
    if len(uv) == 0:
        return out
    ok = np.all(np.isfinite(uv), axis=1)
    ok[ok] = pixel_rays(pose, uv[ok])[:, 2] < -_HORIZON_EPS
    if np.any(ok):
        out[ok] = pixel_to_ground(pose, uv[ok])
    if math.isfinite(max_range_m):
        far = np.hypot(out[:, 0] - pose.east_m, out[:, 1] - pose.north_m) > max_range_m
        out[far] = np.nan
    return out


def _rotated_pose(pose: CameraPose, axis: np.ndarray, angle_deg: float) -> CameraPose:
    """pose with its camera turned by angle_deg about a unit ENU axis (Rodrigues)."""
    a = math.radians(angle_deg)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    rot = np.eye(3) + math.sin(a) * k + (1.0 - math.cos(a)) * (k @ k)
    fwd, right, up = (rot @ v for v in camera_axes(pose))
    heading, pitch, roll = pose_angles_from_axes(fwd, right, up)
    return CameraPose(pose.east_m, pose.north_m, pose.alt_m, heading, pitch, pose.hfov_deg, pose.width, pose.height, roll)


def perturbed_pose(pose: CameraPose, d_alt_m: float = 0.0, d_pitch_deg: float = 0.0, d_roll_deg: float = 0.0,
                   d_heading_deg: float = 0.0, d_east_m: float = 0.0, d_north_m: float = 0.0) -> CameraPose:
    """pose moved and turned by small errors, as ground_uncertainty_m models them: the camera turned
    about the horizontal axis across its heading (pitch, + = more depression), the horizontal axis
    along it (roll, + = as a vehicle rolling right wing down: a nadir camera then looks left) and
    the vertical (heading, + = clockwise)."""
    h = math.radians(pose.heading_deg)
    out = pose
    for axis, angle in (((math.cos(h), -math.sin(h), 0.0), -d_pitch_deg), ((math.sin(h), math.cos(h), 0.0), d_roll_deg),
                        ((0.0, 0.0, 1.0), -d_heading_deg)):
        if angle:
            out = _rotated_pose(out, np.asarray(axis), angle)
    return CameraPose(out.east_m + d_east_m, out.north_m + d_north_m, out.alt_m + d_alt_m, out.heading_deg, out.pitch_deg,
                      out.hfov_deg, out.width, out.height, out.roll_deg)


def ground_uncertainty_m(pose: CameraPose, uv: np.ndarray, alt_sigma_m: float, att_sigma_deg: float,
                         heading_sigma_deg: float | None = None, pos_sigma_m: float = 0.0,
                         max_range_m: float = math.inf) -> np.ndarray:
    """1-sigma radial ground error (N,) in metres of the points hit through pixels uv.

    The derivatives of the ground point with respect to the altitude and to small turns of the
    camera about the horizontal axis across the heading (pitch), the horizontal axis along it
    (roll, as a vehicle rolls) and the vertical (heading), in closed form: the ground point is
    p = c + t r for the ray r from the camera c, t = -c_z / r_z, and a turn by dθ about the unit
    axis k moves the ray by k x r dθ, so dp = t (dr - r dr_z / r_z); a metre of altitude moves
    it by -r / r_z. Each derivative times its sigma, all combined in quadrature (independent
    errors), plus the vehicle's horizontal position sigma. NaN where the nominal ray misses the
    ground or lands beyond max_range_m; huge (or inf) where a ray grazes the horizon.
    """
    heading_sigma_deg = att_sigma_deg if heading_sigma_deg is None else heading_sigma_deg
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    centre = ground_points(pose, uv, max_range_m)
    ok = np.isfinite(centre[:, 0])
    var = np.full(len(uv), float(pos_sigma_m) ** 2)
    if np.any(ok):
        r = pixel_rays(pose, uv[ok])
        rz = r[:, 2:3]
        t = -pose.alt_m / rz
        h = math.radians(pose.heading_deg)
        v = np.zeros(len(r))
        with np.errstate(over="ignore", invalid="ignore"):
            for axis, sigma_deg in (((math.cos(h), -math.sin(h), 0.0), att_sigma_deg),
                                    ((math.sin(h), math.cos(h), 0.0), att_sigma_deg), ((0.0, 0.0, 1.0), heading_sigma_deg)):
                if sigma_deg > 0:
                    dr = _cross(np.asarray(axis), r)
                    dp = t * (dr[:, :2] - r[:, :2] * dr[:, 2:3] / rz) * math.radians(sigma_deg)
                    v += np.sum(dp * dp, axis=1)
            if alt_sigma_m > 0:
                dp = r[:, :2] / rz * alt_sigma_m
                v += np.sum(dp * dp, axis=1)
        var[ok] += v
    err = np.sqrt(var)
    err[~ok] = np.nan
    return err


def geolocate_pixels(pose: CameraPose, origin_lat_deg: float, origin_lon_deg: float, uv: np.ndarray,
                     alt_sigma_m: float = 1.0, att_sigma_deg: float = 1.0, *,
                     heading_sigma_deg: float | None = None, pos_sigma_m: float = 0.0,
                     intrinsics: Intrinsics | None = None,
                     max_range_m: float = math.inf) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ground positions of pixels: (lat_deg (N,), lon_deg (N,), err_m (N,)).

    pose is in the local ENU frame of the origin (camera_pose_from_vehicle: east = north = 0 and
    the vehicle's lat/lon as origin; a synthetic scene: its own origin). Flat ground at z = 0.
    Rows whose ray misses the ground (above the horizon, NaN pixel, beyond max_range_m) are NaN
    in all three outputs; nothing raises for them. err_m: see ground_uncertainty_m
    (heading_sigma_deg defaults to att_sigma_deg). With intrinsics, uv are pixels of that
    calibrated camera (see intrinsics_to_pose_pixels).
    """
    if not (pose.alt_m > 0 and math.isfinite(pose.alt_m)):
        raise GeoError(f"expected a camera altitude above the ground > 0 m, got {pose.alt_m}")
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    if intrinsics is not None:
        uv = intrinsics_to_pose_pixels(intrinsics, pose, uv)
    en = ground_points(pose, uv, max_range_m)
    lat, lon = en_to_latlon(origin_lat_deg, origin_lon_deg, en)
    err = ground_uncertainty_m(pose, uv, alt_sigma_m, att_sigma_deg, heading_sigma_deg, pos_sigma_m, max_range_m)
    return lat, lon, err


def footprint_offsets(pose: CameraPose, heading_deg: float, max_range_m: float | None = None) -> np.ndarray | None:
    """The camera's ground footprint as 4 corners (top-left, top-right, bottom-right, bottom-left
    of the frame), each (forward, right) metres from the point below the camera in the frame of
    ``heading_deg`` (so a receiver can place it at any later position and heading). A corner whose
    ray misses the ground or lands beyond ``max_range_m`` (default 4 x altitude) is pulled along
    the frame's diagonal towards the centre until it lands; None if the centre does not."""
    if not (pose.alt_m > 0 and math.isfinite(pose.alt_m)):
        return None
    max_range_m = 4.0 * pose.alt_m if max_range_m is None else max_range_m
    w, h = pose.width, pose.height
    centre = np.array([w / 2, h / 2])
    corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)
    fracs = np.linspace(1.0, 0.0, 11)  # from the corner to the centre
    out = np.full((4, 2), np.nan)
    for i, c in enumerate(corners):
        uv = centre + fracs[:, None] * (c - centre)
        en = ground_points(pose, uv, max_range_m)
        hit = np.flatnonzero(np.isfinite(en[:, 0]))
        if len(hit) == 0:
            return None
        out[i] = en[hit[0]]
    d = out - np.array([pose.east_m, pose.north_m])
    yaw = math.radians(heading_deg)
    fwd = d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw)
    right = d[:, 0] * math.cos(yaw) - d[:, 1] * math.sin(yaw)
    return np.stack([fwd, right], axis=1)
