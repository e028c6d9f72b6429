"""Adaptive spatial weight w (ALGORITHM.md §2.3, §2.5, §3.6).

w is one spatial map shared by all channels. In this BACF-based family the crop P already zeroes
the filter outside the target box, so w only matters inside the crop: we keep it on the crop block
(D_h x D_w) only, which also keeps the tracker state small.
"""

from __future__ import annotations

import numpy as np

from core.filters.bacf import Grid


def reference_bowl(grid: Grid, target_cells: tuple[float, float]) -> np.ndarray:
    """Initial reference w_r: SRDCF-style bowl, 0.1 at the centre, 5 at the target boundary.

    Evaluated on the full grid with centred coordinates (i - (M-1)/2), then cut to the crop.
    """
    t_h, t_w = (max(float(t), 1.0) for t in target_cells)
    r = np.arange(grid.M, dtype=np.float64) - (grid.M - 1) / 2
    c = np.arange(grid.N, dtype=np.float64) - (grid.N - 1) / 2
    bowl = (5.0 - 0.1) * ((r[:, None] / (0.5 * t_h)) ** 2 + (c[None, :] / (0.5 * t_w)) ** 2) + 0.1
    rows, cols = grid.crop
    return bowl[rows, cols].astype(np.float32)


def filter_energy(h_crop: np.ndarray, grid: Grid) -> np.ndarray:
    """E = sum_k (T h_k)^2 with h in the un-normalised inverse-DFT scale of the ASRCF code."""
    scaled = np.float32(grid.T) * h_crop
    return np.einsum("kij,kij->ij", scaled, scaled)


def update_weight(
    h_crop: np.ndarray,
    w_ref: np.ndarray,
    grid: Grid,
    lambda_w: float,
    lambda_ref: float,
    w_init: float,
    mode: str,
) -> np.ndarray:
    """Solve the w-subproblem min_w lambda_w/2 sum_k ||w h_k||^2 + lambda_ref/2 ||w - w_ref||^2.

    mode 'exact': the closed form. mode 'asrcf': the 2-step ADMM of the ASRCF code (q = v = w_init,
    penalty 1 then 10), which lets w_ref act only weakly (pitfall P10); kept to reproduce ASRCF.
    """
    E = filter_energy(h_crop, grid)
    if mode == "exact":
        return (lambda_ref * w_ref / (lambda_ref + lambda_w * E)).astype(np.float32)
    q = np.full_like(w_ref, w_init)
    v = np.full_like(w_ref, w_init)
    w = q
    mu_w = 1.0
    for _ in range(2):
        w = (q - v) / (1.0 + (lambda_w / mu_w) * E)
        q = (lambda_ref * w_ref + mu_w * (w + v)) / (lambda_ref + mu_w)
        v = v + (w - q)
        mu_w = min(10.0 * mu_w, 1e4)
    return w.astype(np.float32)
