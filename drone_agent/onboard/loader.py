"""What `run`, `detect`, `evaluate` and `fleet-sim` call to make their perception (the default factory).

    load(weights=None, threads=2, int8=True, input_wh=None, tiling=None, provider="cpu", yolo=None, person_class=0)

- ``yolo`` given: an Ultralytics-format YOLO ONNX graph (yolo.py), people of class ``person_class``;
- ``weights`` None: the shipped on-board model file (weights/default.onnx.zip) on onnxruntime;
- ``weights`` an on-board model file (``drone-agent export``): that one on onnxruntime;
- ``weights`` a torch checkpoint (.pt): the torch pipeline (perception/pipeline.py), which needs the
  training install (torch); on the drone, export it first.
"""

from __future__ import annotations

from pathlib import Path

from common.errors import ConfigError, WeightsError
from drone_agent.onboard.model_file import DEFAULT_MODEL, SUFFIX, is_model_file, read_model


def load(weights: str | Path | None = None, threads: int = 2, int8: bool = True, input_wh=None, tiling=None,
         provider: str = "cpu", yolo: str | Path | None = None, person_class: int = 0):
    """The perception for these settings (see the module docstring); WeightsError / ConfigError, one line."""
    if yolo is not None:
        if weights is not None:
            raise ConfigError(f"expected either --weights or --yolo, got both ({weights}, {yolo})")
        if tiling is not None and tiling.count > 1:
            raise ConfigError("expected no --tiles with --yolo (the graph runs on the whole frame)")
        from drone_agent.onboard.yolo import YoloPerception

        return YoloPerception.load(yolo, threads=threads, input_wh=input_wh, provider=provider, person_class=person_class)
    path = DEFAULT_MODEL if weights is None else Path(weights)
    if weights is not None and not path.is_file():
        raise WeightsError(f"expected a model file ({SUFFIX}) or a torch checkpoint (.pt), got missing path {path}")
    if not path.is_file():
        raise WeightsError(f"expected the shipped model file {path}, got none (write it with `drone-agent export`)")
    if is_model_file(path):
        from drone_agent.onboard.pipeline import OnnxPerception

        return OnnxPerception(read_model(path), threads=threads, int8=int8, input_wh=input_wh, tiling=tiling, provider=provider)
    if provider != "cpu":
        raise ConfigError(f"expected an on-board model file for --provider {provider}, got the torch checkpoint {path} "
                          f"(write one with `drone-agent export --weights {path}`)")
    try:
        from drone_agent.perception.pipeline import Perception
    except ModuleNotFoundError as exc:
        raise WeightsError(f"expected an on-board model file ({SUFFIX}), got {path}, which needs {exc.name} (the training "
                           f"install); export it with `drone-agent export --weights {path}`") from None
    options = {"input_wh": input_wh} if input_wh is not None else {}
    return Perception.load(path, threads=threads, int8=int8, tiling=tiling, **options)
