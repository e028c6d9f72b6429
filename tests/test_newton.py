"""Sub-pixel peak refinement on synthetic responses with a known peak."""

import numpy as np
import pytest
import scipy.fft

from core.filters.newton import refine_peaks, signed_freqs, signed_index


def _periodic_gaussian(M, N, cy, cx, sigma):
    rows, cols = np.mgrid[0:M, 0:N]
    dy = (rows - cy + M / 2) % M - M / 2
    dx = (cols - cx + N / 2) % N - N / 2
    return np.exp(-(dy**2 + dx**2) / (2 * sigma**2))


def test_signed_frequency_order_matches_bacf():
    assert signed_freqs(6).tolist() == [0, 1, 2, 3, -2, -1]
    assert signed_freqs(5).tolist() == [0, 1, 2, -2, -1]
    assert signed_index(np.array([0, 1, 2, 3, 4, 5]), 6).tolist() == [0, 1, 2, 3, -2, -1]


@pytest.mark.parametrize("M,N", [(50, 50), (49, 37)])
@pytest.mark.parametrize("cy,cx", [(3.3, -7.6), (0.45, 0.2), (-20.25, 14.7)])
def test_newton_finds_known_subpixel_peak(M, N, cy, cx):
    r = _periodic_gaussian(M, N, cy, cx, 3.0).astype(np.float32)[None]
    r_hat = scipy.fft.rfft2(r)
    dy, dx, value = refine_peaks(r_hat, r, 50)
    assert abs(dy[0] - cy) < 0.02 and abs(dx[0] - cx) < 0.02
    assert value[0] >= r.max()
    # five iterations are enough on a smooth peak
    dy5, dx5, _ = refine_peaks(r_hat, r, 5)
    assert abs(dy5[0] - cy) < 0.02 and abs(dx5[0] - cx) < 0.02


def test_zero_iterations_returns_grid_peak_and_stack_is_independent():
    M = N = 40
    stack = np.stack(
        [_periodic_gaussian(M, N, 5.2, -3.7, 2.5), 0.5 * _periodic_gaussian(M, N, -11.0, 8.4, 2.5)]
    )
    stack = stack.astype(np.float32)
    r_hat = scipy.fft.rfft2(stack)
    dy, dx, value = refine_peaks(r_hat, stack, 0)
    assert dy.tolist() == [5.0, -11.0] and dx.tolist() == [-4.0, 8.0]
    dy, dx, value = refine_peaks(r_hat, stack, 10)
    np.testing.assert_allclose(dy, [5.2, -11.0], atol=0.02)
    np.testing.assert_allclose(dx, [-3.7, 8.4], atol=0.02)
    assert value[0] > value[1]


def test_newton_never_ends_below_grid_maximum():
    rng = np.random.default_rng(0)
    r = rng.standard_normal((3, 20, 20)).astype(np.float32)  # rough, many local maxima
    r_hat = scipy.fft.rfft2(r)
    _, _, value = refine_peaks(r_hat, r, 50)
    assert np.all(value >= r.reshape(3, -1).max(axis=1) - 1e-6)
