"""ADMM training of a background-aware correlation filter (ALGORITHM.md §1.8, §3.4).

One routine serves the plain BACF filter, the target filter, the scale filter and the ASTABSCF
global filter: the extras are optional arguments (a spatial ridge map for the adaptive weight,
a label weight for the response coupling, an attention object for the channel masks).

Arrays are channel-first half spectra: x is (K, M, N//2+1) complex64 from
``scipy.fft.rfft2(..., axes=(-2, -1))``. Every per-frequency step is exact on the half spectrum;
only the crop P (keep the central D_h x D_w cells, where the label puts the target) is spatial.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft

from core.filters.solver import energy, solve


@dataclass(frozen=True)
class Grid:
    """Feature-grid geometry shared by every filter of one feature block."""

    M: int
    N: int
    crop_h: int  # D_h: filter support in cells
    crop_w: int

    @property
    def T(self) -> int:
        return self.M * self.N

    @property
    def crop(self) -> tuple[slice, slice]:
        """The CENTRAL block kept by P (pitfall P3: not the top-left corner)."""
        r0 = self.M // 2 - self.crop_h // 2
        c0 = self.N // 2 - self.crop_w // 2
        return slice(r0, r0 + self.crop_h), slice(c0, c0 + self.crop_w)


def rfft2(x: np.ndarray) -> np.ndarray:
    return scipy.fft.rfft2(x, axes=(-2, -1), workers=1)


def irfft2(x_hat: np.ndarray, grid: Grid) -> np.ndarray:
    return scipy.fft.irfft2(x_hat, s=(grid.M, grid.N), axes=(-2, -1), workers=1)


@lru_cache(maxsize=32)
def _crop_dft_matrices(grid: Grid):
    """DFT matrices between the crop block and the half spectrum (built once per grid).

    The filter h is zero outside the crop, and the h-step only needs h~ on the crop, so both
    transforms are two small matrix products instead of full-grid FFTs (about 2x faster).
    """
    rows, cols = grid.crop
    r = np.arange(rows.start, rows.stop)
    c = np.arange(cols.start, cols.stop)
    ky = np.arange(grid.M)
    kx = np.arange(grid.N // 2 + 1)
    weight = np.full(kx.shape, 2.0)  # half-spectrum columns stand for themselves and their mirror
    weight[0] = 1.0
    if grid.N % 2 == 0:
        weight[-1] = 1.0
    inv_rows = np.exp(2j * np.pi * np.outer(r, ky) / grid.M).astype(np.complex64)  # (D_h, M)
    inv_cols = (weight[:, None] * np.exp(2j * np.pi * np.outer(kx, c) / grid.N) / grid.T).astype(np.complex64)
    fwd_rows = np.exp(-2j * np.pi * np.outer(ky, r) / grid.M).astype(np.complex64)  # (M, D_h)
    fwd_cols = np.exp(-2j * np.pi * np.outer(c, kx) / grid.N).astype(np.complex64)  # (D_w, Nh)
    return inv_rows, inv_cols, fwd_rows, fwd_cols


def crop_inverse(x_hat: np.ndarray, grid: Grid) -> np.ndarray:
    """irfft2(x_hat) restricted to the crop block: (K, M, N//2+1) -> (K, D_h, D_w) float32."""
    inv_rows, inv_cols, _, _ = _crop_dft_matrices(grid)
    K = x_hat.shape[0]
    partial = (x_hat.reshape(K * grid.M, -1) @ inv_cols).reshape(K, grid.M, grid.crop_w)
    return np.ascontiguousarray((inv_rows @ partial).real)


def crop_forward(h_crop: np.ndarray, grid: Grid) -> np.ndarray:
    """rfft2 of the zero-padded crop, P^T then F: (K, D_h, D_w) -> (K, M, N//2+1) complex64."""
    _, _, fwd_rows, fwd_cols = _crop_dft_matrices(grid)
    return fwd_rows @ (h_crop.astype(np.complex64) @ fwd_cols)


def embed(crop_values: np.ndarray, grid: Grid) -> np.ndarray:
    """Zero-pad (..., D_h, D_w) cropped filters back to the full (..., M, N) grid (P transposed)."""
    full = np.zeros(crop_values.shape[:-2] + (grid.M, grid.N), dtype=np.float32)
    rows, cols = grid.crop
    full[..., rows, cols] = crop_values
    return full


@dataclass(frozen=True)
class AdmmSchedule:
    iterations: int
    mu_init: float
    mu_beta: float
    mu_max: float


def train_filter(
    x: np.ndarray,
    label: np.ndarray,
    grid: Grid,
    schedule: AdmmSchedule,
    ridge,
    label_weight: float = 1.0,
    attention=None,
    sxx: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the ADMM from zero and return (g_hat, h_crop).

    g_hat: (K, M, N//2+1) the unconstrained filter spectrum (BACF detects with it);
    h_crop: (K, D_h, D_w) the cropped (and attention-masked) spatial filter h.
    ``ridge`` is lambda (scalar) or a (D_h, D_w) map lambda_r + lambda_w * w**2 on the crop.
    ``label_weight`` = 1/(1+gamma) scales the ADMM penalty of the coupled global filter (§3.4a).
    ``attention`` (core.filters.attention.ChannelAttention) gives the channel masks of step (c).
    """
    T = np.float32(grid.T)
    if sxx is None:
        sxx = energy(x)
    mu = schedule.mu_init
    h_hat = None
    l_hat = None
    h_crop = None
    for it in range(schedule.iterations):
        A = np.float32(T * mu * label_weight)
        if h_hat is None:
            g_hat = x * (label / (A + sxx))  # SOLVE with v = 0 (first iteration, from zero)
        else:
            assert l_hat is not None  # set together with h_hat
            g_hat = solve(x, label, A, h_hat - l_hat / np.float32(mu), sxx)
        spatial = crop_inverse(
            np.float32(mu) * g_hat + l_hat if l_hat is not None else np.float32(mu) * g_hat, grid
        )
        h_tilde = ((T / (ridge + np.float32(mu) * T)) * spatial).astype(np.float32)
        h_crop = h_tilde
        if attention is not None:
            h_crop = h_crop * attention.masks(h_tilde, it)
        if it == schedule.iterations - 1:
            break  # h's spectrum and the multiplier step only feed a next iteration
        h_hat = crop_forward(h_crop, grid)
        update = np.float32(mu) * (g_hat - h_hat)
        l_hat = update if l_hat is None else l_hat + update
        mu = min(schedule.mu_beta * mu, schedule.mu_max)
    assert h_crop is not None, "an ADMM schedule has at least one iteration"
    return g_hat.astype(np.complex64, copy=False), h_crop
