"""The Sherman-Morrison solver and the BACF ADMM pieces against direct computations."""

import numpy as np
import pytest

from core.filters.bacf import AdmmSchedule, Grid, embed, irfft2, rfft2, train_filter
from core.filters.solver import energy, inner, inner_stack, solve


def _random_complex(rng, shape):
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)


@pytest.mark.parametrize("K", [1, 3, 8])
def test_solve_matches_dense_linear_solve(K):
    rng = np.random.default_rng(K)
    F = 7  # frequencies
    x = _random_complex(rng, (K, F))
    v = _random_complex(rng, (K, F))
    c = _random_complex(rng, (F,))
    A = np.float32(0.37)
    z = solve(x, c, A, v)
    for j in range(F):
        xj = x[:, j].astype(np.complex128)[:, None]
        system = xj @ xj.conj().T + A * np.eye(K)
        rhs = c[j] * xj[:, 0] + A * v[:, j]
        expected = np.linalg.solve(system, rhs)
        np.testing.assert_allclose(z[:, j], expected, rtol=2e-4, atol=2e-5)


def test_solve_with_per_frequency_A_and_precomputed_energy():
    rng = np.random.default_rng(1)
    x = _random_complex(rng, (4, 5, 3))
    v = _random_complex(rng, (4, 5, 3))
    c = _random_complex(rng, (5, 3))
    A = rng.uniform(0.1, 3.0, (5, 3)).astype(np.float32)
    z = solve(x, c, A, v, energy(x))
    # the defining equation holds: x (x^H z) + A z == c x + A v
    lhs = x * inner(x, z) + A * z
    np.testing.assert_allclose(lhs, c * x + A * v, rtol=1e-4, atol=1e-4)


def test_energy_and_inner():
    rng = np.random.default_rng(2)
    x = _random_complex(rng, (3, 4))
    v = _random_complex(rng, (3, 4))
    np.testing.assert_allclose(energy(x), np.sum(np.abs(x) ** 2, axis=0), rtol=1e-5)
    np.testing.assert_allclose(inner(x, v), np.sum(np.conj(x) * v, axis=0), rtol=1e-5)


@pytest.mark.parametrize("shape", [(42, 50, 26), (37, 35, 18), (96, 25, 13), (1, 3, 2), (5, 7)])
def test_channel_sums_are_einsums_bytes(shape):
    """The numba kernels add the channels in einsum's order: the same bytes, not just close."""
    rng = np.random.default_rng(sum(shape))
    x = _random_complex(rng, shape)
    v = _random_complex(rng, shape) * np.float32(3.0)
    expected_energy = np.einsum("k...,k...->...", x.real, x.real) + np.einsum(
        "k...,k...->...", x.imag, x.imag
    )
    np.testing.assert_array_equal(energy(x), expected_energy)
    got = inner(x, v)
    assert got.dtype == np.complex64 and got.shape == shape[1:]
    np.testing.assert_array_equal(
        got.view(np.float32), np.einsum("k...,k...->...", x.conj(), v).view(np.float32)
    )
    # a stack of samples (a filter against every scale), and a non-contiguous view
    stack = _random_complex(rng, (5,) + shape)
    np.testing.assert_array_equal(
        inner_stack(x, stack).view(np.float32),
        np.einsum("k...,sk...->s...", x.conj(), stack).view(np.float32),
    )
    view = stack[:, ::-1][0]
    np.testing.assert_array_equal(
        inner(x, view).view(np.float32), np.einsum("k...,k...->...", x.conj(), view).view(np.float32)
    )
    # x^H v and v^T conj(x) are the same sums (products commute bit for bit)
    np.testing.assert_array_equal(
        inner(x, v).view(np.float32), np.einsum("k...,k...->...", v, x.conj()).view(np.float32)
    )


def test_channel_sums_keep_einsum_for_other_dtypes():
    rng = np.random.default_rng(5)
    x = (rng.standard_normal((3, 4)) + 1j * rng.standard_normal((3, 4))).astype(np.complex128)
    assert inner(x, x).dtype == np.complex128 and energy(x).dtype == np.float64
    np.testing.assert_allclose(inner(x, x).real, energy(x))


def test_crop_is_central_block():
    grid = Grid(M=10, N=9, crop_h=4, crop_w=3)
    rows, cols = grid.crop
    assert (rows.start, rows.stop) == (3, 7)
    assert (cols.start, cols.stop) == (3, 6)
    full = embed(np.ones((2, 4, 3), np.float32), grid)
    assert full.shape == (2, 10, 9) and full.sum() == 24 and full[:, 3:7, 3:6].all()


def test_half_spectrum_roundtrip():
    rng = np.random.default_rng(3)
    grid = Grid(M=12, N=11, crop_h=3, crop_w=3)
    x = rng.standard_normal((2, 12, 11)).astype(np.float32)
    np.testing.assert_allclose(irfft2(rfft2(x), grid), x, atol=1e-5)


def _gaussian_label(grid, sigma):
    r = np.roll(np.arange(grid.M) - (grid.M - 1) // 2, -((grid.M - 1) // 2))
    c = np.roll(np.arange(grid.N) - (grid.N - 1) // 2, -((grid.N - 1) // 2))
    return np.exp(-(r[:, None] ** 2 + c[None, :] ** 2) / (2 * sigma**2)).astype(np.float32)


def test_first_admm_g_step_is_ridge_closed_form_and_h_is_cropped():
    rng = np.random.default_rng(4)
    grid = Grid(M=16, N=16, crop_h=5, crop_w=4)
    x = rfft2(rng.standard_normal((3, 16, 16)).astype(np.float32)).astype(np.complex64)
    y = rfft2(_gaussian_label(grid, 1.5)).astype(np.complex64)
    g, h = train_filter(x, y, grid, AdmmSchedule(1, 1.0, 10.0, 1e4), np.float32(0.01))
    expected = x * (y / (grid.T + np.sum(np.abs(x) ** 2, axis=0)))
    np.testing.assert_allclose(g, expected, rtol=1e-4, atol=1e-6)
    # h is T/(T mu + lambda) F^-1(mu g) on the central block only
    full = irfft2(g, grid) * (grid.T / (grid.T + 0.01))
    rows, cols = grid.crop
    np.testing.assert_allclose(h, full[:, rows, cols], rtol=1e-4, atol=1e-7)


def test_admm_filter_localises_a_shifted_sample():
    """A filter trained on a random texture responds with its peak at the shift of a shifted copy."""
    rng = np.random.default_rng(5)
    grid = Grid(M=32, N=32, crop_h=12, crop_w=12)
    base = rng.standard_normal((4, 32, 32)).astype(np.float32)
    x = rfft2(base).astype(np.complex64)
    y = rfft2(_gaussian_label(grid, 1.0)).astype(np.complex64)
    g, _ = train_filter(x, y, grid, AdmmSchedule(2, 1.0, 10.0, 1e4), np.float32(0.01))
    shifted = np.roll(base, (3, -5), axis=(1, 2))
    response = irfft2(np.sum(g.conj() * rfft2(shifted), axis=0), grid)
    peak = np.unravel_index(np.argmax(response), response.shape)
    assert peak == (3, 32 - 5)
