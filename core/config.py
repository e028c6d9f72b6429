"""Tracker configuration: one validated pydantic model, presets that fill the defaults.

A preset mirrors the paper's ablation: ``baseline`` (BACF, ALGORITHM.md §1), ``sr`` (+ adaptive
spatial weight, §2/§3.6), ``bs`` (+ background suppression: saliency mask, target filter, coupled
global filter, response fusion, §3.1-3.4/§3.7), ``full`` (+ channel-wise binary attention, §3.5,
and the robustness rules of §6: quality-gated learning and re-detection; the service default);
``deep`` (baseline + a deep-feature block, §4) and ``full-deep`` (full + the deep block, without
re-detection).
The preset only supplies defaults; any field given explicitly wins. ``model_dump()`` contains every
field, so ``TrackerConfig(**cfg.model_dump()) == cfg``.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

FeatureKind = Literal["hog", "cn", "gray", "ic"]
PresetName = Literal["baseline", "sr", "bs", "full", "deep", "full-deep"]

# Values of the official BACF code (ALGORITHM.md §1.1), except where measurement decided otherwise
# (docs/BENCHMARKS.md, "Design decisions").
_BACF = {
    "detect_with": "g",
    "weight_alternations": 2,
    "features": ["hog"],
    "learning_rate": 0.013,
    "search_area_scale": 5.0,
    "num_scales": 5,
    "scale_step": 1.01,
    "output_sigma_factor": 1.0 / 16.0,
    "cell_size": 4,
    "cell_selection_thresh": 0.75**2,
    "filter_max_area": 2500,
    "admm_iterations": 2,
    "admm_iterations_early": 2,
    "early_frames": 32,
    "admm_lambda": 0.01,
    "mu_init": 1.0,
    "mu_beta": 10.0,
    "mu_max": 1e4,
    "newton_iterations": 5,
    "fourier_shift_training": True,  # measured: better and faster than re-extraction (BENCHMARKS.md)
    "adaptive_weight": False,
    "background_suppression": False,
    "attention": False,
    "scale_filter": False,
}

# ASTABSCF defaults (ALGORITHM.md §3.8): used by sr/bs/full, switched on cumulatively.
_ASTABSCF = {
    **_BACF,
    "features": ["hog", "cn", "gray"],
    "learning_rate": 0.01,
    # measured (BENCHMARKS.md, Design decisions): 3 early iterations buy nothing, detecting with h
    # beats g, and one w/h alternation per frame keeps full at >= 1.5x CSRT's speed
    "admm_iterations_early": 2,
    "detect_with": "h",
    "weight_alternations": 1,
}

# The deep block (ALGORITHM.md §4, design A of §4.3; measured in docs/BENCHMARKS.md "Deep features").
_DEEP = {
    "deep_backbone": "efficientnet_lite0_s8",
    "deep_layer": "block4",
    "deep_cells": 25,
}

# Robustness for the service's tracker (ALGORITHM.md §6; measured on the 26 dev sequences in
# docs/BENCHMARKS.md, "Decisions on 26 sequences"): learn and report `tracking` only on frames
# whose PSR reaches half the target's running reference, and re-detect around the last confident
# position while the target is not tracked. On plain BACF the same rules lose (BENCHMARKS), so
# the ablation presets keep the paper's form and only `full` carries them.
_ROBUST = {
    "quality_rate": 0.3,
    "quality_ref_min": 0.75,
    "learn_min_quality": 0.5,
    "track_min_quality": 0.5,
    "learn_only_tracking": True,
    "redetect": True,
    "redetect_min_quality": 0.8,
}

PRESETS: dict[str, dict] = {
    "baseline": _BACF,
    "sr": {**_ASTABSCF, "adaptive_weight": True},
    "bs": {**_ASTABSCF, "adaptive_weight": True, "background_suppression": True},
    "full": {
        **_ASTABSCF,
        "adaptive_weight": True,
        "background_suppression": True,
        "attention": True,
        **_ROBUST,
    },
}
PRESETS["deep"] = {**PRESETS["baseline"], **_DEEP}
# Re-detection stays off with the deep block: its refined candidates are scored with every block,
# and on the dev set the deep response made it jump onto look-alike distractors (BENCHMARKS).
PRESETS["full-deep"] = {**PRESETS["full"], **_DEEP, "redetect": False}


class TrackerConfig(BaseModel):
    """Every knob of the tracker. Unknown keys are an error."""

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # JSON has no inf or NaN

    def __init__(self, **data: Any) -> None:
        # Fields not given come from the preset (``_fill_from_preset``), so none is required at
        # the call site even where the class declares no default.
        super().__init__(**data)

    preset: PresetName = "full"

    # features and geometry (§1.2, §1.4)
    features: list[FeatureKind] = Field(min_length=1)
    cell_size: int = Field(ge=1, le=8)
    cell_selection_thresh: float = Field(gt=0, le=1)
    filter_max_area: int = Field(ge=64, le=10000)
    search_area_scale: float = Field(gt=1.0, le=10.0)
    # snap the feature grid to the nearest FFT-friendly size (factors 2, 3, 5, 7): a deviation
    # from BACF's exact rounding of at most a cell or two, for a 2-6x faster FFT on prime sizes
    fast_fft_grid: bool = True
    output_sigma_factor: float = Field(gt=0, le=1)

    # learning (§1.7, §1.8)
    learning_rate: float = Field(ge=0, le=1)
    admm_iterations: int = Field(ge=1, le=10)
    admm_iterations_early: int = Field(ge=1, le=10)
    early_frames: int = Field(ge=0, le=1_000_000)
    admm_lambda: float = Field(ge=0)
    mu_init: float = Field(gt=0)
    mu_beta: float = Field(ge=1)
    mu_max: float = Field(gt=0)
    fourier_shift_training: bool
    update_interval: int = Field(default=1, ge=1, le=10)

    # detection (§1.9); scale_estimator "search": the translation filter searches num_scales
    # windows (BACF); "dsst": one window, and a 1-D scale filter over dsst_scales picks the scale
    scale_estimator: Literal["search", "dsst"] = "search"
    dsst_scales: int = Field(default=17, ge=3, le=65)
    dsst_step: float = Field(default=1.02, gt=1.0, le=1.2)
    dsst_learning_rate: float = Field(default=0.025, ge=0, le=1)
    num_scales: int = Field(ge=1, le=33)
    scale_step: float = Field(ge=1.0, le=1.5)
    newton_iterations: int = Field(ge=0, le=100)

    # ASTABSCF switches (§3)
    adaptive_weight: bool
    background_suppression: bool
    attention: bool
    scale_filter: bool

    # adaptive spatial weight (§2, §3.6)
    lambda_w: float = Field(default=1.2, ge=0)
    lambda_ref: float = Field(default=0.001, gt=0)
    w_init: float = Field(default=7.0, ge=0)
    w_mode: Literal["asrcf", "exact"] = "asrcf"
    # 2: ASRCF's h -> w -> h every frame; 1: one h-run per frame with last frame's w, then w
    weight_alternations: Literal[1, 2]

    # background suppression (§3.1-3.4, §3.7)
    gamma: float = Field(default=0.71, ge=0)
    kappa: float = Field(default=0.5, ge=0)
    saliency_threshold: float = Field(default=0.10, ge=0, le=1)

    # attention (§3.5)
    attention_rate: float = Field(default=0.05, gt=0, le=1)
    lambda_j: float = Field(default=1.0, gt=0)
    eta_j: float = Field(default=0.05, ge=0, le=1)
    attention_every_iter: bool = False  # measured: same accuracy as every iteration, faster
    detect_with: Literal["g", "h"]

    # deep-feature block (§4, design A): None = hand-crafted features only
    # a name of core.deep.SHIPPED or of another spec in the models directory (never a path: configs
    # come from service clients)
    deep_backbone: str | None = None
    deep_layer: str | None = None  # one of the backbone's outputs (default: its last)
    deep_cells: int = Field(default=25, ge=3, le=63)  # odd grid side; the patch is cells * stride px
    deep_channels: int | None = Field(default=None, ge=1, le=1024)  # fixed PCA basis from frame 1
    deep_threads: int = Field(default=1, ge=1, le=16)  # onnxruntime intra-op threads
    deep_learning_rate: float = Field(default=0.008, ge=0, le=1)  # η_DEEP (seed value)
    deep_weight: float = Field(default=0.5, ge=0, le=1)  # 1 - β: weight of the deep response
    # adaptive fusion: the weight tilts per frame by (PSR_deep / PSR_HC) ** power (0 = fixed)
    deep_fusion_power: float = Field(default=0.0, ge=0, le=8)
    # "a3dcf": instead, A3DCF's margin rule picks the weight per frame (core/filters/fusion.py)
    deep_fusion_rule: Literal["psr", "a3dcf"] = "psr"
    # True: the deep response is scaled by (HC filter's peak on its own model) / (deep filter's peak
    # on its own model) before the weights apply, so that w = 0.5 weighs both blocks equally
    deep_fusion_normalise: bool = False
    deep_weight_min: float = Field(default=0.1, ge=0, le=1)
    deep_weight_max: float = Field(default=0.9, ge=0, le=1)
    deep_sigma_factor: float = Field(default=0.125, gt=0, le=1)  # label σ / target size (measured)
    deep_attention_rate: float = Field(default=0.2, gt=0, le=1)  # ρ_DEEP (A3DCF)

    # confidence and state machine (see core/tracker.py for the mapping)
    psr_floor: float = Field(default=3.0, ge=0)
    psr_full: float = Field(default=12.0, gt=0)
    min_confidence: float = Field(default=0.15, ge=0, le=1)
    recover_confidence: float = Field(default=0.3, ge=0, le=1)
    max_uncertain_frames: int = Field(default=10, ge=1, le=1_000_000)

    # robustness: quality q = PSR / the target's running PSR reference (an average over the
    # frames it learned on); learning and the state need q, and while the target is not tracked the
    # tracker searches candidate windows around its last confident position (re-detection)
    quality_rate: float = Field(default=0.1, gt=0, le=1)  # update rate of the PSR reference
    quality_ref_min: float = Field(default=0.0, ge=0, le=2)  # only frames with q >= this update it
    learn_min_quality: float = Field(default=0.0, ge=0, le=2)  # learn only when q >= this
    learn_quality_ramp: float = Field(default=0.0, ge=0, le=2)  # >0: the rate ramps up over this q
    track_min_quality: float = Field(default=0.0, ge=0, le=2)  # state tracking needs q >= this
    learn_only_tracking: bool = False  # no learning in states uncertain and lost
    redetect: bool = False
    redetect_after: int = Field(default=1, ge=0, le=100)  # non-tracking frames before searching
    redetect_offset: float = Field(default=0.5, gt=0, le=2)  # candidate offset / search window side
    redetect_refine: int = Field(default=3, ge=1, le=9)  # coarse candidates searched again, centred
    redetect_min_quality: float = Field(default=0.6, ge=0, le=2)  # accept a candidate with q >= this
    redetect_min_confidence: float = Field(default=0.0, ge=0, le=1)  # ... and this confidence

    @model_validator(mode="before")
    @classmethod
    def _fill_from_preset(cls, data):
        if not isinstance(data, dict):
            return data
        preset = data.get("preset", "full")
        if not isinstance(preset, str) or preset not in PRESETS:
            # said here, once: otherwise every field the preset would have filled is reported
            # missing as well, burying the one mistake under twenty
            raise ValueError(f"preset must be one of {', '.join(PRESETS)}, got {preset!r:.40}")
        return {**PRESETS[preset], **data}

    @model_validator(mode="after")
    def _check_consistency(self):
        if set(self.features) == {"ic"}:
            # intensity channels stand in for ColorNames on grey video and are dropped on colour
            # video, where such a tracker would have no feature at all
            raise ValueError(
                'features ["ic"] alone leave nothing to track colour video with; add hog, cn or gray'
            )
        if self.psr_full <= self.psr_floor:
            raise ValueError("psr_full must be greater than psr_floor")
        if self.recover_confidence < self.min_confidence:
            raise ValueError("recover_confidence must be >= min_confidence (hysteresis)")
        if self.dsst_scales % 2 == 0:
            raise ValueError("dsst_scales must be odd (symmetric around no change)")
        if self.num_scales % 2 == 0:
            raise ValueError("num_scales must be odd (scales are symmetric around 1)")
        if len(set(self.features)) != len(self.features):
            raise ValueError("features must not repeat")
        if self.deep_backbone is not None:
            self._check_deep()
        return self

    def _check_deep(self) -> None:
        # names and layers of the shipped backbones are known without their files, so a typo is a
        # config error here; a shipped backbone whose files are missing fails when the tracker
        # opens it (core.deep.ModelFileError, naming `make models`)
        from core.deep.registry import SHIPPED, available

        name = self.deep_backbone
        if self.deep_cells % 2 == 0:
            raise ValueError("deep_cells must be odd (ALGORITHM.md §4.2: the target sits on a cell)")
        if self.deep_channels is not None and self.deep_channels > self.deep_cells**2:
            raise ValueError("deep_channels (the PCA size) cannot exceed deep_cells**2 samples")
        if name in SHIPPED:
            layers = SHIPPED[name][0]
            if self.deep_layer is not None and self.deep_layer not in layers:
                raise ValueError(
                    f"deep_layer {self.deep_layer!r} is not an output of {name} (outputs: {', '.join(layers)})"
                )
        elif name not in available():  # a user's own spec in the models directory, by name only
            raise ValueError(f"unknown deep_backbone {name!r}; shipped: {', '.join(sorted(SHIPPED))}")
