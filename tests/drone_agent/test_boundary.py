"""The drone's runtime never imports training code: `drone-agent run` and `detect` (and what they load)
import nothing of drone_agent.training, nor the training-side libraries; and the packages have no import
circles."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
ON_BOARD = ["drone_agent/run.py", "drone_agent/detect.py", "drone_agent/annotate.py", "drone_agent/node.py",
            "drone_agent/sources.py", "drone_agent/telemetry.py", "drone_agent/config.py", "drone_agent/cli.py",
            "drone_agent/inference.py",
            *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "drone_agent" / "perception").glob("*.py")),
            *sorted(str(p.relative_to(ROOT)) for p in (ROOT / "drone_agent" / "onboard").glob("*.py"))]
TRAINING_LIBRARIES = ("matplotlib", "pycocotools", "onnx")


def _imports(path: Path) -> set[str]:
    """Every module a file imports, at the top or inside functions (absolute names)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("rel", ON_BOARD)
def test_on_board_modules_import_no_training_code(rel):
    found = {m for m in _imports(ROOT / rel) if m.startswith("drone_agent.training") or m.split(".")[0] in TRAINING_LIBRARIES}
    assert not found, f"{rel} imports {sorted(found)}"


def test_run_and_detect_load_the_model_without_importing_training_code():
    code = (
        "import sys, numpy as np\n"
        "from drone_agent.cli import build_parser\n"
        "build_parser('run'); build_parser('detect')\n"
        "import drone_agent.run, drone_agent.detect\n"
        "from drone_agent.run import load_perception_factory\n"
        "p = load_perception_factory(None)(None, threads=1)\n"
        "p(np.zeros((96, 128, 3), np.uint8))\n"
        "bad = sorted(m for m in sys.modules if m.startswith('drone_agent.training') or m.split('.')[0] in %r + ('torch',))\n"
        "print(' '.join(bad))\n" % (TRAINING_LIBRARIES,)
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip() == "", f"the on-board path imported {out.stdout.strip()}"


def _module_graph() -> dict[str, set[str]]:
    graph = {}
    for pkg in ("common", "drone_agent", "ground_station"):
        for path in (ROOT / pkg).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            graph[name] = {m for m in _imports(path) if m.split(".")[0] in ("common", "drone_agent", "ground_station")}
    return {k: {m for m in v if m in graph and m != k} for k, v in graph.items()}


def test_no_import_circles():
    graph = _module_graph()
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycle = path[path.index(nxt):] + [nxt]
                raise AssertionError("import circle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    assert len(graph) > 40  # the walk saw the packages
    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
