"""An Ultralytics-format YOLO ONNX export as the detector (``--yolo FILE.onnx --person-class K``).

The graph takes ``images`` (1, 3, H, W) RGB in [0, 1] and gives ``output0`` (1, 4 + classes, N):
per candidate the box centre x, y and size w, h in input pixels, then one score per class (what
``yolo export format=onnx`` writes for YOLOv8 / YOLO11 / YOLO26 detection models). A frame is
letterboxed into the input (resized keeping its aspect, centred, grey padding 114, as Ultralytics
does); the candidates of class ``person_class`` above ``MIN_SCORE`` go through NMS, back to frame
pixels, then the project's tracker (tracking.py) gives them track ids, so they flow through the
reports, geolocation and the ground station like the project's own people. Their actions are
unknown (primary_p / secondary_p None): such a model has no ActivityNet.

The input size is the graph's own where it is fixed; for a graph with dynamic axes, ``input_wh``
(default 640 x 640).
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np

from common.errors import ConfigError, WeightsError
from drone_agent.onboard import sessions
from drone_agent.perception.box_ops import nms
from drone_agent.perception.frames import check_frame, file_sha256
from drone_agent.perception.tiling import check_input_wh
from drone_agent.perception.tracking import Tracker, TrackerConfig
from drone_agent.perception.types import Detections

MIN_SCORE = 0.05  # candidates below this person score are dropped before NMS
NMS_IOU = 0.5
MAX_PEOPLE = 300
PAD_VALUE = 114
DYNAMIC_INPUT_WH = (640, 640)


class YoloPerception:
    def __init__(self, sess, model_id: str, input_wh: tuple[int, int], person_class: int, tracker: TrackerConfig = TrackerConfig()):
        self.sess = sess
        self.model_id = model_id
        self.input_wh = input_wh
        self.person_class = person_class
        self.input_name = sess.get_inputs()[0].name
        self.tracker = Tracker(tracker)
        self.int8 = None
        self.stages_ms: dict[str, float] = {}

    @classmethod
    def load(cls, path: str | Path, threads: int = 2, input_wh: tuple[int, int] | None = None, provider: str = "cpu",
             person_class: int = 0) -> YoloPerception:
        path = Path(path)
        if not path.is_file():
            raise WeightsError(f"expected a YOLO ONNX file (--yolo), got missing path {path}")
        try:
            sess = sessions.session(path.read_bytes(), threads, provider)
        except ConfigError:
            raise
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own types for a bad graph
            raise WeightsError(f"expected an ONNX graph at {path}, got one onnxruntime cannot load ({str(exc)[:200]})") from None
        inputs = sess.get_inputs()
        shape = inputs[0].shape if len(inputs) == 1 else None
        if shape is None or len(shape) != 4 or shape[1] not in (3, "3"):
            raise WeightsError(f"expected a YOLO graph with one input (1, 3, H, W), got {[(i.name, i.shape) for i in inputs]}")
        fixed = isinstance(shape[2], int) and isinstance(shape[3], int)
        if fixed:
            if input_wh is not None and tuple(input_wh) != (shape[3], shape[2]):
                raise ConfigError(f"expected --input-size {shape[3]}x{shape[2]} (the YOLO graph's fixed input), got "
                                  f"{input_wh[0]}x{input_wh[1]}")
            wh = (int(shape[3]), int(shape[2]))
        else:
            wh = DYNAMIC_INPUT_WH if input_wh is None else check_input_wh(input_wh)
        model_id = f"yolo-{path.stem[:32]}-{file_sha256(path)[:8]}"
        per = cls(sess, model_id, wh, int(person_class))
        out = sess.run(None, {per.input_name: np.zeros((1, 3, wh[1], wh[0]), np.float32)})[0]
        if out.ndim != 3 or out.shape[0] != 1 or out.shape[1] < 5:
            raise WeightsError(f"expected YOLO output0 (1, 4 + classes, N), got {out.shape} from {path} "
                               "(export with `yolo export format=onnx`, no NMS inside the graph)")
        if not 0 <= person_class < out.shape[1] - 4:
            raise ConfigError(f"expected --person-class in [0, {out.shape[1] - 5}] for {path.name} "
                              f"({out.shape[1] - 4} classes), got {person_class}")
        return per

    def reset(self) -> None:
        self.tracker.reset()

    def network_scale(self, frame_wh: tuple[int, int]) -> float:
        return min(self.input_wh[0] / frame_wh[0], self.input_wh[1] / frame_wh[1])

    def letterbox(self, frame_bgr: np.ndarray) -> tuple[np.ndarray, float, tuple[float, float]]:
        """(input (1, 3, H, W) float32 RGB [0, 1], scale, (pad x, pad y)): input px = frame px * scale + pad."""
        h, w = frame_bgr.shape[:2]
        iw, ih = self.input_wh
        scale = min(iw / w, ih / h)
        rw, rh = max(1, round(w * scale)), max(1, round(h * scale))
        img = frame_bgr if (rw, rh) == (w, h) else cv2.resize(frame_bgr, (rw, rh), interpolation=cv2.INTER_LINEAR)
        left, top = (iw - rw) // 2, (ih - rh) // 2
        img = cv2.copyMakeBorder(img, top, ih - rh - top, left, iw - rw - left, cv2.BORDER_CONSTANT, value=(PAD_VALUE,) * 3)
        return cv2.dnn.blobFromImage(img, 1.0 / 255.0, swapRB=True), scale, (float(left), float(top))

    def __call__(self, frame_bgr: np.ndarray) -> Detections:
        check_frame(frame_bgr)
        t0 = time.perf_counter()
        x, scale, (px, py) = self.letterbox(frame_bgr)
        t1 = time.perf_counter()
        out = self.sess.run(None, {self.input_name: x})[0][0]  # (4 + classes, N)
        t2 = time.perf_counter()
        score = out[4 + self.person_class]
        pick = np.flatnonzero(score >= MIN_SCORE)
        cx, cy, bw, bh = out[:4, pick]
        xyxy = np.stack([cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2], axis=1).astype(np.float64)
        score = score[pick]
        keep = nms(xyxy, score, NMS_IOU)[:MAX_PEOPLE]
        xyxy = (xyxy[keep] - np.array([px, py, px, py])) / scale
        h, w = frame_bgr.shape[:2]
        xyxy = np.clip(xyxy, 0, [w, h, w, h]).astype(np.float32)
        track = self.tracker.update(xyxy).track
        self.stages_ms = {"prepare": (t1 - t0) * 1000.0, "detector": (t2 - t1) * 1000.0,
                          "boxes": (time.perf_counter() - t2) * 1000.0}
        return Detections(xyxy, np.clip(score[keep], 0, 1).astype(np.float32), track)
