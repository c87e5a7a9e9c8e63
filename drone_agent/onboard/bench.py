"""`drone-agent bench`: the whole on-board pipeline timed frame in -> report bytes out, beside the bare
forward pass of other detectors' ONNX graphs, interleaved round by round in one run.

    drone-agent bench --json OUT [--threads N] [--compare G.onnx ...] [--weights W] [--input-size WxH]
                      [--float] [--rounds R] [--provider NAME]

Frames: ``--frames`` distinct 960 x 544 synthetic frames with people (drone_agent/data/synth.py, one
moving scene), rendered before timing. Each round runs the pipeline on the next frame (perception,
the confidence cut, ground positions from the scene's camera pose, the encoded Report) and then
each compare graph once on the same frame's input (its own fixed input size, else the pipeline's),
so machine load weighs on all alike. After ``--warmup`` untimed rounds, medians over ``--rounds``.

JSON: {"pipeline_ms_median", "compare": {file name: median ms}, "ratio": {file name: pipeline /
compare}, "ratio_per_round_median": {file name: median over the rounds of each round's pipeline /
compare}, "cpu", "threads", "stages": {stage: median ms}, "network": "int8" | "float",
"model", "input_wh", "frame_wh", "rounds", "people_mean", "report_bytes_mean", "onnxruntime", "provider"}.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from common.cli import EXIT_RUNTIME, EXIT_USAGE, EXIT_WEIGHTS, ensure_file, ensure_writable_file, fail, positive_int, set_examples
from common.errors import ConfigError, WeightsError
from drone_agent import inference

log = logging.getLogger(__name__)

PROG = "drone-agent bench"
FRAME_WH = (960, 544)
MIN_CONF = 0.3  # the agent's default report cut


def add_arguments(p) -> None:
    set_examples(p, [
        "drone-agent bench --json runs/bench.json --threads 2 --compare ../shared/bench/yolo/yolo26n.onnx",
        "drone-agent bench --json runs/bench_640.json --input-size 640x352 --compare yolo26n.onnx yolo11n.onnx",
    ])
    p.add_argument("--json", required=True, type=Path, metavar="OUT", help="results file to write")
    p.add_argument("--threads", type=positive_int, default=2, metavar="N", help="intra-op threads of every graph's main network")
    p.add_argument("--compare", nargs="*", default=[], metavar="G.onnx",
                   help="ONNX graphs whose bare forward pass is timed beside the pipeline (e.g. YOLO exports)")
    p.add_argument("--weights", default=None, metavar="W", help="model file or checkpoint; none given: the shipped model file")
    p.add_argument("--float", action="store_true", help="run the float detector network (default: the faster of int8 and float)")
    p.add_argument("--rounds", type=positive_int, default=15, metavar="R", help="timed rounds")
    p.add_argument("--warmup", type=positive_int, default=3, metavar="K", help="untimed rounds first")
    p.add_argument("--frames", type=positive_int, default=12, metavar="F", help="distinct synthetic frames, used in turn")
    p.add_argument("--seed", type=int, default=4, help="synthetic scene seed")
    inference.add_arguments(p)


def _compare_session(path: str, threads: int, provider: str, input_wh: tuple[int, int]):
    import onnxruntime as ort

    from drone_agent.onboard import sessions

    try:
        sess = sessions.session(Path(path).read_bytes(), threads, provider)
    except ConfigError:
        raise
    except Exception as exc:  # noqa: BLE001 - onnxruntime's own types for a bad graph
        raise WeightsError(f"expected an ONNX graph at {path}, got one onnxruntime cannot load ({str(exc)[:200]})") from None
    inp = sess.get_inputs()[0]
    shape = inp.shape
    if len(shape) != 4:
        raise WeightsError(f"expected a compare graph with an image input (1, 3, H, W), got {inp.name} {shape} in {path}")
    h = shape[2] if isinstance(shape[2], int) else input_wh[1]
    w = shape[3] if isinstance(shape[3], int) else input_wh[0]
    del ort
    return sess, inp.name, (int(w), int(h))


def run_bench(args) -> dict:
    import onnxruntime as ort

    from common.report import encode_report
    from drone_agent.data.synth import SceneStream
    from drone_agent.onboard.loader import load
    from drone_agent.onboard.pipeline import cpu_name, prepare_input
    from drone_agent.run import build_report, resolve_pose
    from drone_agent.sources import Frame, GeoPose

    options = inference.load_options(args.input_wh, args.tiles, args.tile_overlap, args.provider, args.yolo, args.person_class)
    provider = options.get("provider", "cpu")
    per = load(args.weights, threads=args.threads, int8=not args.float, **options)
    stream = SceneStream(args.seed, size=FRAME_WH)
    frames = []
    for i in range(args.frames):
        s = stream.advance_to(0.1 * i)
        frames.append(Frame(s.image, 0.1 * i, i, GeoPose(s.pose, s.origin_lat_deg, s.origin_lon_deg)))
    input_wh = tuple(getattr(per, "input_wh", FRAME_WH))
    compares = {Path(g).name: _compare_session(g, args.threads, provider, input_wh) for g in args.compare}
    feeds = {}
    for name, (_, inp, wh) in compares.items():  # the compare graphs see the frames letterboxed as the pipeline does
        feeds[name] = [{inp: prepare_input(f.image, wh)[0][:, :, :wh[1], :wh[0]]} for f in frames]
        for feed in feeds[name]:
            x = feed[inp]
            if x.shape[2:] != (wh[1], wh[0]):
                feed[inp] = np.pad(x, ((0, 0), (0, 0), (0, wh[1] - x.shape[2]), (0, wh[0] - x.shape[3])))
    pipe_ms, comp_ms = [], {n: [] for n in compares}
    stages: dict[str, list[float]] = {}
    people, sizes = [], []
    total = args.warmup + args.rounds
    for r in range(total):
        k = r % len(frames)
        if k == 0:
            per.reset()
        frame = frames[k]
        t0 = time.perf_counter()
        dets = per(frame.image)
        dets = dets.select(dets.conf >= MIN_CONF)
        t1 = time.perf_counter()
        payload = encode_report(build_report("bench", r, frame.stamp_s, frame.frame_wh, dets, resolve_pose(frame, None, None)))
        t2 = time.perf_counter()
        timed = r >= args.warmup
        if timed:
            pipe_ms.append((t2 - t0) * 1000.0)
            people.append(len(dets))
            sizes.append(len(payload))
            for stage, ms in {**getattr(per, "stages_ms", {}), "report": (t2 - t1) * 1000.0}.items():
                stages.setdefault(stage, []).append(ms)
        for name, (sess, _, _) in compares.items():
            c0 = time.perf_counter()
            sess.run(None, feeds[name][k])
            if timed:
                comp_ms[name].append((time.perf_counter() - c0) * 1000.0)
    med = float(np.median(pipe_ms))
    compare = {n: round(float(np.median(v)), 2) for n, v in comp_ms.items()}
    return {
        "pipeline_ms_median": round(med, 2),
        "compare": compare,
        "ratio": {n: round(med / v, 3) for n, v in compare.items()},
        # the ratio within each round (pipeline, then that graph, on one frame), its median: a drift of
        # the machine's speed over the run weighs on both sides of each ratio alike
        "ratio_per_round_median": {n: round(float(np.median(np.asarray(pipe_ms) / np.asarray(v))), 3) for n, v in comp_ms.items()},
        "cpu": cpu_name(),
        "threads": args.threads,
        "stages": {s: round(float(np.median(v)), 2) for s, v in stages.items()},
        "network": getattr(per, "network", "int8" if getattr(per, "int8", None) is not None else "float"),
        "model": str(getattr(per, "model_id", "unknown")),
        "input_wh": list(input_wh),
        "compare_input_wh": {n: list(wh) for n, (_, _, wh) in compares.items()},
        "frame_wh": list(FRAME_WH),
        "rounds": args.rounds,
        "pipeline_ms_p90": round(float(np.percentile(pipe_ms, 90)), 2),
        "people_mean": round(float(np.mean(people)), 2),
        "report_bytes_mean": round(float(np.mean(sizes)), 1),
        "onnxruntime": ort.__version__,
        "provider": provider,
    }


def main(args) -> int:
    try:
        ensure_writable_file(args.json, "results file (--json)")
        for g in args.compare:
            ensure_file(g, "compare graph (--compare)")
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    try:
        res = run_bench(args)
    except WeightsError as exc:
        return fail(PROG, exc, EXIT_WEIGHTS)
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    except OSError as exc:
        return fail(PROG, exc, EXIT_RUNTIME)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(res, indent=1))
    ratios = ", ".join(f"{n} {ms:.1f} ms (x{res['ratio'][n]:.2f}, by round x{res['ratio_per_round_median'][n]:.2f})"
                       for n, ms in res["compare"].items())
    print(f"pipeline {res['pipeline_ms_median']:.1f} ms median ({res['network']} network, {res['input_wh'][0]}x{res['input_wh'][1]}, "
          f"{res['threads']} threads, {res['cpu']})" + (f"; {ratios}" if ratios else "") + f"; wrote {args.json}")
    return 0
