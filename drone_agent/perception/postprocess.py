"""Every setting between the networks' outputs and the reported people, in one config.

``PostConfig`` has three parts, applied in this order:

- ``box``: the box generator on S and R (``boxes.BoxConfig``; POINet only, the dense baseline
  decodes its own maps);
- ``refiner``: what happens around a box refiner (``RefinerPost``: split proposals before it, how
  its predicted IoU ranks the boxes and the NMS after it); unused without a refiner;
- ``runtime``: the tracker and the confidence NMS of a joint model (``RuntimeConfig``); unused by a
  detector alone.

A checkpoint stores it once, as ``config["post"]`` (``to_dict``). ``from_checkpoint_config`` also reads
files written before that layout, where the parts lived in ``config["box"]``, the ``refiner_*``
keys of the network's config and ``config["runtime"]``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

from common.errors import ConfigError, WeightsError
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.settings import retired_settings
from drone_agent.perception.tracking import TrackerConfig


@dataclass(frozen=True, slots=True)
class RefinerPost:
    split: float = 0.0         # boxes this elongated (long / short side) are also proposed as two halves (0 = off)
    score_weight: float = 1.0  # a in score = box score^(1 - a) x predicted IoU^a (scoring refiner)
    nms_iou: float = 0.5       # NMS after a scoring refiner (1 = none)
    set_nms: bool = False      # the boxes a refiner predicts from one box do not suppress each other

    def __post_init__(self) -> None:
        if not (self.split == 0.0 or self.split >= 1.0):
            raise ConfigError(f"expected refiner split 0 (off) or >= 1, got {self.split}")
        if not 0.0 <= self.score_weight <= 1.0:
            raise ConfigError(f"expected refiner score_weight in [0, 1], got {self.score_weight}")
        if not 0.0 <= self.nms_iou <= 1.0:
            raise ConfigError(f"expected refiner nms_iou in [0, 1], got {self.nms_iou}")


@dataclass(frozen=True, slots=True)
class RuntimeConfig:
    tracker: TrackerConfig = TrackerConfig()
    nms_iou: float = 0.5        # confidence NMS after the heads
    min_conf: float = 0.01      # boxes below this confidence are dropped
    max_boxes: int = 64         # candidate boxes fed to the tracker per frame (by detector score)
    det_weight: float = 0.0     # reported conf = head conf ** (1 - w) * detector score ** w

    def __post_init__(self) -> None:
        if not 0.0 <= self.det_weight <= 1.0:
            raise ConfigError(f"expected det_weight in [0, 1], got {self.det_weight}")
        if not 0.0 <= self.nms_iou <= 1.0 or not 0.0 <= self.min_conf <= 1.0 or self.max_boxes < 1:
            raise ConfigError(f"expected nms_iou and min_conf in [0, 1] and max_boxes >= 1, "
                              f"got {self.nms_iou}, {self.min_conf}, {self.max_boxes}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict | None) -> RuntimeConfig:
        d = dict(d or {})
        tracker = retired_settings(d.pop("tracker", {}), TRACKER_RETIRED, {f.name for f in fields(TrackerConfig)},
                                   "tracker", strict=True)
        try:
            return cls(tracker=TrackerConfig(**tracker), **d)
        except TypeError as exc:
            raise WeightsError(f"expected runtime settings among {[f.name for f in fields(cls)]}, got {sorted(d)}") from exc


TRACKER_RETIRED = {"birth_score": 0.0}  # the two-stage association (a removed mode) is off at 0
# the network config's keys of the refiner's post-processing, before PostConfig, and what each meant when absent
LEGACY_REFINER_KEYS = {"refiner_split": ("split", 0.0), "refiner_score_weight": ("score_weight", 1.0),
                       "refiner_nms_iou": ("nms_iou", 1.0), "refiner_set_nms": ("set_nms", False)}


@dataclass(frozen=True, slots=True)
class PostConfig:
    box: BoxConfig = field(default_factory=BoxConfig)
    refiner: RefinerPost = field(default_factory=RefinerPost)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)

    def to_dict(self) -> dict:
        return {"box": self.box.to_dict(), "refiner": asdict(self.refiner), "runtime": self.runtime.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> PostConfig:
        unknown = set(d) - {"box", "refiner", "runtime"}
        if unknown:
            raise WeightsError(f"expected post-processing parts box, refiner, runtime, got unknown {sorted(unknown)}")
        try:
            refiner = RefinerPost(**d.get("refiner", {}))
        except TypeError as exc:
            raise WeightsError(f"expected refiner settings among {[f.name for f in fields(RefinerPost)]}, "
                               f"got {sorted(d.get('refiner', {}))}") from exc
        return cls(BoxConfig.from_dict(d.get("box")), refiner, RuntimeConfig.from_dict(d.get("runtime")))

    @classmethod
    def from_checkpoint_config(cls, config: dict) -> PostConfig:
        """The post-processing of a checkpoint's ``config``, in either layout; WeightsError if invalid."""
        try:
            if "post" in config:
                return cls.from_dict(config["post"])
            refiner = {new: config.get(old, absent) for old, (new, absent) in LEGACY_REFINER_KEYS.items()}
            return cls(BoxConfig.from_dict(config.get("box")), RefinerPost(**refiner),
                       RuntimeConfig.from_dict(config.get("runtime")))
        except ConfigError as exc:
            raise WeightsError(f"expected valid post-processing settings in the checkpoint, got: {exc}") from exc


def network_config(config: dict) -> dict:
    """A checkpoint's ``config`` without its post-processing (in either layout): what builds the networks."""
    post_keys = {"post", "box", "runtime", *LEGACY_REFINER_KEYS}
    return {k: v for k, v in config.items() if k not in post_keys}


def with_post(config: dict, post: PostConfig) -> dict:
    """A checkpoint ``config`` holding ``post`` as its one post-processing entry (either layout in)."""
    return {**network_config(config), "post": post.to_dict()}
