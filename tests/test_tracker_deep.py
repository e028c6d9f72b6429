"""The deep presets end to end: tracking (synthetic clip and a real sequence), the bit-for-bit
state round trip, the state size, config validation and the missing-model error.

Needs the built models (`make models`); every test that runs a backbone skips with that reason
when they are absent."""

import math

import cv2
import numpy as np
import pytest
from golden.regenerate import clip as golden_clip
from pydantic import ValidationError

from core import Tracker, TrackerConfig, TrackerError
from core.deep import BUILD_COMMAND, ModelFileError, available

from helpers.data import SEQUENCES_DIR
from helpers.synthetic import iou, moving_object_clip

DEEP_PRESETS = ["deep", "full-deep"]


def _require_models(config: TrackerConfig):
    if config.deep_backbone is not None and config.deep_backbone not in available():
        pytest.skip(f"deep model {config.deep_backbone} not built; run `{BUILD_COMMAND}`")


@pytest.fixture(scope="module")
def clip():
    return moving_object_clip()


def _tracker(**kwargs) -> Tracker:
    config = TrackerConfig(**kwargs)
    _require_models(config)
    return Tracker(config)


@pytest.mark.parametrize("preset", DEEP_PRESETS)
def test_deep_presets_track_the_synthetic_object(clip, preset):
    frames, boxes = clip
    tracker = _tracker(preset=preset)
    assert tracker.deep is None  # built with the geometry, at init
    tracker.init(frames[0], boxes[0])
    assert tracker.deep is not None and tracker.deep.grid.M % 2 == 1
    ious = [iou(tracker.update(f).box, b) for f, b in zip(frames[1:], boxes[1:])]
    assert min(ious) > 0.5 and np.mean(ious) > 0.7, (
        f"{preset}: mean IoU {np.mean(ious):.2f}, min {min(ious):.2f}"
    )


def test_deep_response_is_fused(clip):
    # with the deep weight at 0 the deep block trains but does not steer: boxes equal `full`'s;
    # with weight > 0 the responses differ (the deep block is really in the loop)
    frames, boxes = clip
    results = {}
    for name, kwargs in {
        "full": dict(preset="full"),
        "w0": dict(preset="full-deep", deep_weight=0.0),
        "w5": dict(preset="full-deep", deep_weight=0.5),
    }.items():
        tracker = _tracker(**kwargs)
        tracker.init(frames[0], boxes[0])
        results[name] = [tracker.update(f) for f in frames[1:12]]
    assert [r.box for r in results["w0"]] == [r.box for r in results["full"]]
    assert [r.psr for r in results["w5"]] != [r.psr for r in results["full"]]


def test_a3dcf_rule_picks_the_deep_share_per_frame():
    # the fixed rule reports the configured share on every frame; A3DCF's rule picks one per frame
    # from its grid (deep share 0.01 ... 0.70), and the response follows the choice. A real clip: on
    # the synthetic one both maps have one clean peak, so the pull towards 0.5 always decides.
    frames, box = golden_clip("Crossing")
    shares, tracked = {}, {}
    for rule in ("psr", "a3dcf"):
        tracker = _tracker(preset="full-deep", deep_fusion_rule=rule)
        tracker.record_diagnostics = True
        tracker.init(frames[0], box)
        shares[rule], tracked[rule] = [], []
        for frame in frames[1:30]:
            tracked[rule].append(tracker.update(frame).psr)
            shares[rule].append(tracker.diagnostics["deep_share"])
    assert set(shares["psr"]) == {0.5}
    assert all(0.01 - 1e-9 <= w <= 0.70 + 1e-9 for w in shares["a3dcf"])
    assert len(set(shares["a3dcf"])) > 1
    assert tracked["a3dcf"] != tracked["psr"]


def test_normalised_fusion_does_not_depend_on_the_deep_response_scale(clip):
    # scaling the deep detector by 10 scales the deep response by 10: the normalised fusion
    # divides it out (same detection), the plain weight does not
    frames, boxes = clip
    psr = {}
    for normalise in (False, True):
        for factor in (1.0, 10.0):
            tracker = _tracker(preset="full-deep", deep_fusion_normalise=normalise)
            tracker.init(frames[0], boxes[0])
            name = tracker.deep.name("h_det")
            tracker._arrays[name] = tracker._arrays[name] * np.float32(factor)
            psr[normalise, factor] = tracker.update(frames[1]).psr
    assert psr[True, 1.0] == pytest.approx(psr[True, 10.0], rel=1e-4)
    assert abs(psr[False, 1.0] - psr[False, 10.0]) > 0.1


@pytest.mark.parametrize(
    "overrides",
    [
        dict(preset="full-deep"),
        dict(preset="deep"),
        dict(preset="full-deep", deep_channels=16),  # fixed PCA basis travels in the state
        dict(preset="full-deep", deep_backbone="efficientnet_lite0_s16", deep_layer="block10", deep_cells=13),
    ],
)
def test_deep_state_roundtrip_continues_bit_for_bit(clip, overrides):
    frames, boxes = clip
    tracker = _tracker(**overrides)
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:6]:
        tracker.update(frame)
    blob = tracker.state_bytes()
    clone = Tracker.from_state(blob)
    assert clone.state_bytes() == blob
    for frame in frames[6:20]:
        assert tracker.update(frame) == clone.update(frame)
    assert tracker.state_bytes() == clone.state_bytes()
    assert any(name.startswith("deep_") for name in tracker._arrays)


def test_full_deep_state_is_under_one_megabyte(clip):
    frames, boxes = clip
    tracker = _tracker(preset="full-deep")
    tracker.init(frames[0], boxes[0])
    tracker.update(frames[1])
    assert len(tracker.state_bytes()) <= 1_000_000


