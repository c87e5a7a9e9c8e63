"""Synthetic aerial scenes: a live, endless, deterministic stream of drone frames with labels.

``SceneStream(seed)`` simulates a rural area seen by a drone camera (10-45 m altitude, 45-90
degree pitch, any heading, drift and shake) with people who stand, walk, run, sit and lie and
carry, push/pull, call, drink, read, shake hands and hug. Everything is projected with
``common.geo`` (``world_to_pixel``), so the camera pose stored with a frame and the pixels agree
exactly. The data set writer (``synth_cli``) renders frame k of a video at t = k / fps.

Determinism: the camera path ``camera_pose(t)`` is a pure function of (seed, t). The people are
simulated in fixed steps of ``SIM_DT_S`` from their own seeded generator, so their state at t
depends only on the seed and t; per-frame image noise is seeded from (seed, t in ms).

Simplifications (documented, not hidden): flat ground; the terrain texture and static objects
repeat with a period of ``PERIOD_M`` metres; people do not collide with each other or objects;
the occlusion flag counts tree/bush canopies only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from common.geo import CameraPose, camera_axes, ground_to_pixel, pixel_to_ground, world_to_pixel
from drone_agent.data.okutama import PersonLabel, make_label

GENERATOR_VERSION = "1.0"
SIM_DT_S = 0.05
TEX_PX = 2048
TEX_RES_M = 0.05  # metres per texture pixel at mip level 0
PERIOD_M = TEX_PX * TEX_RES_M  # the terrain repeats every 102.4 m
MIP_LEVELS = 5
ALT_RANGE_M = (10.0, 45.0)
PITCH_RANGE_DEG = (45.0, 90.0)
HFOV_RANGE_DEG = (60.0, 85.0)
MAX_PEOPLE = 12
LOST_VISIBLE_FRACTION = 0.5  # lost = 1 when less than this fraction of the box is inside the frame
OCCLUDED_FRACTION = 0.25  # occluded = 1 when at least this fraction of the joints is under a canopy
HIDDEN_FRACTION = 0.85  # ... and lost = 1 when (almost) all of it is
SHIFT = 4  # sub-pixel bits for cv2 drawing
_S = float(1 << SHIFT)

DEFAULT_ORIGIN_LAT_DEG = 35.7890  # near Okutama, Japan
DEFAULT_ORIGIN_LON_DEG = 139.0950


@dataclass(frozen=True)
class SynthFrame:
    image: np.ndarray  # BGR uint8 H x W x 3
    pose: CameraPose
    origin_lat_deg: float
    origin_lon_deg: float
    stamp_s: float
    labels: tuple[PersonLabel, ...]  # visible and lost people, as the writer writes them
    ground_en: dict[int, tuple[float, float]]  # track -> (east_m, north_m)


# --------------------------------------------------------------------------- helpers


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _periodic_noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth periodic value noise (size x size, float32 in about [-1, 1]) with `cells` cells per period."""
    grid = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
    pad = 2
    k = size // cells
    big = cv2.resize(np.pad(grid, pad, mode="wrap"), ((cells + 2 * pad) * k,) * 2, interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[pad * k : pad * k + size, pad * k : pad * k + size])


def _fbm(rng: np.random.Generator, size: int, cells: tuple[int, ...], gain: float = 0.55) -> np.ndarray:
    """Sum of periodic noise octaves (coarse first), normalised to unit std."""
    out = np.zeros((size, size), np.float32)
    amp = 1.0
    for c in cells:
        out += amp * _periodic_noise(rng, size, c)
        amp *= gain
    return out / (out.std() + 1e-6)


def _bgr(rgb: tuple[float, float, float]) -> np.ndarray:
    return np.array(rgb[::-1], np.float32)


def _col(c) -> tuple[int, int, int]:
    return (int(c[0]), int(c[1]), int(c[2]))


def _jitter(rng: np.random.Generator, bgr: np.ndarray, amount: float) -> np.ndarray:
    return np.clip(bgr * rng.uniform(1 - amount, 1 + amount, 3) * _u(rng, 1 - amount, 1 + amount), 0, 255)


# --------------------------------------------------------------------------- scene parameters


@dataclass(frozen=True, slots=True)
class _CameraPath:
    hfov_deg: float
    alt0_m: float
    alt_amp_m: float
    pitch0_deg: float
    pitch_amp_deg: float
    heading0_deg: float
    heading_amp_deg: float
    yaw_rate_dps: float
    radius_en_m: tuple[float, float]
    drift_en_mps: tuple[float, float]
    periods_s: tuple[float, ...]  # alt, pitch, heading, east, north
    phases: tuple[float, ...]
    shake_deg: float
    shake_m: float
    shake_freqs_hz: tuple[float, ...]
    shake_phases: tuple[float, ...]


def _sample_camera_path(rng: np.random.Generator) -> _CameraPath:
    regime = rng.uniform()
    pitch0 = _u(rng, 80, 90) if regime < 0.35 else _u(rng, 45, 80)
    return _CameraPath(
        hfov_deg=_u(rng, *HFOV_RANGE_DEG),
        alt0_m=_u(rng, *ALT_RANGE_M),
        alt_amp_m=_u(rng, 0, 6),
        pitch0_deg=pitch0,
        pitch_amp_deg=_u(rng, 0, 8),
        heading0_deg=_u(rng, 0, 360),
        heading_amp_deg=_u(rng, 0, 40),
        yaw_rate_dps=float(rng.choice([0.0, 0.0, _u(rng, -6, 6)])),
        radius_en_m=(_u(rng, 0, 25), _u(rng, 0, 25)),
        drift_en_mps=(_u(rng, -1.2, 1.2), _u(rng, -1.2, 1.2)),
        periods_s=tuple(_u(rng, 40, 240) for _ in range(5)),
        phases=tuple(_u(rng, 0, 2 * math.pi) for _ in range(5)),
        shake_deg=_u(rng, 0.03, 0.5),
        shake_m=_u(rng, 0.01, 0.15),
        shake_freqs_hz=tuple(_u(rng, 0.3, 3.7) for _ in range(12)),
        shake_phases=tuple(_u(rng, 0, 2 * math.pi) for _ in range(12)),
    )


@dataclass(frozen=True, slots=True)
class _Look:
    sun_az_rad: float
    shadow_len_per_m: float  # shadow length per metre of height (1 / tan(sun elevation))
    shadow_strength: float  # 0..1 darkening in shadows
    gain: float
    haze_bgr: tuple[float, float, float]
    haze_per_m: float  # haze density (extinction per metre of range)
    haze_floor: float  # constant veil
    softness_px: float
    blur_prob: float
    exposure_s: float
    noise_sigma: float
    vignette: float
    jpeg_quality: int


def _sample_look(rng: np.random.Generator) -> _Look:
    overcast = rng.uniform() < 0.35
    el = math.radians(_u(rng, 25, 70))
    haze = _bgr(_jitter(rng, np.array([200.0, 205.0, 210.0]), 0.08))
    return _Look(
        sun_az_rad=_u(rng, 0, 2 * math.pi),
        shadow_len_per_m=1.0 / math.tan(el),
        shadow_strength=_u(rng, 0.1, 0.25) if overcast else _u(rng, 0.35, 0.6),
        gain=_u(rng, 0.75, 1.15),
        haze_bgr=tuple(float(v) for v in haze[::-1]),
        haze_per_m=_u(rng, 0.001, 0.008),
        haze_floor=_u(rng, 0.03, 0.25),
        softness_px=_u(rng, 0.3, 1.1),
        blur_prob=_u(rng, 0.0, 0.5),
        exposure_s=_u(rng, 0.005, 0.03),
        noise_sigma=_u(rng, 1.5, 6.0),
        vignette=_u(rng, 0.0, 0.25),
        jpeg_quality=int(rng.integers(45, 92)),
    )


# --------------------------------------------------------------------------- terrain


_GROUND_RGB = {
    "grass": (96, 112, 70),
    "dry_grass": (140, 132, 96),
    "dirt": (128, 108, 84),
    "gravel": (140, 136, 128),
    "asphalt": (88, 88, 92),
    "crop_a": (80, 106, 56),
    "crop_b": (118, 100, 76),
}


