"""The on-board model file: one zip archive holding the ONNX graphs of a checkpoint and every setting
between them, versioned.

    model.json            {"format": "drone-fleet-onnx/1", "model_id", "kind": "joint" | "poinet",
                           "stride", "input_wh", "post" (postprocess.PostConfig), "activity"
                           (ActivityConfig, joint only), "refiner": {"hypotheses", "score"} or null,
                           "graphs": {role: member name}, "source": {...}, "export": {...}}
    detector.onnx         "image" (1, 3, H, W) RGB [0, 1], H, W multiples of 32 (any) ->
                          "features" F_t, "seg_prob" (sigmoid of S), "reg" R (left out, with the
                          regression head, where post.box's decoder reads S only: "moments")
    detector.int8.onnx    the same network, onnxruntime static int8 (QDQ), optional; its "image" is
                          uint8 RGB 0-255 where the network's normalisation allows (the graph's input
                          type says which: training/onboard_export.uint8_input)
    refiner.onnx          "features", "seg_prob", "image", "boxes" (N, 4 input px) -> "refined" (N * K, 4), "iou"
    activity.onnx         one ActivityNet step for N tracks: "features" (T, C, h, w), "boxes" (N, 4 tile px),
                          "tile" (N,) int64, "prev" (N, 4), "h", "c" (N, hidden), "step" (N,) int64 ->
                          "h_out", "c_out", "primary_p", "secondary_p", "conf" (the recurrent state
                          goes in and out: the runtime keeps it per track)

Reading it needs only the standard library; the graphs are handed to onnxruntime as bytes.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

from common.errors import WeightsError

FORMAT = "drone-fleet-onnx/1"
SUFFIX = ".onnx.zip"
SETTINGS = "model.json"
DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "weights" / ("default" + SUFFIX)
KINDS = ("joint", "poinet")
ROLES = ("detector", "detector_int8", "refiner", "activity")


@dataclass(frozen=True)
class ModelFile:
    path: Path
    settings: dict
    graphs: dict[str, bytes]  # role -> ONNX bytes

    @property
    def model_id(self) -> str:
        return str(self.settings["model_id"])


def is_model_file(path: str | Path) -> bool:
    """Whether ``path`` is a zip archive holding a model.json (the format is checked by ``read_model``)."""
    p = Path(path)
    if not p.is_file() or not zipfile.is_zipfile(p):
        return False
    with zipfile.ZipFile(p) as z:
        return SETTINGS in z.namelist()


def read_model(path: str | Path) -> ModelFile:
    """The model file at ``path``, checked; WeightsError with one line otherwise."""
    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"expected an on-board model file ({SUFFIX}), got missing path {p}")
    try:
        with zipfile.ZipFile(p) as z:
            settings = json.loads(z.read(SETTINGS))
            if not isinstance(settings, dict) or settings.get("format") != FORMAT:
                got = settings.get("format") if isinstance(settings, dict) else type(settings).__name__
                raise WeightsError(f"expected a model file of format {FORMAT!r} at {p}, got {got!r}")
            graphs = settings.get("graphs")
            if not isinstance(graphs, dict) or "detector" not in graphs or set(graphs) - set(ROLES):
                raise WeightsError(f"expected graphs among {ROLES} with a detector in {p}, got {graphs!r}")
            data = {role: z.read(name) for role, name in graphs.items()}
    except (zipfile.BadZipFile, KeyError, ValueError, OSError) as exc:
        raise WeightsError(f"expected a readable model file at {p}, got {type(exc).__name__}: {exc}") from None
    for key, typ in (("model_id", str), ("kind", str), ("stride", int), ("input_wh", list), ("post", dict)):
        if not isinstance(settings.get(key), typ):
            raise WeightsError(f"expected {key!r} of type {typ.__name__} in {p}'s {SETTINGS}, got {settings.get(key)!r}")
    if settings["kind"] not in KINDS:
        raise WeightsError(f"expected kind in {KINDS} in {p}, got {settings['kind']!r}")
    if settings["kind"] == "joint" and ("activity" not in data or not isinstance(settings.get("activity"), dict)):
        raise WeightsError(f"expected an activity graph and settings in the joint model {p}, got none")
    return ModelFile(p, settings, data)


def write_model(path: str | Path, settings: dict, graphs: dict[str, bytes]) -> None:
    """Write a model file: ``settings`` (without "format" and "graphs", added here) and the graphs by role."""
    unknown = set(graphs) - set(ROLES)
    if unknown or "detector" not in graphs:
        raise ValueError(f"expected graph roles among {ROLES} with a detector, got {sorted(graphs)}")
    names = {role: role.replace("_", ".") + ".onnx" for role in graphs}
    body = {"format": FORMAT, **settings, "graphs": names}
    tmp = Path(str(path) + ".part")
    with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as z:
        z.writestr(SETTINGS, json.dumps(body, indent=1))
        for role, data in graphs.items():
            z.writestr(names[role], data)
    tmp.replace(path)
