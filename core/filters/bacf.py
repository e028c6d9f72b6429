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
    rows, cols = grid.crop
    mu = schedule.mu_init
    h_hat = None
    l_hat = None
    h_crop = None
    for it in range(schedule.iterations):
        A = np.float32(T * mu * label_weight)
        if h_hat is None:
            g_hat = x * (label / (A + sxx))  # SOLVE with v = 0 (first iteration, from zero)
        else:
            g_hat = solve(x, label, A, h_hat - l_hat / np.float32(mu), sxx)
        spatial = irfft2(np.float32(mu) * g_hat + l_hat if l_hat is not None else np.float32(mu) * g_hat, grid)
        h_tilde = (T / (ridge + np.float32(mu) * T)) * spatial[:, rows, cols]
        h_crop = h_tilde.astype(np.float32)
        if attention is not None:
            h_crop = h_crop * attention.masks(h_tilde, it)
        h_hat = rfft2(embed(h_crop, grid)).astype(np.complex64)
        update = np.float32(mu) * (g_hat - h_hat)
        l_hat = update if l_hat is None else l_hat + update
        mu = min(schedule.mu_beta * mu, schedule.mu_max)
    return g_hat.astype(np.complex64), h_crop