@dataclass(frozen=True)
class _Objects:
    """Static objects of one terrain period, positions in metres within [0, PERIOD_M)."""

    trees: np.ndarray  # (N, 6): east, north, canopy radius, canopy centre height, trunk radius, kind (0 tree, 1 bush)
    tree_bgr: np.ndarray  # (N, 3)
    blobs: np.ndarray  # (N, 6): east, north, radius, height, yaw, kind (0 rock, 1 dark debris, 2 post, 3 tarp)
    blob_bgr: np.ndarray  # (N, 3)
    blob_shape: np.ndarray  # (N, 8) relative radii of the outline
    cars: np.ndarray  # (N, 6): east, north, yaw, length, width, height
    car_bgr: np.ndarray  # (N, 3)


class _Terrain:
    """Procedural periodic ground texture (with mip levels) and static objects."""

    def __init__(self, rng: np.random.Generator):
        n = TEX_PX
        base = _fbm(rng, n // 4, (2, 4, 8, 16))  # large-scale layout
        patches = _fbm(rng, n // 4, (4, 8, 16, 32))
        base = cv2.resize(base, (n, n), interpolation=cv2.INTER_LINEAR)
        patches = cv2.resize(patches, (n, n), interpolation=cv2.INTER_LINEAR)
        grain = _fbm(rng, n, (64, 128, 256, 512), gain=0.8)
        fine = rng.standard_normal((n, n)).astype(np.float32)

        dry = rng.uniform()
        grass = _bgr(_GROUND_RGB["grass"]) * (1 - dry) + _bgr(_GROUND_RGB["dry_grass"]) * dry
        cols = {k: _jitter(rng, _bgr(v), 0.12) for k, v in _GROUND_RGB.items()}
        cols["grass"] = _jitter(rng, grass, 0.1)
        img = np.empty((n, n, 3), np.float32)
        img[:] = cols["grass"]
        img *= (1 + 0.08 * base + 0.06 * patches)[..., None]
        kind = np.zeros((n, n), np.uint8)  # 0 grass, 1 dirt, 2 gravel, 3 road, 4 crops

        # dirt patches and worn areas
        dirt = np.clip((patches - _u(rng, 0.6, 1.6)) * 2.0, 0, 1)
        img = img * (1 - dirt[..., None]) + cols["dirt"] * (1 + 0.1 * base[..., None]) * dirt[..., None]
        kind[dirt > 0.5] = 1

        yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
        # crop rows in a large region
        if rng.uniform() < 0.5:
            region = base > _u(rng, 0.3, 1.0)
            kx, ky = int(rng.integers(-3, 4)), int(rng.integers(20, 60))
            if rng.uniform() < 0.5:
                kx, ky = ky, kx
            stripes = 0.5 + 0.5 * np.sin(2 * np.pi * (kx * xx + ky * yy) / n)
            crop = cols["crop_a"] * stripes[..., None] + cols["crop_b"] * (1 - stripes[..., None])
            img[region] = crop[region] * (1 + 0.05 * grain[region, None])
            kind[region] = 4
        # gravel area
        if rng.uniform() < 0.4:
            region = (base < -_u(rng, 0.5, 1.2)) & (kind != 4)
            img[region] = cols["gravel"] * (1 + 0.12 * fine[region, None] + 0.08 * grain[region, None])
            kind[region] = 2
        # one road or track per period, periodic centre line
        if rng.uniform() < 0.75:
            width_px = _u(rng, 3.0, 7.0) / TEX_RES_M
            y0, amp, m = _u(rng, 0, n), _u(rng, 0, n / 6), int(rng.integers(1, 3))
            centre = y0 + amp * np.sin(2 * np.pi * m * xx / n)
            d = np.abs(((yy - centre) + n / 2) % n - n / 2)
            road = np.clip((width_px / 2 - d) / 6.0 + 0.5, 0, 1)
            if rng.uniform() < 0.5:
                road = road.T.copy()
            paved = rng.uniform() < 0.5
            rcol = cols["asphalt"] if paved else cols["dirt"] * 1.08
            tex = rcol * (1 + (0.04 if paved else 0.1) * grain[..., None] + 0.04 * fine[..., None])
            img = img * (1 - road[..., None]) + tex * road[..., None]
            kind[road > 0.5] = 3
        img *= (1 + 0.07 * grain + 0.03 * fine)[..., None]
        tex0 = np.clip(img, 0, 255).astype(np.uint8)
        self.mips = [tex0]
        for _ in range(MIP_LEVELS - 1):
            prev = self.mips[-1]
            self.mips.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
        self.kind = kind
        self.objects = self._place_objects(rng, kind)

    @staticmethod
    def _place_objects(rng: np.random.Generator, kind: np.ndarray) -> _Objects:
        def spots(count: int, allowed: tuple[int, ...]) -> np.ndarray:
            pts = rng.uniform(0, PERIOD_M, (count * 3, 2))
            px = (pts / TEX_RES_M).astype(int) % TEX_PX
            ok = np.isin(kind[px[:, 1], px[:, 0]], allowed)
            return pts[ok][:count]

        # trees in clusters (woods, hedges), bushes scattered
        n_clusters = int(rng.integers(0, 6))
        trees = []
        for _ in range(n_clusters):
            c = rng.uniform(0, PERIOD_M, 2)
            for _ in range(int(rng.integers(2, 14))):
                p = (c + rng.normal(0, _u(rng, 3, 10), 2)) % PERIOD_M
                r = _u(rng, 1.5, 4.0)
                trees.append([p[0], p[1], r, _u(rng, 3.0, 8.0) + r * 0.5, _u(rng, 0.12, 0.3), 0])
        for p in spots(int(rng.integers(0, 40)), (0, 1, 2)):
            r = _u(rng, 0.4, 1.3)
            trees.append([p[0], p[1], r, r * _u(rng, 0.5, 0.9), 0.0, 1])
        trees_a = np.array(trees, np.float64).reshape(-1, 6)
        tree_bgr = np.array(
            [_jitter(rng, _bgr((52, 74, 40)) if t[5] == 0 else _bgr((70, 84, 48)), 0.25) for t in trees_a], np.float32
        ).reshape(-1, 3)

        blobs = []
        blob_bgr = []
        for p in spots(int(rng.integers(10, 120)), (0, 1, 2, 4)):
            k = int(rng.choice(4, p=[0.45, 0.3, 0.12, 0.13]))
            if k == 0:  # rock
                r, h, c = _u(rng, 0.15, 0.9), 0.0, _jitter(rng, _bgr((125, 120, 112)), 0.2)
            elif k == 1:  # dark debris: bags, tyres, logs - person-sized dark blobs
                r, h, c = _u(rng, 0.2, 0.5), 0.0, _jitter(rng, _bgr((40, 38, 36)), 0.4)
            elif k == 2:  # post / stake / sign: vertical, person-like when oblique
                r, h, c = _u(rng, 0.05, 0.15), _u(rng, 0.8, 1.9), _jitter(rng, _bgr((70, 60, 50)), 0.4)
            else:  # tarp / sheet / litter: flat, bright or coloured
                r, h = _u(rng, 0.3, 1.2), 0.0
                c = rng.uniform(30, 230, 3).astype(np.float32)
            blobs.append([p[0], p[1], r, h, _u(rng, 0, 2 * math.pi), k])
            blob_bgr.append(c)
        blobs_a = np.array(blobs, np.float64).reshape(-1, 6)
        blob_shape = rng.uniform(0.6, 1.0, (len(blobs_a), 8))

        cars = []
        car_bgr = []
        for p in spots(int(rng.integers(0, 5)), (1, 2, 3)):
            cars.append([p[0], p[1], _u(rng, 0, 2 * math.pi), _u(rng, 3.8, 5.0), _u(rng, 1.6, 1.9), _u(rng, 1.4, 1.8)])
            car_bgr.append(rng.choice([_bgr((200, 200, 205)), _bgr((30, 30, 34)), _bgr((150, 30, 30)),
                                       _bgr((40, 60, 120)), _bgr((120, 122, 125))]) * _u(rng, 0.8, 1.1))
        return _Objects(
            trees_a, tree_bgr, blobs_a, np.array(blob_bgr, np.float32).reshape(-1, 3), blob_shape,
            np.array(cars, np.float64).reshape(-1, 6), np.array(car_bgr, np.float32).reshape(-1, 3),
        )


# --------------------------------------------------------------------------- people


_SECONDARY_BY_PRIMARY: dict[str, tuple[tuple[str | None, float], ...]] = {
    "Standing": ((None, 0.4), ("Carrying", 0.14), ("Calling", 0.14), ("Drinking", 0.12), ("Reading", 0.14), ("Pushing/Pulling", 0.06)),
    "Walking": ((None, 0.45), ("Carrying", 0.22), ("Pushing/Pulling", 0.17), ("Calling", 0.11), ("Drinking", 0.05)),
    "Running": ((None, 0.85), ("Carrying", 0.15)),
    "Sitting": ((None, 0.45), ("Calling", 0.17), ("Drinking", 0.17), ("Reading", 0.21)),
    "Lying": ((None, 1.0),),
}
_PRIMARY_WEIGHTS = {"Standing": 0.27, "Walking": 0.36, "Running": 0.12, "Sitting": 0.15, "Lying": 0.10}
_SPEED_MPS = {"Standing": (0.0, 0.0), "Walking": (0.9, 1.6), "Running": (2.5, 4.2), "Sitting": (0.0, 0.0), "Lying": (0.0, 0.0)}
_CADENCE_HZ = {"Walking": 0.9, "Running": 1.45}

_CLOTHES_RGB = (
    (30, 30, 35), (50, 50, 60), (200, 200, 200), (240, 240, 235), (40, 60, 130), (30, 40, 80), (170, 30, 30),
    (210, 120, 30), (220, 200, 40), (40, 110, 50), (90, 80, 60), (120, 120, 125), (160, 140, 110), (200, 80, 140),
    (70, 140, 200), (20, 20, 20),
)
_SKIN_RGB = ((235, 200, 170), (200, 150, 110), (150, 100, 70), (95, 65, 45))
_HAIR_RGB = ((20, 18, 16), (60, 40, 25), (110, 80, 50), (180, 160, 120), (130, 130, 130))

# joints of the body model
HEAD, NECK, LSHO, RSHO, LELB, RELB, LHAND, RHAND, LHIP, RHIP, LKNEE, RKNEE, LFOOT, RFOOT, PELVIS = range(15)
_LIMBS = ((LHIP, LKNEE, "legs", 0.075), (LKNEE, LFOOT, "legs", 0.06), (RHIP, RKNEE, "legs", 0.075),
          (RKNEE, RFOOT, "legs", 0.06), (LSHO, LELB, "shirt", 0.05), (LELB, LHAND, "arms", 0.042),
          (RSHO, RELB, "shirt", 0.05), (RELB, RHAND, "arms", 0.042))
HEAD_R_M = 0.11


@dataclass
class _Person:
    track: int
    east_m: float
    north_m: float
    heading_rad: float  # compass, clockwise from north
    height_m: float
    width: float
    colours: dict
    primary: str = "Standing"
    secondary: str | None = None
    speed_mps: float = 0.0
    phase: float = 0.0
    next_change_s: float = 0.0
    partner: int | None = None
    style: int = 0  # carrying style, cart push/pull, ...
    prop_bgr: tuple = (90, 120, 150)
    out_since_s: float | None = None
    turn_rate: float = 0.0


def _local_joints(p: _Person, t_s: float) -> tuple[np.ndarray, list]:
    """Joints (15, 3) in the person frame (forward, right, up) in metres, and extra prop parts."""
    H = p.height_m
    w = p.width
    j = np.zeros((15, 3))
    sho_z, hip_z, head_z = 0.82 * H, 0.52 * H, 0.93 * H
    sho_w, hip_w = 0.2 * w, 0.1 * w
    thigh, shin = 0.25 * H, 0.26 * H
    upper, fore = 0.18 * H, 0.2 * H
    props: list = []
    if p.primary == "Lying":
        # along the forward axis, on the ground
        z = 0.1
        j[PELVIS] = (0, 0, z)
        j[LHIP], j[RHIP] = (0, -hip_w, z), (0, hip_w, z)
        j[LKNEE], j[RKNEE] = (-thigh, -hip_w, z), (-thigh, hip_w, z)
        j[LFOOT], j[RFOOT] = (-thigh - shin, -hip_w * 1.3, z * 0.7), (-thigh - shin, hip_w * 1.3, z * 0.7)
        j[LSHO], j[RSHO] = (0.3 * H, -sho_w, z), (0.3 * H, sho_w, z)
        j[NECK] = (0.34 * H, 0, z)
        j[HEAD] = (0.41 * H, 0, z + 0.02)
        j[LELB], j[RELB] = (0.2 * H, -sho_w - 0.1, z * 0.6), (0.2 * H, sho_w + 0.1, z * 0.6)
        j[LHAND], j[RHAND] = (0.08 * H, -sho_w - 0.12, z * 0.5), (0.08 * H, sho_w + 0.14, z * 0.5)
        return j, props
    if p.primary == "Sitting":
        hz = 0.12
        lean = -0.05
        j[PELVIS] = (0, 0, hz)
        j[LHIP], j[RHIP] = (0, -hip_w, hz), (0, hip_w, hz)
        j[LKNEE], j[RKNEE] = (thigh * 0.85, -hip_w - 0.03, 0.32), (thigh * 0.85, hip_w + 0.03, 0.32)
        j[LFOOT], j[RFOOT] = (thigh + shin * 0.55, -hip_w, 0.03), (thigh + shin * 0.55, hip_w, 0.03)
        torso = sho_z - hip_z
        j[LSHO], j[RSHO] = (lean, -sho_w, hz + torso), (lean, sho_w, hz + torso)
        j[NECK] = (lean, 0, hz + torso + 0.05 * H)
        j[HEAD] = (lean + 0.02, 0, hz + torso + 0.11 * H)
        j[LELB], j[RELB] = (0.12, -sho_w - 0.05, hz + torso - upper * 0.9), (0.12, sho_w + 0.05, hz + torso - upper * 0.9)
        j[LHAND], j[RHAND] = (thigh * 0.7, -hip_w - 0.05, 0.3), (thigh * 0.7, hip_w + 0.05, 0.3)
    else:
        moving = p.primary in ("Walking", "Running")
        run = p.primary == "Running"
        amp = (0.75 if run else 0.42) if moving else 0.0
        ph = p.phase
        bob = (0.05 if run else 0.02) * abs(math.cos(ph)) if moving else 0.005 * math.sin(0.7 * t_s + p.track)
        lean = 0.18 * H * math.sin(0.25) if run else 0.0
        hz = hip_z - bob - (0.04 * H if run else 0.0)
        j[PELVIS] = (0, 0, hz)
        j[LHIP], j[RHIP] = (0, -hip_w, hz), (0, hip_w, hz)
        for hip, knee, foot, sgn in ((LHIP, LKNEE, LFOOT, 1.0), (RHIP, RKNEE, RFOOT, -1.0)):
            a = sgn * amp * math.sin(ph)
            bend = (1.1 if run else 0.6) * max(0.0, math.sin(ph + sgn * math.pi / 2 + math.pi)) if moving else 0.0
            side = j[hip][1]
            j[knee] = (thigh * math.sin(a), side, hz - thigh * math.cos(a))
            b = a - bend
            j[foot] = (j[knee][0] + shin * math.sin(b), side, max(0.0, j[knee][2] - shin * math.cos(b)))
        sz = hz + (sho_z - hip_z)
        j[LSHO], j[RSHO] = (lean, -sho_w, sz), (lean, sho_w, sz)
        j[NECK] = (lean * 1.1, 0, sz + 0.05 * H)
        j[HEAD] = (lean * 1.25, 0, sz + (head_z - sho_z))
        for sho, elb, hand, sgn in ((LSHO, LELB, LHAND, -1.0), (RSHO, RELB, RHAND, 1.0)):
            a = sgn * 0.8 * amp * math.sin(ph)
            eb = 1.4 if run else 0.25
            s = j[sho]
            j[elb] = (s[0] + upper * math.sin(a), s[1] * 1.1, s[2] - upper * math.cos(a))
            j[hand] = (j[elb][0] + fore * math.sin(a + eb), s[1] * 1.1, j[elb][2] - fore * math.cos(a + eb))
    _apply_secondary(p, j, props, t_s)
    return j, props


def _apply_secondary(p: _Person, j: np.ndarray, props: list, t_s: float) -> None:
    """Arms and held / pushed objects of the secondary action (props: ('box'|'line'|'quad', points, radius, bgr))."""
    H = p.height_m
    s = p.secondary
    sho_z = j[LSHO][2]
    if s == "Carrying":
        if p.style % 2 == 0:  # box held in front with both hands
            hz = sho_z - 0.3 * H
            for elb, hand, sgn in ((LELB, LHAND, -1), (RELB, RHAND, 1)):
                j[elb] = (j[LSHO][0] + 0.12, sgn * 0.2, sho_z - 0.2 * H)
                j[hand] = (j[LSHO][0] + 0.32, sgn * 0.15, hz)
            c = np.array([j[LSHO][0] + 0.38, 0.0, hz])
            props.append(("box", c, (0.17, 0.22, 0.15), p.prop_bgr))
        else:  # bag in one hand at the side
            hand = j[RHAND]
            props.append(("box", np.array([hand[0], hand[1] + 0.05, hand[2] - 0.17]), (0.12, 0.06, 0.17), p.prop_bgr))
    elif s == "Pushing/Pulling":
        push = p.style % 2 == 0
        d = 1.0 if push else -1.0
        hz = 0.5 * H
        for elb, hand, sgn in ((LELB, LHAND, -1), (RELB, RHAND, 1)):
            j[elb] = (j[LSHO][0] + d * 0.2, sgn * 0.22, sho_z - 0.15 * H)
            j[hand] = (j[LSHO][0] + d * 0.45, sgn * 0.2, hz)
        cx = d * 0.45 + d * 0.55
        props.append(("box", np.array([cx, 0.0, 0.3]), (0.45, 0.3, 0.22), p.prop_bgr))
        props.append(("line", np.array([[d * 0.45, -0.2, hz], [d * 0.45, 0.2, hz]]), 0.02, (40, 40, 40)))
        props.append(("line", np.array([[d * 0.45, 0.0, hz], [cx - d * 0.45, 0.0, 0.45]]), 0.02, (40, 40, 40)))
    elif s in ("Calling", "Drinking"):
        head = j[HEAD]
        if s == "Calling":
            hand = head + np.array([0.02, 0.11, -0.02])
        else:
            up = 0.5 + 0.5 * math.sin(2 * math.pi * t_s / 3.0 + p.track)  # bottle up and down
            hand = head + np.array([0.12, 0.05, -0.05 - 0.3 * (1 - up)])
            props.append(("line", np.array([hand, hand + np.array([0.03, -0.02, 0.15])]), 0.035, p.prop_bgr))
        j[RELB] = (j[RSHO][0] + 0.05, j[RSHO][1] + 0.12, j[RSHO][2] - 0.12)
        j[RHAND] = hand
        if s == "Calling":
            props.append(("line", np.array([hand, hand + np.array([0.0, 0.0, 0.1])]), 0.02, (30, 30, 30)))
    elif s == "Reading":
        hz = sho_z - 0.17 * H
        for elb, hand, sgn in ((LELB, LHAND, -1), (RELB, RHAND, 1)):
            j[elb] = (j[LSHO][0] + 0.05, sgn * 0.2, sho_z - 0.25 * H)
            j[hand] = (j[LSHO][0] + 0.3, sgn * 0.12, hz)
        x = j[LSHO][0] + 0.3
        props.append(("quad", np.array([[x, -0.14, hz], [x, 0.14, hz], [x + 0.1, 0.14, hz + 0.15], [x + 0.1, -0.14, hz + 0.15]]),
                      0.0, p.prop_bgr))
    elif s == "Hand Shaking":
        osc = 0.04 * math.sin(2 * math.pi * 2.0 * t_s)
        j[RELB] = (j[RSHO][0] + 0.18, 0.18, sho_z - 0.2 * H)
        j[RHAND] = (0.38, 0.05, 0.55 * H + osc)
    elif s == "Hugging":
        for elb, hand, sgn in ((LELB, LHAND, -1), (RELB, RHAND, 1)):
            j[elb] = (j[LSHO][0] + 0.2, sgn * 0.28, sho_z - 0.05)
            j[hand] = (j[LSHO][0] + 0.45, sgn * 0.1, sho_z - 0.08)


# --------------------------------------------------------------------------- the stream


class SceneStream:
    """Endless deterministic synthetic drone view; ``advance_to(t_s)`` renders the scene at t_s."""

    def __init__(
        self,
        seed: int,
        size: tuple[int, int] = (960, 544),
        origin_lat_deg: float = DEFAULT_ORIGIN_LAT_DEG,
        origin_lon_deg: float = DEFAULT_ORIGIN_LON_DEG,
        *,
        jpeg_roundtrip: bool = True,
    ):
        self.seed = int(seed)
        self.size = (int(size[0]), int(size[1]))
        self.origin_lat_deg = float(origin_lat_deg)
        self.origin_lon_deg = float(origin_lon_deg)
        self.jpeg_roundtrip = jpeg_roundtrip
        cam_ss, look_ss, terrain_ss, people_ss = np.random.SeedSequence([self.seed, 0x5EED]).spawn(4)
        self._path = _sample_camera_path(np.random.default_rng(cam_ss))
        self.look = _sample_look(np.random.default_rng(look_ss))
        self._terrain = _Terrain(np.random.default_rng(terrain_ss))
        self._rng = np.random.default_rng(people_ss)
        self._people: list[_Person] = []
        self._next_track = 0
        self._step = 0  # simulated steps so far
        self._frame = 0
        self._last_t = -math.inf
        base = self._rng.uniform()
        self._crowd = int(self._rng.integers(0, MAX_PEOPLE + 1)) if base > 0.08 else 0
        self._crowd_amp = self._rng.uniform(0, 4)
        self._crowd_period = self._rng.uniform(20, 90)
        w, h = self.size
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        self._vignette = (1.0 - self.look.vignette * 0.5 * r2).astype(np.float32)

    # ---------------------------------------------------------------- camera

    def camera_pose(self, t_s: float) -> CameraPose:
        """The camera path: a pure function of the seed and t_s."""
        p = self._path
        t = float(t_s)
        sp = lambda i: math.sin(2 * math.pi * t / p.periods_s[i] + p.phases[i])  # noqa: E731

        def shake(k: int) -> float:
            return sum(math.sin(2 * math.pi * p.shake_freqs_hz[i] * t + p.shake_phases[i]) for i in range(3 * k, 3 * k + 3)) / 3

        alt = min(max(p.alt0_m + p.alt_amp_m * sp(0) + p.shake_m * shake(0), ALT_RANGE_M[0]), ALT_RANGE_M[1])
        pitch = min(max(p.pitch0_deg + p.pitch_amp_deg * sp(1) + p.shake_deg * shake(1), PITCH_RANGE_DEG[0]), PITCH_RANGE_DEG[1])
        heading = (p.heading0_deg + p.heading_amp_deg * sp(2) + p.yaw_rate_dps * t + p.shake_deg * shake(2)) % 360.0
        roll = p.shake_deg * shake(3) * 1.5
        east = p.radius_en_m[0] * sp(3) + p.drift_en_mps[0] * t
        north = p.radius_en_m[1] * sp(4) + p.drift_en_mps[1] * t
        return CameraPose(east, north, alt, heading, pitch, p.hfov_deg, self.size[0], self.size[1], roll)

    # ---------------------------------------------------------------- people simulation

    def _view_ground(self, pose: CameraPose, uv: np.ndarray) -> np.ndarray:
        return pixel_to_ground(pose, uv)

    def _new_person(self, east: float, north: float, t_s: float, heading: float | None = None) -> _Person:
        rng = self._rng
        rgb = lambda pal: _bgr(pal[int(rng.integers(len(pal)))]) * rng.uniform(0.8, 1.1)  # noqa: E731
        shirt = rgb(_CLOTHES_RGB)
        colours = {
            "shirt": shirt,
            "legs": rgb(_CLOTHES_RGB),
            "skin": rgb(_SKIN_RGB),
            "hair": rgb(_HAIR_RGB) if rng.uniform() < 0.8 else rgb(_CLOTHES_RGB),  # hair or a hat
        }
        colours["arms"] = colours["skin"] if rng.uniform() < 0.35 else shirt
        person = _Person(
            track=self._next_track,
            east_m=east,
            north_m=north,
            heading_rad=float(rng.uniform(0, 2 * math.pi)) if heading is None else heading,
            height_m=float(rng.uniform(1.5, 1.92)),
            width=float(rng.uniform(0.85, 1.2)),
            colours=colours,
            phase=float(rng.uniform(0, 2 * math.pi)),
            style=int(rng.integers(0, 4)),
            prop_bgr=tuple(float(v) for v in rng.uniform(30, 230, 3)),
        )
        self._next_track += 1
        self._choose_action(person, t_s)
        return person

    def _choose_action(self, p: _Person, t_s: float) -> None:
        rng = self._rng
        names = list(_PRIMARY_WEIGHTS)
        probs = np.array([_PRIMARY_WEIGHTS[n] for n in names])
        primary = names[int(rng.choice(len(names), p=probs / probs.sum()))]
        options = _SECONDARY_BY_PRIMARY[primary]
        w = np.array([o[1] for o in options])
        secondary = options[int(rng.choice(len(options), p=w / w.sum()))][0]
        p.primary, p.secondary = primary, secondary
        lo, hi = _SPEED_MPS[primary]
        p.speed_mps = float(rng.uniform(lo, hi))
        if secondary == "Pushing/Pulling" and primary == "Walking":
            p.speed_mps = min(p.speed_mps, 1.2)
        p.turn_rate = float(rng.normal(0, 0.15))
        p.next_change_s = t_s + float(rng.uniform(3.0, 12.0)) * (2.0 if primary == "Lying" else 1.0)

    def _spawn_pair(self, east: float, north: float, t_s: float) -> None:
        rng = self._rng
        h = float(rng.uniform(0, 2 * math.pi))
        action = "Hand Shaking" if rng.uniform() < 0.55 else "Hugging"
        gap = 0.8 if action == "Hand Shaking" else 0.38
        fe, fn = math.sin(h), math.cos(h)
        a = self._new_person(east - fe * gap / 2, north - fn * gap / 2, t_s, h)
        b = self._new_person(east + fe * gap / 2, north + fn * gap / 2, t_s, h + math.pi)
        until = t_s + float(rng.uniform(3.0, 8.0))
        for x, y in ((a, b), (b, a)):
            x.primary, x.secondary, x.speed_mps, x.partner, x.next_change_s = "Standing", action, 0.0, y.track, until
        self._people += [a, b]

    def _spawn(self, pose: CameraPose, t_s: float, inside: bool) -> None:
        rng = self._rng
        w, h = self.size
        if inside:
            uv = np.array([[rng.uniform(0.03, 0.97) * w, rng.uniform(0.05, 0.97) * h]])
        else:  # just outside a random edge, walking in
            edge = int(rng.integers(4))
            s = rng.uniform(0.05, 0.95)
            uv = np.array([[(-0.06 if edge == 0 else 1.06) * w, s * h]] if edge < 2 else [[s * w, (-0.06 if edge == 2 else 1.06) * h]])
            uv[0, 1] = min(max(uv[0, 1], 0.02 * h), 1.06 * h)
        en = self._view_ground(pose, uv)[0]
        r = rng.uniform()
        if r < 0.1:
            self._spawn_pair(float(en[0]), float(en[1]), t_s)
            return
        centre = self._view_ground(pose, np.array([[w / 2, h / 2]]))[0]
        heading = None if inside else math.atan2(centre[0] - en[0], centre[1] - en[1]) + float(rng.normal(0, 0.5))
        group = int(rng.integers(2, 5)) if r < 0.2 else 1
        for _ in range(group):
            off = rng.normal(0, 1.2, 2) if group > 1 else np.zeros(2)
            p = self._new_person(float(en[0] + off[0]), float(en[1] + off[1]), t_s, heading)
            if not inside and p.primary not in ("Walking", "Running"):
                p.primary, p.secondary, p.speed_mps = "Walking", None, float(rng.uniform(0.9, 1.6))
            self._people.append(p)

    def _target_count(self, t_s: float) -> int:
        v = self._crowd + self._crowd_amp * math.sin(2 * math.pi * t_s / self._crowd_period)
        return int(min(max(round(v), 0), MAX_PEOPLE))

    def _in_view(self, pose: CameraPose, en: np.ndarray, margin: float) -> np.ndarray:
        if len(en) == 0:
            return np.zeros(0, bool)
        uv, depth = world_to_pixel(pose, np.concatenate([en, np.full((len(en), 1), 0.9)], axis=1))
        w, h = self.size
        return (depth > 0) & (uv[:, 0] > -margin * w) & (uv[:, 0] < (1 + margin) * w) & (uv[:, 1] > -margin * h) & (uv[:, 1] < (1 + margin) * h)

    def _sim_step(self, t_s: float) -> None:
        pose = self.camera_pose(t_s)
        rng = self._rng
        by_track = {p.track: p for p in self._people}
        for p in self._people:
            if t_s >= p.next_change_s:
                if p.partner is not None:
                    partner = by_track.get(p.partner)
                    if partner is not None:
                        partner.partner = None
                    p.partner = None
                self._choose_action(p, t_s)
            if p.speed_mps > 0:
                p.heading_rad += (p.turn_rate + float(rng.normal(0, 0.3))) * SIM_DT_S
                p.east_m += math.sin(p.heading_rad) * p.speed_mps * SIM_DT_S
                p.north_m += math.cos(p.heading_rad) * p.speed_mps * SIM_DT_S
                p.phase += 2 * math.pi * _CADENCE_HZ.get(p.primary, 0.0) * (p.speed_mps / 1.3) ** 0.5 * SIM_DT_S
        # despawn people long out of view; keep the population near the target
        en = np.array([[p.east_m, p.north_m] for p in self._people]).reshape(-1, 2)
        near = self._in_view(pose, en, 0.0)
        far = ~self._in_view(pose, en, 0.35)
        keep = []
        for p, is_far in zip(self._people, far):
            if is_far:
                p.out_since_s = p.out_since_s if p.out_since_s is not None else t_s
                if t_s - p.out_since_s > 2.0:
                    continue
            else:
                p.out_since_s = None
            keep.append(p)
        self._people = keep
        visible = int(near.sum())
        target = self._target_count(t_s)
        if self._step == 0:
            for _ in range(target):
                self._spawn(pose, t_s, inside=True)
        elif visible < target and rng.uniform() < 0.04 and len(self._people) < MAX_PEOPLE + 6:
            self._spawn(pose, t_s, inside=rng.uniform() < 0.15)

    # ---------------------------------------------------------------- frames

    def advance_to(self, t_s: float) -> SynthFrame:
        """The frame at time t_s (seconds since the stream started); t_s must not decrease."""
        t_s = float(t_s)
        if t_s < self._last_t:
            raise ValueError(f"expected non-decreasing t_s, got {t_s} after {self._last_t}")
        self._last_t = t_s
        target_step = int(math.floor(t_s / SIM_DT_S + 1e-6))
        while self._step <= target_step:
            self._sim_step(self._step * SIM_DT_S)
            self._step += 1
        pose = self.camera_pose(t_s)
        frame_rng = np.random.default_rng([self.seed, int(round(t_s * 1000)), 7])
        image, labels = _render(self, pose, t_s, frame_rng, self._frame)
        ground = {p.track: (p.east_m, p.north_m) for p in self._people}
        frame = SynthFrame(image, pose, self.origin_lat_deg, self.origin_lon_deg, t_s, labels, ground)
        self._frame += 1
        return frame


# --------------------------------------------------------------------------- rendering


def _ground_homography(pose: CameraPose) -> np.ndarray:
    """3x3 H with pixel ~ H @ (east, north, 1) for points on the ground (exact pinhole model)."""
    fwd, right, up = camera_axes(pose)
    c = np.array([pose.east_m, pose.north_m, pose.alt_m])

    def row(axis: np.ndarray) -> np.ndarray:
        return np.array([axis[0], axis[1], -axis @ c])

    f = pose.focal_px
    d = row(fwd)
    return np.stack([pose.width / 2.0 * d + f * row(right), pose.height / 2.0 * d - f * row(up), d])


def _render_ground(terrain: _Terrain, pose: CameraPose) -> np.ndarray:
    w, h = pose.width, pose.height
    H = _ground_homography(pose)
    # keep texture coordinates small: shift by whole periods around the camera
    ke, kn = math.floor(pose.east_m / PERIOD_M), math.floor(pose.north_m / PERIOD_M)
    tex_from_ground = np.array([[1 / TEX_RES_M, 0, -ke * PERIOD_M / TEX_RES_M], [0, -1 / TEX_RES_M, kn * PERIOD_M / TEX_RES_M + TEX_PX], [0, 0, 1]])
    M = tex_from_ground @ np.linalg.inv(H)  # image pixel -> texture pixel (level 0)
    # mip level per row from the area scale at the centre column
    ys = np.arange(h, dtype=np.float64) + 0.5
    pts = np.stack([np.full(h, w / 2.0), ys, np.ones(h)], axis=1)
    q = pts @ M.T
    a = q[:, :2] / q[:, 2:3]
    dx = (pts + [1, 0, 0]) @ M.T
    dy = (pts + [0, 1, 0]) @ M.T
    ax = dx[:, :2] / dx[:, 2:3] - a
    ay = dy[:, :2] / dy[:, 2:3] - a
    sx = np.hypot(ax[:, 0], ax[:, 1])
    sy = np.hypot(ay[:, 0], ay[:, 1])
    scale = np.sqrt(sx * sy) * (np.maximum(sx, sy) / np.maximum(np.minimum(sx, sy), 1e-9)) ** 0.25
    level = np.clip(np.floor(np.log2(np.maximum(scale, 1e-9)) + 0.3), 0, MIP_LEVELS - 1).astype(int)
    out = np.empty((h, w, 3), np.uint8)
    y0 = 0
    while y0 < h:
        lv = level[y0]
        y1 = y0 + 1
        while y1 < h and level[y1] == lv:
            y1 += 1
        s = 1.0 / (1 << lv)
        Ml = np.diag([s, s, 1.0]) @ M @ np.array([[1, 0, 0], [0, 1, y0], [0, 0, 1.0]])
        cv2.warpPerspective(terrain.mips[lv], Ml, (w, y1 - y0), dst=out[y0:y1], flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
        y0 = y1
    return out


def _tile_copies(en: np.ndarray, pose: CameraPose, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World positions of periodic objects (tile positions en (N, 2)) within reach of the camera; (positions, index)."""
    if len(en) == 0:
        return np.zeros((0, 2)), np.zeros(0, int)
    ke, kn = math.floor(pose.east_m / PERIOD_M), math.floor(pose.north_m / PERIOD_M)
    r = int(math.ceil(reach_m / PERIOD_M)) + 1
    offs = np.array([(i, j) for i in range(ke - r, ke + r + 1) for j in range(kn - r, kn + r + 1)], np.float64) * PERIOD_M
    pos = (en[None, :, :] + offs[:, None, :]).reshape(-1, 2)
    idx = np.tile(np.arange(len(en)), len(offs))
    d = np.hypot(pos[:, 0] - pose.east_m, pos[:, 1] - pose.north_m)
    keep = d < reach_m
    return pos[keep], idx[keep]


class _Canvas:
    """The frame being drawn, a shadow mask, and canopy discs (for the occlusion flag)."""

    def __init__(self, pose: CameraPose, ground: np.ndarray, look: _Look):
        self.pose = pose
        self.img = ground
        self.shadow = np.zeros(ground.shape[:2], np.uint8)
        self.look = look
        se = -math.sin(look.sun_az_rad) * look.shadow_len_per_m
        sn = -math.cos(look.sun_az_rad) * look.shadow_len_per_m
        self.shadow_dir = np.array([se, sn])
        self.canopies: list[tuple[float, float, float, float]] = []  # u, v, r_px, depth

    def project(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return world_to_pixel(self.pose, pts)

    def to_shadow(self, pts: np.ndarray) -> np.ndarray:
        """Ground points where the shadows of 3D points fall."""
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        out = pts.copy()
        out[:, 0] += pts[:, 2] * self.shadow_dir[0]
        out[:, 1] += pts[:, 2] * self.shadow_dir[1]
        out[:, 2] = 0.0
        return out

    def px_radius(self, r_m: float, depth: float) -> float:
        return self.pose.focal_px * r_m / max(depth, 1e-3)


def _fix(uv: np.ndarray) -> np.ndarray:
    return np.round(uv * _S).astype(np.int32)


def _thickness(r_px: float) -> int:
    return max(1, int(round(2 * r_px)))


def _hull(uv: np.ndarray) -> np.ndarray:
    return cv2.convexHull(_fix(uv).reshape(-1, 1, 2))


def _draw_box_prop(cv: _Canvas, img: np.ndarray, centre: np.ndarray, half: tuple, axes: np.ndarray, bgr, shadow: bool) -> None:
    """A 3D box (centre in world, half extents along the given world axes (3, 3))."""
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64) * np.asarray(half)
    pts = centre[None, :] + corners @ axes
    if shadow:
        sp, d = cv.project(cv.to_shadow(pts))
        if np.all(d > 0):
            cv2.fillConvexPoly(cv.shadow, _hull(sp), 255, cv2.LINE_AA, SHIFT)
        return
    uv, d = cv.project(pts)
    if np.all(d > 0):
        cv2.fillConvexPoly(img, _hull(uv), _col(bgr), cv2.LINE_AA, SHIFT)
        tuv, _ = cv.project(pts[[1, 3, 5, 7]])  # the top face, a little brighter
        cv2.fillConvexPoly(img, _hull(tuv), _col(np.minimum(np.asarray(bgr) * 1.15 + 8, 255)), cv2.LINE_AA, SHIFT)


class _Drawable:
    __slots__ = ("depth", "kind", "data")

    def __init__(self, depth: float, kind: str, data):
        self.depth, self.kind, self.data = depth, kind, data


def _person_world(p: _Person, t_s: float) -> tuple[np.ndarray, list, np.ndarray]:
    joints, props = _local_joints(p, t_s)
    f = np.array([math.sin(p.heading_rad), math.cos(p.heading_rad), 0.0])
    r = np.array([math.cos(p.heading_rad), -math.sin(p.heading_rad), 0.0])
    axes = np.stack([f, r, np.array([0.0, 0.0, 1.0])])  # rows: local axes in world
    origin = np.array([p.east_m, p.north_m, 0.0])
    world = origin[None, :] + joints @ axes
    wprops = []
    for kind, pts, rad, bgr in props:
        if kind == "box":
            wprops.append((kind, origin + pts @ axes, rad, bgr))
        else:
            wprops.append((kind, origin[None, :] + np.asarray(pts).reshape(-1, 3) @ axes, rad, bgr))
    return world, wprops, axes


def _torso_pts(j: np.ndarray, depth_m: float) -> np.ndarray:
    spine = j[NECK] - j[PELVIS]
    across = j[RSHO] - j[LSHO]
    n = np.cross(across, spine)
    n = n / (np.linalg.norm(n) + 1e-9) * depth_m / 2
    base = np.stack([j[LSHO], j[RSHO], j[LHIP], j[RHIP]])
    return np.concatenate([base + n, base - n])


def _person_parts(p: _Person, world: np.ndarray, cv: _Canvas) -> tuple[list, tuple[float, float, float, float] | None, float]:
    """Drawing parts (depth, kind, uv, r_px, bgr) of the body, its tight box, mean depth."""
    torso = _torso_pts(world, 0.24 * p.width)
    pts = np.concatenate([world, torso])
    uv, d = cv.project(pts)
    if np.any(d <= 0.05):
        return [], None, 0.0
    parts = []
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for a, b, colour, rad in _LIMBS:
        rp = _thickness(cv.px_radius(rad, (d[a] + d[b]) / 2)) / 2
        parts.append(((d[a] + d[b]) / 2, "line", uv[[a, b]], rp, p.colours[colour]))
        lo = np.minimum(lo, uv[[a, b]].min(0) - rp)
        hi = np.maximum(hi, uv[[a, b]].max(0) + rp)
    tuv = uv[15:]
    parts.append((float(d[15:].mean()), "poly", tuv, 0.0, p.colours["shirt"]))
    lo = np.minimum(lo, tuv.min(0))
    hi = np.maximum(hi, tuv.max(0))
    hr = max(cv.px_radius(HEAD_R_M, d[HEAD]), 0.5)
    parts.append((d[HEAD] - 0.05, "head", uv[HEAD], hr, p.colours["skin"]))
    lo = np.minimum(lo, uv[HEAD] - hr)
    hi = np.maximum(hi, uv[HEAD] + hr)
    return parts, (lo[0], lo[1], hi[0], hi[1]), float(d.mean())


def _draw_person(cv: _Canvas, p: _Person, world: np.ndarray, parts: list, props: list, axes: np.ndarray, shadow: bool) -> None:
    img = cv.img
    if shadow:
        sw = cv.to_shadow(world)
        suv, sd = cv.project(sw)
        if np.any(sd <= 0):
            return
        for a, b, _, rad in _LIMBS:
            cv2.line(cv.shadow, tuple(_fix(suv[a])), tuple(_fix(suv[b])), 255, _thickness(cv.px_radius(rad, sd[a])), cv2.LINE_AA, SHIFT)
        tuv, _ = cv.project(cv.to_shadow(_torso_pts(world, 0.24 * p.width)))
        cv2.fillConvexPoly(cv.shadow, _hull(tuv), 255, cv2.LINE_AA, SHIFT)
        cv2.circle(cv.shadow, tuple(_fix(suv[HEAD])), int(round(cv.px_radius(HEAD_R_M, sd[HEAD]) * _S)), 255, -1, cv2.LINE_AA, SHIFT)
        for kind, pts, rad, _ in props:
            if kind == "box":
                _draw_box_prop(cv, img, pts, rad, axes, (0, 0, 0), True)
        return
    items = list(parts)
    for kind, pts, rad, bgr in props:
        if kind == "box":
            d = float(cv.project(pts[None, :])[1][0])
            items.append((d, "box", pts, rad, bgr))
        else:
            uv, dd = cv.project(pts)
            if np.all(dd > 0):
                items.append((float(dd.mean()) - (0.02 if kind == "quad" else 0.0), kind, uv, cv.px_radius(rad, float(dd.mean())), bgr))
    items.sort(key=lambda it: -it[0])
    for d, kind, data, rad, bgr in items:
        c = _col(bgr)
        if kind == "line":
            cv2.line(img, tuple(_fix(data[0])), tuple(_fix(data[1])), c, _thickness(rad), cv2.LINE_AA, SHIFT)
        elif kind == "poly":
            cv2.fillConvexPoly(img, _hull(data), c, cv2.LINE_AA, SHIFT)
        elif kind == "quad":
            cv2.fillConvexPoly(img, _hull(data), c, cv2.LINE_AA, SHIFT)
        elif kind == "head":
            cv2.circle(img, tuple(_fix(data)), max(int(round(rad * _S)), 1), c, -1, cv2.LINE_AA, SHIFT)
            # hair / hat on the top-back of the head
            top, _ = cv.project((world[HEAD] + np.array([0, 0, 0.03]) - axes[0] * 0.03)[None, :])
            cv2.circle(img, tuple(_fix(top[0])), max(int(round(rad * 0.85 * _S)), 1), _col(p.colours["hair"]), -1, cv2.LINE_AA, SHIFT)
        elif kind == "box":
            _draw_box_prop(cv, img, data, rad, axes, bgr, False)


def _draw_tree(cv: _Canvas, tree: np.ndarray, bgr: np.ndarray, depth: float, shadow: bool) -> None:
    e, n, r, hc, trunk, kind = tree
    centre = np.array([e, n, hc])
    if shadow:
        ang = np.linspace(0, 2 * np.pi, 14, endpoint=False)
        ring = np.stack([e + r * np.cos(ang), n + r * np.sin(ang), np.full_like(ang, hc)], axis=1)
        suv, sd = cv.project(cv.to_shadow(ring))
        if np.all(sd > 0):
            cv2.fillPoly(cv.shadow, [_fix(suv).reshape(-1, 1, 2)], 255, cv2.LINE_AA, SHIFT)
        return
    img = cv.img
    if kind == 0 and trunk > 0:
        tuv, td = cv.project(np.array([[e, n, 0.0], [e, n, hc]]))
        if np.all(td > 0):
            cv2.line(img, tuple(_fix(tuv[0])), tuple(_fix(tuv[1])), (40, 55, 70), _thickness(cv.px_radius(trunk, td[0])), cv2.LINE_AA, SHIFT)
    uv, d = cv.project(centre[None, :])
    rp = cv.px_radius(r, d[0])
    u, v = uv[0]
    cv2.circle(img, tuple(_fix(uv[0])), int(round(rp * _S)), _col(bgr * 0.75), -1, cv2.LINE_AA, SHIFT)
    # lumpy canopy: sub-blobs, lit towards the sun
    rng = np.random.default_rng(int(abs(e * 1000 + n * 7)) % (2**31))
    sun = np.array([math.sin(cv.look.sun_az_rad), -math.cos(cv.look.sun_az_rad)])
    for k in range(6):
        off = rng.uniform(-0.45, 0.45, 2) * rp + sun * rp * 0.15 * (k % 3)
        lit = 0.85 + 0.1 * (k % 3) + rng.uniform(0, 0.15)
        cv2.circle(img, tuple(_fix(uv[0] + off)), int(round(rp * rng.uniform(0.35, 0.6) * _S)), _col(np.minimum(bgr * lit, 255)), -1, cv2.LINE_AA, SHIFT)
    cv.canopies.append((u, v, rp, d[0]))


def _draw_blob(cv: _Canvas, blob: np.ndarray, bgr: np.ndarray, shape: np.ndarray, shadow: bool) -> None:
    e, n, r, h, yaw, kind = blob
    img = cv.img
    if kind == 2:  # post
        pts = np.array([[e, n, 0.0], [e, n, h]])
        if shadow:
            suv, sd = cv.project(cv.to_shadow(pts))
            if np.all(sd > 0):
                cv2.line(cv.shadow, tuple(_fix(suv[0])), tuple(_fix(suv[1])), 255, _thickness(cv.px_radius(r, sd[0])), cv2.LINE_AA, SHIFT)
            return
        uv, d = cv.project(pts)
        if np.all(d > 0):
            cv2.line(img, tuple(_fix(uv[0])), tuple(_fix(uv[1])), _col(bgr), _thickness(cv.px_radius(r, d[0])), cv2.LINE_AA, SHIFT)
        return
    ang = yaw + np.linspace(0, 2 * np.pi, 8, endpoint=False)
    rr = r * shape
    z = r * 0.5 if kind in (0, 1) else 0.02
    ring = np.stack([e + rr * np.cos(ang) * (1.0 if kind != 3 else 1.4), n + rr * np.sin(ang), np.full(8, z)], axis=1)
    if shadow:
        if kind in (0, 1):
            suv, sd = cv.project(cv.to_shadow(ring))
            if np.all(sd > 0):
                cv2.fillPoly(cv.shadow, [_fix(suv).reshape(-1, 1, 2)], 255, cv2.LINE_AA, SHIFT)
        return
    uv, d = cv.project(ring)
    if np.all(d > 0):
        cv2.fillPoly(img, [_fix(uv).reshape(-1, 1, 2)], _col(bgr), cv2.LINE_AA, SHIFT)
        if kind == 0:  # lit top of a rock
            c = uv.mean(0)
            cv2.fillPoly(img, [_fix(c + (uv - c) * 0.55).reshape(-1, 1, 2)], _col(np.minimum(bgr * 1.15, 255)), cv2.LINE_AA, SHIFT)


def _draw_car(cv: _Canvas, car: np.ndarray, bgr: np.ndarray, shadow: bool) -> None:
    e, n, yaw, length, width, height = car
    f = np.array([math.sin(yaw), math.cos(yaw), 0.0])
    r = np.array([math.cos(yaw), -math.sin(yaw), 0.0])
    axes = np.stack([f, r, [0.0, 0.0, 1.0]])
    body_h = height * 0.55
    _draw_box_prop(cv, cv.img, np.array([e, n, body_h / 2 + 0.15]), (length / 2, width / 2, body_h / 2), axes, bgr, shadow)
    cab = np.array([e, n, 0.15 + body_h + (height - body_h) / 2]) - f * length * 0.05
    _draw_box_prop(cv, cv.img, cab, (length * 0.28, width * 0.45, (height - body_h) / 2), axes, bgr * 0.4 if not shadow else bgr, shadow)


def _render(stream: SceneStream, pose: CameraPose, t_s: float, rng: np.random.Generator, frame: int) -> tuple[np.ndarray, tuple[PersonLabel, ...]]:
    look = stream.look
    terrain = stream._terrain
    w, h = pose.width, pose.height
    ground = _render_ground(terrain, pose)
    cv = _Canvas(pose, ground, look)
    reach = min(pose.alt_m / math.tan(math.radians(max(pose.pitch_deg - pose.hfov_deg * 0.45, 8.0))) + 40.0, 600.0)
    obj = terrain.objects
    drawables: list[_Drawable] = []

    def cull(en: np.ndarray, z: np.ndarray, radius_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos, idx = _tile_copies(en, pose, reach)
        if len(idx) == 0:
            return pos, idx, np.zeros(0)
        uv, d = world_to_pixel(pose, np.concatenate([pos, z[idx, None]], axis=1))
        rp = pose.focal_px * (radius_m[idx] + np.abs(z[idx]) * look.shadow_len_per_m + 1.0) / np.maximum(d, 1e-3)
        ok = (d > 0.5) & (uv[:, 0] > -rp) & (uv[:, 0] < w + rp) & (uv[:, 1] > -rp) & (uv[:, 1] < h + rp)
        return pos[ok], idx[ok], d[ok]

    pos, idx, dep = cull(obj.trees[:, :2], obj.trees[:, 3], obj.trees[:, 2])
    for p, i, d in zip(pos, idx, dep):
        tree = obj.trees[i].copy()
        tree[:2] = p
        drawables.append(_Drawable(d, "tree", (tree, obj.tree_bgr[i])))
    pos, idx, dep = cull(obj.blobs[:, :2], obj.blobs[:, 3], obj.blobs[:, 2])
    for p, i, d in zip(pos, idx, dep):
        b = obj.blobs[i].copy()
        b[:2] = p
        drawables.append(_Drawable(d, "blob", (b, obj.blob_bgr[i], obj.blob_shape[i])))
    pos, idx, dep = cull(obj.cars[:, :2], obj.cars[:, 5], obj.cars[:, 3])
    for p, i, d in zip(pos, idx, dep):
        c = obj.cars[i].copy()
        c[:2] = p
        drawables.append(_Drawable(d, "car", (c, obj.car_bgr[i])))

    people_info = []
    for p in stream._people:
        world, props, axes = _person_world(p, t_s)
        parts, box, depth = _person_parts(p, world, cv)
        if box is None:
            continue
        people_info.append((p, world, box, depth))
        drawables.append(_Drawable(depth, "person", (p, world, parts, props, axes)))

    # shadows first (all on the ground), then everything far to near
    for dr in drawables:
        if dr.kind == "tree":
            _draw_tree(cv, dr.data[0], dr.data[1], dr.depth, True)
        elif dr.kind == "blob":
            _draw_blob(cv, dr.data[0], dr.data[1], dr.data[2], True)
        elif dr.kind == "car":
            _draw_car(cv, dr.data[0], dr.data[1], True)
        else:
            p, world, parts, props, axes = dr.data
            _draw_person(cv, p, world, parts, props, axes, True)
    if drawables:
        sh = cv2.GaussianBlur(cv.shadow, (0, 0), 0.8)
        fac = 255 - (sh.astype(np.uint16) * int(255 * look.shadow_strength) >> 8).astype(np.uint8)
        cv.img = cv2.multiply(cv.img, cv2.merge([fac, fac, fac]), scale=1 / 255.0)
    drawables.sort(key=lambda dr: -dr.depth)
    for dr in drawables:
        if dr.kind == "tree":
            _draw_tree(cv, dr.data[0], dr.data[1], dr.depth, False)
        elif dr.kind == "blob":
            _draw_blob(cv, dr.data[0], dr.data[1], dr.data[2], False)
        elif dr.kind == "car":
            _draw_car(cv, dr.data[0], dr.data[1], False)
        else:
            p, world, parts, props, axes = dr.data
            _draw_person(cv, p, world, parts, props, axes, False)

    labels = _labels(cv, people_info, frame)
    img = _post(stream, cv.img, pose, t_s, rng)
    return img, labels


def _labels(cv: _Canvas, people_info: list, frame: int) -> tuple[PersonLabel, ...]:
    w, h = cv.pose.width, cv.pose.height
    can = np.array(cv.canopies, np.float64).reshape(-1, 4)
    out = []
    for p, world, box, depth in people_info:
        x0, y0, x1, y1 = box
        cx0, cy0, cx1, cy1 = max(x0, 0.0), max(y0, 0.0), min(x1, float(w)), min(y1, float(h))
        area = (x1 - x0) * (y1 - y0)
        inside = max(cx1 - cx0, 0.0) * max(cy1 - cy0, 0.0) / max(area, 1e-9)
        lost = inside < LOST_VISIBLE_FRACTION or (cx1 - cx0) < 1.0 or (cy1 - cy0) < 1.0
        occ = 0.0
        if len(can):
            uv, d = cv.project(world)
            front = can[can[:, 3] < depth]
            if len(front):
                dist2 = (uv[:, None, 0] - front[None, :, 0]) ** 2 + (uv[:, None, 1] - front[None, :, 1]) ** 2
                occ = float(np.mean(np.any(dist2 < front[None, :, 2] ** 2, axis=1)))
        occluded = occ >= OCCLUDED_FRACTION
        if occ >= HIDDEN_FRACTION:
            lost = True
        xyxy = (x0, y0, x1, y1) if lost else (cx0, cy0, cx1, cy1)
        actions = (p.primary,) + ((p.secondary,) if p.secondary else ())
        out.append(make_label(p.track, xyxy, frame, actions, lost=lost, occluded=occluded))
    out.sort(key=lambda lb: lb.track_id)
    return tuple(out)


def _post(stream: SceneStream, img: np.ndarray, pose: CameraPose, t_s: float, rng: np.random.Generator) -> np.ndarray:
    """Haze, lighting, vignette, blur, sensor noise and (optionally) JPEG artefacts."""
    look = stream.look
    w, h = pose.width, pose.height
    # range to the ground per row (centre column) -> haze
    fwd, right, up = camera_axes(pose)
    f = pose.focal_px
    ys = (np.arange(h) + 0.5 - h / 2.0) / f
    dz = fwd[2] - ys * up[2]
    rng_m = pose.alt_m / np.maximum(-dz, 1e-3) * np.sqrt(1 + ys**2)
    haze = 1.0 - (1.0 - look.haze_floor) * np.exp(-look.haze_per_m * rng_m)
    mult = (look.gain * (1.0 - haze)).astype(np.float32)[:, None] * stream._vignette
    add = (haze[:, None] * np.array(look.haze_bgr)[None, :]).astype(np.float32)
    out = img.astype(np.float32)
    out *= mult[:, :, None]
    out += add[:, None, :]
    noise = np.empty((h, w), np.float32)
    cv2.setRNGSeed(int(rng.integers(1 << 30)))
    cv2.randn(noise, 0.0, look.noise_sigma)
    out += noise[:, :, None]
    np.clip(out, 0, 255, out=out)
    img = out.astype(np.uint8)
    # optics: softness always, motion blur sometimes
    if rng.uniform() < look.blur_prob:
        prev = stream.camera_pose(max(t_s - look.exposure_s, 0.0))
        c = np.array([[w / 2.0, h / 2.0]])
        g = pixel_to_ground(pose, c)
        uv_prev, _ = ground_to_pixel(prev, g)
        mv = (uv_prev - c)[0] * rng.uniform(2.0, 6.0)
        length = float(np.hypot(*mv))
        if length >= 1.0:
            k = int(min(max(3, math.ceil(length) | 1), 9))
            ker = np.zeros((k, k), np.float32)
            d = mv / length
            cv2.line(ker, (int(round(k / 2 - d[0] * k / 2)), int(round(k / 2 - d[1] * k / 2))), (int(round(k / 2 + d[0] * k / 2)), int(round(k / 2 + d[1] * k / 2))), 1.0, 1)
            ker /= ker.sum()
            img = cv2.filter2D(img, -1, ker)
    if look.softness_px > 0.4:
        img = cv2.GaussianBlur(img, (0, 0), look.softness_px)
    if stream.jpeg_roundtrip:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img
