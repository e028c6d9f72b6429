"""Sub-pixel peak of a correlation response by Newton's method (ALGORITHM.md §1.9 step 3).

The response r (M x N, real) is the inverse DFT of r_hat; its trigonometric interpolant

    f(py, px) = (1/T) Re sum_{ky,kx} r_hat[ky, kx] exp(i (ky py + kx px))

is smooth, so the grid maximum is refined by Newton steps on (py, px), phases in radians.
We work on the half spectrum (rfft2 layout): columns 1..N/2-1 stand for themselves and their
mirrored conjugates, so they carry weight 2; column 0 and (N even) the Nyquist column weight 1.
Rows use the FFT order [0 .. ceil((M-1)/2), -floor((M-1)/2) .. -1] (the Nyquist row counts as +M/2),
the convention of the BACF code.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np


def signed_freqs(n: int) -> np.ndarray:
    """Integer frequencies of an n-point DFT in FFT order, Nyquist (n even) taken as +n/2."""
    k = np.arange(n)
    return np.where(k <= (n - 1) // 2 + (n % 2 == 0), k, k - n).astype(np.float64)


def signed_index(idx: np.ndarray, n: int) -> np.ndarray:
    """Grid index -> signed displacement in [-floor((n-1)/2), ceil((n-1)/2)]."""
    half = (n - 1) // 2
    return (idx + half) % n - half


@lru_cache(maxsize=64)
def _frequency_tables(M: int, N: int, Nh: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per grid (built once, read-only): the row and column frequencies and their derivative
    factors, d^0, d^1, d^2 of exp(i ky py) per row frequency, and of exp(i kx px) per column
    frequency times the half-spectrum weight of the column."""
    ky = signed_freqs(M)
    kx = np.arange(Nh, dtype=np.float64)
    wx = np.full(kx.shape, 2.0)
    wx[0] = 1.0
    if N % 2 == 0:
        wx[-1] = 1.0
    ky_powers = np.stack([np.ones_like(ky), 1j * ky, -(ky**2)])
    kx_powers = np.stack([np.ones_like(kx), 1j * kx, -(kx**2)], axis=1) * wx[:, None]
    tables = (ky, kx, ky_powers, kx_powers)
    for table in tables:
        table.flags.writeable = False
    return tables


def refine_peaks(
    r_hat: np.ndarray, r: np.ndarray, iterations: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine the grid maximum of each response of a stack.

    r_hat: (S, M, N//2+1) half spectra, r: (S, M, N) the matching real responses.
    Returns (dy, dx, value): signed sub-cell displacements of the peak and the interpolated peak
    value, each of shape (S,). If Newton ends below the grid maximum, the grid maximum is kept.
    """
    S, M, N = r.shape
    flat = r.reshape(S, -1).argmax(axis=1)
    grid_val = r.reshape(S, -1)[np.arange(S), flat].astype(np.float64)
    row, col = np.divmod(flat, N)
    dy0 = signed_index(row, M).astype(np.float64)
    dx0 = signed_index(col, N).astype(np.float64)
    if iterations <= 0:
        return dy0, dx0, grid_val

    R = r_hat.astype(np.complex128)
    ky, kx, ky_powers, kx_powers = _frequency_tables(M, N, r_hat.shape[2])
    T = float(M * N)
    py = 2 * np.pi * dy0 / M
    px = 2 * np.pi * dx0 / N

    def evaluate(py, px):
        """(S, 3, 3) table F[a, b] = d^a/dpy^a d^b/dpx^b f, from two batched matrix products."""
        ey = np.exp(1j * py[:, None] * ky[None, :])[:, None, :] * ky_powers[None]  # (S, 3, M)
        ex = np.exp(1j * px[:, None] * kx[None, :])[:, :, None] * kx_powers[None]  # (S, Nh, 3)
        return (ey @ R @ ex).real / T

    for _ in range(iterations):
        table = evaluate(py, px)
        fy, fx = table[:, 1, 0], table[:, 0, 1]
        fyy, fxx, fxy = table[:, 2, 0], table[:, 0, 2], table[:, 1, 1]
        det = fyy * fxx - fxy * fxy
        safe = np.abs(det) > 1e-30
        det = np.where(safe, det, 1.0)
        step_y = np.where(safe, (fxx * fy - fxy * fx) / det, 0.0)
        step_x = np.where(safe, (fyy * fx - fxy * fy) / det, 0.0)
        py = py - step_y
        px = px - step_x

    value = evaluate(py, px)[:, 0, 0]
    dy = (np.mod(py + np.pi, 2 * np.pi) - np.pi) / (2 * np.pi) * M
    dx = (np.mod(px + np.pi, 2 * np.pi) - np.pi) / (2 * np.pi) * N
    worse = ~(value >= grid_val)  # also catches NaN
    dy = np.where(worse, dy0, dy)
    dx = np.where(worse, dx0, dx)
    value = np.where(worse, grid_val, value)
    return dy, dx, value
