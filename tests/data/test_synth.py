"""Synthetic scenes: determinism, pose/pixel consistency, layout read back, COCO conversion, person sizes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from pycocotools.coco import COCO

from common.actions import PRIMARY, SECONDARY
from common.errors import ConfigError
from common.geo import CameraPose, ground_to_pixel
from drone_agent.data.convert import convert
from drone_agent.data.okutama import DataSet, image_id, make_label
from drone_agent.data.synth import ALT_RANGE_M, PITCH_RANGE_DEG, SceneStream
from drone_agent.data.synth_cli import generate, parse_size, single_action, video_seed


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    """2 videos x 30 frames, as `drone-agent synth` writes them."""
    out = tmp_path_factory.mktemp("synth")
    manifest = generate(out, videos=2, frames=30, seed=11, size=(320, 192), split="auto", show_progress=False)
    return out, manifest


def _files(root, pattern):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob(pattern))}


def test_sample_reads_back_through_dataset_open(sample):
    root, manifest = sample
    ds = DataSet.open(root)
    assert [v.name for v in ds.videos] == ["synth.0000", "synth.0001"] and ds.skipped == 0
    assert manifest["seed"] == 11 and manifest["version"] and manifest["parameters"]["size"] == [320, 192]
    for video in ds.videos:
        assert len(video.frame_paths) == 30 and video.frame_wh == (320, 192)
        assert len(video.poses) == 30 and [p["frame"] for p in video.poses] == list(range(30))
        tracks = {lb.track_id for k in video.labels for lb in video.labels[k]}
        assert tracks <= {p["track"] for pose in video.poses for p in pose["people"]}
    single = DataSet.open(root, label_set="SingleActionTrackingLabels")
    assert all(len(lb.actions) == 1 for v in single.videos for k in v.labels for lb in v.labels[k])


def test_sample_converts_to_coco_that_pycocotools_loads(sample, tmp_path):
    root, _ = sample
    coco = convert(root, tmp_path / "gt.json")
    gt = COCO(str(tmp_path / "gt.json"))
    assert len(gt.getImgIds()) == 60 and gt.getCatIds() == [1]
    ds = DataSet.open(root)
    visible = sum(not lb.lost for v in ds.videos for k in v.labels for lb in v.labels[k])
    assert len(gt.getAnnIds()) == visible == len(coco["annotations"])
    ann = gt.loadAnns(gt.getAnnIds())[0]
    assert {"track_id", "occluded", "actions", "bbox", "area"} <= set(ann) and ann["iscrowd"] == 0
    assert image_id(1, 0) in gt.getImgIds()
    # the test split keeps the ids it has in the whole set
    test_ids = {im["id"] for im in convert(root, tmp_path / "t.json", split="test")["images"]}
    assert test_ids <= set(gt.getImgIds())


def test_generator_is_deterministic_and_seeds_differ(tmp_path):
    runs = []
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        generate(tmp_path / name, videos=1, frames=8, seed=seed, size=(256, 160), show_progress=False)
        runs.append({k: v for pat in ("*.txt", "*.jsonl", "*.jpg") for k, v in _files(tmp_path / name, pat).items()})
    assert runs[0] == runs[1]
    assert runs[0].keys() == runs[2].keys() and runs[0] != runs[2]
    labels = [r["Labels/MultiActionLabels/256x160/synth.0000.txt"] for r in runs]
    poses = [r["Poses/synth.0000.jsonl"] for r in runs]
    assert labels[0] != labels[2] or poses[0] != poses[2]


def test_camera_pose_is_a_pure_function_of_seed_and_time():
    a, b = SceneStream(3, (320, 192)), SceneStream(3, (320, 192))
    b.advance_to(0.0)
    b.advance_to(4.0)
    for t in (0.0, 1.3, 4.0, 100.0):
        assert a.camera_pose(t) == b.camera_pose(t)
    assert SceneStream(4, (320, 192)).camera_pose(1.0) != a.camera_pose(1.0)
    with pytest.raises(ValueError, match="non-decreasing"):
        b.advance_to(1.0)


def test_stored_ground_positions_project_into_their_boxes(sample):
    root, _ = sample
    checked = 0
    for video in DataSet.open(root).videos:
        for k, pose_rec in enumerate(video.poses):
            fields = ("east_m", "north_m", "alt_m", "heading_deg", "pitch_deg", "hfov_deg", "width", "height", "roll_deg")
            pose = CameraPose(**{f: pose_rec[f] for f in fields})
            ground = {p["track"]: (p["east_m"], p["north_m"]) for p in pose_rec["people"]}
            for lb in video.labels[k]:
                x0, y0, x1, y1 = lb.xyxy
                if lb.lost or x0 <= 0 or y0 <= 0 or x1 >= pose.width or y1 >= pose.height:
                    continue
                (u, v), = ground_to_pixel(pose, np.array([ground[lb.track_id]]))[0]
                assert x0 - 1.5 <= u <= x1 + 1.5 and y0 - 1.5 <= v <= y1 + 1.5, (video.name, k, lb)
                checked += 1
    assert checked > 20


def test_person_heights_span_small_to_large_and_actions_and_views_vary():
    heights, primaries, secondaries, pitches, alts, counts = [], set(), set(), [], [], []
    for seed in range(12):
        stream = SceneStream(1000 + seed, (960, 544), jpeg_roundtrip=False)
        for k in range(16):
            frame = stream.advance_to(k * 1.5)
            visible = [lb for lb in frame.labels if not lb.lost]
            counts.append(len(visible))
            heights += [lb.xyxy[3] - lb.xyxy[1] for lb in visible]
            primaries |= {PRIMARY[lb.primary] for lb in visible}
            secondaries |= {SECONDARY[lb.secondary] for lb in visible if lb.secondary < len(SECONDARY)}
            pitches.append(frame.pose.pitch_deg)
            alts.append(frame.pose.alt_m)
            assert frame.image.shape == (544, 960, 3) and frame.image.dtype == np.uint8
    heights = np.array(heights)
    assert (heights < 16).sum() > 10 and (heights > 32).sum() > 10 and ((heights >= 16) & (heights <= 32)).sum() > 10
    assert heights.min() >= 3 and heights.max() <= 120
    assert primaries == set(PRIMARY)
    assert len(secondaries) >= 5
    assert min(counts) == 0 or max(counts) <= 14
    assert ALT_RANGE_M[0] <= min(alts) and max(alts) <= ALT_RANGE_M[1] and max(alts) - min(alts) > 15
    assert PITCH_RANGE_DEG[0] <= min(pitches) and max(pitches) <= PITCH_RANGE_DEG[1] and max(pitches) - min(pitches) > 20


def test_people_leave_the_view_and_are_labelled_lost():
    lost_seen = visible_seen = 0
    for seed in range(4):
        stream = SceneStream(seed, (320, 192), jpeg_roundtrip=False)
        for k in range(40):
            frame = stream.advance_to(k * 0.5)
            for lb in frame.labels:
                x0, y0, x1, y1 = lb.xyxy
                assert x0 < x1 and y0 < y1
                if lb.lost:
                    lost_seen += 1
                else:
                    visible_seen += 1
                    assert 0 <= x0 and 0 <= y0 and x1 <= 320 and y1 <= 192
            assert set(frame.ground_en) >= {lb.track_id for lb in frame.labels}
    assert lost_seen > 0 and visible_seen > lost_seen


@pytest.mark.parametrize("text, wh", [("960x544", (960, 544)), ("320X192", (320, 192))])
def test_parse_size(text, wh):
    assert parse_size(text) == wh


@pytest.mark.parametrize("text", ["", "960", "axb", "10x10", "960x544x3"])
def test_parse_size_rejects(text):
    with pytest.raises(ConfigError):
        parse_size(text)


@pytest.mark.parametrize(
    "actions, single",
    [((), ()), (("Walking",), ("Walking",)), (("Walking", "Carrying"), ("Carrying",)), (("Sitting", "Hand Shaking"), ("Hand Shaking",))],
)
def test_single_action_labels(actions, single):
    assert single_action(make_label(1, (0, 0, 1, 1), 0, actions)).actions == single


def test_video_seeds_are_distinct_and_stable():
    seeds = [video_seed(1, i) for i in range(50)]
    assert len(set(seeds)) == 50 and seeds[:3] == [video_seed(1, i) for i in range(3)] and video_seed(2, 0) != seeds[0]


def test_generate_rejects_bad_arguments(tmp_path):
    for kwargs in ({"videos": -1}, {"split": "val"}, {"fps": 0.0}):
        args = {"videos": 1, "frames": 1, "seed": 0, "show_progress": False} | kwargs
        with pytest.raises(ConfigError):
            generate(tmp_path, **args)
    manifest = generate(tmp_path, videos=0, frames=0, seed=0, show_progress=False)
    assert manifest["videos"] == [] and json.loads((tmp_path / "manifest.json").read_text())["split"] == {}


def test_synth_command_writes_a_set(tmp_path, capsys):
    from drone_agent.cli import main as cli_main

    out = tmp_path / "s"
    assert cli_main(["synth", "--out", str(out), "--videos", "1", "--frames", "2", "--seed", "3", "--size", "64x64",
                     "--split", "test"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["parameters"]["size"] == [64, 64] and manifest["split"] == {"synth.0000": "test"}
    assert "wrote 1 videos x 2 frames" in capsys.readouterr().out


@pytest.mark.parametrize("flag, value", [("--videos", "0"), ("--frames", "0"), ("--size", "32x32"), ("--fps", "-1")])
def test_synth_command_refuses_nonsense_in_one_line(tmp_path, capsys, flag, value):
    from drone_agent.cli import main as cli_main

    argv = ["synth", "--out", str(tmp_path / "s"), "--videos", "1", "--frames", "1", "--seed", "0", flag, value]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"drone-agent synth: argument {flag}: expected")
    assert not (tmp_path / "s").exists()


def test_an_empty_scene_writes_frames_without_people(tmp_path):
    # seed 5's crowd is empty at the start (found once by search; the assertion below guards it)
    manifest = generate(tmp_path, videos=1, frames=3, seed=0, size=(160, 96), show_progress=False)
    assert manifest["videos"][0]["frames"] == 3
    stream = SceneStream(5, (160, 96), jpeg_roundtrip=False)
    frame = stream.advance_to(0.0)
    assert frame.labels == () and frame.ground_en == {} and frame.image.shape == (96, 160, 3)
    from drone_agent.data.okutama import write_label_file

    write_label_file(tmp_path / "Labels" / "MultiActionLabels" / "160x96" / "synth.0000.txt", frame.labels)
    video = DataSet.open(tmp_path).videos[0]
    assert all(video.labels[k] == () for k in range(3)) and len(video.poses) == 3


def test_visible_extent_lies_in_the_label_and_leaves_the_frame_unchanged():
    """The measurement reads the drawing, it does not change it; what is seen lies inside the label."""
    ious, seen_people = [], 0
    for seed in (5, 6, 7):
        plain = SceneStream(seed, (480, 272), jpeg_roundtrip=False)
        measured = SceneStream(seed, (480, 272), jpeg_roundtrip=False, visible_contrast=24)
        for k in range(4):
            a, b = plain.advance_to(k * 2.0), measured.advance_to(k * 2.0)
            assert np.array_equal(a.image, b.image) and a.labels == b.labels and a.visible == {}
            assert set(b.visible) == {lb.track_id for lb in b.labels}
            for lb in b.labels:
                box = b.visible.get(lb.track_id)
                if lb.lost or box is None:
                    continue
                seen_people += 1
                x0, y0, x1, y1 = lb.xyxy
                assert x0 - 1 <= box[0] < box[2] <= x1 + 1 and y0 - 1 <= box[1] < box[3] <= y1 + 1
                inter = (box[2] - box[0]) * (box[3] - box[1])
                ious.append(inter / ((x1 - x0) * (y1 - y0)))
    assert seen_people > 10 and np.median(ious) > 0.6


def test_nothing_is_seen_above_the_largest_contrast():
    frame = SceneStream(6, (480, 272), jpeg_roundtrip=False, visible_contrast=255).advance_to(0.0)
    assert any(not lb.lost for lb in frame.labels) and all(v is None for v in frame.visible.values())


def _photo_folder(root, places=("field", "park"), per_place=2):
    """Background photos made here: textured noise, one colour per place."""
    rng = np.random.default_rng(5)
    for k, place in enumerate(places):
        (root / place).mkdir(parents=True)
        for i in range(per_place):
            img = np.clip(rng.normal(90 + 40 * k, 25, (120, 160, 3)), 0, 255).astype(np.uint8)
            cv2.imwrite(str(root / place / f"{i}.jpg"), img)
    return root


def test_a_ground_photo_becomes_the_ground_and_keeps_labels_exact():
    photo = np.zeros((300, 400, 3), np.uint8)
    photo[:] = (40, 200, 40)  # a green field no procedural ground has
    a = SceneStream(4, (320, 192), ground_photo=photo).advance_to(1.0)
    b = SceneStream(4, (320, 192), ground_photo=photo).advance_to(1.0)
    plain = SceneStream(4, (320, 192)).advance_to(1.0)
    assert np.array_equal(a.image, b.image) and a.labels == b.labels  # deterministic
    assert a.pose == plain.pose and [lb.track_id for lb in a.labels] == [lb.track_id for lb in plain.labels]
    green = cv2.cvtColor(a.image, cv2.COLOR_BGR2HSV)[..., 0]
    assert np.median(green) > 45 and np.median(cv2.cvtColor(plain.image, cv2.COLOR_BGR2HSV)[..., 0]) != np.median(green)


def test_held_out_places_carry_only_the_test_videos(tmp_path):
    photos = _photo_folder(tmp_path / "bg")
    manifest = generate(tmp_path / "s", videos=10, frames=1, seed=2, size=(96, 64), show_progress=False,
                        backgrounds=photos, hold_out=("park",))
    for entry in manifest["videos"]:
        place = entry["background"].split("/")[-2]
        assert place == ("park" if manifest["split"][entry["name"]] == "test" else "field")
    assert manifest["parameters"]["hold_out"] == ["park"]
    mixed = generate(tmp_path / "m", videos=20, frames=1, seed=2, size=(96, 64), show_progress=False,
                     backgrounds=photos, procedural=0.5)
    kinds = [entry["background"] is None for entry in mixed["videos"]]
    assert 0 < sum(kinds) < 20  # some videos on procedural ground, some on photos


@pytest.mark.parametrize("extra, message", [
    (["--hold-out", "nowhere"], "expected --hold-out places among ['field', 'park'], got nowhere"),
    (["--hold-out", "field,park", "--split", "train"], "expected photos for the train videos, got none"),
    (["--procedural", "1.5"], "argument --procedural: expected"),
])
def test_synth_backgrounds_refuse_nonsense_in_one_line(tmp_path, capsys, extra, message):
    from drone_agent.cli import main as cli_main

    photos = _photo_folder(tmp_path / "bg")
    argv = ["synth", "--out", str(tmp_path / "s"), "--videos", "2", "--frames", "1", "--seed", "0", "--size", "64x64",
            "--backgrounds", str(photos)] + extra
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err


def test_people_are_lit_from_the_sun_and_only_their_pixels_change():
    from types import SimpleNamespace

    from drone_agent.data.synth import HEAD, PELVIS, _light_person

    img = np.full((40, 40, 3), 90, np.uint8)
    before = img.copy()
    cv2.circle(img, (20, 20), 10, (150, 150, 150), -1)  # a flat-coloured person seen from above
    disc = img[..., 0] == 150
    uv = np.zeros((24, 2))
    uv[PELVIS] = (20, 20)
    shadow_uv = np.zeros((24, 2))
    shadow_uv[HEAD] = (35, 20)  # the shadow falls to the right: the sun is to the left
    person = SimpleNamespace(albedo=1.0, tex_seed=3)
    g = SimpleNamespace(person=person, box=(10.0, 10.0, 30.0, 30.0), uv=uv, shadow_uv=shadow_uv)
    sc = SimpleNamespace(img=img, look=SimpleNamespace(shadow_strength=0.7))
    _light_person(sc, g, before, 0, 0)
    gray = img[..., 0].astype(float)
    assert np.array_equal(img[~disc], before[~disc])  # the ground around the person is untouched
    left, right = gray[:, :20][disc[:, :20]].mean(), gray[:, 20:][disc[:, 20:]].mean()
    assert left > 1.25 * right  # the side facing the sun is brighter
    assert abs(gray[disc].mean() - 150) < 15  # light moves brightness around; it does not repaint the person
