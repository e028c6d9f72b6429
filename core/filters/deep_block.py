"""The DEEP feature block (ALGORITHM.md §3.0, §3.7, §4; design A of §4.3).

A second, independent correlation-filter block on CNN features: its own odd n x n grid over the
SAME image support as the hand-crafted (HC) block, its own label (sigma factor 1/4 of the target
size, pytracking's deep value), window, crop, saliency mask, spatial weight and attention prior,
and its own feature-model learning rate (0.008, the seed's value). One CNN forward per frame at
the centre scale; the training sample is that detection sample Fourier-shifted onto the new
position (as the HC block does), so the network never runs twice per frame.

Fusion (§3.7): the deep response spectrum is brought onto the HC grid by ``resize_dft2`` (zero
padding / truncating the spectrum, which is exact trigonometric interpolation because both grids
cover the same support) and mixed as ``r = (1 - w_deep) r_HC + w_deep r_DEEP`` before Newton.

Everything persistent lives in the caller's array dict under ``deep_*`` names; the geometry here
is derived from the HC block's scalars and the config, so a restored tracker rebuilds it exactly.
"""

from __future__ import annotations

import math

import numpy as np

from core.features.patch import sample_patch
from core.filters.astabscf import train_block
from core.filters.bacf import Grid, crop_forward, rfft2

PREFIX = "deep_"


