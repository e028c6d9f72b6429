"""Channel-wise binary attention (ALGORITHM.md §3.5, A3DCF's J-step with the ridge corrected).

Inside each ADMM iteration of the global filter, a ridge-regularised copy J of the filter is
solved, blended with last frame's filter, and each channel keeps only its ceil(rho*T)-1 strongest
cells (within the target-rectangle prior, which is the crop block itself). The resulting 0/1
masks P^k multiply the cropped filter.
"""

from __future__ import annotations

import math

import numpy as np

from core.filters.bacf import Grid, crop_forward, irfft2
from core.filters.solver import solve


class ChannelAttention:
    def __init__(
        self,
        x: np.ndarray,
        label: np.ndarray,
        grid: Grid,
        sxx: np.ndarray,
        lambda_j: float,
        label_weight: float,
        rate: float,
        eta: float,
        h_prev_crop: np.ndarray | None,
        every_iter: bool,
    ):
        self.x = x
        self.label = label
        self.grid = grid
        self.sxx = sxx
        self.A = np.float32(grid.T * lambda_j * label_weight)
        self.keep = max(math.ceil(rate * grid.T) - 1, 1)
        self.eta = np.float32(eta)
        self.h_prev_crop = h_prev_crop
        self.every_iter = every_iter
        K = x.shape[0]
        self.prior = np.ones((K, grid.crop_h, grid.crop_w), dtype=np.float32)
        self.P = self.prior

    def masks(self, h_tilde_crop: np.ndarray, iteration: int) -> np.ndarray:
        if iteration > 0 and not self.every_iter:
            return self.P
        grid = self.grid
        j_ref = crop_forward(h_tilde_crop * self.P, grid)
        j_hat = solve(self.x, self.label, self.A, j_ref, self.sxx)
        J = irfft2(j_hat, grid)
        rows, cols = grid.crop
        if self.h_prev_crop is not None:
            # F^-1(eta j_hat + (1-eta) h_prev_hat) = eta J + (1-eta) h_prev, and h_prev lives on the crop
            J = self.eta * J
            J[:, rows, cols] += (1 - self.eta) * self.h_prev_crop
        magnitude = np.abs(J).reshape(J.shape[0], -1)
        T = magnitude.shape[1]
        threshold = np.partition(magnitude, T - self.keep, axis=1)[:, T - self.keep]
        inside = np.abs(J[:, rows, cols])
        P = (inside >= threshold[:, None, None]) & (inside > 0)
        empty = ~P.any(axis=(1, 2))
        P = P.astype(np.float32)
        P[empty] = self.prior[empty]  # guard: a channel never loses its whole support
        self.P = P
        return P
