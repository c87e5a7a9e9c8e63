import pytest

from drone_agent.perception.activity import RuntimeConfig
from drone_agent.perception.joint_pipeline import runtime_config_from_dict, runtime_config_to_dict
from tests.scripts import load_script

tune_runtime = load_script("tune_runtime")


def test_with_setting_types_values_and_leaves_the_base_alone():
    base = runtime_config_to_dict(RuntimeConfig())
    out = tune_runtime.with_setting(base, "det_weight", 0.3)
    out = tune_runtime.with_setting(out, "tracker.min_hits", 1.0)
    assert out["det_weight"] == 0.3 and out["tracker"]["min_hits"] == 1 and isinstance(out["tracker"]["min_hits"], int)
    assert base["det_weight"] == 0.0 and base["tracker"]["min_hits"] == 2  # a copy, not an edit
    cfg = runtime_config_from_dict(out)
    assert cfg.det_weight == 0.3 and cfg.tracker.min_hits == 1
    with pytest.raises(SystemExit, match="unknown runtime key"):
        tune_runtime.with_setting(base, "bogus", 1.0)
    with pytest.raises(SystemExit, match="unknown runtime key"):
        tune_runtime.with_setting(base, "tracker.bogus", 1.0)
