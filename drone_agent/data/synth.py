"""Synthetic aerial scenes: a live, endless, deterministic stream of drone frames with labels.

``SceneStream(seed)`` simulates a rural area seen by a drone camera (10-60 m altitude, 45-90
degree pitch, any heading, drift and shake) with people who stand, walk, run, sit and lie and
carry, push/pull, call, drink, read, shake hands and hug. Everything is projected with
``common.geo`` (``world_to_pixel``), so the camera pose stored with a frame and the pixels agree
exactly. The data set writer (``synth_cli``) renders frame k of a video at t = k / fps.

Determinism: the camera path ``camera_pose(t)`` is a pure function of (seed, t). The people are
simulated in fixed steps of ``SIM_DT_S`` from their own seeded generator, so their state at t
depends only on the seed and t; per-frame image noise is seeded from (seed, t in ms).

Ground: procedural (fields, tracks, crops, gravel) or, with ``ground_photo``, a real aerial photo
of terrain without people: a random square of it, turned and flipped at random, mirrored 2 x 2 into
a seamless periodic texture at a random 4-10 cm per photo pixel (the stated range of the project's
background photos). People, their shadows and the static objects are drawn onto it as onto the
procedural ground, and the labels and camera poses stay exact.

Simplifications (documented, not hidden): flat ground; the terrain texture and static objects
repeat (``PERIOD_M`` metres for the procedural texture and the objects, twice the photo square for
a photo); people do not collide with each other or objects; the occlusion flag counts tree/bush
canopies only.
"""

from __future__ import annotations

import math
from contextlib import contextmanager
from dataclasses import dataclass, field

import cv2
import numpy as np

from common.geo import CameraPose, camera_axes, ground_to_pixel, pixel_to_ground, world_to_pixel
from drone_agent.data.okutama import PersonLabel, make_label

GENERATOR_VERSION = "1.2"
SIM_DT_S = 0.05
TEX_PX = 1024
TEX_RES_M = 0.1  # metres per texture pixel at mip level 0
PERIOD_M = TEX_PX * TEX_RES_M  # the terrain and its objects repeat every 102.4 m
PHOTO_TEX_PX = 2048  # a ground photo becomes a mirrored periodic texture of this many pixels
PHOTO_RES_RANGE_M = (0.04, 0.10)  # ground metres per pixel of a background photo, drawn per stream
DETAIL_PX = 512
DETAIL_RES_M = 0.025  # fine detail texture for low flights (12.8 m period)
HAZE_BAND_PX = 16
WARP_BAND_PX = 68  # rows per warp call at most (keeps each band inside the tiled texture)
DETAIL_LEVELS = 3  # detail mip levels drawn; its contrast fades to none at this level
MIP_LEVELS = 5
ALT_RANGE_M = (10.0, 60.0)
PITCH_RANGE_DEG = (45.0, 90.0)
HFOV_RANGE_DEG = (60.0, 85.0)
MAX_PEOPLE = 12
LOST_VISIBLE_FRACTION = 0.5  # lost = 1 when less than this fraction of the box is inside the frame
OCCLUDED_FRACTION = 0.25  # occluded = 1 when at least this fraction of the joints is under a canopy
HIDDEN_FRACTION = 0.85  # ... and lost = 1 when (almost) all of it is
SHIFT = 4  # sub-pixel bits for cv2 drawing
_UNIT_U8 = 200.0  # the value of a factor 1.0 in the uint8 shading image (room to brighten by 1.27 without clipping)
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
    # track -> box of the person's pixels that can be seen, or None (only with ``visible_contrast``)
    visible: dict[int, tuple[float, float, float, float] | None] = field(default_factory=dict)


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


def _jitter(rng: np.random.Generator, bgr: np.ndarray, per_channel: float, overall: float) -> np.ndarray:
    return np.clip(bgr * rng.uniform(1 - per_channel, 1 + per_channel, 3) * _u(rng, 1 - overall, 1 + overall), 0, 255)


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
    saturation: float
    white_balance: tuple[float, float, float]  # B, G, R gains


def _sample_look(rng: np.random.Generator) -> _Look:
    overcast = rng.uniform() < 0.35
    el = math.radians(_u(rng, 20, 65))
    haze = _jitter(rng, _bgr((205.0, 205.0, 200.0)), 0.05, 0.1)
    return _Look(
        sun_az_rad=_u(rng, 0, 2 * math.pi),
        shadow_len_per_m=1.0 / math.tan(el),
        shadow_strength=_u(rng, 0.15, 0.3) if overcast else _u(rng, 0.45, 0.75),
        gain=_u(rng, 0.75, 1.15),
        haze_bgr=tuple(float(v) for v in haze),
        haze_per_m=_u(rng, 0.001, 0.008),
        haze_floor=_u(rng, 0.03, 0.25),
        softness_px=_u(rng, 0.0, 0.8),
        blur_prob=_u(rng, 0.0, 0.3),
        exposure_s=_u(rng, 0.005, 0.03),
        noise_sigma=_u(rng, 1.5, 6.0),
        vignette=_u(rng, 0.0, 0.25),
        jpeg_quality=int(rng.integers(45, 92)),
        saturation=_u(rng, 0.45, 1.0),
        white_balance=tuple(float(v) for v in rng.uniform(0.92, 1.08, 3)),
    )


# --------------------------------------------------------------------------- terrain


_GROUND_RGB = {
    "grass": (96, 110, 72),
    "dry_grass": (138, 130, 100),
    "dirt": (126, 110, 90),
    "gravel": (138, 134, 126),
    "asphalt": (86, 87, 90),
    "crop_a": (82, 104, 60),
    "crop_b": (116, 102, 82),
}


@dataclass(frozen=True)
class _Objects:
    """Static objects of one terrain period, positions in metres within [0, PERIOD_M)."""

    trees: np.ndarray  # (N, 6): east, north, canopy radius, canopy centre height, trunk radius, kind (0 tree, 1 bush)
    tree_bgr: np.ndarray  # (N, 3)
    tree_lumps: np.ndarray  # (N, LUMPS, 4): offset u, v (x radius), radius (x radius), brightness
    blobs: np.ndarray  # (N, 6): east, north, radius, height, yaw, kind (0 rock, 1 dark debris, 2 post, 3 tarp)
    blob_bgr: np.ndarray  # (N, 3)
    blob_shape: np.ndarray  # (N, 8) relative radii of the outline
    cars: np.ndarray  # (N, 6): east, north, yaw, length, width, height
    car_bgr: np.ndarray  # (N, 3)


LUMPS = 6


def _photo_texture(rng: np.random.Generator, photo: np.ndarray) -> tuple[np.ndarray, float]:
    """(periodic texture, metres per texture pixel) from a ground photo: a random square of it,
    turned by a multiple of 90 degrees and maybe flipped, mirrored 2 x 2 so its edges meet seamlessly."""
    h, w = photo.shape[:2]
    s = min(h, w)
    y0, x0 = int(rng.integers(0, h - s + 1)), int(rng.integers(0, w - s + 1))
    square = np.rot90(photo[y0:y0 + s, x0:x0 + s], int(rng.integers(4)))
    if rng.uniform() < 0.5:
        square = square[:, ::-1]
    half = PHOTO_TEX_PX // 2
    res_m = _u(rng, *PHOTO_RES_RANGE_M) * s / half
    square = cv2.resize(np.ascontiguousarray(square), (half, half), interpolation=cv2.INTER_AREA)
    top = np.hstack([square, square[:, ::-1]])
    return np.ascontiguousarray(np.vstack([top, top[::-1]])), res_m


