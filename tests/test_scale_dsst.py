"""The 1-D scale filter (core/filters/scale_dsst.py) on a synthetic object that grows and shrinks:
it reads the scale change of a frame within a fraction of a step, its Fourier shift equals
sampling again at the new scale, and its state arrays have the declared shapes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.filters.scale_dsst import ScaleFilter


def _scene(scale: float, size=200, obj=(40, 30)) -> np.ndarray:
    """A textured object of obj * scale pixels centred in a flat grey frame."""
    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120, 90, 3)).astype(np.float32), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    h, w = (max(int(round(v * scale)), 2) for v in obj)
    frame = np.full((size, size, 3), 128, np.uint8)
    y0, x0 = size // 2 - h // 2, size // 2 - w // 2
    frame[y0 : y0 + h, x0 : x0 + w] = cv2.resize(texture, (w, h), interpolation=cv2.INTER_AREA)
    return frame


@pytest.mark.parametrize("change", [0.96, 0.98, 1.0, 1.02, 1.04])
def test_scale_filter_reads_the_scale_change(change):
    """No change read as none; a frame's change of up to a step within three quarters of a step; two steps in one frame at
    least in the right direction and by more than half a step (a filter trained on one sample
    underestimates large jumps; the tracker follows them over a few frames)."""
    filt = ScaleFilter((40.0, 30.0), scales=17, step=1.02, learning_rate=0.025)
    arrays: dict = {}
    center = (100.0, 100.0)
    filt.learn(arrays, filt.sample(_scene(1.0), center, 1.0), first=True)
    steps = filt.detect(arrays, filt.sample(_scene(change), center, 1.0))
    if change == 1.0:
        assert filt.step**steps == pytest.approx(1.0, abs=0.005)
    elif abs(change - 1.0) <= 0.021:
        assert filt.step**steps == pytest.approx(change, abs=0.015)  # within three quarters of a step
    else:
        assert np.sign(steps) == np.sign(change - 1.0) and abs(steps) > 0.5


def test_shifted_sample_matches_sampling_again_at_the_new_scale():
    filt = ScaleFilter((40.0, 30.0), scales=17, step=1.02, learning_rate=0.025)
    frame, center = _scene(1.0), (100.0, 100.0)
    shifted = filt.shifted(filt.sample(frame, center, 1.0), 1.0)
    again = filt.sample(frame, center, 1.02)
    # the middle scales agree (the shift wraps the end columns around)
    inner = np.fft.ifft(shifted, axis=1).real[:, 3:-3]
    truth = np.fft.ifft(again, axis=1).real[:, 3:-3]
    assert np.corrcoef(inner.ravel(), truth.ravel())[0, 1] > 0.9


def test_state_arrays_have_the_declared_shapes():
    filt = ScaleFilter((60.0, 20.0), scales=13, step=1.03, learning_rate=0.05)
    arrays: dict = {}
    filt.learn(arrays, filt.sample(_scene(1.0, obj=(60, 20)), (100.0, 100.0), 1.0), first=True)
    for name, (dtype, shape) in filt.array_shapes().items():
        assert arrays[name].dtype == dtype and arrays[name].shape == shape
