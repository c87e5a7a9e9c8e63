"""PostConfig: one place for every post-processing setting, read from either checkpoint layout."""

import pytest

from common.errors import WeightsError
from drone_agent.perception.boxes import BoxConfig
from drone_agent.perception.postprocess import PostConfig, RefinerPost, RuntimeConfig, network_config, with_post
from drone_agent.perception.tracking import TrackerConfig

LEGACY = {"width": 0.5, "stride": 4, "box_refiner": True, "refiner_hypotheses": 2,
          "box": {"decoder": "moments", "moment_k": 3.6, "plane_ridge": 0.02, "soft_mask": True},
          "refiner_split": 1.4, "refiner_nms_iou": 0.5, "refiner_set_nms": True,
          "runtime": {"tracker": {"iou_gate": 0.1, "duplicate_ios": 0.3}, "det_weight": 0.6}}


def test_the_older_layout_is_read_into_one_config_and_written_back_in_one_place():
    post = PostConfig.from_checkpoint_config(LEGACY)
    assert post.box == BoxConfig(decoder="moments", moment_k=3.6)
    assert post.refiner == RefinerPost(split=1.4, nms_iou=0.5, set_nms=True)
    assert post.runtime == RuntimeConfig(tracker=TrackerConfig(iou_gate=0.1, duplicate_ios=0.3), det_weight=0.6)
    new = with_post(LEGACY, post)
    assert set(new) == {"width", "stride", "box_refiner", "refiner_hypotheses", "post"}  # network keys + one entry
    assert network_config(new) == network_config(LEGACY) == {k: new[k] for k in new if k != "post"}
    assert PostConfig.from_checkpoint_config(new) == post


@pytest.mark.parametrize("config, want", [
    ({}, PostConfig(refiner=RefinerPost(nms_iou=1.0))),  # no refiner keys: what the older files meant, no NMS
    ({"post": {}}, PostConfig()),
    ({"post": PostConfig().to_dict()}, PostConfig()),
])
def test_absent_settings(config, want):
    assert PostConfig.from_checkpoint_config(config) == want


@pytest.mark.parametrize("config, match", [
    ({"post": {"boxes": {}}}, "unknown"),
    ({"post": {"refiner": {"passes": 2}}}, "refiner settings"),
    ({"post": {"refiner": {"nms_iou": 2.0}}}, "nms_iou"),
    ({"post": {"runtime": {"tracker": {"birth_score": 0.2}}}}, "birth_score"),  # a removed mode, on
    ({"post": {"runtime": {"tracker": {"bogus": 1}}}}, "bogus"),
    ({"runtime": {"det_weight": 1.5}}, "det_weight"),
    ({"box": {"component_boxes": True}}, "component_boxes"),
])
def test_bad_or_retired_settings_are_refused(config, match):
    with pytest.raises(WeightsError, match=match):
        PostConfig.from_checkpoint_config(config)


def test_a_retired_setting_at_its_off_value_loads():
    cfg = {"runtime": {"tracker": {"birth_score": 0.0, "min_hits": 3}}}
    assert PostConfig.from_checkpoint_config(cfg).runtime.tracker == TrackerConfig(min_hits=3)
