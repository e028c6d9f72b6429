"""Operations on half spectra (rfft2 layout) that every feature block uses.

* `gaussian_label`: the regression target of a block, a Gaussian with its peak at index (0, 0)
  (FFT order), so a filter trained on it has the target template at the patch centre.
* `shift_spectrum`: move a sample by a sub-cell displacement (ASRCF's training sample: the
  detection sample Fourier-shifted onto the new position, which saves one extraction).
* `resize_dft2`: carry a response spectrum onto another grid that covers the same image support
  (exact trigonometric interpolation; used to fuse the deep block's response into the HC grid).
"""

from __future__ import annotations

import numpy as np

from core.filters.bacf import Grid, rfft2


def gaussian_label(grid: Grid, sigma: float) -> np.ndarray:
    """Half spectrum (M, N//2+1) complex64 of exp(-(r^2 + c^2) / (2 sigma^2)), peak at index 0."""
    rows = np.roll(np.arange(grid.M) - (grid.M - 1) // 2, -((grid.M - 1) // 2))
    cols = np.roll(np.arange(grid.N) - (grid.N - 1) // 2, -((grid.N - 1) // 2))
    label = np.exp(-(rows[:, None] ** 2 + cols[None, :] ** 2) / (2 * sigma**2)).astype(np.float32)
    return rfft2(label).astype(np.complex64)


def shift_spectrum(x_hat: np.ndarray, dy_cells: float, dx_cells: float, grid: Grid) -> np.ndarray:
    """Fourier-shift (..., M, N//2+1) spectra so the content at (dy, dx) cells moves to the centre."""
    ky = np.fft.fftfreq(grid.M) * grid.M
    kx = np.arange(grid.N // 2 + 1)
    phase = np.exp(2j * np.pi * (ky[:, None] * dy_cells / grid.M + kx[None, :] * dx_cells / grid.N))
    return (x_hat * phase.astype(np.complex64)).astype(np.complex64)


def resize_dft2(r_hat: np.ndarray, small: Grid, big: Grid) -> np.ndarray:
    """Move (..., m, n//2+1) half spectra of an m x n map onto an M x N grid (resizeDFT2).

    Frequencies are copied by their signed index (zero padding when the target is larger, dropping
    the highest ones when it is smaller); Nyquist bins are never written, so the result is the
    half spectrum of a real map. Scaled by T_big / T_small so the spatial values keep their size.
    """
    ky_max = min((small.M - 1) // 2, (big.M - 1) // 2)
    kx_max = min((small.N - 1) // 2, (big.N - 1) // 2)
    out = np.zeros(r_hat.shape[:-2] + (big.M, big.N // 2 + 1), dtype=np.complex64)
    gain = np.float32(big.T / small.T)
    out[..., : ky_max + 1, : kx_max + 1] = r_hat[..., : ky_max + 1, : kx_max + 1] * gain
    if ky_max > 0:
        out[..., big.M - ky_max :, : kx_max + 1] = r_hat[..., small.M - ky_max :, : kx_max + 1] * gain
    return out
