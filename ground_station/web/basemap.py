"""The operator page's base map, from a file the user brings (the field has no internet).

- ``FILE.mbtiles``: an MBTiles 1.x SQLite file of raster tiles (png / jpg / webp; TMS rows,
  served as XYZ ``/tiles/{z}/{x}/{y}``).
- an image (``.png``, ``.jpg``, ``.jpeg``, ``.webp``) placed by a world file beside it
  (``.pgw``, ``.jgw``, ``.pngw``, ``.jpgw``, ``.wld``: six lines, pixel sizes and the centre of the
  top-left pixel in WGS84 degrees, longitude first, north up), or by ``bounds`` given as
  ``S,W,N,E`` degrees (``--basemap-bounds``).

``load_basemap`` checks everything before the ground station starts (ConfigError: one line).
"""

from __future__ import annotations

import math
import sqlite3
import struct
from dataclasses import dataclass
from pathlib import Path

from common.errors import ConfigError

IMAGE_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp"}
TILE_TYPES = {"png": "image/png", "jpg": "image/jpeg", "jpeg": "image/jpeg", "webp": "image/webp"}
WORLD_SUFFIXES = (".pgw", ".jgw", ".pngw", ".jpgw", ".wld")


@dataclass(frozen=True, slots=True)
class ImageBasemap:
    path: Path
    content_type: str
    bounds: tuple[float, float, float, float]  # south, west, north, east (degrees)

    def info(self) -> dict:
        s, w, n, e = self.bounds
        return {"kind": "image", "url": "/basemap/image", "bounds": [[s, w], [n, e]]}


@dataclass(frozen=True, slots=True)
class TilesBasemap:
    path: Path
    content_type: str
    min_zoom: int
    max_zoom: int
    bounds: tuple[float, float, float, float] | None  # south, west, north, east

    def info(self) -> dict:
        out = {"kind": "tiles", "url": "/tiles/{z}/{x}/{y}", "min_zoom": self.min_zoom, "max_zoom": self.max_zoom}
        if self.bounds is not None:
            s, w, n, e = self.bounds
            out["bounds"] = [[s, w], [n, e]]
        return out

    def tile(self, db: sqlite3.Connection, z: int, x: int, y: int) -> bytes | None:
        """Tile z/x/y (XYZ, y down) or None."""
        if not (0 <= z <= 30 and 0 <= x < 2 ** z and 0 <= y < 2 ** z):
            return None
        row = db.execute("SELECT tile_data FROM tiles WHERE zoom_level = ? AND tile_column = ? AND tile_row = ?",
                         (z, x, 2 ** z - 1 - y)).fetchone()
        return bytes(row[0]) if row else None


Basemap = ImageBasemap | TilesBasemap


def check_bounds(bounds: tuple[float, float, float, float], what: str) -> tuple[float, float, float, float]:
    s, w, n, e = bounds
    if not all(math.isfinite(v) for v in bounds) or not (-90 <= s < n <= 90 and -180 <= w < e <= 180):
        raise ConfigError(f"expected {what} as S,W,N,E degrees with S < N and W < E, got {','.join(f'{v:g}' for v in bounds)}")
    return (s, w, n, e)


