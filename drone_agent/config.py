"""Configuration of the on-board agent (``drone-agent run``): one frozen dataclass, validated."""

from __future__ import annotations

import math
import re
from dataclasses import MISSING, dataclass, fields

from common.errors import ConfigError, KeyExprError
from common.geo import CameraMount, CameraPose
from common.keys import validate_uav_id
from common.zenoh_config import ZenohSettings, settings_json5
from drone_agent.outbox import OutboxConfig
from drone_agent.perception.tiling import Tiling, check_input_wh

_FACTORY_RE = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")


@dataclass(frozen=True, slots=True)
class AgentConfig:
    uav_id: str
    source: str  # camera index, stream URL, video file, image folder or synthetic:SEED
    zenoh: ZenohSettings  # the session: mode, connect endpoints of the router, TLS, lease
    weights: str | None = None  # None: the shipped default weights
    threads: int = 2  # perception threads
    float_network: bool = False  # run the float network of weights that also hold an int8 one
    max_rate_hz: float = 10.0  # reports per second at most (the bandwidth budget)
    min_conf: float = 0.3  # people below this confidence stay off the report (same default as detect)
    input_wh: tuple[int, int] | None = None  # network input size in place of the weights' own (multiples of 32)
    tiles: tuple[int, int] | None = None  # (cols, rows): frames cut into overlapping tiles (perception/tiling.py)
    tile_overlap: float = 0.2  # with tiles: fraction of a tile shared with its neighbour, at least
    provider: str | None = None  # onnxruntime execution provider (cpu, cuda, tensorrt); None: cpu
    yolo: str | None = None  # an Ultralytics-format YOLO ONNX graph in place of the project's model
    person_class: int | None = None  # with yolo: the class index of a person (None: 0)
    # Fallback pose (and camera mount): used when no MAVLink pose with a GPS fix exists and the
    # source carries no pose of its own. Position all-or-none.
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_agl_m: float | None = None
    heading_deg: float = 0.0  # optical axis azimuth, clockwise from north
    pitch_deg: float = 90.0  # camera depression below the horizon (90 = nadir)
    hfov_deg: float = 70.0
    fixed_mount: bool = False  # camera fixed to the airframe (vehicle roll/pitch turn it); else a gimbal
    mavlink: str | None = None  # pymavlink connection string, e.g. /dev/ttyACM0 or udpin:127.0.0.1:14550
    baud: int = 57600
    mavlink_tolerance_s: float = 0.5  # nearest MAVLink sample this close to a frame's capture, if no interpolation
    status_period_s: float = 1.0
    duration_s: float | None = None  # None: run until stopped
    loop: bool = False  # video files and folders start over at their end
    source_fps: float | None = None  # pace files / folders / synthetic at this rate (None: their own)
    scene_epoch_s: float | None = None  # synthetic: wall time of the scene's t = 0 (None: start)
    perception_factory: str | None = None  # test hook "module:name", called like Perception.load
    outbox: OutboxConfig = OutboxConfig()  # store-and-forward of reports the router did not take

    def __post_init__(self) -> None:
        try:
            validate_uav_id(self.uav_id)
        except KeyExprError as exc:
            raise ConfigError(f"uav id: {exc}") from None
        if not isinstance(self.source, str) or not self.source:
            raise ConfigError(f"expected a source, got {self.source!r}")
        if not isinstance(self.zenoh, ZenohSettings) or self.zenoh.mode == "router":
            raise ConfigError(f"expected client or peer ZenohSettings, got {self.zenoh!r}")
        settings_json5(self.zenoh)  # ConfigError: no connect endpoint for a client, bad endpoint, missing file
        _positive("threads", self.threads, integer=True)
        _positive("max_rate_hz", self.max_rate_hz)
        _positive("status_period_s", self.status_period_s)
        if not 0.0 <= self.min_conf <= 1.0:
            raise ConfigError(f"expected min_conf in [0, 1], got {self.min_conf!r}")
        if self.input_wh is not None:
            check_input_wh(self.input_wh)
        if self.tiles is not None:
            if not isinstance(self.tiles, tuple) or len(self.tiles) != 2:
                raise ConfigError(f"expected tiles as (cols, rows), got {self.tiles!r}")
            Tiling(*self.tiles, overlap=self.tile_overlap)
        _positive("baud", self.baud, integer=True)
        if not 0.0 <= _finite("mavlink_tolerance_s", self.mavlink_tolerance_s) <= 60.0:
            raise ConfigError(f"expected mavlink_tolerance_s in [0, 60], got {self.mavlink_tolerance_s!r}")
        for name in ("duration_s", "source_fps"):
            if getattr(self, name) is not None:
                _positive(name, getattr(self, name))
        position = (self.lat_deg, self.lon_deg, self.alt_agl_m)
        if any(v is None for v in position) and any(v is not None for v in position):
            raise ConfigError(f"expected lat, lon and alt-agl all given or all omitted, got {position}")
        if self.lat_deg is not None:
            _in_range("lat_deg", self.lat_deg, -90.0, 90.0)
            _in_range("lon_deg", self.lon_deg, -180.0, 180.0)
            _positive("alt_agl_m", self.alt_agl_m)
        _in_range("heading_deg", self.heading_deg, -360.0, 360.0)
        if not 0.0 < _finite("pitch_deg", self.pitch_deg) <= 90.0:
            raise ConfigError(f"expected pitch_deg in (0, 90] (below the horizon), got {self.pitch_deg}")
        if not 0.0 < _finite("hfov_deg", self.hfov_deg) < 180.0:
            raise ConfigError(f"expected hfov_deg in (0, 180), got {self.hfov_deg}")
        if self.perception_factory is not None and not _FACTORY_RE.fullmatch(self.perception_factory):
            raise ConfigError(f"expected a perception factory as module:name, got {self.perception_factory!r}")

    def camera_mount(self) -> CameraMount:
        """The mount for MAVLink poses: pitch_deg below the nose, hfov_deg."""
        return CameraMount(pitch_deg=self.pitch_deg, hfov_deg=self.hfov_deg, stabilised=not self.fixed_mount)

    @property
    def connect(self) -> tuple[str, ...]:
        return self.zenoh.connect

    @property
    def has_static_position(self) -> bool:
        return self.lat_deg is not None

    def static_camera_pose(self, frame_wh: tuple[int, int]) -> CameraPose | None:
        """The fallback camera pose (at the local origin = the given lat/lon), None if no position."""
        if not self.has_static_position:
            return None
        return CameraPose(0.0, 0.0, float(self.alt_agl_m), self.heading_deg % 360.0, self.pitch_deg, self.hfov_deg,
                          int(frame_wh[0]), int(frame_wh[1]))


def field_defaults() -> dict[str, object]:
    """{field name: default} of every AgentConfig field that has one; the command line's defaults."""
    return {f.name: f.default for f in fields(AgentConfig) if f.default is not MISSING}


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"expected {name} as a finite number, got {value!r}")
    return float(value)


def _positive(name: str, value: object, integer: bool = False) -> None:
    if integer and (isinstance(value, bool) or not isinstance(value, int)):
        raise ConfigError(f"expected {name} as an int, got {value!r}")
    if _finite(name, value) <= 0:
        raise ConfigError(f"expected {name} > 0, got {value!r}")


def _in_range(name: str, value: object, lo: float, hi: float) -> None:
    if not lo <= _finite(name, value) <= hi:
        raise ConfigError(f"expected {name} in [{lo}, {hi}], got {value!r}")
