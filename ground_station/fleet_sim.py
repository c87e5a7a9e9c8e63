"""`fleet-sim`: the demo. A router, N simulated drones and the ground station on this machine.

    fleet-sim --drones N --duration S [--seed S] [--weights W] [--no-mavlink] [--separate-scenes]
              [--no-events] [--http HOST:PORT] [--perception-factory M:N]

It starts ``field-router`` on a free 127.0.0.1 port (and waits for its endpoint line), the
ground station (``ground-station --connect EP --db runs/fleet-sim.db --http HOST:PORT``, the
operator's page; its URL is printed) and N agents. By default the drones fly over one shared
world (``drone-agent run --source synthetic:<seed>:<i>``, drone_agent/data/world.py): the same
people in every view, neighbouring footprints overlapping, so the ground station fuses the people
two drones see. Scripted events an operator must see within the first minute: a person lies down
and stays (a possible casualty), a person walks into a zone given to the ground station
(``OUT/fleet-sim/zones.json``), and one drone goes silent at ``--silent-at`` seconds (its agent
is stopped with SIGSTOP: no reports, its link times out). ``--no-events`` leaves out the zone and
the silent drone; ``--separate-scenes`` gives each drone its own scene (``synthetic:<seed+i>``,
the old demo; no scripted events). The shipped weights unless ``--weights``. Each agent gets a
simulated MAVLink flight controller
(drone_agent/sim_fc.py, a thread of this process) flying its scene's camera path, so the MAVLink
pose and the pixels agree; it sends to the agent's own UDP loopback port (the agent listens with
``--mavlink udpin:127.0.0.1:PORT``). ``--no-mavlink``: the agents use the scene's own pose.

While it runs it prints a live summary (per UAV: reports, fps, people, GPS) and every alert as
it arrives, subscribing to the fleet's keys itself. After ``--duration`` it stops by itself.
Every child is stopped by PID (SIGTERM, then SIGKILL after a grace period) on the way out,
whether the run ended, was interrupted (Ctrl-C, SIGTERM) or one child died (reported, with the
end of its log; the rest are then shut down and the exit code is 1). Child logs go to
``runs/fleet-sim/<name>.log``.

Exit codes: 0 done, 1 a child failed, 2 bad arguments, 3 no usable model weights (the real
model is checked first; ``--perception-factory`` is the test hook that replaces it, hidden from
``--help``). Flags and the ``--out`` folder are checked before anything starts (one line, exit 2).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from common.cli import (
    EXIT_RUNTIME,
    EXIT_USAGE,
    EXIT_WEIGHTS,
    ensure_writable_dir,
    fail,
    make_parser,
    non_negative_int,
    positive_float,
    positive_int,
)
from common.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parents[1]
STOP_GRACE_S = 5.0  # SIGTERM -> SIGKILL
ROUTER_READY_S = 20.0
SUMMARY_PERIOD_S = 2.0
CHILD_SELF_STOP_MARGIN_S = 30.0  # agents bound their own run, in case fleet-sim is killed outright
WEIGHTS_EXIT = EXIT_WEIGHTS
MAX_DRONES = 16
SHARED_LYING_S = 10.0  # the ground station's --lying-s in the shared world (the scripted casualty lies down at 6 s)
SHARED_STALE_S = 5.0
PROG = "fleet-sim"
_FACTORY_RE = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_]\w*")  # as drone_agent/config.py checks it


# ----------------------------------------------------------------------------- child processes


def module_cmd(module: str, *args: str, func: str = "main") -> list[str]:
    """Command that runs ``module.func()`` (an entry point) with this interpreter and ``args``."""
    return [sys.executable, "-c", f"import sys; from {module} import {func}; sys.exit({func}())", *args]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that was free a moment ago (TCP by default, SOCK_DGRAM for UDP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _die_with_parent() -> None:  # pragma: no cover - runs in the child between fork and exec
    """Linux: the child gets SIGTERM when fleet-sim dies, even by SIGKILL."""
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


@dataclass
class Child:
    """One child process with its log file; stopped by PID."""

    name: str
    proc: subprocess.Popen
    log_path: Path | None
    expected_exit: bool = False  # set once we asked it to stop (or it was meant to end)

    @classmethod
    def start(cls, name: str, cmd: Sequence[str], log_dir: Path | None, *, stdout_pipe: bool = False,
              die_with_parent: bool = False, cwd: Path = REPO_ROOT) -> Child:
        """Start ``cmd``; stderr (and stdout unless piped) go to ``log_dir/<name>.log``.

        ``die_with_parent`` uses a pre-exec hook: only safe while this process has one thread.
        """
        log_path = None if log_dir is None else log_dir / f"{name}.log"
        log_file: IO | int = subprocess.DEVNULL if log_path is None else open(log_path, "wb")
        try:
            proc = subprocess.Popen(
                list(cmd), cwd=cwd, stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if stdout_pipe else log_file, stderr=log_file,
                start_new_session=True,  # Ctrl-C reaches fleet-sim only; it stops the children in order
                preexec_fn=_die_with_parent if die_with_parent and sys.platform.startswith("linux") else None,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
            )
        finally:
            if log_file is not subprocess.DEVNULL:
                log_file.close()  # the child holds its own descriptor
        return cls(name, proc, log_path)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc.poll() is None

    def read_line(self, timeout_s: float) -> str | None:
        """One line of the piped stdout within timeout_s (None on timeout or EOF)."""
        if self.proc.stdout is None:
            raise RuntimeError(f"{self.name}: stdout is not piped")
        ready, _, _ = select.select([self.proc.stdout], [], [], max(0.0, timeout_s))
        if not ready:
            return None
        line = self.proc.stdout.readline()
        return line.decode("utf-8", "replace").rstrip("\n") if line else None

    def wait_for_line(self, prefix: str, timeout_s: float) -> str:
        """The first stdout line starting with ``prefix``; RuntimeError if the child exits or time runs out."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.read_line(min(0.25, deadline - time.monotonic()))
            if line is not None and line.startswith(prefix):
                return line
            if line is None and not self.alive():
                raise RuntimeError(f"{self.name} exited with {self.proc.returncode} before printing {prefix!r}"
                                   f"{self.log_tail()}")
        raise RuntimeError(f"{self.name} printed no {prefix!r} line within {timeout_s:.0f} s{self.log_tail()}")

    def stop(self, grace_s: float = STOP_GRACE_S) -> int | None:
        """SIGTERM, wait up to grace_s, then SIGKILL; the exit code (negative: killed by a signal)."""
        self.expected_exit = True
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGTERM)
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, signal.SIGKILL)
                self.proc.wait(5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        return self.proc.returncode

    def log_tail(self, lines: int = 8) -> str:
        if self.log_path is None or not self.log_path.exists():
            return ""
        tail = self.log_path.read_text("utf-8", "replace").splitlines()[-lines:]
        return "".join(f"\n    | {t}" for t in tail)


def start_router(log_dir: Path | None, port: int | None = None, *, die_with_parent: bool = False) -> tuple[Child, str]:
    """``field-router`` on 127.0.0.1 (a free port unless given); returns (child, endpoint) once it listens."""
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    child = Child.start("router", module_cmd("common.router", "--listen", endpoint), log_dir, stdout_pipe=True,
                        die_with_parent=die_with_parent)
    try:
        child.wait_for_line("field-router listening on", ROUTER_READY_S)
    except RuntimeError:
        child.stop()
        raise
    return child, endpoint


# ----------------------------------------------------------------------------- the fleet


@dataclass(frozen=True, slots=True)
class DronePlan:
    uav: str
    seed: int
    mavlink_port: int | None
    view: int | None = None  # view of the shared world of ``seed``; None: the drone's own scene

    @property
    def source(self) -> str:
        return f"synthetic:{self.seed}" + ("" if self.view is None else f":{self.view}")


def agent_command(plan: DronePlan, endpoint: str, args, *, scene_epoch_s: float | None = None,
                  mount_pitch_deg: float | None = None, mount_hfov_deg: float | None = None) -> list[str]:
    cmd = module_cmd("drone_agent.cli", "run", "--uav-id", plan.uav, "--source", plan.source,
                     "--connect", endpoint, "--threads", str(args.threads), "--max-rate", str(args.max_rate),
                     "--duration", str(args.duration + CHILD_SELF_STOP_MARGIN_S))
    if args.weights:
        cmd += ["--weights", args.weights]
    if args.fps:
        cmd += ["--source-fps", str(args.fps)]
    if args.perception_factory:
        cmd += ["--perception-factory", args.perception_factory]
    if plan.mavlink_port is not None:
        cmd += ["--mavlink", f"udpin:127.0.0.1:{plan.mavlink_port}", "--fixed-mount",
                "--pitch", f"{mount_pitch_deg:.6f}", "--hfov", f"{mount_hfov_deg:.6f}"]
    if scene_epoch_s is not None:
        cmd += ["--scene-epoch", f"{scene_epoch_s:.6f}"]
    return cmd


def start_flight_controller(plan: DronePlan):
    """A SimFlightController flying the scene's camera path to the agent's UDP port; returns
    (controller, scene epoch, mount). The epoch is taken just before the controller starts, so the
    agent's scene time and the controller's flight time agree to about a millisecond."""
    from drone_agent.data.synth import SceneStream
    from drone_agent.data.world import SharedWorld
    from drone_agent.sim_fc import SimFlightController, scene_flight

    scene = SceneStream(plan.seed) if plan.view is None else SharedWorld(plan.seed, plan.view)
    path, mount = scene_flight(scene.camera_pose, scene.origin_lat_deg, scene.origin_lon_deg)
    fc = SimFlightController(f"udpout:127.0.0.1:{plan.mavlink_port}", path)
    epoch_s = time.time()
    fc.start()
    return fc, epoch_s, mount


def write_world_zone(path: Path) -> Path:
    """The shared world's scripted zone (drone_agent/data/world.py ZONE_EN) as a ground-station
    zone file in lat/lon of the scene origin."""
    import json

    import numpy as np

    from common.geo import en_to_latlon
    from drone_agent.data.synth import DEFAULT_ORIGIN_LAT_DEG, DEFAULT_ORIGIN_LON_DEG
    from drone_agent.data.world import ZONE_EN

    lat, lon = en_to_latlon(DEFAULT_ORIGIN_LAT_DEG, DEFAULT_ORIGIN_LON_DEG, np.array(ZONE_EN))
    zone = {"name": "river", "polygon": [[round(float(a), 7), round(float(b), 7)] for a, b in zip(lat, lon)]}
    path.write_text(json.dumps({"zones": [zone]}, indent=1) + "\n")
    return path


def check_weights(weights: str | None) -> str | None:
    """None if the real model loads, else why not (run in a child: torch stays out of fleet-sim)."""
    code = ("import sys\n"
            "from common.errors import WeightsError\n"
            "from drone_agent.onboard.loader import load\n"
            "try:\n"
            "    load(sys.argv[1] or None, threads=1)\n"
            "except WeightsError as exc:\n"
            "    print(exc); sys.exit(3)\n")
    try:
        proc = subprocess.run([sys.executable, "-c", code, weights or ""], cwd=REPO_ROOT, capture_output=True,
                              text=True, timeout=300)
    except subprocess.TimeoutExpired:
        return "loading it took over 300 s"
    if proc.returncode == 0:
        return None
    why = (proc.stdout.strip() or proc.stderr.strip().splitlines()[-1:] or ["unknown error"])
    return why if isinstance(why, str) else why[0]


# ----------------------------------------------------------------------------- live summary


@dataclass(slots=True)
class UavView:
    reports: int = 0
    people: int = 0
    located: int = 0
    fps: float = 0.0
    lat_deg: float | None = None
    lon_deg: float | None = None
    gps_fix: bool = False
    camera_ok: bool = False
    link_ok: bool = False
    alive: bool = False
    model_id: str = ""
    last_stamp_ms: int = 0


@dataclass(slots=True)
class Summary:
    uavs: dict[str, UavView] = field(default_factory=dict)
    alerts: list = field(default_factory=list)
    rejected: int = 0  # payloads that did not decode

    def view(self, uav: str) -> UavView:
        return self.uavs.setdefault(uav, UavView())


class FleetWatcher:
    """A Zenoh client subscribed to reports, statuses, liveliness and alerts (FIFO channels,
    drained by ``poll`` in the caller's loop)."""

    def __init__(self, endpoint: str):
        import zenoh

        from common import keys
        from common.zenoh_config import client_config

        self._zenoh = zenoh
        self._keys = keys
        self.session = zenoh.open(client_config(endpoint))
        self._subs = {
            "report": self.session.declare_subscriber(keys.ALL_REPORTS),
            "status": self.session.declare_subscriber(keys.ALL_STATUS),
            "alert": self.session.declare_subscriber(keys.ALL_ALERTS),
            "alive": self.session.liveliness().declare_subscriber(keys.ALL_ALIVE, history=True),
        }
        self.summary = Summary()

    def poll(self, on_alert) -> None:
        from common.errors import FleetError
        from common.report import decode_alert, decode_report, decode_status

        s = self.summary
        for kind, sub in self._subs.items():
            for _ in range(10_000):  # bounded drain
                sample = sub.try_recv()
                if sample is None:
                    break
                try:
                    if kind == "alive":
                        v = s.view(self._keys.parse_uav(sample.key_expr))
                        v.alive = sample.kind == self._zenoh.SampleKind.PUT
                    elif kind == "report":
                        r = decode_report(sample.payload.to_bytes())
                        v = s.view(r.uav)
                        v.reports += 1
                        v.people = len(r.people)
                        v.located = sum(p.lat_deg is not None for p in r.people)
                        v.lat_deg, v.lon_deg, v.gps_fix, v.last_stamp_ms = r.lat_deg, r.lon_deg, r.gps_fix, r.stamp_ms
                    elif kind == "status":
                        st = decode_status(sample.payload.to_bytes())
                        v = s.view(st.uav)
                        v.fps, v.camera_ok, v.link_ok, v.model_id = st.fps, st.camera_ok, st.link_ok, st.model_id
                    else:
                        alert = decode_alert(sample.payload.to_bytes())
                        s.alerts.append(alert)
                        on_alert(alert)
                except FleetError:
                    s.rejected += 1

    def close(self) -> None:
        for sub in self._subs.values():
            with contextlib.suppress(Exception):
                sub.undeclare()
        self.session.close()


def format_summary(summary: Summary, elapsed_s: float, now_ms: int) -> str:
    lines = [f"--- t={elapsed_s:5.1f} s: {len(summary.uavs)} UAVs, {len(summary.alerts)} alerts"
             + (f", {summary.rejected} bad payloads" if summary.rejected else "")]
    for uav in sorted(summary.uavs):
        v = summary.uavs[uav]
        gps = f"{v.lat_deg:.6f},{v.lon_deg:.6f}" if v.lat_deg is not None else "no position"
        age = f"{(now_ms - v.last_stamp_ms) / 1000:.1f} s ago" if v.last_stamp_ms else "never"
        lines.append(f"  {uav:10s} {'alive' if v.alive else 'GONE ':5s} {v.reports:5d} reports (last {age}), "
                     f"{v.fps:4.1f} fps, {v.people:2d} people ({v.located} located), GPS {gps}"
                     f"{'' if v.camera_ok or not v.reports else ', camera LOST'}")
    return "\n".join(lines)


def format_alert(alert) -> str:
    where = f" at {alert.lat_deg:.6f},{alert.lon_deg:.6f}" if alert.lat_deg is not None else ""
    return f"[ALERT {alert.type}] {alert.uav or '-'}: {alert.message}{where}"


# ----------------------------------------------------------------------------- main


DESCRIPTION = """the demo: a router, N simulated drones and the ground station on this machine.

Starts field-router on a free 127.0.0.1 port, the ground station (--db OUT/fleet-sim.db) and N
agents on synthetic scenes, each with a simulated MAVLink flight controller; prints a summary
every 2 s and every alert; stops every child by PID on the way out. Child logs: OUT/fleet-sim/.
Exit codes: 0 done, 1 a child failed, 2 bad flags, 3 no usable model weights."""
EXAMPLES = [
    "fleet-sim --drones 3 --duration 60",
    "fleet-sim --drones 2 --duration 120 --seed 7 --weights drone_agent/weights/dense_joint.pt --out runs/demo",
    "fleet-sim --drones 4 --no-mavlink --fps 5 --max-rate 5",
    "fleet-sim --drones 3 --http 0.0.0.0:8080 --silent-at 30",
    "fleet-sim --drones 2 --separate-scenes --no-events",
]


def drone_count(text: str) -> int:
    n = positive_int(text)
    if n > MAX_DRONES:
        raise argparse.ArgumentTypeError(f"expected an integer in [1, {MAX_DRONES}], got {text}")
    return n


def factory_spec(text: str) -> str:
    if not _FACTORY_RE.fullmatch(text):
        raise argparse.ArgumentTypeError(f"expected MODULE:NAME such as tests.doubles:FakePerception, got {text!r}")
    return text


def build_parser() -> argparse.ArgumentParser:
    p = make_parser(PROG, DESCRIPTION, examples=EXAMPLES)
    p.add_argument("--drones", type=drone_count, default=3, metavar="N", help=f"number of simulated drones, 1 to {MAX_DRONES}")
    p.add_argument("--duration", type=positive_float, default=60.0, metavar="S", help="seconds to run")
    p.add_argument("--seed", type=non_negative_int, default=0, metavar="N", help="scene seed of the first drone; drone i flies seed + i")
    p.add_argument("--weights", metavar="FILE",
                   help="model for every agent (a .onnx.zip model file or a .pt checkpoint); not given: the shipped model file")
    p.add_argument("--no-mavlink", action="store_true", help="no simulated flight controllers: agents use the scene pose")
    # a test hook passed to every agent (e.g. tests.doubles:FakePerception): no real model
    p.add_argument("--perception-factory", metavar="MODULE:NAME", type=factory_spec, help=argparse.SUPPRESS)
    p.add_argument("--threads", type=positive_int, metavar="N",
                   help="perception threads per agent; not given: cores / drones, at least 1")
    p.add_argument("--max-rate", type=positive_float, default=10.0, metavar="HZ", help="reports per second per agent at most")
    p.add_argument("--fps", type=positive_float, metavar="FPS",
                   help="synthetic frames per second per drone at most; not given: the agent's own, 10")
    p.add_argument("--out", type=Path, default=Path("runs"), metavar="DIR", help="folder for fleet-sim.db and logs")
    p.add_argument("--separate-scenes", action="store_true",
                   help="each drone flies its own scene (synthetic:<seed+i>) instead of one shared world; no scripted events")
    p.add_argument("--no-events", action="store_true", help="no zone and no silent drone (the shared world's people stay)")
    p.add_argument("--silent-at", type=positive_float, default=40.0, metavar="S",
                   help="the last drone goes silent (its agent is stopped) this many seconds in (with 2 drones or more)")
    p.add_argument("--http", metavar="HOST:PORT", help="the operator's page; not given: 127.0.0.1 on a free port")
    return p


class _Stop(Exception):
    pass


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads is None:
        args.threads = max(1, (os.cpu_count() or 1) // args.drones)
    out = args.out if args.out.is_absolute() else Path.cwd() / args.out
    log_dir = out / "fleet-sim"
    db_path = out / "fleet-sim.db"
    try:  # before the (slow) model check and before any child starts
        ensure_writable_dir(log_dir, "output folder (--out)")
        if db_path.is_dir():
            raise ConfigError(f"expected {db_path} to be a SQLite file or missing, got a folder")
        http = args.http or f"127.0.0.1:{free_port()}"
        from ground_station.web.server import parse_listen

        http_host, http_port = parse_listen(http)
        if http_port == 0:
            http_port = free_port()
            http = f"{http_host}:{http_port}"
    except ConfigError as exc:
        return fail(PROG, exc, EXIT_USAGE)
    if args.perception_factory is None and args.weights is not None and not Path(args.weights).is_file():
        return fail(PROG, f"the real model cannot be loaded: expected an existing weights file (--weights), got "
                          f"{args.weights}; train or fetch weights (see README), or run with --perception-factory "
                          "tests.doubles:FakePerception for a model-free demo", WEIGHTS_EXIT)
    if args.perception_factory is None:
        print("fleet-sim: checking the model weights ...", flush=True)
        why = check_weights(args.weights)
        if why is not None:
            return fail(PROG, f"the real model cannot be loaded: {why}; train or fetch weights (see README), pass "
                              "--weights W, or run with --perception-factory tests.doubles:FakePerception for a "
                              "model-free demo", WEIGHTS_EXIT)

    def _on_signal(signum, _frame):
        raise _Stop(f"signal {signum}")

    old_handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    children: list[Child] = []
    controllers = []
    watcher = None
    start = time.monotonic()
    failed: list[str] = []
    silenced: list[Child] = []
    exit_code = 0
    try:
        router, endpoint = start_router(log_dir, die_with_parent=True)
        children.append(router)
        print(f"fleet-sim: router {endpoint} (pid {router.pid}); logs in {log_dir}", flush=True)
        shared = not args.separate_scenes
        gs_args = ["--connect", endpoint, "--db", str(db_path), "--http", http]
        if shared:
            gs_args += ["--lying-s", f"{SHARED_LYING_S:g}", "--stale-s", f"{SHARED_STALE_S:g}"]
            if not args.no_events:
                gs_args += ["--zone", str(write_world_zone(log_dir / "zones.json"))]
        gs = Child.start("ground-station", module_cmd("ground_station.cli", *gs_args), log_dir, die_with_parent=True)
        children.append(gs)
        host = f"[{http_host}]" if ":" in http_host else http_host
        print(f"fleet-sim: ground station (pid {gs.pid}), db {db_path}", flush=True)
        print(f"fleet-sim: operator page at http://{host}:{http_port}/", flush=True)
        silent = None  # (child, at_s) of the drone that goes silent
        for i in range(args.drones):
            mavlink_port = None if args.no_mavlink else free_port(socket.SOCK_DGRAM)
            plan = DronePlan(f"uav-{i + 1}", args.seed if shared else args.seed + i, mavlink_port, i if shared else None)
            extra = {}
            if plan.mavlink_port is not None:
                fc, epoch_s, mount = start_flight_controller(plan)
                controllers.append(fc)
                extra = dict(scene_epoch_s=epoch_s, mount_pitch_deg=mount.pitch_deg, mount_hfov_deg=mount.hfov_deg)
            agent = Child.start(plan.uav, agent_command(plan, endpoint, args, **extra), log_dir)
            children.append(agent)
            print(f"fleet-sim: {plan.uav} (pid {agent.pid}) on {plan.source}"
                  + (f", MAVLink on udp {plan.mavlink_port}" if plan.mavlink_port else ", scene pose"), flush=True)
        if shared and not args.no_events and args.drones >= 2 and args.silent_at < args.duration:
            silent = (children[-1], args.silent_at)
        watcher = FleetWatcher(endpoint)
        start = time.monotonic()
        next_summary = start + SUMMARY_PERIOD_S
        while time.monotonic() - start < args.duration:
            watcher.poll(lambda a: print(format_alert(a), flush=True))
            dead = [c for c in children if not c.alive()]
            if dead:
                for c in dead:
                    failed.append(c.name)
                    print(f"fleet-sim: {c.name} (pid {c.pid}) exited with {c.proc.returncode}{c.log_tail()}",
                          file=sys.stderr, flush=True)
                exit_code = 1
                break
            if silent is not None and time.monotonic() - start >= silent[1]:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(silent[0].pid, signal.SIGSTOP)
                print(f"fleet-sim: {silent[0].name} goes silent (its agent is stopped) at t={silent[1]:g} s", flush=True)
                silenced.append(silent[0])
                silent = None
            if time.monotonic() >= next_summary:
                print(format_summary(watcher.summary, time.monotonic() - start, int(time.time() * 1000)), flush=True)
                next_summary += SUMMARY_PERIOD_S
            time.sleep(0.1)  # the loop's tick: poll channels and children ~10 times a second
        else:
            print(f"fleet-sim: {args.duration:g} s done", flush=True)
    except _Stop as exc:
        print(f"fleet-sim: stopping ({exc})", flush=True)
    except RuntimeError as exc:  # a child that did not come up
        print(f"fleet-sim: {exc}", file=sys.stderr, flush=True)
        exit_code = EXIT_RUNTIME
    finally:
        for s in old_handlers:
            signal.signal(s, signal.SIG_IGN)  # a second Ctrl-C must not cut the clean-up short
        if watcher is not None:
            watcher.poll(lambda a: print(format_alert(a), flush=True))
            print(format_summary(watcher.summary, time.monotonic() - start, int(time.time() * 1000)), flush=True)
            watcher.close()
        # the ground station first (so it records no "lost" alerts for the drones we stop), then
        # the agents, then the router
        order = [c for c in children if c.name == "ground-station"] + \
                [c for c in children if c.name not in ("ground-station", "router")] + \
                [c for c in children if c.name == "router"]
        for c in silenced:  # stopped on purpose: let it go on, so it can stop cleanly
            with contextlib.suppress(ProcessLookupError):
                os.kill(c.pid, signal.SIGCONT)
        for c in order:
            was_alive = c.alive()
            code = c.stop()
            if was_alive and code not in (0, None) and c.name not in failed:
                print(f"fleet-sim: {c.name} (pid {c.pid}) stopped with exit code {code}{c.log_tail(4)}",
                      file=sys.stderr, flush=True)
                exit_code = exit_code or 1
        for fc in controllers:
            fc.stop()
        for s, h in old_handlers.items():
            signal.signal(s, h)
    print(f"fleet-sim: stopped {len(children)} processes; exit {exit_code}", flush=True)
    return exit_code


if __name__ == "__main__":
    sys.exit(main())
