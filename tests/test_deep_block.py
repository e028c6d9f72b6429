"""The deep block's helpers (core/blocks/deep.py, core/filters/spectrum.py): spectral resize, Fourier shift, the
per-block power normalisation and the fixed PCA basis. Pure numpy; no model files needed."""

import numpy as np
import pytest

from core.blocks.deep import pca_basis, power_normalise
from core.filters.bacf import Grid, irfft2, rfft2
from core.filters.spectrum import resize_dft2, shift_spectrum


def test_resize_dft2_interpolates_through_the_coarse_samples():
    # an odd n x n map, upsampled onto a 3n x 3n grid covering the same support: every third
    # sample of the fine map is the coarse map (trigonometric interpolation, no Nyquist bin)
    rng = np.random.default_rng(0)
    small, big = Grid(13, 13, 3, 3), Grid(39, 39, 9, 9)
    coarse = rng.normal(size=(13, 13)).astype(np.float32)
    fine = irfft2(resize_dft2(rfft2(coarse).astype(np.complex64), small, big), big)
    np.testing.assert_allclose(fine[::3, ::3], coarse, atol=1e-4)
    assert not np.allclose(fine[1::3, ::3], coarse, atol=1e-2)  # in between, interpolated values


@pytest.mark.parametrize("big_shape", [(50, 50), (48, 60), (25, 25)])
def test_resize_dft2_keeps_the_peak_location_of_a_smooth_response(big_shape):
    n = 25
    small, big = Grid(n, n, 5, 5), Grid(*big_shape, 5, 5)
    yy, xx = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    dy, dx = 3, -4  # the peak, in signed small-grid cells (FFT order: index 0 = no shift)
    d2 = ((yy - dy + n // 2) % n - n // 2) ** 2 + ((xx - dx + n // 2) % n - n // 2) ** 2
    response = np.exp(-d2 / (2 * 2.0**2)).astype(np.float32)
    fine = irfft2(resize_dft2(rfft2(response).astype(np.complex64), small, big), big)
    py, px = np.unravel_index(np.argmax(fine), fine.shape)
    py = (py + big.M // 2) % big.M - big.M // 2
    px = (px + big.N // 2) % big.N - big.N // 2
    assert abs(py - dy * big.M / n) <= 1 and abs(px - dx * big.N / n) <= 1
    assert fine.max() == pytest.approx(response.max(), rel=0.05)  # the amplitude is kept


def test_resize_dft2_down_then_identity():
    rng = np.random.default_rng(1)
    g = Grid(25, 25, 5, 5)
    spectrum = rfft2(rng.normal(size=(2, 25, 25))).astype(np.complex64)
    np.testing.assert_allclose(resize_dft2(spectrum, g, g), spectrum, rtol=1e-6, atol=1e-4)
    smaller = resize_dft2(spectrum, g, Grid(13, 13, 3, 3))
    assert smaller.shape == (2, 13, 7)


def test_shift_spectrum_moves_content_by_whole_cells():
    rng = np.random.default_rng(2)
    g = Grid(25, 25, 5, 5)
    x = rng.normal(size=(3, 25, 25)).astype(np.float32)
    shifted = irfft2(shift_spectrum(rfft2(x).astype(np.complex64), 2.0, -3.0, g), g)
    np.testing.assert_allclose(shifted, np.roll(x, (-2, 3), axis=(1, 2)), atol=1e-4)


def test_power_normalise_gives_unit_mean_energy():
    x = np.random.default_rng(3).normal(5, 3, size=(13, 13, 40)).astype(np.float32)
    y = power_normalise(x)
    assert float(np.mean(y.astype(np.float64) ** 2)) == pytest.approx(1.0, rel=1e-5)
    assert np.all(power_normalise(np.zeros((3, 3, 2), np.float32)) == 0)  # no division by zero


def test_pca_basis_is_orthonormal_deterministic_and_captures_the_main_directions():
    rng = np.random.default_rng(4)
    # 40 channels that are mixtures of 4 sources plus small noise: 4 components explain them
    sources = rng.normal(size=(25 * 25, 4))
    cells = (sources @ rng.normal(size=(4, 40)) + 0.01 * rng.normal(size=(625, 40))).astype(np.float32)
    basis = pca_basis(cells.reshape(25, 25, 40), 4)
    assert basis.shape == (40, 4) and basis.dtype == np.float32
    np.testing.assert_allclose(basis.T @ basis, np.eye(4), atol=1e-5)
    np.testing.assert_array_equal(basis, pca_basis(cells.reshape(25, 25, 40), 4))
    centred = cells - cells.mean(axis=0)
    kept = np.linalg.norm(centred @ basis) ** 2 / np.linalg.norm(centred) ** 2
    assert kept > 0.999
