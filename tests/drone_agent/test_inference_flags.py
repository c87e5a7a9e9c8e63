"""--input-size, --tiles and --tile-overlap of `detect`, `run` and `evaluate`: one-line refusals of
bad values, and the settings reaching the perception factory (and AgentConfig)."""

from __future__ import annotations

import argparse
import json
import threading

import cv2
import numpy as np
import pytest

from common.errors import ConfigError
from common.zenoh_config import ZenohSettings
from drone_agent.cli import main as cli_main
from drone_agent.config import AgentConfig
from drone_agent.inference import load_options
from drone_agent.perception.tiling import Tiling
from drone_agent.run import add_arguments, config_from_args, run_agent
from tests.doubles import FakeNode, FakePerception

LOADS: list[dict] = []  # keyword arguments of each load of the recording double


def recording_factory(weights=None, **kw):
    """Test double of Perception.load: records its keyword arguments, then acts as FakePerception."""
    LOADS.append(kw)
    return FakePerception(weights)


FACTORY = ["--perception-factory", f"{__name__}:recording_factory"]

BAD = [
    (["--tiles", "2"], "argument --tiles: expected COLSxROWS (e.g. 2x2) with integers in [1, 8], got '2'"),
    (["--tiles", "0x2"], "argument --tiles: expected COLSxROWS (e.g. 2x2) with integers in [1, 8], got 0x2"),
    (["--tiles", "9x1"], "got 9x1"),
    (["--tiles", "axb"], "got 'axb'"),
    (["--tiles", "2x2x2"], "got '2x2x2'"),
    (["--tiles", "-1x2"], "argument --tiles: expected one argument"),  # argparse takes it for an option
    (["--input-size", "961x544"], "argument --input-size: expected WxH (e.g. 1280x736) with integers in [32, 4096] "
                                  "that are multiples of 32, got 961x544"),
    (["--input-size", "960"], "got '960'"),
    (["--tiles", "2x2", "--tile-overlap", "0.9"], "argument --tile-overlap: expected a number in [0, 0.5], got 0.9"),
]


def _argparse_exit(argv) -> int:
    try:
        return cli_main(argv)
    except SystemExit as exc:
        return int(exc.code or 0)


@pytest.mark.parametrize("extra, words", BAD, ids=[" ".join(b[0]) for b in BAD])
@pytest.mark.parametrize("command", ["detect", "run", "evaluate"])
def test_bad_values_are_one_line_exit_2(tmp_path, capsys, command, extra, words):
    LOADS.clear()
    base = {
        "detect": ["detect", "--source", "synthetic:1", "--out", str(tmp_path / "o"), *FACTORY],
        "run": ["run", "--uav-id", "d1", "--source", "synthetic:1", "--connect", "tcp/127.0.0.1:7447", *FACTORY],
        "evaluate": ["evaluate", "--data", str(tmp_path), "--json", str(tmp_path / "r.json")],
    }[command]
    assert _argparse_exit([*base, *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"drone-agent {command}: ") and words in err[0], err
    assert LOADS == [] and not (tmp_path / "o").exists()


def test_detect_hands_the_settings_to_the_factory(tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((96, 128, 3), np.uint8))
    LOADS.clear()
    assert cli_main(["detect", "--source", str(tmp_path / "a.png"), "--out", str(tmp_path / "o"), *FACTORY,
                     "--input-size", "640x384", "--tiles", "2x3", "--tile-overlap", "0.3"]) == 0
    assert LOADS == [{"threads": 2, "input_wh": (640, 384), "tiling": Tiling(2, 3, 0.3)}]
    LOADS.clear()
    assert cli_main(["detect", "--source", str(tmp_path / "a.png"), "--out", str(tmp_path / "p"), *FACTORY]) == 0
    assert LOADS == [{"threads": 2}]  # nothing asked for: nothing passed
    line = json.loads((tmp_path / "p" / "detections.jsonl").read_text().splitlines()[0])
    assert line["frame_wh"] == [128, 96]


def test_run_keeps_the_settings_in_its_config_and_hands_them_to_the_factory():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--uav-id", "d1", "--source", "synthetic:1", "--connect", "tcp/127.0.0.1:7447",
                              "--tiles", "3x2", "--input-size", "1280x736", *FACTORY])
    config = config_from_args(args)
    assert (config.tiles, config.input_wh, config.tile_overlap) == ((3, 2), (1280, 736), 0.2)
    stop = threading.Event()
    stop.set()
    LOADS.clear()
    assert run_agent(config, stop, node=FakeNode()) == 0
    assert LOADS == [{"threads": 2, "input_wh": (1280, 736), "tiling": Tiling(3, 2, 0.2)}]


@pytest.mark.parametrize("kw", [{"tiles": (0, 2)}, {"tiles": (2,)}, {"tiles": (2, 2), "tile_overlap": 0.7},
                                {"input_wh": (100, 64)}])
def test_agent_config_refuses_bad_settings(kw):
    with pytest.raises(ConfigError):
        AgentConfig(uav_id="d1", source="0", zenoh=ZenohSettings(connect=("tcp/127.0.0.1:7447",)), **kw)


def test_load_options():
    assert load_options(None, None) == {}
    assert load_options((960, 544), (1, 1), 0.1) == {"input_wh": (960, 544), "tiling": Tiling(1, 1, 0.1)}
    with pytest.raises(ConfigError):
        load_options((960, 543), None)
