"""scripts/diag_label_extent.py end to end on a small set written by the generator."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import pytest

from drone_agent.data.synth_cli import generate
from tests.scripts import load_script

diag = load_script("diag_label_extent")


@pytest.fixture(scope="module")
def data_root(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("extent")
    generate(out, videos=2, frames=8, seed=3, size=(480, 272), split="test", show_progress=False)
    return out


def run(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["diag_label_extent.py", *map(str, args)])
    rc = diag.main()
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_labels_mostly_match_what_is_seen_and_the_table_is_written(monkeypatch, capsys, data_root, tmp_path):
    rc, out, _ = run(monkeypatch, capsys, "--data", data_root, "--frames", 3, "--min-height", 0,
                     "--json", tmp_path / "t.json", "--png", tmp_path / "g.png")
    table = json.loads((tmp_path / "t.json").read_text())["bands"]
    assert rc == 0 and "all" in out and table["all"]["people"] > 0
    assert 0.5 < table["all"]["label_seen_iou50"] <= 1.0 and table["all"]["unseen"] < 0.5


def test_nothing_is_seen_at_the_largest_contrast(monkeypatch, capsys, data_root, tmp_path):
    rc, _, _ = run(monkeypatch, capsys, "--data", data_root, "--frames", 2, "--contrast", 255, "--json", tmp_path / "t.json")
    row = json.loads((tmp_path / "t.json").read_text())["bands"]["all"]
    assert rc == 0 and row["unseen"] == 1.0 and row["label_seen_iou50"] == 0.0


def test_a_set_whose_labels_do_not_re_render_is_refused(monkeypatch, capsys, data_root, tmp_path):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(data_root, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["videos"][0]["seed"] += 1  # another scene than the one written
    (copy / "manifest.json").write_text(json.dumps(manifest))
    rc, _, err = run(monkeypatch, capsys, "--data", copy, "--frames", 2)
    assert rc == 2 and "re-rendered labels" in err


def test_grid_tiles(tmp_path):
    from drone_agent.training.tiles import box_tile, tile_grid
    import numpy as np

    img = np.full((100, 200, 3), 90, np.uint8)
    t = box_tile(img, [(np.array([10, 10, 30, 60]), (0, 255, 0)), (np.array([190, 90, 199, 99]), (0, 0, 255))], "x")
    assert t.shape == (142, 132, 3) and (t[..., 1] == 255).any() and (t[..., 2] == 255).any()
    grid = tile_grid([t] * 5, 2)
    assert grid.shape == (3 * 142, 2 * 132, 3) and not grid[2 * 142:, 132:].any()
    assert cv2.imencode(".png", grid)[0]