def test_deep_state_with_missing_arrays_is_refused(clip):
    from core import StateFormatError
    from core import state as codec

    frames, boxes = clip
    tracker = _tracker(preset="full-deep")
    tracker.init(frames[0], boxes[0])
    header, arrays = codec.decode(tracker.state_bytes())
    del arrays["deep_model"]
    with pytest.raises(StateFormatError):
        Tracker.from_state(codec.encode(header, arrays))


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(deep_backbone="no_such_net"),
        dict(deep_backbone="../models/efficientnet_lite0_s8.json"),  # paths are not accepted from configs
        dict(deep_backbone="efficientnet_lite0_s8", deep_layer="layer3"),
        dict(deep_backbone="efficientnet_lite0_s8", deep_cells=24),
        dict(deep_backbone="efficientnet_lite0_s8", deep_cells=1),
        dict(deep_backbone="efficientnet_lite0_s8", deep_cells=5, deep_channels=26),
        dict(deep_backbone="efficientnet_lite0_s8", deep_weight=1.5),
        dict(deep_backbone="efficientnet_lite0_s8", deep_threads=0),
    ],
)
def test_deep_config_validation(kwargs):
    with pytest.raises(ValidationError):
        TrackerConfig(preset="full", **kwargs)


def test_deep_presets_and_defaults():
    # full-deep is full + the deep block, without re-detection (measured: BENCHMARKS, Decisions)
    for preset, base, also in (("deep", "baseline", set()), ("full-deep", "full", {"redetect"})):
        deep, hc = TrackerConfig(preset=preset), TrackerConfig(preset=base)
        assert deep.deep_backbone is not None and hc.deep_backbone is None
        differing = {k for k, v in deep.model_dump().items() if hc.model_dump()[k] != v}
        assert (
            {"preset", "deep_backbone", "deep_layer"} | also
            <= differing
            <= {"preset", "deep_backbone", "deep_layer", "deep_cells"} | also
        )
        assert deep.deep_learning_rate == 0.008
        assert TrackerConfig(**deep.model_dump()) == deep


def test_missing_model_is_a_tracker_error_naming_make_models(tmp_path, monkeypatch):
    # an empty models directory: the shipped name validates, opening it fails clearly
    import core.deep.extractor as extractor_module

    monkeypatch.setenv("ASTABSCF_MODELS_DIR", str(tmp_path))
    monkeypatch.setattr(extractor_module, "_extractors", {})  # as in a fresh process
    with pytest.raises(ModelFileError) as info:
        Tracker(TrackerConfig(preset="full-deep"))
    assert isinstance(info.value, TrackerError)
    assert "make models" in str(info.value)


@pytest.mark.skipif(
    not (SEQUENCES_DIR / "Couple").is_dir(), reason=f"shared data not found at {SEQUENCES_DIR}"
)
def test_full_deep_tracks_a_real_sequence():
    seq = SEQUENCES_DIR / "Couple"
    files = sorted((seq / "img").glob("*.jpg"))[:40]
    truth = np.loadtxt(seq / "groundtruth_rect.txt", delimiter=",")[: len(files)]
    truth[:, :2] -= 1  # 1-based OTB boxes -> 0-based
    tracker = _tracker(preset="full-deep")
    tracker.init(cv2.imread(str(files[0])), tuple(truth[0]))
    errors = []
    for f, t in zip(files[1:], truth[1:]):
        x, y, w, h = tracker.update(cv2.imread(str(f))).box
        errors.append(math.hypot(x + w / 2 - t[0] - t[2] / 2, y + h / 2 - t[1] - t[3] / 2))
    assert np.mean(np.array(errors) <= 20) > 0.9, f"centre errors {np.round(errors, 1)}"


def test_service_step_reports_a_missing_model_as_invalid_config(clip, tmp_path, monkeypatch):
    import core.deep.extractor as extractor_module
    from service.step import step

    monkeypatch.setenv("ASTABSCF_MODELS_DIR", str(tmp_path))
    monkeypatch.setattr(extractor_module, "_extractors", {})
    frames, boxes = clip
    _, jpeg = cv2.imencode(".jpg", frames[0])
    result = step(
        None, jpeg.tobytes(), {"op": "init", "box": list(boxes[0]), "config": {"preset": "full-deep"}}
    )
    error = result[1]["error"]
    assert error["code"] == "invalid_config" and "make models" in error["detail"]


def test_full_deep_on_a_grey_clip():
    # grey frames reach the backbone replicated to three channels; HxW frames are accepted
    frames, boxes = moving_object_clip(n_frames=15, seed=3, grey=True)
    tracker = _tracker(preset="full-deep")
    tracker.init(frames[0][:, :, 0], boxes[0])
    for frame in frames[1:]:
        r = tracker.update(frame)
    assert iou(r.box, boxes[-1]) > 0.5


def test_more_pca_channels_than_the_layer_has_is_a_config_error():
    """A PCA cannot make more channels than the layer gives it (block4 has 40). Before, the
    tracker ran with 40 and wrote a state that no tracker of its config could read back."""
    from core.deep import DeepConfigError

    config = TrackerConfig(preset="deep", deep_channels=64)
    _require_models(config)
    frames, boxes = moving_object_clip(n_frames=2)
    with pytest.raises(DeepConfigError, match="exceeds the 40 channels"):
        Tracker(config).init(frames[0], boxes[0])
    tracker = Tracker(TrackerConfig(preset="deep", deep_channels=40))
    tracker.init(frames[0], boxes[0])
    tracker.update(frames[1])
    Tracker.from_state(tracker.state_bytes())