class _Terrain:
    """Periodic ground texture (procedural or from a photo, with mip levels), a fine detail texture, static objects."""

    def __init__(self, rng: np.random.Generator, photo: np.ndarray | None = None):
        if photo is not None:
            tex, self.res_m = _photo_texture(rng, photo)
            self.mips = _mips(tex)
            cv2.setRNGSeed(int(rng.integers(1 << 30)))
            self.detail_mips = _detail_mips(rng)
            self.kind = np.zeros((TEX_PX, TEX_PX), np.uint8)  # unknown ground: objects may stand anywhere
            self.objects = self._place_objects(rng, self.kind, sparse=True)
            return
        self.res_m = TEX_RES_M
        n = TEX_PX
        m = n // 2  # the colour layout is composed at half resolution, the grain at full
        base = cv2.resize(_fbm(rng, m // 4, (2, 4, 8, 16)), (m, m), interpolation=cv2.INTER_LINEAR)
        patches = cv2.resize(_fbm(rng, m // 4, (4, 8, 16, 32, 64)), (m, m), interpolation=cv2.INTER_LINEAR)
        dry = rng.uniform()
        grass = _bgr(_GROUND_RGB["grass"]) * (1 - dry) + _bgr(_GROUND_RGB["dry_grass"]) * dry
        cols = {k: _jitter(rng, _bgr(v), 0.05, 0.15) for k, v in _GROUND_RGB.items()}
        cols["grass"] = _jitter(rng, grass, 0.05, 0.15)
        img = np.empty((m, m, 3), np.float32)
        img[:] = cols["grass"]
        kind = np.zeros((m, m), np.uint8)  # 0 grass, 1 dirt, 2 gravel, 3 road, 4 crops

        def paint(alpha: np.ndarray, layer: np.ndarray, code: int) -> None:
            a = alpha[..., None]
            img[:] += (layer - img) * a
            kind[alpha > 0.5] = code

        paint(np.clip((patches - _u(rng, 0.5, 1.6)) * 2.0, 0, 1), cols["dirt"], 1)  # worn / bare patches
        yy, xx = np.mgrid[0:m, 0:m].astype(np.float32)
        if rng.uniform() < 0.45:  # crop rows in a large region, rows 0.8-1.6 m apart
            k = int(round(PERIOD_M / _u(rng, 0.8, 1.6)))
            kx, ky = (k, int(rng.integers(-2, 3))) if rng.uniform() < 0.5 else (int(rng.integers(-2, 3)), k)
            stripes = (0.5 + 0.5 * np.sin(2 * np.pi * (kx * xx + ky * yy) / m))[..., None]
            paint(np.clip((base - _u(rng, 0.2, 1.0)) * 3.0, 0, 1), cols["crop_a"] * stripes + cols["crop_b"] * (1 - stripes), 4)
        if rng.uniform() < 0.4:  # gravel yard
            paint(np.clip((-base - _u(rng, 0.5, 1.2)) * 3.0, 0, 1) * (kind != 4), cols["gravel"], 2)
        if rng.uniform() < 0.75:  # one road or track per period, periodic centre line
            width_px = _u(rng, 2.5, 7.0) / (TEX_RES_M * 2)
            y0, amp, cyc = _u(rng, 0, m), _u(rng, 0, m / 6), int(rng.integers(1, 3))
            centre = y0 + amp * np.sin(2 * np.pi * cyc * xx / m)
            d = np.abs(((yy - centre) + m / 2) % m - m / 2)
            road = np.clip((width_px / 2 - d) / 1.5 + 0.5, 0, 1)
            if rng.uniform() < 0.5:
                road = np.ascontiguousarray(road.T)
            paint(road, cols["asphalt"] if rng.uniform() < 0.5 else cols["dirt"] * 1.06, 3)
        img *= (1 + 0.09 * base + 0.07 * patches)[..., None]
        # full resolution: grain and per-pixel noise (stronger on gravel)
        grain = _fbm(rng, n, (128, 256, 512), gain=0.8)
        fine = np.empty((n, n), np.float32)
        cv2.setRNGSeed(int(rng.integers(1 << 30)))
        cv2.randn(fine, 0.0, 1.0)
        kind = cv2.resize(kind, (n, n), interpolation=cv2.INTER_NEAREST)
        lum = 1 + 0.07 * grain + np.where(kind == 2, 0.1, 0.03).astype(np.float32) * fine
        full = cv2.resize(img, (n, n), interpolation=cv2.INTER_LINEAR) * lum[..., None]
        self.mips = _mips(np.clip(full, 0, 255).astype(np.uint8))
        self.detail_mips = _detail_mips(rng)
        self.kind = kind
        self.objects = self._place_objects(rng, kind)

    @staticmethod
    def _place_objects(rng: np.random.Generator, kind: np.ndarray, sparse: bool = False) -> _Objects:
        """Trees, bushes, blobs and cars of one period. ``sparse``: a photo ground has its own trees and
        vehicles, so fewer are added (and cars may stand anywhere, as the ground kind is unknown)."""
        def spots(count: int, allowed: tuple[int, ...]) -> np.ndarray:
            pts = rng.uniform(0, PERIOD_M, (count * 3, 2))
            px = (pts / TEX_RES_M).astype(int) % TEX_PX
            ok = np.isin(kind[TEX_PX - 1 - px[:, 1], px[:, 0]], allowed)
            return pts[ok][:count]

        trees = []  # in clusters (woods, hedges); bushes scattered
        for _ in range(int(rng.integers(0, 2 if sparse else 6))):
            c = rng.uniform(0, PERIOD_M, 2)
            spread = _u(rng, 3, 10)
            for _ in range(int(rng.integers(2, 14))):
                p = (c + rng.normal(0, spread, 2)) % PERIOD_M
                r = _u(rng, 1.5, 4.0)
                trees.append([p[0], p[1], r, _u(rng, 3.0, 8.0) + r * 0.5, _u(rng, 0.12, 0.3), 0])
        for p in spots(int(rng.integers(0, 10 if sparse else 40)), (0, 1, 2)):
            r = _u(rng, 0.4, 1.3)
            trees.append([p[0], p[1], r, r * _u(rng, 0.5, 0.9), 0.0, 1])
        trees_a = np.array(trees, np.float64).reshape(-1, 6)
        tree_bgr = np.array(
            [_jitter(rng, _bgr((52, 72, 42)) if t[5] == 0 else _bgr((70, 82, 52)), 0.15, 0.25) for t in trees_a], np.float32
        ).reshape(-1, 3)
        lumps = np.concatenate(
            [rng.uniform(-0.45, 0.45, (len(trees_a), LUMPS, 2)), rng.uniform(0.35, 0.6, (len(trees_a), LUMPS, 1)),
             rng.uniform(0.8, 1.15, (len(trees_a), LUMPS, 1))], axis=2)

        blobs, blob_bgr = [], []
        for p in spots(int(rng.integers(10, 120)), (0, 1, 2, 4)):
            k = int(rng.choice(4, p=[0.45, 0.3, 0.12, 0.13]))
            if k == 0:  # rock
                r, h, c = _u(rng, 0.15, 0.9), 0.0, _jitter(rng, _bgr((125, 120, 112)), 0.05, 0.25)
            elif k == 1:  # dark debris: bags, tyres, logs - person-sized dark blobs
                r, h, c = _u(rng, 0.2, 0.5), 0.0, _jitter(rng, _bgr((42, 40, 38)), 0.1, 0.4)
            elif k == 2:  # post / stake / sign: vertical, person-like when oblique
                r, h, c = _u(rng, 0.05, 0.15), _u(rng, 0.8, 1.9), _jitter(rng, _bgr((70, 62, 54)), 0.1, 0.4)
            else:  # tarp / sheet / litter: flat, muted colours
                r, h = _u(rng, 0.3, 1.2), 0.0
                c = rng.uniform(50, 210, 3).astype(np.float32)
                c = (0.5 * c + 0.5 * c.mean()).astype(np.float32)
            blobs.append([p[0], p[1], r, h, _u(rng, 0, 2 * math.pi), k])
            blob_bgr.append(c)
        blobs_a = np.array(blobs, np.float64).reshape(-1, 6)
        blob_shape = rng.uniform(0.6, 1.0, (len(blobs_a), 8))

        cars, car_bgr = [], []
        palette = [(200, 200, 205), (30, 30, 34), (150, 30, 30), (40, 60, 120), (120, 122, 125), (220, 220, 215)]
        for p in spots(int(rng.integers(0, 5)), (0,) if sparse else (1, 2, 3)):
            cars.append([p[0], p[1], _u(rng, 0, 2 * math.pi), _u(rng, 3.8, 5.0), _u(rng, 1.6, 1.9), _u(rng, 1.4, 1.8)])
            car_bgr.append(_bgr(palette[int(rng.integers(len(palette)))]) * _u(rng, 0.8, 1.05))
        return _Objects(
            trees_a, tree_bgr, lumps, blobs_a, np.array(blob_bgr, np.float32).reshape(-1, 3), blob_shape,
            np.array(cars, np.float64).reshape(-1, 6), np.array(car_bgr, np.float32).reshape(-1, 3),
        )


def _detail_mips(rng: np.random.Generator) -> list[tuple[np.ndarray, np.ndarray]]:
    """Fine detail (grass blades, grit) for low flights: grey, 128 = neutral, its contrast fading out
    with the mip level (no seam where it stops)."""
    detail = _fbm(rng, DETAIL_PX, (64, 128, 256), gain=0.9)
    dn = np.empty((DETAIL_PX, DETAIL_PX), np.float32)
    cv2.randn(dn, 0.0, 1.0)  # OpenCV's generator: the caller seeds it
    levels = _mips(np.clip(128 * (1 + 0.15 * detail + 0.1 * dn), 0, 255).astype(np.uint8))
    for lv, (m_, _) in enumerate(levels):
        faded = (128 + (m_.astype(np.float32) - 128) * max(0.0, 1 - lv / DETAIL_LEVELS)).astype(np.uint8)
        levels[lv] = (faded, np.tile(faded, (3, 3)))
    return levels


def _mips(tex: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Mip levels of a periodic texture, each with a 3 x 3 tiled copy (warps that stay inside it are fast)."""
    levels = [tex]
    for _ in range(MIP_LEVELS - 1):
        prev = levels[-1]
        levels.append(cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA))
    return [(m, np.tile(m, (3, 3) + (1,) * (m.ndim - 2))) for m in levels]



# --------------------------------------------------------------------------- people


_SECONDARY_BY_PRIMARY: dict[str, tuple[tuple[str | None, float], ...]] = {
    "Standing": ((None, 0.42), ("Carrying", 0.15), ("Calling", 0.15), ("Drinking", 0.13), ("Reading", 0.15)),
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
_LIMB_A = np.array([a for a, _, _, _ in _LIMBS])
_LIMB_B = np.array([b for _, b, _, _ in _LIMBS])
_LIMB_R_M = np.array([r for _, _, _, r in _LIMBS])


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
    albedo: float = 1.0  # overall brightness of the clothes under the scene's light
    tex_seed: int = 0  # the person's fixed cloth texture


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
        visible_contrast: float | None = None,
        ground_photo: np.ndarray | None = None,
    ):
        """``ground_photo``: a BGR aerial photo of terrain without people to use as the ground (None:
        procedural ground). ``visible_contrast``: also measure each person's visible extent (``SynthFrame.visible``): the box
        of its pixels that differ from what lay beneath by more than this (0-255, largest channel
        difference, before haze, grading and noise) and that nothing drawn later covers. Off by default
        (it costs time); the labels are unchanged either way."""
        self.seed = int(seed)
        self.visible_contrast = visible_contrast
        self.size = (int(size[0]), int(size[1]))
        self.origin_lat_deg = float(origin_lat_deg)
        self.origin_lon_deg = float(origin_lon_deg)
        self.jpeg_roundtrip = jpeg_roundtrip
        cam_ss, look_ss, terrain_ss, people_ss = np.random.SeedSequence([self.seed, 0x5EED]).spawn(4)
        self._path = _sample_camera_path(np.random.default_rng(cam_ss))
        self.look = _sample_look(np.random.default_rng(look_ss))
        self._terrain = _Terrain(np.random.default_rng(terrain_ss), ground_photo)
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
        self._init_optics()

    def _init_optics(self) -> None:
        """Per-stream vignette, colour grading matrix and sensor-noise bank."""
        w, h = self.size
        look = self.look
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - w / 2) / (w / 2)) ** 2 + ((yy - h / 2) / (h / 2)) ** 2
        self._vignette_u8 = np.clip(_UNIT_U8 * (1.0 - look.vignette * 0.5 * r2), 0, 255).astype(np.uint8)
        luma = np.array([[0.114, 0.587, 0.299]])
        s = look.saturation
        self._grade = np.diag(look.white_balance) @ (s * np.eye(3) + (1 - s) * np.repeat(luma, 3, axis=0))
        noise = np.empty((h + 32, w + 32, 3), np.float32)
        cv2.setRNGSeed(self.seed % (1 << 30))
        cv2.randn(noise, 0.0, look.noise_sigma)
        self._noise_bank = (np.clip(noise, 0, 255).astype(np.uint8), np.clip(-noise, 0, 255).astype(np.uint8))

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

    def _new_person(self, east: float, north: float, t_s: float, heading: float | None = None) -> _Person:
        rng = self._rng
        rgb = lambda pal: _bgr(pal[int(rng.integers(len(pal)))]) * rng.uniform(0.8, 1.1)  # noqa: E731
        # clothes seen from the air are mostly muted: each garment pulled part of the way to its own grey
        muted = lambda c: c + (c.mean() - c) * rng.uniform(0.25, 0.85)  # noqa: E731
        shirt = muted(rgb(_CLOTHES_RGB))
        colours = {
            "shirt": shirt,
            "legs": muted(rgb(_CLOTHES_RGB)),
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
            albedo=float(rng.uniform(0.8, 1.15)),
            tex_seed=int(rng.integers(1 << 31)),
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

    def _spawn(self, pose: CameraPose, t_s: float, inside: bool, room: int) -> None:
        """A person, a pair or a group (at most `room` people) inside the view or walking in from an edge."""
        rng = self._rng
        w, h = self.size
        if inside:
            uv = np.array([[rng.uniform(0.03, 0.97) * w, rng.uniform(0.05, 0.97) * h]])
        else:  # just outside a random edge, walking in
            edge = int(rng.integers(4))
            s = rng.uniform(0.05, 0.95)
            uv = np.array([[(-0.06 if edge == 0 else 1.06) * w, s * h]] if edge < 2 else [[s * w, (-0.06 if edge == 2 else 1.06) * h]])
            uv[0, 1] = min(max(uv[0, 1], 0.02 * h), 1.06 * h)
        en = pixel_to_ground(pose, uv)[0]
        r = rng.uniform()
        if r < 0.1 and room >= 2:
            self._spawn_pair(float(en[0]), float(en[1]), t_s)
            return
        centre = pixel_to_ground(pose, np.array([[w / 2, h / 2]]))[0]
        heading = None if inside else math.atan2(centre[0] - en[0], centre[1] - en[1]) + float(rng.normal(0, 0.5))
        group = min(int(rng.integers(2, 5)), room) if r < 0.2 else 1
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
        inside_u = (uv[:, 0] > -margin * w) & (uv[:, 0] < (1 + margin) * w)
        return (depth > 0) & inside_u & (uv[:, 1] > -margin * h) & (uv[:, 1] < (1 + margin) * h)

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
            while len(self._people) < target:
                self._spawn(pose, t_s, True, target - len(self._people))
        elif visible < target and rng.uniform() < 0.04 and len(self._people) < MAX_PEOPLE + 6:
            self._spawn(pose, t_s, rng.uniform() < 0.15, target - visible)

    # ---------------------------------------------------------------- frames

    def advance_to(self, t_s: float) -> SynthFrame:
        """The frame at time t_s (seconds since the stream started); t_s must not decrease."""
        t_s = float(t_s)
        if not t_s >= 0.0:
            raise ValueError(f"expected t_s >= 0, got {t_s}")
        if t_s < self._last_t:
            raise ValueError(f"expected non-decreasing t_s, got {t_s} after {self._last_t}")
        self._last_t = t_s
        target_step = int(math.floor(t_s / SIM_DT_S + 1e-6))
        while self._step <= target_step:
            self._sim_step(self._step * SIM_DT_S)
            self._step += 1
        pose = self.camera_pose(t_s)
        frame_rng = np.random.default_rng([self.seed, int(round(t_s * 1000)), 7])
        image, labels, visible = _render(self, pose, t_s, frame_rng, self._frame)
        ground = {p.track: (p.east_m, p.north_m) for p in self._people}
        frame = SynthFrame(image, pose, self.origin_lat_deg, self.origin_lon_deg, t_s, labels, ground, visible)
        self._frame += 1
        return frame


# --------------------------------------------------------------------------- rendering


def _ground_homography(pose: CameraPose) -> np.ndarray:
    """3x3 H with pixel ~ H @ (east, north, 1) for points on the ground: world_to_pixel's pinhole model, exact."""
    fwd, right, up = camera_axes(pose)
    c = np.array([pose.east_m, pose.north_m, pose.alt_m])

    def row(axis: np.ndarray) -> np.ndarray:
        return np.array([axis[0], axis[1], -axis @ c])

    f = pose.focal_px
    d = row(fwd)
    return np.stack([pose.width / 2.0 * d + f * row(right), pose.height / 2.0 * d - f * row(up), d])


def _tex_from_image(pose: CameraPose, res_m: float, tex_px: int) -> np.ndarray:
    """Image pixel -> pixel of a periodic texture of tex_px pixels at res_m (coordinates kept small)."""
    period = tex_px * res_m
    ke, kn = math.floor(pose.east_m / period), math.floor(pose.north_m / period)
    tex_from_ground = np.array([[1 / res_m, 0, -ke * tex_px], [0, -1 / res_m, (kn + 1) * tex_px], [0, 0, 1]])
    return tex_from_ground @ np.linalg.inv(_ground_homography(pose))


def _row_scale(M: np.ndarray, w: int, h: int) -> np.ndarray:
    """Texture pixels per image pixel along each image row (centre column), anisotropy-weighted."""
    pts = np.stack([np.full(h, w / 2.0), np.arange(h) + 0.5, np.ones(h)], axis=1)

    def at(p: np.ndarray) -> np.ndarray:
        q = p @ M.T
        return q[:, :2] / q[:, 2:3]

    a = at(pts)
    sx = np.hypot(*(at(pts + [1, 0, 0]) - a).T)
    sy = np.hypot(*(at(pts + [0, 1, 0]) - a).T)
    return np.sqrt(sx * sy) * (np.maximum(sx, sy) / np.maximum(np.minimum(sx, sy), 1e-9)) ** 0.25


def _warp_mips(mips: list[tuple[np.ndarray, np.ndarray]], M: np.ndarray, w: int, h: int, out: np.ndarray,
               max_level: int, wrap_fallback: bool = True) -> None:
    """Warp the mip level that suits each band of rows into out.

    Rows whose level exceeds max_level are left as they are. A band is warped from the 3 x 3 tiled
    copy when it fits into it (fast); otherwise from the plain level with BORDER_WRAP (slow, same
    pixels) when wrap_fallback, else left as it is.
    """
    level = np.clip(np.floor(np.log2(np.maximum(_row_scale(M, w, h), 1e-9)) + 0.3), 0, len(mips) - 1).astype(int)
    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    y0 = 0
    while y0 < h:
        lv = level[y0]
        y1 = y0 + 1
        while y1 < h and level[y1] == lv and y1 - y0 < WARP_BAND_PX:
            y1 += 1
        if lv <= max_level:
            s = 1.0 / (1 << lv)
            Ml = np.diag([s, s, 1.0]) @ M @ np.array([[1, 0, 0], [0, 1, y0], [0, 0, 1.0]])
            mip, tiled = mips[lv]
            period = mip.shape[0]
            q = np.array([[0, 0, 1], [w, 0, 1], [0, y1 - y0, 1], [w, y1 - y0, 1]], np.float64) @ Ml.T
            q = q[:, :2] / q[:, 2:3]
            k = np.floor(q.mean(0) / period) - 1  # put the band into the middle tile
            q -= k * period
            if q.min() >= 1 and q.max() <= 3 * period - 2:
                Ml = np.array([[1, 0, -k[0] * period], [0, 1, -k[1] * period], [0, 0, 1.0]]) @ Ml
                cv2.warpPerspective(tiled, Ml, (w, y1 - y0), dst=out[y0:y1], flags=flags, borderMode=cv2.BORDER_REPLICATE)
            elif wrap_fallback:
                cv2.warpPerspective(mip, Ml, (w, y1 - y0), dst=out[y0:y1], flags=flags, borderMode=cv2.BORDER_WRAP)
        y0 = y1


def _render_ground(terrain: _Terrain, pose: CameraPose) -> tuple[np.ndarray, np.ndarray | None]:
    """The ground image and, for low views, the detail factor (128 = 1) or None."""
    w, h = pose.width, pose.height
    out = np.empty((h, w, 3), np.uint8)
    _warp_mips(terrain.mips, _tex_from_image(pose, terrain.res_m, terrain.mips[0][0].shape[0]), w, h, out, MIP_LEVELS)
    Md = _tex_from_image(pose, DETAIL_RES_M, DETAIL_PX)
    if _row_scale(Md, w, h).min() > 2.5:  # detail finer than the pixels everywhere
        return out, None
    detail = np.full((h, w), 128, np.uint8)
    _warp_mips(terrain.detail_mips, Md, w, h, detail, DETAIL_LEVELS - 1, wrap_fallback=False)
    return out, detail


def _tile_copies(en: np.ndarray, pose: CameraPose, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World positions of periodic objects (tile positions en (N, 2)) within reach of the camera; (positions, index)."""
    if len(en) == 0:
        return np.zeros((0, 2)), np.zeros(0, int)
    ke, kn = math.floor(pose.east_m / PERIOD_M), math.floor(pose.north_m / PERIOD_M)
    r = int(math.ceil(reach_m / PERIOD_M)) + 1
    offs = np.array([(i, j) for i in range(ke - r, ke + r + 1) for j in range(kn - r, kn + r + 1)], np.float64) * PERIOD_M
    pos = (en[None, :, :] + offs[:, None, :]).reshape(-1, 2)
    idx = np.tile(np.arange(len(en)), len(offs))
    keep = np.hypot(pos[:, 0] - pose.east_m, pos[:, 1] - pose.north_m) < reach_m
    return pos[keep], idx[keep]


def _fix(uv: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(uv) * _S).astype(np.int32)


def _pt(uv: np.ndarray) -> tuple[int, int]:
    return (int(round(uv[0] * _S)), int(round(uv[1] * _S)))


def _thickness(r_px: float) -> int:
    return max(1, int(round(2 * r_px)))


def _hull(uv: np.ndarray) -> np.ndarray:
    return cv2.convexHull(_fix(uv).reshape(-1, 1, 2))


_BOX_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], np.float64)
_BOX_TOP = np.array([1, 3, 5, 7])


class _Scene:
    """One frame being drawn: the pose, the image, the shadow mask and the canopy discs (for occlusion)."""

    def __init__(self, pose: CameraPose, image: np.ndarray, look: _Look):
        self.pose = pose
        self.img = image
        self.shadow = np.zeros(image.shape[:2], np.uint8)
        self.look = look
        self.shadow_dir = np.array([-math.sin(look.sun_az_rad), -math.cos(look.sun_az_rad)]) * look.shadow_len_per_m
        self.canopies: list[tuple[float, float, float, float]] = []  # u, v, r_px, depth
        self.f = pose.focal_px

    def to_shadow(self, pts: np.ndarray) -> np.ndarray:
        """Ground points where the shadows of 3D points fall (sun direction of the scene)."""
        out = np.array(pts, np.float64).reshape(-1, 3)
        out[:, 0] += out[:, 2] * self.shadow_dir[0]
        out[:, 1] += out[:, 2] * self.shadow_dir[1]
        out[:, 2] = 0.0
        return out

    def project(self, pts: np.ndarray, with_shadow: np.ndarray | None = None):
        """world_to_pixel of pts, and of the shadows of with_shadow, in one call: (uv, depth, suv, sdepth)."""
        pts = np.asarray(pts, np.float64).reshape(-1, 3)
        n = len(pts)
        if with_shadow is not None:
            pts = np.concatenate([pts, self.to_shadow(with_shadow)])
        uv, d = world_to_pixel(self.pose, pts)
        return uv[:n], d[:n], uv[n:], d[n:]

    def px(self, r_m, depth):
        return self.f * np.asarray(r_m) / np.maximum(depth, 1e-3)


# ---- people


@dataclass(slots=True)
class _PersonGeom:
    person: _Person
    depth: float
    box: tuple[float, float, float, float]
    uv: np.ndarray  # joints (15) + torso (8) + hair (1)
    d: np.ndarray
    limb_t: list[int]
    head_r: float
    props: list  # (kind, uv, thickness, bgr, depth)
    shadow_uv: np.ndarray  # joints (15) + torso (8) + box prop corners
    shadow_limb_t: list[int]
    shadow_head_r: float
    n_shadow_boxes: int


def _torso_pts(j: np.ndarray, depth_m: float) -> np.ndarray:
    a = j[RSHO] - j[LSHO]
    b = j[NECK] - j[PELVIS]
    n = np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])  # chest normal
    n = n * (depth_m / 2 / (math.sqrt(n @ n) + 1e-9))
    base = np.stack([j[LSHO], j[RSHO], j[LHIP], j[RHIP]])
    return np.concatenate([base + n, base - n])


def _person_points(p: _Person, t_s: float) -> tuple[np.ndarray, np.ndarray, list]:
    """World points of a person: joints (15), torso (8), hair (1), props; shadow casters; prop specs."""
    joints, props = _local_joints(p, t_s)
    f = np.array([math.sin(p.heading_rad), math.cos(p.heading_rad), 0.0])
    r = np.array([math.cos(p.heading_rad), -math.sin(p.heading_rad), 0.0])
    axes = np.stack([f, r, np.array([0.0, 0.0, 1.0])])  # rows: the person's axes in world
    origin = np.array([p.east_m, p.north_m, 0.0])
    world = origin[None, :] + joints @ axes
    torso = _torso_pts(world, 0.24 * p.width)
    hair = world[HEAD] + np.array([0, 0, 0.03]) - f * 0.03
    chunks = [world, torso, hair[None, :]]
    shadow_chunks = [world, torso]
    specs = []
    for kind, pts, rad, bgr in props:
        if kind == "box":
            corners = origin + (pts[None, :] + _BOX_SIGNS * np.asarray(rad)) @ axes
            chunks.append(corners)
            shadow_chunks.append(corners)
            specs.append((kind, 8, 0.0, bgr))
        else:
            wp = origin[None, :] + np.asarray(pts).reshape(-1, 3) @ axes
            chunks.append(wp)
            specs.append((kind, len(wp), rad, bgr))
    return np.concatenate(chunks), np.concatenate(shadow_chunks), specs


def _people_geometry(sc: _Scene, people: list[_Person], t_s: float) -> list[_PersonGeom]:
    """Projected geometry and tight boxes of every person in front of the camera (one projection call)."""
    pts = [_person_points(p, t_s) for p in people]
    if not pts:
        return []
    uv_all, d_all, suv_all, sd_all = sc.project(np.concatenate([a for a, _, _ in pts]), np.concatenate([b for _, b, _ in pts]))
    out = []
    i = j = 0
    for p, (body, casters, specs) in zip(people, pts):
        uv, d = uv_all[i:i + len(body)], d_all[i:i + len(body)]
        suv, sd = suv_all[j:j + len(casters)], sd_all[j:j + len(casters)]
        i += len(body)
        j += len(casters)
        if np.any(d <= 0.05) or np.any(sd <= 0.05):
            continue
        # the tight box of what is drawn: limbs (with their drawn thickness), torso, head
        limb_t = np.maximum(1, np.round(2 * sc.px(_LIMB_R_M, (d[_LIMB_A] + d[_LIMB_B]) / 2))).astype(int)
        shadow_t = np.maximum(1, np.round(2 * sc.px(_LIMB_R_M, (sd[_LIMB_A] + sd[_LIMB_B]) / 2))).astype(int)
        half = limb_t[:, None] / 2
        head_r = max(float(sc.px(HEAD_R_M, d[HEAD])), 0.5)
        lo = np.min(np.concatenate([uv[_LIMB_A] - half, uv[_LIMB_B] - half, uv[15:23], uv[HEAD:HEAD + 1] - head_r]), axis=0)
        hi = np.max(np.concatenate([uv[_LIMB_A] + half, uv[_LIMB_B] + half, uv[15:23], uv[HEAD:HEAD + 1] + head_r]), axis=0)
        prop_items = []
        k = 24
        for kind, n, rad, bgr in specs:
            puv, pd = uv[k:k + n], d[k:k + n]
            prop_items.append((kind, puv, _thickness(float(sc.px(rad, pd.mean()))) if kind == "line" else 0, bgr, float(pd.mean())))
            k += n
        out.append(_PersonGeom(p, float(d[:23].mean()), (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])), uv, d,
                               limb_t.tolist(), head_r, prop_items, suv, shadow_t.tolist(),
                               max(float(sc.px(HEAD_R_M, sd[HEAD])), 0.5), (len(casters) - 23) // 8))
    return out


def _draw_person_shadow(sc: _Scene, g: _PersonGeom) -> None:
    m = sc.shadow
    s = g.shadow_uv
    si = _fix(s).tolist()
    for (a, b, _, _), t in zip(_LIMBS, g.shadow_limb_t):
        cv2.line(m, si[a], si[b], 255, t, cv2.LINE_AA, SHIFT)
    cv2.fillConvexPoly(m, _hull(s[15:23]), 255, cv2.LINE_AA, SHIFT)
    cv2.circle(m, si[HEAD], int(round(g.shadow_head_r * _S)), 255, -1, cv2.LINE_AA, SHIFT)
    for i in range(g.n_shadow_boxes):
        cv2.fillConvexPoly(m, _hull(s[23 + 8 * i:31 + 8 * i]), 255, cv2.LINE_AA, SHIFT)


def _draw_person(sc: _Scene, g: _PersonGeom) -> None:
    """The person's flat-coloured parts, then the light on them (see ``_light_person``)."""
    h, w = sc.img.shape[:2]
    pad = max(g.limb_t) + 2
    lo = np.floor(np.min(g.uv, axis=0)).astype(int) - pad
    hi = np.ceil(np.max(g.uv, axis=0)).astype(int) + pad
    x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
    x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
    before = sc.img[y0:y1, x0:x1].copy() if x1 > x0 and y1 > y0 else None
    _draw_person_parts(sc, g)
    if before is not None:
        _light_person(sc, g, before, x0, y0)


def _light_person(sc: _Scene, g: _PersonGeom, before: np.ndarray, x0: int, y0: int) -> None:
    """Sunlight on a drawn person: brighter on the side facing the sun, darker on the far side (by the
    scene's shadow strength), the clothes' overall albedo, and a fixed fine cloth texture, applied to the
    pixels the person changed."""
    patch = sc.img[y0:y0 + before.shape[0], x0:x0 + before.shape[1]]
    changed = cv2.absdiff(patch, before).max(axis=2) > 0
    if not changed.any():
        return
    p = g.person
    ph, pw = changed.shape
    yy, xx = np.mgrid[0:ph, 0:pw].astype(np.float32)
    cx, cy = (g.box[0] + g.box[2]) / 2 - x0, (g.box[1] + g.box[3]) / 2 - y0
    r = max((g.box[2] - g.box[0]) / 2, (g.box[3] - g.box[1]) / 2, 1.0)
    to_sun = g.uv[PELVIS] - g.shadow_uv[HEAD]  # image direction from the head's shadow back to the body
    n = float(np.hypot(*to_sun))
    fac = np.full((ph, pw), p.albedo, np.float32)
    if n > 1e-3:
        t = np.clip(((xx - cx) * to_sun[0] + (yy - cy) * to_sun[1]) / (n * r), -1.0, 1.0)
        fac *= 1.0 + 0.6 * sc.look.shadow_strength * t
    tex = np.random.default_rng(p.tex_seed).normal(0.0, 0.12, (ph, pw)).astype(np.float32)
    fac *= np.exp(cv2.GaussianBlur(tex, (0, 0), 0.7))
    lit = np.clip(patch.astype(np.float32) * fac[..., None], 0, 255).astype(np.uint8)
    patch[changed] = lit[changed]


def _draw_person_parts(sc: _Scene, g: _PersonGeom) -> None:
    img = sc.img
    p, uv, d = g.person, g.uv, g.d
    ui = _fix(uv).tolist()
    items = []  # (depth, order, kind, payload)
    for i, ((a, b, colour, _), t) in enumerate(zip(_LIMBS, g.limb_t)):
        items.append(((d[a] + d[b]) / 2, i, "line", (ui[a], ui[b], t, p.colours[colour])))
    items.append((float(d[15:23].mean()), 20, "poly", (uv[15:23], p.colours["shirt"])))
    items.append((float(d[HEAD]) - 0.05, 21, "head", None))
    for j, (kind, puv, t, bgr, pd) in enumerate(g.props):
        if kind == "line":
            items.append((pd, 30 + j, "line", (_pt(puv[0]), _pt(puv[1]), t, bgr)))
        elif kind == "quad":
            items.append((pd - 0.02, 30 + j, "poly", (puv, bgr)))
        else:
            items.append((pd, 30 + j, "box", (puv, bgr)))
    items.sort(key=lambda it: (-it[0], it[1]))
    for _, _, kind, data in items:
        if kind == "line":
            a, b, t, bgr = data
            cv2.line(img, a, b, _col(bgr), t, cv2.LINE_AA, SHIFT)
        elif kind == "poly":
            cv2.fillConvexPoly(img, _hull(data[0]), _col(data[1]), cv2.LINE_AA, SHIFT)
        elif kind == "box":
            puv, bgr = data
            cv2.fillConvexPoly(img, _hull(puv), _col(bgr), cv2.LINE_AA, SHIFT)
            cv2.fillConvexPoly(img, _hull(puv[_BOX_TOP]), _col(np.minimum(np.asarray(bgr) * 1.15 + 8, 255)), cv2.LINE_AA, SHIFT)
        else:  # head: face/skin, then hair or hat on its top-back
            cv2.circle(img, ui[HEAD], max(int(round(g.head_r * _S)), 1), _col(p.colours["skin"]), -1, cv2.LINE_AA, SHIFT)
            cv2.circle(img, ui[23], max(int(round(g.head_r * 0.85 * _S)), 1), _col(p.colours["hair"]), -1, cv2.LINE_AA, SHIFT)


# ---- static objects (batched projection per kind)


class _Trees:
    RING = 14

    def __init__(self, sc: _Scene, trees: np.ndarray, bgr: np.ndarray, lumps: np.ndarray):
        self.trees, self.bgr, self.lumps = trees, bgr, lumps
        n = len(trees)
        ang = np.linspace(0, 2 * np.pi, self.RING, endpoint=False)
        e, nn, r, hc = trees[:, 0:1], trees[:, 1:2], trees[:, 2:3], trees[:, 3:4]
        ring = np.stack([e + r * np.cos(ang), nn + r * np.sin(ang), np.repeat(hc, self.RING, axis=1)], axis=2).reshape(-1, 3)
        centres = trees[:, [0, 1, 3]]
        bases = np.concatenate([trees[:, :2], np.zeros((n, 1))], axis=1)
        uv, d, suv, sd = sc.project(np.concatenate([centres, bases]), ring)
        self.c_uv, self.c_d = uv[:n], d[:n]
        self.b_uv, self.b_d = uv[n:], d[n:]
        self.ring_uv = suv.reshape(n, self.RING, 2)
        self.ring_ok = (sd.reshape(n, self.RING) > 0).all(axis=1)
        self.r_px = sc.px(trees[:, 2], self.c_d)
        self.trunk_t = [_thickness(float(v)) for v in sc.px(trees[:, 4], self.b_d)]

    def __len__(self) -> int:
        return len(self.trees)

    def depth(self, i: int) -> float:
        return float(self.c_d[i])

    def shadow(self, sc: _Scene, i: int) -> None:
        if self.ring_ok[i]:
            cv2.fillPoly(sc.shadow, [_fix(self.ring_uv[i]).reshape(-1, 1, 2)], 255, cv2.LINE_AA, SHIFT)

    def draw(self, sc: _Scene, i: int) -> None:
        img = sc.img
        bgr = self.bgr[i]
        if self.trees[i, 5] == 0 and self.b_d[i] > 0:
            cv2.line(img, _pt(self.b_uv[i]), _pt(self.c_uv[i]), (40, 55, 70), self.trunk_t[i], cv2.LINE_AA, SHIFT)
        c, rp = self.c_uv[i], float(self.r_px[i])
        cv2.circle(img, _pt(c), int(round(rp * _S)), _col(bgr * 0.72), -1, cv2.LINE_AA, SHIFT)
        sun = np.array([math.sin(sc.look.sun_az_rad), -math.cos(sc.look.sun_az_rad)])  # roughly, in the image
        for k, (ou, ov, rr, lit) in enumerate(self.lumps[i]):
            off = np.array([ou, ov]) * rp + sun * rp * 0.12 * (k % 3)
            cv2.circle(img, _pt(c + off), int(round(rp * rr * _S)), _col(np.minimum(bgr * lit, 255)), -1, cv2.LINE_AA, SHIFT)
        sc.canopies.append((float(c[0]), float(c[1]), rp, float(self.c_d[i])))


class _Blobs:
    RING = 8

    def __init__(self, sc: _Scene, blobs: np.ndarray, bgr: np.ndarray, shape: np.ndarray):
        self.blobs, self.bgr = blobs, bgr
        n = len(blobs)
        e, nn, r, h, yaw, kind = (blobs[:, i:i + 1] for i in range(6))
        ang = yaw + np.linspace(0, 2 * np.pi, self.RING, endpoint=False)[None, :]
        rr = r * shape
        z = np.where(kind < 2, r * 0.5, 0.02)
        stretch = np.where(kind == 3, 1.4, 1.0)
        ring = np.stack([e + rr * np.cos(ang) * stretch, nn + rr * np.sin(ang), np.repeat(z, self.RING, axis=1)], axis=2).reshape(-1, 3)
        post = np.concatenate([np.concatenate([blobs[:, :2], np.zeros((n, 1))], 1), blobs[:, [0, 1, 3]]])
        uv, d, suv, sd = sc.project(np.concatenate([ring, post]), np.concatenate([ring, post]))
        m = n * self.RING
        self.ring_uv, self.ring_ok = uv[:m].reshape(n, self.RING, 2), (d[:m].reshape(n, self.RING) > 0).all(1)
        self.sring_uv, self.sring_ok = suv[:m].reshape(n, self.RING, 2), (sd[:m].reshape(n, self.RING) > 0).all(1)
        self.post_uv, self.post_d = uv[m:].reshape(2, n, 2), d[m:].reshape(2, n)
        self.spost_uv = suv[m:].reshape(2, n, 2)
        self.post_t = [_thickness(float(v)) for v in sc.px(blobs[:, 2], self.post_d[0])]
        self.depths = d[:m].reshape(n, self.RING).mean(1)

    def __len__(self) -> int:
        return len(self.blobs)

    def depth(self, i: int) -> float:
        return float(self.depths[i])

    def shadow(self, sc: _Scene, i: int) -> None:
        kind = self.blobs[i, 5]
        if kind == 2:
            cv2.line(sc.shadow, _pt(self.spost_uv[0, i]), _pt(self.spost_uv[1, i]), 255, self.post_t[i], cv2.LINE_AA, SHIFT)
        elif kind < 2 and self.sring_ok[i]:
            cv2.fillPoly(sc.shadow, [_fix(self.sring_uv[i]).reshape(-1, 1, 2)], 255, cv2.LINE_AA, SHIFT)

    def draw(self, sc: _Scene, i: int) -> None:
        kind, bgr = self.blobs[i, 5], self.bgr[i]
        if kind == 2:
            if (self.post_d[:, i] > 0).all():
                cv2.line(sc.img, _pt(self.post_uv[0, i]), _pt(self.post_uv[1, i]), _col(bgr), self.post_t[i], cv2.LINE_AA, SHIFT)
            return
        if not self.ring_ok[i]:
            return
        ring = self.ring_uv[i]
        cv2.fillPoly(sc.img, [_fix(ring).reshape(-1, 1, 2)], _col(bgr), cv2.LINE_AA, SHIFT)
        if kind == 0:  # lit top of a rock
            c = ring.mean(0)
            cv2.fillPoly(sc.img, [_fix(c + (ring - c) * 0.55).reshape(-1, 1, 2)], _col(np.minimum(bgr * 1.15, 255)), cv2.LINE_AA, SHIFT)


class _Cars:
    def __init__(self, sc: _Scene, cars: np.ndarray, bgr: np.ndarray):
        self.bgr = bgr
        self.parts = []  # per car: [(uv8, suv8, shade)] body and cabin
        self.depths = []
        for e, n, yaw, length, width, height in cars:
            f = np.array([math.sin(yaw), math.cos(yaw), 0.0])
            r = np.array([math.cos(yaw), -math.sin(yaw), 0.0])
            axes = np.stack([f, r, [0.0, 0.0, 1.0]])
            body_h = height * 0.55
            body = np.array([e, n, body_h / 2 + 0.15]) + (_BOX_SIGNS * [length / 2, width / 2, body_h / 2]) @ axes
            cab_c = np.array([e, n, 0.15 + body_h + (height - body_h) / 2]) - f * length * 0.05
            cab = cab_c + (_BOX_SIGNS * [length * 0.28, width * 0.45, (height - body_h) / 2]) @ axes
            pts = np.concatenate([body, cab])
            uv, d, suv, sd = sc.project(pts, pts)
            ok = bool((d > 0).all() and (sd > 0).all())
            self.parts.append((uv, suv) if ok else None)
            self.depths.append(float(d.mean()))

    def __len__(self) -> int:
        return len(self.depths)

    def depth(self, i: int) -> float:
        return self.depths[i]

    def shadow(self, sc: _Scene, i: int) -> None:
        if self.parts[i] is not None:
            cv2.fillConvexPoly(sc.shadow, _hull(self.parts[i][1]), 255, cv2.LINE_AA, SHIFT)

    def draw(self, sc: _Scene, i: int) -> None:
        if self.parts[i] is None:
            return
        uv = self.parts[i][0]
        bgr = self.bgr[i]
        for box, shade in ((uv[:8], 1.0), (uv[8:], 0.45)):
            c = bgr * shade
            cv2.fillConvexPoly(sc.img, _hull(box), _col(c), cv2.LINE_AA, SHIFT)
            cv2.fillConvexPoly(sc.img, _hull(box[_BOX_TOP]), _col(np.minimum(c * 1.15 + 8, 255)), cv2.LINE_AA, SHIFT)


def _cull(sc: _Scene, en: np.ndarray, z: np.ndarray, radius_m: np.ndarray, reach_m: float) -> tuple[np.ndarray, np.ndarray]:
    """World positions and indices of the periodic objects whose projection (with shadow) may touch the frame."""
    pose = sc.pose
    pos, idx = _tile_copies(en, pose, reach_m)
    if len(idx) == 0:
        return pos, idx
    uv, d = world_to_pixel(pose, np.concatenate([pos, z[idx, None]], axis=1))
    rp = sc.px(radius_m[idx] + np.abs(z[idx]) * sc.look.shadow_len_per_m + 1.0, d)
    w, h = pose.width, pose.height
    ok = (d > 0.5) & (uv[:, 0] > -rp) & (uv[:, 0] < w + rp) & (uv[:, 1] > -rp) & (uv[:, 1] < h + rp)
    return pos[ok], idx[ok]


def _render(stream: SceneStream, pose: CameraPose, t_s: float, rng: np.random.Generator, frame: int):
    """(image, labels, visible extents by track: empty unless ``stream.visible_contrast``)."""
    look = stream.look
    terrain = stream._terrain
    ground, detail = _render_ground(terrain, pose)
    sc = _Scene(pose, ground, look)
    top_dep = max(pose.pitch_deg - math.degrees(math.atan(math.hypot(pose.width, pose.height) / 2 / pose.focal_px)), 5.0)
    reach = min(pose.alt_m / math.tan(math.radians(top_dep)) + 30.0, 600.0)
    obj = terrain.objects
    groups = []
    pos, idx = _cull(sc, obj.trees[:, :2], obj.trees[:, 3], obj.trees[:, 2], reach)
    if len(idx):
        t = obj.trees[idx].copy()
        t[:, :2] = pos
        # the drone keeps clear of trees: none whose canopy comes within 3 m of the camera
        clear = np.hypot(np.hypot(t[:, 0] - pose.east_m, t[:, 1] - pose.north_m), t[:, 3] - pose.alt_m) > t[:, 2] + 3.0
        if clear.any():
            groups.append(_Trees(sc, t[clear], obj.tree_bgr[idx][clear], obj.tree_lumps[idx][clear]))
    pos, idx = _cull(sc, obj.blobs[:, :2], obj.blobs[:, 3], obj.blobs[:, 2], reach)
    if len(idx):
        b = obj.blobs[idx].copy()
        b[:, :2] = pos
        groups.append(_Blobs(sc, b, obj.blob_bgr[idx], obj.blob_shape[idx]))
    pos, idx = _cull(sc, obj.cars[:, :2], obj.cars[:, 5], obj.cars[:, 3], reach)
    if len(idx):
        c = obj.cars[idx].copy()
        c[:, :2] = pos
        groups.append(_Cars(sc, c, obj.car_bgr[idx]))
    people = _people_geometry(sc, stream._people, t_s)

    # shadows first (all on the ground), then everything from far to near
    for grp in groups:
        for i in range(len(grp)):
            grp.shadow(sc, i)
    for g in people:
        _draw_person_shadow(sc, g)
    _shade(sc, stream, detail)
    order = [(grp.depth(i), k, i) for k, grp in enumerate(groups) for i in range(len(grp))]
    order += [(g.depth, -1, i) for i, g in enumerate(people)]
    order.sort(key=lambda o: (-o[0], o[1], o[2]))
    seen = _VisibleExtent(sc.img, stream.visible_contrast) if stream.visible_contrast is not None else None
    for _, k, i in order:
        if k < 0:
            if seen is None:
                _draw_person(sc, people[i])
            else:
                with seen.drawing(people[i]):
                    _draw_person(sc, people[i])
        else:
            groups[k].draw(sc, i)
    labels = _labels(sc, people, frame)
    visible = seen.boxes() if seen is not None else {}
    return _post(stream, sc.img, pose, t_s, rng), labels, visible


class _VisibleExtent:
    """Which pixels of each person can be seen: inside its box, changed by more than ``contrast`` when it
    was drawn, and unchanged by everything drawn after it (people and objects nearer the camera)."""

    def __init__(self, img: np.ndarray, contrast: float):
        self.img, self.contrast = img, float(contrast)
        self.drawn: list[tuple[int, int, int, np.ndarray, np.ndarray]] = []  # track, x0, y0, pixels after, changed

    @contextmanager
    def drawing(self, g: _PersonGeom):
        h, w = self.img.shape[:2]
        x0, y0 = max(int(math.floor(g.box[0])), 0), max(int(math.floor(g.box[1])), 0)
        x1, y1 = min(int(math.ceil(g.box[2])), w), min(int(math.ceil(g.box[3])), h)
        if x1 <= x0 or y1 <= y0:
            self.drawn.append((g.person.track, 0, 0, np.zeros((0, 0, 3), np.uint8), np.zeros((0, 0), bool)))
            yield
            return
        before = self.img[y0:y1, x0:x1].copy()
        yield
        after = self.img[y0:y1, x0:x1].copy()
        self.drawn.append((g.person.track, x0, y0, after, cv2.absdiff(after, before).max(axis=2) > self.contrast))

    def boxes(self) -> dict[int, tuple[float, float, float, float] | None]:
        out = {}
        for track, x0, y0, after, changed in self.drawn:
            h, w = changed.shape
            mine = changed & np.all(self.img[y0:y0 + h, x0:x0 + w] == after, axis=2)
            ys, xs = np.nonzero(mine)
            out[track] = None
            if len(xs):
                out[track] = (float(x0 + xs.min()), float(y0 + ys.min()), float(x0 + xs.max() + 1), float(y0 + ys.max() + 1))
        return out


def _shade(sc: _Scene, stream: SceneStream, detail: np.ndarray | None) -> None:
    """Multiply the ground by (shadows x vignette x fine detail) in one pass."""
    sh = cv2.GaussianBlur(sc.shadow, (0, 0), 0.7)
    fac = cv2.subtract(stream._vignette_u8, cv2.multiply(sh, stream._vignette_u8, scale=sc.look.shadow_strength / 255.0))
    if detail is not None:
        fac = cv2.multiply(fac, detail, scale=1 / 128.0)
    sc.img = cv2.multiply(sc.img, cv2.merge([fac, fac, fac]), scale=1 / _UNIT_U8)


def _labels(sc: _Scene, people: list[_PersonGeom], frame: int) -> tuple[PersonLabel, ...]:
    w, h = sc.pose.width, sc.pose.height
    can = np.array(sc.canopies, np.float64).reshape(-1, 4)
    out = []
    for g in people:
        p = g.person
        x0, y0, x1, y1 = g.box
        cx0, cy0, cx1, cy1 = max(x0, 0.0), max(y0, 0.0), min(x1, float(w)), min(y1, float(h))
        inside = max(cx1 - cx0, 0.0) * max(cy1 - cy0, 0.0) / max((x1 - x0) * (y1 - y0), 1e-9)
        lost = inside < LOST_VISIBLE_FRACTION or (cx1 - cx0) < 1.0 or (cy1 - cy0) < 1.0
        occ = 0.0
        front = can[can[:, 3] < g.depth] if len(can) else can
        if len(front):
            uv = g.uv[:15]
            dist2 = (uv[:, None, 0] - front[None, :, 0]) ** 2 + (uv[:, None, 1] - front[None, :, 1]) ** 2
            occ = float(np.mean(np.any(dist2 < front[None, :, 2] ** 2, axis=1)))
        if occ >= HIDDEN_FRACTION:
            lost = True
        xyxy = (x0, y0, x1, y1) if lost else (cx0, cy0, cx1, cy1)
        actions = (p.primary,) + ((p.secondary,) if p.secondary else ())
        out.append(make_label(p.track, xyxy, frame, actions, lost=lost, occluded=occ >= OCCLUDED_FRACTION))
    out.sort(key=lambda lb: lb.track_id)
    return tuple(out)


def _post(stream: SceneStream, img: np.ndarray, pose: CameraPose, t_s: float, rng: np.random.Generator) -> np.ndarray:
    """Haze and colour grading by bands of rows, motion blur, softness, sensor noise, optional JPEG round trip."""
    look = stream.look
    w, h = pose.width, pose.height
    fwd, _, up = camera_axes(pose)
    ys = (np.arange(0, h, HAZE_BAND_PX) + HAZE_BAND_PX / 2 - h / 2.0) / pose.focal_px
    range_m = pose.alt_m / np.maximum(-(fwd[2] - ys * up[2]), 1e-3) * np.sqrt(1 + ys**2)
    haze = 1.0 - (1.0 - look.haze_floor) * np.exp(-look.haze_per_m * range_m)
    out = np.empty_like(img)
    for b, y0 in enumerate(range(0, h, HAZE_BAND_PX)):
        m = np.concatenate([stream._grade * (look.gain * (1.0 - haze[b])), (haze[b] * np.asarray(look.haze_bgr))[:, None]], axis=1)
        cv2.transform(img[y0:y0 + HAZE_BAND_PX], m.astype(np.float32), dst=out[y0:y0 + HAZE_BAND_PX])
    img = out
    if rng.uniform() < look.blur_prob:  # motion blur along the image motion of the centre during the exposure
        c = np.array([[w / 2.0, h / 2.0]])
        uv_prev, _ = ground_to_pixel(stream.camera_pose(t_s - look.exposure_s), pixel_to_ground(pose, c))
        mv = (uv_prev - c)[0] * rng.uniform(2.0, 6.0)
        length = float(np.hypot(*mv))
        if length >= 1.0:
            k = int(min(max(3, math.ceil(length) | 1), 9))
            ker = np.zeros((k, k), np.float32)
            d = mv / length * (k - 1) / 2
            a, b = (int(round(k // 2 - d[0])), int(round(k // 2 - d[1]))), (int(round(k // 2 + d[0])), int(round(k // 2 + d[1])))
            cv2.line(ker, a, b, 1.0, 1)
            img = cv2.filter2D(img, -1, ker / ker.sum())
    if look.softness_px > 0.4:
        img = cv2.GaussianBlur(img, (0, 0), look.softness_px)
    # sensor noise: a random window of the stream's noise bank (positive and negative parts)
    bank_pos, bank_neg = stream._noise_bank
    oy = int(rng.integers(0, bank_pos.shape[0] - h + 1))
    ox = int(rng.integers(0, bank_pos.shape[1] - w + 1))
    img = cv2.subtract(cv2.add(img, bank_pos[oy:oy + h, ox:ox + w]), bank_neg[oy:oy + h, ox:ox + w])
    if stream.jpeg_roundtrip:
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, look.jpeg_quality])
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    return img
