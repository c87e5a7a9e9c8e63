"""How soon agents report after they start: a field-router on a free loopback port, N `drone-agent run`
processes started together (synthetic sources, the shipped model file unless --weights), and a
Zenoh subscriber that notes when each one's first report arrives, timed from its process start.

    python scripts/bench_first_report.py [--agents 3] [--runs 2] [--weights W] [--threads 1] [--json OUT]

Prints one line per run and writes {"first_report_s": [[per agent] per run], "median_s", "max_s",
"agents", "cpu", ...}. Every child is stopped by its PID at the end.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.report import decode_report  # noqa: E402
from common.zenoh_config import client_config  # noqa: E402
from drone_agent.onboard.pipeline import cpu_name  # noqa: E402
from ground_station.fleet_sim import Child, module_cmd, start_router  # noqa: E402

TIMEOUT_S = 120.0


def one_run(agents: int, weights: str | None, threads: int, log_dir: Path) -> list[float]:
    import zenoh

    router, endpoint = start_router(log_dir)
    children = [router]
    first: dict[str, float] = {}
    started: dict[str, float] = {}
    lock = threading.Lock()
    session = zenoh.open(client_config(endpoint))

    def on_sample(sample) -> None:
        uav = decode_report(sample.payload.to_bytes()).uav
        with lock:
            if uav in started and uav not in first:
                first[uav] = time.monotonic() - started[uav]

    sub = session.declare_subscriber("fleet/*/report", on_sample)
    try:
        for i in range(agents):
            uav = f"d{i}"
            cmd = module_cmd("drone_agent.cli", "run", "--uav-id", uav, "--source", f"synthetic:{i + 1}", "--connect", endpoint,
                             "--threads", str(threads), "--duration", str(TIMEOUT_S), *(["--weights", weights] if weights else []))
            with lock:
                started[uav] = time.monotonic()
            children.append(Child.start(uav, cmd, log_dir))
        deadline = time.monotonic() + TIMEOUT_S
        while time.monotonic() < deadline:
            with lock:
                if len(first) == agents:
                    break
            time.sleep(0.05)
        return [round(first.get(f"d{i}", float("inf")), 2) for i in range(agents)]
    finally:
        sub.undeclare()
        session.close()
        for child in reversed(children):
            child.stop(grace_s=5.0)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=3)
    p.add_argument("--runs", type=int, default=2)
    p.add_argument("--weights", default=None)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.runs):
            got = one_run(args.agents, args.weights, args.threads, Path(tmp))
            runs.append(got)
            print(f"run {r}: first report after {', '.join(f'{s:.2f}' for s in got)} s ({args.agents} agents, {cpu_name()})")
    flat = sorted(s for run in runs for s in run)
    res = {"first_report_s": runs, "median_s": flat[len(flat) // 2], "max_s": flat[-1], "agents": args.agents,
           "threads": args.threads, "weights": args.weights or "shipped model file", "cpu": cpu_name()}
    if args.json:
        args.json.write_text(json.dumps(res, indent=1))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