def parse_bounds(text: str) -> tuple[float, float, float, float]:
    """``S,W,N,E`` degrees, else ConfigError."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ConfigError(f"expected --basemap-bounds as S,W,N,E degrees, got {text!r}")
    return check_bounds(values, "--basemap-bounds")  # type: ignore[arg-type]


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of a PNG, JPEG or WebP file from its header, else ConfigError."""
    try:
        data = path.read_bytes()[:1 << 20]
    except OSError as exc:
        raise ConfigError(f"expected a readable base map image, got {str(path)!r}: {exc.strerror}") from None
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) >= 24:
        return struct.unpack(">II", data[16:24])
    if data[:2] == b"\xff\xd8":
        i = 2
        while i + 9 < len(data):
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            length = struct.unpack(">H", data[i + 2:i + 4])[0]
            if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return w, h
            i += 2 + length
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        import cv2  # WebP headers come in three kinds: let the decoder read it
        import numpy as np

        img = cv2.imdecode(np.frombuffer(path.read_bytes(), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is not None:
            return img.shape[1], img.shape[0]
    raise ConfigError(f"expected a PNG, JPEG or WebP base map image, got unreadable {str(path)!r}")


def world_file_bounds(world: Path, width: int, height: int) -> tuple[float, float, float, float]:
    try:
        values = [float(line) for line in world.read_text(encoding="utf-8").split()]
    except (OSError, ValueError) as exc:
        raise ConfigError(f"expected a world file of six numbers at {str(world)!r}, got {exc}") from None
    if len(values) != 6:
        raise ConfigError(f"expected a world file of six numbers at {str(world)!r}, got {len(values)}")
    a, d, b, e, c, f = values
    if d != 0 or b != 0:
        raise ConfigError(f"expected a north-up world file (no rotation terms) at {str(world)!r}, got {d:g}, {b:g}")
    if not (a > 0 and e < 0):
        raise ConfigError(f"expected a world file with x size > 0 and y size < 0 at {str(world)!r}, got {a:g}, {e:g}")
    west, north = c - a / 2, f - e / 2
    return check_bounds((north + e * height, west, north, west + a * width), f"the bounds of world file {str(world)!r} (degrees)")


def _mbtiles(path: Path) -> TilesBasemap:
    try:
        db = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            meta = dict(db.execute("SELECT name, value FROM metadata").fetchall())
            zooms = db.execute("SELECT MIN(zoom_level), MAX(zoom_level) FROM tiles").fetchone()
        finally:
            db.close()
    except sqlite3.DatabaseError as exc:
        raise ConfigError(f"expected an MBTiles file (tables metadata and tiles) at {str(path)!r}, got {exc}") from None
    fmt = str(meta.get("format", "png")).lower()
    if fmt not in TILE_TYPES:
        raise ConfigError(f"expected MBTiles of raster tiles ({', '.join(TILE_TYPES)}), got format {fmt!r} in {str(path)!r}")
    if zooms is None or zooms[0] is None:
        raise ConfigError(f"expected MBTiles with at least one tile, got none in {str(path)!r}")
    bounds = None
    if "bounds" in meta:
        try:
            w, s, e, n = (float(v) for v in str(meta["bounds"]).split(","))
        except ValueError:
            raise ConfigError(f"expected MBTiles metadata bounds as W,S,E,N, got {meta['bounds']!r} in {str(path)!r}") from None
        bounds = check_bounds((s, w, n, e), f"the bounds of {str(path)!r}")
    return TilesBasemap(path, TILE_TYPES[fmt], int(zooms[0]), int(zooms[1]), bounds)


def load_basemap(path: str | Path, bounds: tuple[float, float, float, float] | None = None) -> Basemap:
    """The base map of ``--basemap`` (and ``--basemap-bounds``), checked; ConfigError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"expected a base map file (--basemap), got {str(path)!r} (missing)")
    suffix = path.suffix.lower()
    if suffix == ".mbtiles":
        if bounds is not None:
            raise ConfigError("expected --basemap-bounds only with an image base map, got an MBTiles file")
        return _mbtiles(path)
    if suffix not in IMAGE_TYPES:
        raise ConfigError(f"expected a base map .mbtiles or image ({', '.join(IMAGE_TYPES)}), got {str(path)!r}")
    width, height = image_size(path)
    if bounds is None:
        worlds = [w for w in (path.with_suffix(s) for s in WORLD_SUFFIXES) if w.is_file()]
        if not worlds:
            raise ConfigError(f"expected a world file beside {str(path)!r} ({', '.join(WORLD_SUFFIXES)}) or --basemap-bounds S,W,N,E")
        bounds = world_file_bounds(worlds[0], width, height)
    return ImageBasemap(path, IMAGE_TYPES[suffix], bounds)
