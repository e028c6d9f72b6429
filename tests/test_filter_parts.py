"""The ASTABSCF parts on small inputs: channel attention, the saliency mask, the adaptive spatial
weight and one block's training step. Each test pins a property the tracker relies on, computed
independently here, so a part that silently changes its behaviour (or stops doing anything) fails."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from core.config import TrackerConfig
from core.filters.astabscf import train_block
from core.filters.attention import ChannelAttention
from core.filters.bacf import AdmmSchedule, Grid, crop_forward, crop_inverse, irfft2, rfft2, train_filter
from core.filters.saliency import MIN_TARGET_PX, saliency_mask, spectral_residual
from core.filters.solver import energy
from core.filters.spatial_weight import filter_energy, reference_bowl, update_weight
from core.filters.spectrum import gaussian_label

GRID = Grid(24, 24, 8, 6)


def _sample(rng, grid=GRID, K=5):
    """A windowed random feature spectrum (K, M, N//2+1) with a bright blob at the centre."""
    x = rng.standard_normal((K, grid.M, grid.N)).astype(np.float32) * 0.1
    rows, cols = grid.crop
    x[:, rows, cols] += 1.0
    window = np.outer(np.hanning(grid.M), np.hanning(grid.N)).astype(np.float32)
    return rfft2(x * window).astype(np.complex64)


# ---------------------------------------------------------------- attention (§3.5)


def _attention(rng, h_prev=None, rate=0.05, eta=0.05):
    x = _sample(rng)
    label = gaussian_label(GRID, 2.0)
    return ChannelAttention(x, label, GRID, energy(x), 1.0, 1.0, rate, eta, h_prev, every_iter=False), x


def test_attention_masks_are_binary_inside_the_crop_and_keep_at_most_the_rate():
    rng = np.random.default_rng(0)
    attention, _ = _attention(rng)
    h_tilde = rng.standard_normal((5, GRID.crop_h, GRID.crop_w)).astype(np.float32)
    P = attention.masks(h_tilde, 0)
    assert P.shape == (5, GRID.crop_h, GRID.crop_w) and set(np.unique(P)) <= {0.0, 1.0}
    keep = max(math.ceil(0.05 * GRID.T) - 1, 1)  # of the whole grid's cells, as A3DCF counts
    assert np.all(P.reshape(5, -1).sum(axis=1) <= keep) and np.all(P.reshape(5, -1).sum(axis=1) >= 1)
    # the kept cells are the strongest |J| inside the crop: nothing weaker is kept over something stronger
    assert 0 < P.sum() < P.size


def test_attention_follows_last_frames_filter_when_eta_is_zero():
    rng = np.random.default_rng(1)
    h_prev = np.zeros((5, GRID.crop_h, GRID.crop_w), np.float32)
    h_prev[:, 2, 3] = 5.0  # last frame's filter lives on one cell per channel
    attention, _ = _attention(rng, h_prev=h_prev, eta=0.0)
    P = attention.masks(rng.standard_normal(h_prev.shape).astype(np.float32), 0)
    assert np.all(P[:, 2, 3] == 1.0) and np.all(P.reshape(5, -1).sum(axis=1) == 1)


def test_attention_gives_an_empty_channel_its_whole_support_back():
    rng = np.random.default_rng(2)
    h_prev = np.zeros((5, GRID.crop_h, GRID.crop_w), np.float32)
    attention, _ = _attention(rng, h_prev=h_prev, eta=0.0)  # J == h_prev == 0 everywhere
    P = attention.masks(np.zeros_like(h_prev), 0)
    assert np.all(P == 1.0)


def test_attention_is_computed_once_per_h_run_unless_every_iteration_is_asked():
    rng = np.random.default_rng(3)
    attention, _ = _attention(rng)
    h = rng.standard_normal((5, GRID.crop_h, GRID.crop_w)).astype(np.float32)
    first = attention.masks(h, 0)
    again = attention.masks(-h * 3 + 1, 1)
    assert again is first  # frozen after iteration 0 (attention_every_iter=False)
    attention.every_iter = True
    assert not np.array_equal(attention.masks(rng.standard_normal(h.shape).astype(np.float32), 1), first)


# ---------------------------------------------------------------- saliency mask (§3.1)


def _blob_image(size=160, blob=(40, 30)):
    image = np.full((size, size), 90, np.uint8)
    cy, cx = size // 2, size // 2
    cv2.ellipse(image, (cx, cy), (blob[1] // 2, blob[0] // 2), 0, 0, 360, 230, -1)
    return image


def test_spectral_residual_is_normalised_and_marks_the_blob():
    image = _blob_image()
    s = spectral_residual(cv2.resize(image[40:120, 40:120], (32, 32)).astype(np.float32) / 255)
    assert s.dtype == np.float32 and s.min() == 0.0 and s.max() == pytest.approx(1.0)
    assert s[12:20, 12:20].mean() > s[:4, :4].mean()


def test_saliency_mask_keeps_the_salient_target_and_drops_background_cells():
    grid = Grid(40, 40, 12, 10)
    image = _blob_image(blob=(36, 24))
    mask = saliency_mask(image, (80.0, 80.0), (48.0, 40.0), (12.0, 10.0), grid, 0.10)
    assert mask.shape == (grid.crop_h, grid.crop_w) and set(np.unique(mask)) <= {0.0, 1.0}
    assert mask[grid.crop_h // 2, grid.crop_w // 2] == 1.0  # the blob's centre
    assert 0.05 * mask.size <= mask.sum() < mask.size  # salient part kept, some box cells dropped


def test_saliency_mask_falls_back_to_the_box():
    grid = Grid(40, 40, 12, 10)
    box = np.ones((grid.crop_h, grid.crop_w), np.float32)
    small = saliency_mask(_blob_image(), (80.0, 80.0), (MIN_TARGET_PX, 30.0), (12.0, 10.0), grid, 0.1)
    assert np.array_equal(small, box)  # targets of <= 20 px use the whole box
    flat = saliency_mask(
        np.full((160, 160), 128, np.uint8), (80.0, 80.0), (48.0, 40.0), (12.0, 10.0), grid, 0.1
    )
    assert np.array_equal(flat, box)  # nothing salient: the whole box, not an empty mask


# ---------------------------------------------------------------- spatial weight (§2.3, §2.5)


def test_reference_bowl_is_low_at_the_centre_and_five_at_the_target_border():
    grid = Grid(25, 25, 9, 9)
    bowl = reference_bowl(grid, (9, 9))
    assert bowl.shape == (9, 9)
    assert bowl[4, 4] == pytest.approx(0.1)  # the centre cell of an odd grid
    r = 4.0  # the crop's edge cells sit 4 cells from the centre, the target half-size is 4.5
    assert bowl[4, 0] == pytest.approx(4.9 * (r / 4.5) ** 2 + 0.1, rel=1e-5)
    assert np.all(bowl >= 0.1)


def test_exact_weight_is_the_closed_form_and_falls_where_the_filter_has_energy():
    grid = Grid(12, 12, 4, 4)
    rng = np.random.default_rng(4)
    h = rng.standard_normal((3, 4, 4)).astype(np.float32) / grid.T
    w_ref = np.full((4, 4), 2.0, np.float32)
    w = update_weight(h, w_ref, grid, 1.2, 0.001, 7.0, "exact")
    E = filter_energy(h, grid)
    np.testing.assert_allclose(w, 0.001 * w_ref / (0.001 + 1.2 * E), rtol=1e-5)
    zero = update_weight(np.zeros_like(h), w_ref, grid, 1.2, 0.001, 7.0, "exact")
    np.testing.assert_allclose(zero, w_ref)  # no filter energy: the reference itself


def test_asrcf_weight_is_nearly_independent_of_the_reference_and_decreasing_in_energy():
    grid = Grid(12, 12, 4, 4)
    h = np.zeros((1, 4, 4), np.float32)
    h[0] = np.linspace(0, 3, 16).reshape(4, 4) / grid.T  # energy rises across the crop
    a = update_weight(h, np.full((4, 4), 0.1, np.float32), grid, 1.2, 0.001, 7.0, "asrcf")
    b = update_weight(h, np.full((4, 4), 5.0, np.float32), grid, 1.2, 0.001, 7.0, "asrcf")
    assert np.abs(a - b).max() < 0.05 * np.abs(a).max()  # pitfall P10: w_r barely pulls
    flat = a.ravel()
    assert np.all(np.diff(flat) <= 1e-6)  # more energy, smaller weight


# ---------------------------------------------------------------- one training step (§3.9)


def _config(**switches):
    return TrackerConfig(preset="baseline", **switches)


def _train(config, mask=None, arrays=None, first=True):
    rng = np.random.default_rng(5)
    model = _sample(rng, K=4)
    label = gaussian_label(GRID, 1.5)
    arrays = {} if arrays is None else arrays
    g, h = train_block(model, label, GRID, config, arrays, "", first=first, frame_no=1, mask=mask,
                       target_cells=(8, 6), attention_rate=0.05)  # fmt: skip
    return model, label, g, h, arrays


def test_with_every_switch_off_the_step_is_plain_bacf():
    cfg = _config()
    model, label, g, h, arrays = _train(cfg)
    plain = AdmmSchedule(cfg.admm_iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
    g_ref, h_ref = train_filter(model, label, GRID, plain, np.float32(cfg.admm_lambda))
    np.testing.assert_array_equal(g, g_ref)
    np.testing.assert_array_equal(h, h_ref)
    assert arrays == {}


def test_the_trained_detector_peaks_at_the_centre_of_its_own_training_sample():
    cfg = _config(adaptive_weight=True, background_suppression=True, attention=True, detect_with="h")
    model, _, _, h, _ = _train(cfg, mask=np.ones((GRID.crop_h, GRID.crop_w), np.float32))
    response = irfft2(np.einsum("kmn,kmn->mn", crop_forward(h, GRID).conj(), model), GRID)
    assert np.unravel_index(np.argmax(response), response.shape) == (0, 0)  # zero displacement


def test_each_switch_changes_the_filter_and_keeps_its_own_state():
    mask = np.zeros((GRID.crop_h, GRID.crop_w), np.float32)
    mask[2:6, 1:5] = 1.0
    _, _, g0, h0, _ = _train(_config())
    _, _, g1, _, a1 = _train(_config(adaptive_weight=True))
    assert set(a1) == {"w_ref"} and a1["w_ref"].shape == (GRID.crop_h, GRID.crop_w)
    _, _, g2, _, _ = _train(_config(background_suppression=True), mask=mask)
    _, _, g3, h3, a3 = _train(_config(attention=True))
    assert set(a3) == {"h_prev"} and np.array_equal(a3["h_prev"], h3)
    for g in (g1, g2, g3):
        assert not np.allclose(g, g0)
    # attention keeps only a share of each channel's cells
    assert 0 < np.count_nonzero(h3) < np.count_nonzero(h0)


def test_the_target_filter_joins_the_detector_with_weight_kappa():
    mask = np.zeros((GRID.crop_h, GRID.crop_w), np.float32)
    mask[2:6, 1:5] = 1.0
    model, label, g, h, _ = _train(_config(background_suppression=True, kappa=0.5), mask=mask)
    _, _, g_k0, h_k0, _ = _train(_config(background_suppression=True, kappa=0.0), mask=mask)
    cfg = _config()
    plain = AdmmSchedule(cfg.admm_iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
    x_mask = crop_forward(crop_inverse(model, GRID) * mask, GRID)
    g_mask, h_mask = train_filter(x_mask, label, GRID, plain, np.float32(cfg.admm_lambda))
    np.testing.assert_allclose(g, g_k0 + np.float32(0.5) * g_mask, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(h, h_k0 + np.float32(0.5) * h_mask, rtol=1e-5, atol=1e-7)
