"""Every tracker switch does something: flipping it away from the preset changes the tracker's
output on a real clip (the golden Crossing clip, 20 frames). A switch that silently became a no-op
(a branch no longer reached, a parameter no longer read) fails here. The switches that only act
when the target is lost (re-detection, learning only while tracking) are proven on synthetic
occlusions and jumps in test_tracker_robustness.py."""

from __future__ import annotations

import numpy as np
import pytest
from golden.regenerate import clip

from core import Tracker, TrackerConfig
from core.deep import ModelFileError

FRAMES = 20

HAND_CRAFTED = {
    "adaptive_weight": False,
    "background_suppression": False,
    "attention": False,
    "scale_filter": True,
    "detect_with": "g",
    "fourier_shift_training": False,
    "weight_alternations": 2,
    "w_mode": "exact",
    "attention_every_iter": True,
    "kappa": 0.0,
    "gamma": 3.0,
    "features": ["hog"],
    "learning_rate": 0.03,
    "update_interval": 2,
    "newton_iterations": 0,
    "num_scales": 1,
    "scale_step": 1.03,
    "lambda_w": 5.0,
    "lambda_ref": 1.0,
    "admm_iterations": 3,
    "admm_lambda": 1.0,
    "attention_rate": 0.3,
    "output_sigma_factor": 0.1,
    "learn_quality_ramp": 2.0,
    "learn_min_quality": 0.95,
    "scale_estimator": "dsst",
}
DEEP = {
    "deep_weight": 0.2,
    "deep_fusion_power": 2.0,
    "deep_fusion_rule": "a3dcf",
    "deep_fusion_normalise": True,
    "deep_sigma_factor": 0.25,
    "deep_channels": 16,
    "deep_learning_rate": 0.03,
    "deep_attention_rate": 0.5,
    "deep_cells": 19,
}


def _psr_trace(config: dict) -> np.ndarray:
    frames, box = clip("Crossing")
    tracker = Tracker(TrackerConfig(**config))
    tracker.init(frames[0], box)
    return np.array([tracker.update(frame).psr for frame in frames[1:FRAMES]])


@pytest.fixture(scope="module")
def reference():
    return {preset: _psr_trace({"preset": preset}) for preset in ("full",)}


@pytest.mark.parametrize("switch", sorted(HAND_CRAFTED))
def test_hand_crafted_switch_changes_the_output(switch, reference):
    assert TrackerConfig(preset="full").model_dump()[switch] != HAND_CRAFTED[switch]
    flipped = _psr_trace({"preset": "full", switch: HAND_CRAFTED[switch]})
    assert not np.allclose(flipped, reference["full"], rtol=0, atol=1e-6), f"{switch} changed nothing"


@pytest.mark.parametrize("switch", sorted(DEEP))
def test_deep_switch_changes_the_output(switch):
    try:
        base = _psr_trace({"preset": "full-deep"})
    except ModelFileError as exc:
        pytest.skip(f"the deep models are not built: {exc}")
    assert TrackerConfig(preset="full-deep").model_dump()[switch] != DEEP[switch]
    flipped = _psr_trace({"preset": "full-deep", switch: DEEP[switch]})
    assert not np.allclose(flipped, base, rtol=0, atol=1e-6), f"{switch} changed nothing"
