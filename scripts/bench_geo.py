"""Ground-position error of people in synthetic scenes, and the fused count of 3 overlapping drones.

    .venv/bin/python scripts/bench_geo.py [--seeds 60] [--frames-per-seed 3] [--trials 150] [--json OUT]

Part 1 (SceneStream, drone_agent/data/synth.py): frames whose camera is near 10, 25 or 45 m above
the ground; every visible person (not lost, box not cut by the frame border) is located by the
bottom-centre of its ground-truth box with geolocate_pixels and compared with the scene's
ground truth (ground_en). Twice: with the exact camera pose, and with telemetry-like pose errors
(one random draw per frame: altitude, pitch/roll, heading, GPS position; sigmas below), which
also checks err_m: the share of people whose error is within their err_m (a 2-D Gaussian
with that radial RMS gives 63 %) and within 2 err_m (98 %).

Part 2 (geometry): 3 drones with camera poses taken from SceneStream paths (altitude, pitch,
FOV, heading), moved so that their views overlap on one 40 x 40 m area; N people stand there
(at least 0.8 m apart); each drone sees those inside its frame, with 2 px of feet-pixel noise
and its own telemetry error; Fusion counts them. Reported against the true number of people
seen by at least one drone, with purity (fused people whose members are one true person).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from common.geo import CameraPose, feet_pixels, geolocate_pixels, ground_to_pixel, latlon_to_en, perturbed_pose  # noqa: E402
from drone_agent.data.synth import SceneStream  # noqa: E402
from ground_station.fusion import Fusion, PersonObservation  # noqa: E402

BANDS_M = {10: (10.0, 13.0), 25: (22.5, 27.5), 45: (41.0, 45.0)}
UPRIGHT = {0, 1, 2}  # standing, walking, running (common.actions.PRIMARY order)


def pose_noise(rng, args) -> dict:
    return dict(d_alt_m=rng.normal(0, args.alt_sigma_m), d_pitch_deg=rng.normal(0, args.att_sigma_deg),
                d_roll_deg=rng.normal(0, args.att_sigma_deg), d_heading_deg=rng.normal(0, args.heading_sigma_deg),
                d_east_m=rng.normal(0, args.gps_sigma_m / math.sqrt(2)), d_north_m=rng.normal(0, args.gps_sigma_m / math.sqrt(2)))


def locate(pose: CameraPose, origin, uv, args, noisy: bool):
    sig = dict(alt_sigma_m=args.alt_sigma_m, att_sigma_deg=args.att_sigma_deg, heading_sigma_deg=args.heading_sigma_deg,
               pos_sigma_m=args.gps_sigma_m) if noisy else dict(alt_sigma_m=0.0, att_sigma_deg=0.0)
    lat, lon, err = geolocate_pixels(pose, origin[0], origin[1], uv, **sig)
    return latlon_to_en(origin[0], origin[1], lat, lon), err


def frames_in_bands(args):
    """(band, seed, t) of frames whose altitude lies in a band, at most frames_per_seed per seed."""
    picks = {b: [] for b in BANDS_M}
    for seed in range(args.seeds):
        stream = SceneStream(seed)
        times = np.arange(2.0, 60.0, 0.5)
        alts = np.array([stream.camera_pose(t).alt_m for t in times])
        for band, (lo, hi) in BANDS_M.items():
            ok = times[(alts >= lo) & (alts <= hi)]
            chosen = []
            for t in ok:
                if len(chosen) < args.frames_per_seed and all(abs(t - c) >= 4.0 for c in chosen):
                    chosen.append(float(t))
            picks[band] += [(seed, t) for t in chosen]
    return picks


def part1(args) -> dict:
    rng = np.random.default_rng(args.seed)
    picks = frames_in_bands(args)
    out = {}
    for band, items in picks.items():
        exact, noisy, upright, lying, within1, within2, err_m = [], [], [], [], [], [], []
        by_seed: dict[int, list[float]] = {}
        for seed, t in items:
            by_seed.setdefault(seed, []).append(t)
        frames = 0
        for seed, ts in by_seed.items():
            stream = SceneStream(seed)
            for t in sorted(ts):
                f = stream.advance_to(t)
                frames += 1
                w, h = f.pose.width, f.pose.height
                people = [lb for lb in f.labels if not lb.lost and lb.track_id in f.ground_en
                          and lb.xyxy[0] > 0.5 and lb.xyxy[2] < w - 0.5 and lb.xyxy[3] < h - 0.5]
                if not people:
                    continue
                uv = feet_pixels(np.array([lb.xyxy for lb in people]))
                truth = np.array([f.ground_en[lb.track_id] for lb in people])
                origin = (f.origin_lat_deg, f.origin_lon_deg)
                en, _ = locate(f.pose, origin, uv, args, noisy=False)
                e = np.hypot(*(en - truth).T)
                exact += e.tolist()
                upright += [x for x, lb in zip(e, people) if lb.primary in UPRIGHT]
                lying += [x for x, lb in zip(e, people) if lb.primary == 4]
                bad = perturbed_pose(f.pose, **pose_noise(rng, args))  # GPS error: the pose's east/north
                en_n, err = locate(bad, origin, uv, args, noisy=True)
                e_n = np.hypot(*(en_n - truth).T)
                noisy += e_n.tolist()
                err_m += err.tolist()
                within1 += (e_n <= err).tolist()
                within2 += (e_n <= 2 * err).tolist()
        q = lambda v, p: round(float(np.percentile(v, p)), 2) if len(v) else None  # noqa: E731
        out[f"{band}m"] = {
            "frames": frames, "people": len(exact),
            "exact_pose_median_m": q(exact, 50), "exact_pose_p95_m": q(exact, 95),
            "exact_upright_median_m": q(upright, 50), "exact_lying_median_m": q(lying, 50),
            "noisy_pose_median_m": q(noisy, 50), "noisy_pose_p95_m": q(noisy, 95),
            "err_m_median": q(err_m, 50),
            "within_err_m": round(float(np.mean(within1)), 3) if within1 else None,
            "within_2err_m": round(float(np.mean(within2)), 3) if within2 else None,
        }
    return out


def aim_at(pose: CameraPose, target_en) -> CameraPose:
    """pose moved so that its optical axis meets the ground at target_en."""
    p = math.radians(max(pose.pitch_deg, 1e-3))
    ahead = pose.alt_m / math.tan(p) if pose.pitch_deg < 89.999 else 0.0
    h = math.radians(pose.heading_deg)
    return CameraPose(target_en[0] - ahead * math.sin(h), target_en[1] - ahead * math.cos(h), pose.alt_m,
                      pose.heading_deg, pose.pitch_deg, pose.hfov_deg, pose.width, pose.height, pose.roll_deg)


def part2(args) -> dict:
    rng = np.random.default_rng(args.seed + 1)
    streams = [SceneStream(s) for s in range(3 * args.pose_seeds)]
    origin = (35.7890, 139.0950)
    out = {}
    for n_people in (5, 10, 20):
        exact, abs_err, pure_total, fused_total, true_total, counts = 0, [], 0, 0, 0, []
        for _ in range(args.trials):
            people = []
            while len(people) < n_people:
                c = rng.uniform(-20, 20, 2)
                if all(np.hypot(*(c - q)) >= 0.8 for q in people):
                    people.append(c)
            people = np.array(people)
            seen = np.zeros(n_people, dtype=bool)
            obs = []
            for d, idx in enumerate(rng.choice(len(streams), 3, replace=False)):
                pose = aim_at(streams[idx].camera_pose(float(rng.uniform(0, 120))), rng.uniform(-8, 8, 2))
                uv, depth = ground_to_pixel(pose, people)
                vis = (depth > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < pose.width) & (uv[:, 1] >= 0) & (uv[:, 1] < pose.height)
                if not vis.any():
                    continue
                seen |= vis
                uv_n = uv[vis] + rng.normal(0, args.pixel_sigma, (int(vis.sum()), 2))
                bad = perturbed_pose(pose, **pose_noise(rng, args))
                lat, lon, err = geolocate_pixels(bad, *origin, uv_n, alt_sigma_m=args.alt_sigma_m,
                                                 att_sigma_deg=args.att_sigma_deg, heading_sigma_deg=args.heading_sigma_deg,
                                                 pos_sigma_m=args.gps_sigma_m)
                for k, i in enumerate(np.flatnonzero(vis)):
                    if np.isfinite(lat[k]):
                        obs.append(PersonObservation(f"uav{d}", int(i), float(lat[k]), float(lon[k]), float(err[k]), 0))
            fused = Fusion(gate_m=args.gate_m, window_ms=3000, chi2_gate=args.chi2_gate,
                           register_iterations=args.register).update(obs, 0)
            truth = int(seen.sum())
            counts.append(len(fused))
            exact += len(fused) == truth
            abs_err.append(abs(len(fused) - truth))
            true_total += truth
            fused_total += len(fused)
            pure_total += sum(len({t for _, t in p.members}) == 1 for p in fused)
        out[f"{n_people}_people"] = {
            "trials": args.trials, "true_seen_mean": round(true_total / args.trials, 2),
            "fused_mean": round(fused_total / args.trials, 2), "exact_count_share": round(exact / args.trials, 3),
            "mean_abs_count_error": round(float(np.mean(abs_err)), 2),
            "purity": round(pure_total / max(fused_total, 1), 3),
        }
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=60, help="SceneStream seeds scanned for part 1")
    ap.add_argument("--frames-per-seed", type=int, default=3)
    ap.add_argument("--trials", type=int, default=150, help="trials per crowd size in part 2")
    ap.add_argument("--pose-seeds", type=int, default=4, help="3 x this many SceneStream camera paths in part 2")
    ap.add_argument("--alt-sigma-m", type=float, default=1.0)
    ap.add_argument("--att-sigma-deg", type=float, default=1.0)
    ap.add_argument("--heading-sigma-deg", type=float, default=2.0)
    ap.add_argument("--gps-sigma-m", type=float, default=1.5, help="horizontal, radial RMS")
    ap.add_argument("--pixel-sigma", type=float, default=2.0)
    ap.add_argument("--gate-m", type=float, default=3.0)
    ap.add_argument("--chi2-gate", type=float, default=13.8)
    ap.add_argument("--register", type=int, default=2, help="Fusion register_iterations (0 = off)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="also write the results here")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    result = {"sigmas": {"alt_m": args.alt_sigma_m, "att_deg": args.att_sigma_deg, "heading_deg": args.heading_sigma_deg,
                         "gps_m": args.gps_sigma_m, "pixel": args.pixel_sigma},
              "ground_error": part1(args), "fused_count_3_drones": part2(args)}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    result["load_average"] = round(os.getloadavg()[0], 2)
    print(json.dumps(result, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
