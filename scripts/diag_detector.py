"""Where does a POINet checkpoint lose its det AP50: S, R or the box generator?

For frames of a test set, runs the network once and decodes boxes from four pairs of maps:
ground-truth S and R (the ceiling of the box generator at this stride), predicted S with
ground-truth R, ground-truth S with predicted R, and both predicted (what the detector does).
Also prints the pixel-level quality of S (dice at 0.5, mean S on people / background).
``--grid key=v1,v2 ...`` then scores every combination of those box-generator settings on the
predicted maps (pick them on a validation set, never on the test set); ``--write OUT.pt`` then
stores the best combination (highest AP50 over all people) as the checkpoint's box settings.
With a box refiner in the checkpoint, a row "+refiner" scores the refined predicted boxes (with
the checkpoint's refiner settings: passes, score head, NMS), and the mean IoU of the boxes that
overlap a person (IoU >= 0.2) is printed before and after refining (``--split train`` on the
training set shows whether the refiner memorised it). ``--refiner-grid key=v1,v2 ...`` scores
combinations of the refiner's POINetConfig settings (refiner_passes, refiner_score_weight,
refiner_nms_iou) the same way; with ``--write`` the best goes into the written checkpoint too.

    .venv/bin/python scripts/diag_detector.py --weights drone_agent/weights/poinet.pt --data data/test
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drone_agent.data.okutama import DataSet  # noqa: E402
from drone_agent.perception.boxes import _iou_matrix, generate_boxes, map_boxes_to_frame  # noqa: E402
from drone_agent.perception.pipeline import Perception, read_checkpoint  # noqa: E402
from drone_agent.perception.refine import refine_boxes, rescore, second_look  # noqa: E402
from drone_agent.training.evaluate import average_precision  # noqa: E402
from drone_agent.training.targets import encode_targets  # noqa: E402


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--frames", type=int, default=12, help="frames per video (spread over the video)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--split", default="test", choices=("train", "test", "all"))
    p.add_argument("--videos", type=int, default=None, help="only the first N videos of the split")
    p.add_argument("--box", nargs="*", default=[], help="BoxConfig overrides key=value")
    p.add_argument("--grid", nargs="*", default=[], help="BoxConfig values to search, key=v1,v2,...")
    p.add_argument("--refiner-grid", nargs="*", default=[], help="refiner settings to search, key=v1,v2,...")
    p.add_argument("--write", default=None, help="copy of --weights with the best grid setting as its box config")
    a = p.parse_args()
    per = Perception.load(a.weights, threads=a.threads)
    det = getattr(per, "detector", per)
    cfg = det.box_cfg
    for kv in a.box:
        k, v = kv.split("=")
        cfg = dataclasses.replace(cfg, **{k: _typed(cfg, k, v)})
    ds = DataSet.open(a.data, split=a.split)
    stride = det.stride
    refiner = getattr(det.model, "box_refiner", None)
    iou_before, iou_after = [], []
    cached = []  # (image id, seg, reg, scale_xy, frame_wh, (F_t, input, boxes, scores) or None) for the grids
    rows = {k: ([], [], []) for k in ("gtS+gtR", "predS+gtR", "gtS+predR", "predS+predR")
            + (("+refiner",) if refiner is not None else ())}
    gt_img, gt_box = [], []
    inter = union = s_pos = n_pos = s_neg = n_neg = 0.0
    img_id = 0
    for video in ds.videos[: a.videos]:
        n = len(video.frame_paths)
        for f in np.linspace(0, n - 1, min(a.frames, n)).astype(int):
            frame = cv2.imread(str(video.frame_paths[f]))
            boxes = np.array([lb.xyxy for lb in video.labels.get(int(f), ()) if not lb.lost], np.float32).reshape(-1, 4)
            x, scale_xy = det.prepare(frame)
            with torch.inference_mode():
                out = det.model(x)
            seg = torch.sigmoid(out["seg_logits"][0, 0]).numpy()
            reg = out["reg"][0].numpy()
            bnet = boxes * np.array([scale_xy[0], scale_xy[1]] * 2, np.float32)
            gseg, greg = encode_targets(bnet, seg.shape, stride)
            pos = gseg > 0
            s_pos += seg[pos].sum(); n_pos += pos.sum(); s_neg += seg[~pos].sum(); n_neg += (~pos).sum()
            inter += ((seg >= 0.5) & pos).sum(); union += (seg >= 0.5).sum() + pos.sum()
            mixed_r = np.where(pos[None], greg, reg)  # ground-truth R where it is defined, else the network's
            decoded = {k: generate_boxes(sm, rm, cfg) for k, (sm, rm) in {
                "gtS+gtR": (gseg, greg), "predS+gtR": (seg, mixed_r), "gtS+predR": (gseg, reg), "predS+predR": (seg, reg)}.items()}
            if refiner is not None:
                b, s = decoded["predS+predR"]
                refined, iou = refine_boxes(refiner, out["features"], seg, x, b, stride, det.model.config.refiner_passes)
                decoded["+refiner"] = rescore(det.model.config, refined, np.repeat(s, refiner.hypotheses), iou)
                if len(b) and len(bnet):
                    iou_before += _iou_matrix(b.astype(np.float64) * stride, bnet.astype(np.float64))[0].max(axis=1).tolist()
                    iou_after += _iou_matrix(refined.astype(np.float64) * stride, bnet.astype(np.float64))[0].max(axis=1).tolist()
            for k, (b, s) in decoded.items():
                fb = map_boxes_to_frame(b, stride, scale_xy, (frame.shape[1], frame.shape[0]))
                rows[k][0].extend([img_id] * len(fb)); rows[k][1].extend(fb.tolist()); rows[k][2].extend(s.tolist())
            cached.append((img_id, seg, reg, scale_xy, (frame.shape[1], frame.shape[0]),
                           (out["features"], x, *decoded["predS+predR"]) if a.refiner_grid else None))
            gt_img.extend([img_id] * len(boxes)); gt_box.extend(boxes.tolist())
            img_id += 1
    gh = np.array(gt_box)[:, 3] - np.array(gt_box)[:, 1]
    print(f"{img_id} frames, {len(gt_box)} people (median height {np.median(gh):.1f} px); stride {stride}; box config {cfg}")
    print(f"S: dice@0.5 {2 * inter / max(union, 1):.3f}, mean S on people {s_pos / max(n_pos, 1):.3f}, "
          f"on background {s_neg / max(n_neg, 1):.4f}")
    bands = {"all": None, "<16": (0, 16), "16-32": (16, 32), ">=32": (32, 1e9)}

    def band_aps(di, db, dsc) -> list:
        return [average_precision(gt_img, gt_box, di, np.array(db).reshape(-1, 4), dsc, height_band_px=band).ap
                for band in bands.values()]

    print(f"{'maps':<14}" + "".join(f"{b:>8}" for b in bands) + "   n_det")
    for k, (di, db, dsc) in rows.items():
        aps = band_aps(di, db, dsc)
        print(f"{k:<14}" + "".join(f"{(v if v is not None else float('nan')):8.3f}" for v in aps) + f"   {len(di)}")
    if iou_before:
        b, r = np.array(iou_before), np.array(iou_after)
        m = b >= 0.2
        print(f"refiner: {m.sum()} boxes at IoU >= 0.2 with a person: mean IoU {b[m].mean():.3f} -> {r[m].mean():.3f}, "
              f"share at IoU >= 0.5 {np.mean(b[m] >= 0.5):.3f} -> {np.mean(r[m] >= 0.5):.3f}")

    def search(title: str, base, grid: list[str], decode_fn) -> tuple[float, dict]:
        """Scores every combination of ``grid`` (key=v1,v2 over the fields of ``base``); decode_fn(c) gives
        (image ids, frame boxes, scores) for one replaced config. Returns the best (AP50, overrides)."""
        keys = [kv.split("=")[0] for kv in grid]
        values = [[_typed(base, k, v) for v in kv.split("=")[1].split(",")] for k, kv in zip(keys, grid)]
        print(f"{title}: " + " ".join(keys) + " -> AP50 all / <16 / 16-32 / >=32")
        best = (-1.0, {})
        for combo in itertools.product(*values):
            aps = band_aps(*decode_fn(dataclasses.replace(base, **dict(zip(keys, combo)))))
            print("  " + " ".join(f"{k}={v}" for k, v in zip(keys, combo)) + " -> "
                  + " / ".join(f"{(v if v is not None else float('nan')):.3f}" for v in aps))
            if (aps[0] or 0.0) > best[0]:
                best = (aps[0] or 0.0, dict(zip(keys, combo)))
        return best

    def decode(frame_boxes):
        """(image ids, frame boxes, scores) over the cached frames; frame_boxes(entry) -> (boxes in cells, scores)."""
        di, db, dsc = [], [], []
        for entry in cached:
            i, scale_xy, wh = entry[0], entry[3], entry[4]
            b, s = frame_boxes(entry)
            di.extend([i] * len(b)); db.extend(map_boxes_to_frame(b, stride, scale_xy, wh).tolist()); dsc.extend(s.tolist())
        return di, db, dsc

    def decode_boxes(c):
        return decode(lambda e: generate_boxes(e[1], e[2], c))

    def decode_refined(c):
        return decode(lambda e: second_look(refiner, c, e[5][0], e[1], e[5][1], e[5][2], e[5][3], stride))

    if a.grid:
        ap, best = search("grid (predicted maps)", cfg, a.grid, decode_boxes)
        if a.write:
            box = dataclasses.replace(cfg, **best)
            ckpt, _ = read_checkpoint(a.weights)
            ckpt["config"]["box"] = box.to_dict()
            ckpt.setdefault("meta", {})["box_tuned"] = {"data": str(Path(a.data).resolve()), "frames_per_video": a.frames,
                                                        "grid": a.grid, "det_ap50": round(ap, 4)}
            torch.save(ckpt, a.write)
            print(f"wrote {a.write} with box config {box} (AP50 {ap:.3f} on {a.data})")
    if a.refiner_grid and refiner is not None:
        ap, best = search("refiner grid", det.model.config, a.refiner_grid, decode_refined)
        if a.write:
            ckpt, _ = read_checkpoint(a.write if a.grid else a.weights)
            ckpt["config"].update(best)
            ckpt.setdefault("meta", {})["refiner_tuned"] = {"data": str(Path(a.data).resolve()), "frames_per_video": a.frames,
                                                            "grid": a.refiner_grid, "det_ap50": round(ap, 4)}
            torch.save(ckpt, a.write)
            print(f"wrote {a.write} with refiner settings {best} (AP50 {ap:.3f} on {a.data})")
    return 0


def _typed(cfg, key: str, text: str):
    cur = getattr(cfg, key)
    if isinstance(cur, bool):
        return text.lower() in ("1", "true")
    return type(cur)(text)


if __name__ == "__main__":
    raise SystemExit(main())
