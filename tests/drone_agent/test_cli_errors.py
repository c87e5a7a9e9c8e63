"""Every expected fault of drone-agent run / synth / export / quantize is one line on stderr,
``drone-agent <sub>: ...``, with its exit code (2 usage, 3 weights), before any long work; and
the helps show defaults and examples."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from drone_agent.cli import main as cli_main
from drone_agent.data.synth_cli import generate

REPO = Path(__file__).resolve().parents[2]
RUN = ["run", "--uav-id", "d1", "--source", "synthetic:1", "--connect", "tcp/127.0.0.1:7447"]
FAKE = ["--perception-factory", "tests.doubles:FakePerception"]
SYNTH = ["synth", "--out", "{tmp}/s", "--videos", "1", "--frames", "1", "--seed", "0"]
EXPORT = ["export", "--out", "{tmp}/m.onnx"]
QUANT = ["quantize", "--data", "{data}", "--out", "{tmp}/q.pt"]


def _with(base: list[str], flag: str, value: str | None = None) -> list[str]:
    """``base`` with ``flag`` set to ``value`` (replaced if present, added if not)."""
    argv = list(base)
    if flag in argv:
        i = argv.index(flag)
        if value is None:
            del argv[i:i + 2]
        else:
            argv[i + 1] = value
        return argv
    return argv + [flag] + ([] if value is None else [value])


CASES = [
    # synth
    (_with(SYNTH, "--out", "{file}/x"), 2, "is a file, not a folder"),
    (_with(SYNTH, "--out", "{file}"), 2, "is a file, not a folder"),
    (_with(SYNTH, "--videos", "0"), 2, "argument --videos: expected an integer >= 1, got 0"),
    (_with(SYNTH, "--frames", "0"), 2, "argument --frames: expected an integer >= 1, got 0"),
    (_with(SYNTH, "--frames", "two"), 2, "argument --frames: expected an integer >= 1, got 'two'"),
    (_with(SYNTH, "--seed", "-1"), 2, "argument --seed: expected an integer >= 0"),
    (_with(SYNTH, "--size", "3x"), 2, "argument --size: expected a size WxH"),
    (_with(SYNTH, "--size", "10x10"), 2, "argument --size: expected a size between 64x64 and 8192x8192"),
    (_with(SYNTH, "--fps", "0"), 2, "argument --fps: expected a number > 0"),
    (_with(SYNTH, "--workers", "0"), 2, "argument --workers: expected an integer >= 1"),
    (_with(SYNTH, "--split", "val"), 2, "argument --split: invalid choice"),
    (_with(SYNTH, "--out"), 2, "the following arguments are required: --out"),
    (SYNTH + ["--bogus"], 2, "unrecognized arguments: --bogus"),
    # export
    (_with(EXPORT, "--out", "{file}/x.onnx"), 2, "is a file, not a folder"),
    (_with(EXPORT, "--out", "{tmp}"), 2, "which is a folder"),
    (EXPORT + ["--weights", "{tmp}/none.pt"], 3, "expected a checkpoint file, got missing path"),
    (EXPORT + ["--weights", "{junk}"], 3, "expected a torch checkpoint at"),
    (_with(EXPORT, "--out", "{junk}") + ["--weights", "{junk}"], 2, "expected --out to differ from the checkpoint"),
    (EXPORT + ["--size", "big"], 2, "argument --size: expected --size WxH"),
    (EXPORT + ["--size", "0x5"], 2, "argument --size: expected a positive --size"),
    (EXPORT + ["--opset", "5"], 2, "argument --opset: expected an ONNX opset from 11 to 20, got 5"),
    # quantize
    (_with(QUANT, "--data", "{tmp}/nope"), 2, "expected a data set directory"),
    (_with(QUANT, "--data", "{file}"), 2, "expected a data set directory"),
    (_with(QUANT, "--data", "{empty}"), 2, "expected label files under"),
    (_with(QUANT, "--out", "{file}/q.pt"), 2, "is a file, not a folder"),
    (_with(QUANT, "--out", "{tmp}"), 2, "which is a folder"),
    (QUANT + ["--weights", "{tmp}/none.pt"], 3, "expected a checkpoint file, got missing path"),
    (QUANT + ["--weights", "{junk}"], 3, "expected a torch checkpoint at"),
    (_with(QUANT, "--out", "{junk}") + ["--weights", "{junk}"], 2, "expected --out to differ from the input checkpoint"),
    (QUANT + ["--frames", "0"], 2, "argument --frames: expected an integer >= 1"),
    (QUANT + ["--threads", "0"], 2, "argument --threads: expected an integer >= 1"),
    # run
    (_with(RUN, "--uav-id", "Bad!"), 2, "uav id: expected uav id of 1-32 characters"),
    (_with(RUN, "--source", "{tmp}/no/such/video.mp4") + FAKE, 2, "expected a camera index, a stream URL"),
    (_with(RUN, "--source", "{file}") + FAKE, 2, "expected a video file OpenCV can open"),
    (_with(RUN, "--source", "synthetic:abc") + FAKE, 2, "expected synthetic:SEED with a non-negative integer seed"),
    (_with(RUN, "--connect", "bogus"), 2, "expected connect endpoint like tcp/HOST:PORT, got 'bogus'"),
    (_with(RUN, "--connect"), 2, "connect"),  # a client needs a router endpoint
    (RUN + ["--max-rate", "-1"], 2, "argument --max-rate: expected a number > 0, got -1"),
    (RUN + ["--max-rate", "nan"], 2, "argument --max-rate: expected a number > 0, got nan"),
    (RUN + ["--min-conf", "2"], 2, "argument --min-conf: expected a number in [0, 1], got 2"),
    (RUN + ["--threads", "0"], 2, "argument --threads: expected an integer >= 1"),
    (RUN + ["--baud", "-9600"], 2, "argument --baud: expected an integer >= 1"),
    (RUN + ["--lat", "91", "--lon", "0", "--alt-agl", "10"], 2, "argument --lat: expected a number in [-90, 90]"),
    (RUN + ["--lat", "1"], 2, "expected lat, lon and alt-agl all given or all omitted"),
    (RUN + ["--alt-agl", "0"], 2, "argument --alt-agl: expected a number > 0"),
    (RUN + ["--pitch", "0"], 2, "argument --pitch: expected a number in (0, 90], got 0"),
    (RUN + ["--hfov", "180"], 2, "argument --hfov: expected a number in (0, 180), got 180"),
    (RUN + ["--heading", "400"], 2, "argument --heading: expected a number in [-360, 360]"),
    (RUN + ["--duration", "0"], 2, "argument --duration: expected a number > 0"),
    (RUN + ["--source-fps", "-5"], 2, "argument --source-fps: expected a number > 0"),
    (RUN + ["--status-period", "0"], 2, "argument --status-period: expected a number > 0"),
    (RUN + ["--scene-epoch", "inf"], 2, "argument --scene-epoch: expected a finite number"),
    (RUN + ["--mavlink", "bogus"] + FAKE, 2, "expected udpin:HOST:PORT"),
    (RUN + ["--mavlink", "udpin:127.0.0.1:99999"] + FAKE, 2, "with a port 0-65535"),
    (RUN + ["--user-password-file", "{tmp}/none"], 2, "expected user:password file to be an existing file"),
    (RUN + ["--tls-root-ca", "{tmp}/none.pem"], 2, "expected TLS root CA to be an existing file"),
    (RUN + ["--config", "{tmp}/none.json5"] + FAKE, 2, "expected an existing zenoh json5 config file"),
    (RUN + ["--lease-ms", "-5"], 2, "expected lease_ms in"),
    (RUN + ["--perception-factory", "no_such_module_x:F"], 2, "expected an importable perception factory"),
    (RUN + ["--perception-factory", "no-colon"], 2, "expected a perception factory as module:name"),
    (RUN + ["--perception-factory", "tests.doubles:NoWeightsPerception"], 3, "no usable model weights"),
    (RUN + ["--weights", "{tmp}/none.pt"], 3, "no usable model weights: expected a model file (.onnx.zip) or a torch checkpoint (.pt), got missing path"),
    (RUN + ["--bogus", "1"], 2, "unrecognized arguments: --bogus 1"),
]


@pytest.fixture(scope="module")
def places(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("cli")
    (root / "file").write_text("a regular file\n")
    (root / "junk.pt").write_bytes(b"not a checkpoint")
    (root / "empty").mkdir()
    generate(root / "data", videos=1, frames=1, seed=0, size=(64, 64), show_progress=False)
    return {"tmp": str(root / "t"), "file": str(root / "file"), "junk": str(root / "junk.pt"),
            "empty": str(root / "empty"), "data": str(root / "data")}


def _one_line(err: str, prefix: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(prefix), err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.parametrize("argv, code, message", CASES, ids=[" ".join(c[0][:1] + c[0][-2:]) for c in CASES])
def test_each_expected_fault_is_one_line(argv, code, message, places, capsys):
    os.makedirs(places["tmp"], exist_ok=True)
    argv = [a.format(**places) for a in argv]
    assert cli_main(argv) == code
    line = _one_line(capsys.readouterr().err, f"drone-agent {argv[0]}: ")
    assert message.format(**places) in line


def test_an_unknown_command_is_one_line(capsys):
    assert cli_main(["nope"]) == 2
    assert "invalid choice: 'nope'" in _one_line(capsys.readouterr().err, "drone-agent: ")
    assert cli_main([]) == 2
    assert "required: COMMAND" in _one_line(capsys.readouterr().err, "drone-agent: ")


@pytest.mark.parametrize("argv, expect", [(["--version"], "drone-agent "), (["run", "--version"], "drone-agent run "),
                                          (["synth", "--version"], "drone-agent synth ")])
def test_version(argv, expect, capsys):
    assert cli_main(argv) == 0
    out = capsys.readouterr().out.strip()
    assert out.startswith(expect) and len(out.splitlines()) == 1


@pytest.mark.parametrize("command, default", [("run", "(default: 10.0)"), ("synth", "(default: 960x544)"),
                                              ("export", "(default: 17)"), ("quantize", "(default: 32)")])
def test_helps_show_defaults_and_examples(command, default, capsys):
    assert cli_main([command, "--help"]) == 0
    out = capsys.readouterr().out
    assert default in out and f"examples:\n  drone-agent {command} " in out
    assert "perception-factory" not in out and "perception_factory" not in out


# ----------------------------------------------------------------------------- as a process

CONSOLE_SCRIPT = Path(sys.executable).parent / "drone-agent"


def _agent(*argv: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run([str(CONSOLE_SCRIPT), *argv], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "PYTHONPATH": ""})


@pytest.mark.skipif(not CONSOLE_SCRIPT.is_file(), reason="the drone-agent console script is not installed")
def test_console_script_finds_the_test_hook_in_the_current_folder():
    proc = _agent(*RUN, "--perception-factory", "tests.doubles:NoWeightsPerception")
    assert proc.returncode == 3, proc.stderr  # the double was imported (a missing module would be 2)
    assert "no usable model weights" in _one_line(proc.stderr, "drone-agent run: ")


@pytest.mark.skipif(not CONSOLE_SCRIPT.is_file(), reason="the drone-agent console script is not installed")
def test_console_script_error_is_one_line_with_logging_on():
    proc = _agent(*RUN, "--perception-factory", "no_such_module_x:F")
    assert proc.returncode == 2
    assert "No module named 'no_such_module_x'" in _one_line(proc.stderr, "drone-agent run: ")