def fft_label(grid: Grid, sigma: float) -> np.ndarray:
    """Half spectrum of a Gaussian label with its peak at index 0 (FFT order), as the HC block's."""
    rows = np.roll(np.arange(grid.M) - (grid.M - 1) // 2, -((grid.M - 1) // 2))
    cols = np.roll(np.arange(grid.N) - (grid.N - 1) // 2, -((grid.N - 1) // 2))
    label = np.exp(-(rows[:, None] ** 2 + cols[None, :] ** 2) / (2 * sigma**2)).astype(np.float32)
    return rfft2(label).astype(np.complex64)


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


def shift_spectrum(x_hat: np.ndarray, dy_cells: float, dx_cells: float, grid: Grid) -> np.ndarray:
    """Fourier-shift (K, M, N//2+1) spectra so the content at (dy, dx) cells moves to the centre."""
    ky = np.fft.fftfreq(grid.M) * grid.M
    kx = np.arange(grid.N // 2 + 1)
    phase = np.exp(2j * np.pi * (ky[:, None] * dy_cells / grid.M + kx[None, :] * dx_cells / grid.N))
    return (x_hat * phase.astype(np.complex64)).astype(np.complex64)


def power_normalise(x: np.ndarray) -> np.ndarray:
    """ECO's per-block L2 normalisation (§4.4): unit mean energy per element."""
    total = float(np.sum(x * x, dtype=np.float64))
    return x * np.float32(math.sqrt(x.size / max(total, 1e-12)))


class DeepBlock:
    """Geometry, features, detection and training of the deep block of one tracker."""

    def __init__(self, config, extractor, window_px: int, base_hw: tuple[float, float], hc_grid: Grid):
        self.config = config
        self.extractor = extractor
        self.layer = config.deep_layer or extractor.spec.outputs[-1].name
        out = extractor.spec.output(self.layer)
        self.channels_in = out.channels
        n = config.deep_cells
        self.patch_px = n * out.stride
        self.hc_grid = hc_grid
        # one deep cell covers window_px / n pixels of the (scale-1) support
        cell_px = window_px / n
        self.cell_px = cell_px
        target_cells = (base_hw[0] / cell_px, base_hw[1] / cell_px)
        crop_h = min(max(int(math.floor(target_cells[0])), 1), n)
        crop_w = min(max(int(math.floor(target_cells[1])), 1), n)
        self.grid = Grid(n, n, crop_h, crop_w)
        self.target_cells = target_cells
        self.window = np.outer(np.hanning(n), np.hanning(n)).astype(np.float32)
        sigma = math.sqrt(max(target_cells[0], 1.0) * max(target_cells[1], 1.0)) * config.deep_sigma_factor
        self.label = fft_label(self.grid, sigma)
        self.K = config.deep_channels or out.channels

    # ------------------------------------------------------------------ state layout

    def array_shapes(self) -> dict[str, tuple[np.dtype, tuple]]:
        cfg, g = self.config, self.grid
        spectrum = (self.K, g.M, g.N // 2 + 1)
        crop = (self.K, g.crop_h, g.crop_w)
        shapes: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
            PREFIX + "model": (np.dtype(np.complex64), spectrum)
        }
        if cfg.detect_with == "g":
            shapes[PREFIX + "g_det"] = (np.dtype(np.complex64), spectrum)
        else:
            shapes[PREFIX + "h_det"] = (np.dtype(np.float32), crop)
        if cfg.attention:
            shapes[PREFIX + "h_prev"] = (np.dtype(np.float32), crop)
        if cfg.adaptive_weight:
            shapes[PREFIX + "w_ref"] = (np.dtype(np.float32), (g.crop_h, g.crop_w))
        if cfg.deep_channels:
            shapes[PREFIX + "basis"] = (np.dtype(np.float32), (self.channels_in, self.K))
        return shapes

    # ------------------------------------------------------------------ features

    def features(self, image: np.ndarray, center_yx, side_px: int, arrays: dict, first: bool) -> np.ndarray:
        """Windowed, normalised deep spectrum (K, n, n//2+1) of the patch of ``side_px`` at center."""
        patch = sample_patch(image, center_yx, (side_px, side_px), (self.patch_px, self.patch_px))
        cells = self.extractor.extract(patch)[self.layer]  # (n, n, C)
        if self.config.deep_channels:
            if first:
                arrays[PREFIX + "basis"] = pca_basis(cells, self.K)
            cells = cells @ arrays[PREFIX + "basis"]
        cells = power_normalise(cells)
        windowed = cells.transpose(2, 0, 1) * self.window
        return rfft2(windowed).astype(np.complex64)

    # ------------------------------------------------------------------ detection

    def response_on_hc_grid(self, arrays: dict, x_hat: np.ndarray) -> np.ndarray:
        """The deep response spectrum on the HC grid, (M, N//2+1) complex64."""
        if PREFIX + "g_det" in arrays:
            filt = arrays[PREFIX + "g_det"]
        else:
            filt = crop_forward(arrays[PREFIX + "h_det"], self.grid)
        r_hat = np.einsum("kmn,kmn->mn", filt.conj(), x_hat)
        return resize_dft2(r_hat, self.grid, self.hc_grid)

    def training_sample(
        self, x_hat: np.ndarray, move_y_px: float, move_x_px: float, scale: float
    ) -> np.ndarray:
        step = self.cell_px * scale
        return shift_spectrum(x_hat, move_y_px / step, move_x_px / step, self.grid)

    # ------------------------------------------------------------------ training

    def learn(
        self, arrays: dict, sample: np.ndarray, first: bool, frame_no: int, mask: np.ndarray | None
    ) -> None:
        """One training step of the deep block (§3.9), same order as the HC block's."""
        cfg, grid = self.config, self.grid
        if first:
            model = sample
        else:
            eta = np.float32(cfg.deep_learning_rate)
            model = ((1 - eta) * arrays[PREFIX + "model"] + eta * sample).astype(np.complex64)
        arrays[PREFIX + "model"] = model
        g, h = train_block(
            model,
            self.label,
            grid,
            cfg,
            arrays,
            PREFIX,
            first=first,
            frame_no=frame_no,
            mask=mask,
            target_cells=self.target_cells,
            attention_rate=cfg.deep_attention_rate,
        )
        self._store(arrays, g, h)

    def _store(self, arrays: dict, g: np.ndarray, h: np.ndarray) -> None:
        if self.config.detect_with == "g":
            arrays[PREFIX + "g_det"] = g
        else:
            arrays[PREFIX + "h_det"] = h


def pca_basis(cells: np.ndarray, k: int) -> np.ndarray:
    """(C, k) float32 orthonormal basis of the k leading principal directions of (n*n, C) cells."""
    flat = cells.reshape(-1, cells.shape[-1]).astype(np.float64)
    flat = flat - flat.mean(axis=0)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    basis = vt[:k].T
    # fix each direction's sign (SVD's is arbitrary) so the basis is reproducible
    signs = np.sign(basis[np.argmax(np.abs(basis), axis=0), np.arange(basis.shape[1])])
    return np.ascontiguousarray(basis * signs, dtype=np.float32)
