"""Boxes and labels on a frame, drawn the way Ultralytics' predict draws them.

Line width and font scale grow with the frame's size, and a label shrinks on a box much shorter
than it (down to ``MIN_LABEL_SCALE``: in an aerial frame of small people, full-size labels hide
the people and their neighbours); each track id has its own colour of a
fixed palette (untracked people share one neutral grey); the label sits on a filled background
above the box, or inside it where the box touches the top edge. A label names the primary
action, the secondary one unless it is "none", and the confidence ("#3 walking | carrying 0.82");
detector-only people read "person 0.82".

People are the dicts of ``detections.jsonl`` (see drone_agent/detect.py): ``xyxy``, ``conf`` and
optionally ``track``, ``primary`` and ``secondary`` (action names).
"""

from __future__ import annotations

import cv2
import numpy as np

from common.actions import NONE

# Ultralytics' default palette (RGB hex), the colour of track id k is PALETTE[k % 20]
_PALETTE_HEX = (
    "FF3838", "FF9D97", "FF701F", "FFB21D", "CFD231", "48F90A", "92CC17", "3DDB86", "1A9334", "00D4BB",
    "2C99A8", "00C2FF", "344593", "6473FF", "0018EC", "8438FF", "520085", "CB38FF", "FF95C8", "FF37C7",
)
PALETTE_BGR: tuple[tuple[int, int, int], ...] = tuple(
    (int(h[4:6], 16), int(h[2:4], 16), int(h[0:2], 16)) for h in _PALETTE_HEX
)
UNTRACKED_BGR = (160, 160, 160)
FONT = cv2.FONT_HERSHEY_SIMPLEX
MIN_LABEL_SCALE = 0.35  # the smallest label font scale (text about 8 px tall)
LABEL_PX_PER_SCALE = 30.0  # a label's scale is at most the box height / this (text about 2/3 of the box)


def track_color(track: int | None) -> tuple[int, int, int]:
    """The BGR colour of a track id; one neutral grey for None or a negative (unconfirmed) id."""
    if track is None or track < 0:
        return UNTRACKED_BGR
    return PALETTE_BGR[int(track) % len(PALETTE_BGR)]


def line_width(frame_shape: tuple[int, ...]) -> int:
    """Box line width in pixels for a frame of shape (H, W, ...): 2 up to about 1000 px, then growing."""
    return max(round((frame_shape[0] + frame_shape[1]) / 2 * 0.003), 2)


def label_text(person: dict) -> str:
    """``[#track ]primary[ | secondary] conf``, ``person`` in place of the actions where there are none."""
    words = []
    if person.get("track") is not None:
        words.append(f"#{person['track']}")
    primary = person.get("primary")
    secondary = person.get("secondary")
    what = str(primary).lower() if primary is not None else "person"
    if secondary is not None and str(secondary).lower() != NONE:
        what += f" | {str(secondary).lower()}"
    words += [what, f"{float(person['conf']):.2f}"]
    return " ".join(words)


def text_color(bg_bgr: tuple[int, int, int]) -> tuple[int, int, int]:
    """Black on light backgrounds, white on dark ones."""
    b, g, r = bg_bgr
    return (0, 0, 0) if 0.299 * r + 0.587 * g + 0.114 * b > 150 else (255, 255, 255)


def draw_box(img: np.ndarray, xyxy, label: str, color: tuple[int, int, int], lw: int) -> None:
    """One box with its label, in place."""
    h_img, w_img = img.shape[:2]
    x0, y0, x1, y1 = (int(round(float(v))) for v in xyxy)
    cv2.rectangle(img, (x0, y0), (x1, y1), color, lw, cv2.LINE_AA)
    if not label:
        return
    scale = min(lw / 3, max(MIN_LABEL_SCALE, (y1 - y0) / LABEL_PX_PER_SCALE))
    thick = max(1, min(lw - 1, round(2.5 * scale)))
    (tw, th), _ = cv2.getTextSize(label, FONT, scale, thick)
    th += 3  # padding
    outside = y0 >= th  # room above the box
    lx = max(0, min(x0, w_img - tw))  # keep the label inside the frame on the right
    top = y0 - th if outside else max(0, y0)
    cv2.rectangle(img, (lx, top), (lx + tw, top + th), color, -1, cv2.LINE_AA)
    cv2.putText(img, label, (lx, top + th - 2), FONT, scale, text_color(color), thick, cv2.LINE_AA)


def draw_people(frame: np.ndarray, people: list[dict]) -> np.ndarray:
    """A copy of the BGR frame with every person's box and label (the most confident drawn last, on top)."""
    img = frame.copy()
    lw = line_width(img.shape)
    for p in sorted(people, key=lambda q: float(q["conf"])):
        draw_box(img, p["xyxy"], label_text(p), track_color(p.get("track")), lw)
    return img
