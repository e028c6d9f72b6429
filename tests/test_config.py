"""TrackerConfig: presets, overrides, validation, round trip."""

import pytest
from pydantic import ValidationError

from core.config import PRESETS, TrackerConfig


def test_presets_are_cumulative_ablation():
    base, sr, bs, full = (TrackerConfig(preset=p) for p in ("baseline", "sr", "bs", "full"))
    assert base.features == ["hog"] and base.learning_rate == 0.013 and base.newton_iterations >= 1
    assert not (base.adaptive_weight or base.background_suppression or base.attention)
    assert sr.adaptive_weight and not sr.background_suppression and not sr.attention
    assert bs.adaptive_weight and bs.background_suppression and not bs.attention
    assert full.adaptive_weight and full.background_suppression and full.attention
    assert TrackerConfig().preset == "full"


def test_only_full_carries_the_robustness_rules():
    # measured on the 26 dev sequences: the rules help ASTABSCF and hurt plain BACF (BENCHMARKS)
    for preset in ("baseline", "sr", "bs", "deep"):
        cfg = TrackerConfig(preset=preset)
        assert cfg.learn_min_quality == 0 and not cfg.redetect and not cfg.learn_only_tracking
    full, full_deep = TrackerConfig(preset="full"), TrackerConfig(preset="full-deep")
    assert full.learn_min_quality > 0 and full.track_min_quality > 0 and full.learn_only_tracking
    assert full.redetect and full.scale_estimator == "search"
    # the deep block keeps the gate, not the re-detection (it jumped onto distractors)
    assert full_deep.learn_min_quality == full.learn_min_quality and not full_deep.redetect


def test_explicit_fields_override_preset():
    cfg = TrackerConfig(preset="baseline", learning_rate=0.02, num_scales=3, features=["hog", "cn"])
    assert cfg.learning_rate == 0.02 and cfg.num_scales == 3 and cfg.features == ["hog", "cn"]
    assert cfg.scale_step == PRESETS["baseline"]["scale_step"]


@pytest.mark.parametrize("preset", ["baseline", "sr", "bs", "full"])
def test_model_dump_roundtrips(preset):
    cfg = TrackerConfig(preset=preset, kappa=0.25)
    assert TrackerConfig(**cfg.model_dump()) == cfg
    assert TrackerConfig.model_validate_json(cfg.model_dump_json()) == cfg


@pytest.mark.parametrize(
    "kwargs",
    [
        {"preset": "nope"},
        {"unknown_knob": 1},
        {"learning_rate": -0.1},
        {"learning_rate": 2.0},
        {"num_scales": 4},
        {"num_scales": 0},
        {"features": []},
        {"features": ["hog", "sift"]},
        {"features": ["hog", "hog"]},
        {"scale_step": 0.9},
        {"w_mode": "fast"},
        {"detect_with": "x"},
        {"min_confidence": 0.5, "recover_confidence": 0.2},
        {"psr_floor": 10.0, "psr_full": 5.0},
        {"early_frames": 2**70},
        {"max_uncertain_frames": 2**64},
        {"admm_lambda": float("inf")},
    ],
)
def test_invalid_values_raise_validation_error(kwargs):
    with pytest.raises(ValidationError):
        TrackerConfig(**kwargs)


def test_config_is_immutable():
    cfg = TrackerConfig(preset="baseline")
    with pytest.raises(ValidationError):
        cfg.learning_rate = 0.5


@pytest.mark.parametrize("preset", ["bogus", "", ["full"], 3])
def test_an_unknown_preset_is_one_error_naming_the_presets(preset):
    """Not twenty: before, every field the preset would have filled was reported missing too."""
    with pytest.raises(ValidationError) as err:
        TrackerConfig(preset=preset)
    assert err.value.error_count() == 1
    assert "preset must be one of baseline, sr, bs, full, deep, full-deep" in str(err.value)


def test_intensity_channels_alone_are_refused():
    """They replace ColorNames on grey video and are dropped on colour video, where a tracker
    with only them had no feature left (init failed with an internal error)."""
    with pytest.raises(ValidationError, match="nothing to track colour video"):
        TrackerConfig(preset="baseline", features=["ic"])
    assert TrackerConfig(preset="baseline", features=["hog", "ic"]).features == ["hog", "ic"]
