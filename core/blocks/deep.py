"""The DEEP feature block (ALGORITHM.md §3.0, §3.7, §4; design A of §4.3).

A second correlation-filter block on CNN features: its own odd n x n grid over the SAME image
support as the hand-crafted (HC) block, and its own label width, window, crop, saliency mask,
spatial weight, attention keep-rate (0.2) and feature-model learning rate (0.008, the seed's
value). One CNN forward per frame at the centre scale; the training sample is that detection
sample Fourier-shifted onto the new position (as the HC block does), so the network never runs
twice per frame.

Fusion (§3.7): the deep response spectrum is brought onto the HC grid by `resize_dft2` (exact
trigonometric interpolation, because both grids cover the same support) and mixed into the HC
response by the tracker before Newton.
"""

from __future__ import annotations

import math

import numpy as np

from core.blocks.base import REAL, ArrayShapes, FeatureBlock
from core.config import TrackerConfig
from core.deep.errors import DeepConfigError
from core.features.patch import sample_patch
from core.filters.bacf import Grid, rfft2
from core.filters.solver import inner
from core.filters.spectrum import resize_dft2

PREFIX = "deep_"


def power_normalise(x: np.ndarray) -> np.ndarray:
    """ECO's per-block L2 normalisation (§4.4): unit mean energy per element."""
    total = float(np.sum(x * x, dtype=np.float64))
    return x * np.float32(math.sqrt(x.size / max(total, 1e-12)))


def pca_basis(cells: np.ndarray, k: int) -> np.ndarray:
    """(C, k) float32 orthonormal basis of the k leading principal directions of (n*n, C) cells."""
    flat = cells.reshape(-1, cells.shape[-1]).astype(np.float64)
    flat = flat - flat.mean(axis=0)
    _, _, vt = np.linalg.svd(flat, full_matrices=False)
    basis = vt[:k].T
    # fix each direction's sign (SVD's is arbitrary) so the basis is reproducible (P24)
    signs = np.sign(basis[np.argmax(np.abs(basis), axis=0), np.arange(basis.shape[1])])
    return np.ascontiguousarray(basis * signs, dtype=np.float32)


class DeepBlock(FeatureBlock):
    """Features, detection and training of the deep block of one tracker."""

    def __init__(self, config: TrackerConfig, extractor, window_px: int, base_hw, hc_grid: Grid):
        self.extractor = extractor
        self.layer = config.deep_layer or extractor.spec.outputs[-1].name
        out = extractor.spec.output(self.layer)
        self.channels_in = out.channels
        if config.deep_channels is not None and config.deep_channels > out.channels:
            # a PCA cannot make more channels than it is given: the tracker would run with the
            # layer's, and write a state that no tracker of this config can read back
            raise DeepConfigError(
                f"deep_channels {config.deep_channels} exceeds the {out.channels} channels of "
                f"{extractor.spec.name} {self.layer}"
            )
        n = config.deep_cells
        self.patch_px = n * out.stride
        self.hc_grid = hc_grid
        cell_px = window_px / n  # one deep cell covers this many pixels of the scale-1 support
        target_cells = (base_hw[0] / cell_px, base_hw[1] / cell_px)
        crop_h = min(max(int(math.floor(target_cells[0])), 1), n)
        crop_w = min(max(int(math.floor(target_cells[1])), 1), n)
        super().__init__(
            config,
            grid=Grid(n, n, crop_h, crop_w),
            channels=config.deep_channels or out.channels,
            cell_px=cell_px,
            target_cells=target_cells,
            sigma=self.label_sigma(target_cells, config.deep_sigma_factor),
            learning_rate=config.deep_learning_rate,
            attention_rate=config.deep_attention_rate,
            prefix=PREFIX,
        )

    def extra_array_shapes(self) -> ArrayShapes:
        if not self.config.deep_channels:
            return {}
        return {self.name("basis"): (REAL, (self.channels_in, self.K))}

    def mask_cells(self, target_px: tuple[float, float], scale: float) -> tuple[float, float]:
        """The target's size in deep cells, for the saliency mask."""
        return self.target_cells

    def features(self, image: np.ndarray, center_yx, side_px: int, arrays: dict, first: bool) -> np.ndarray:
        """Windowed, normalised deep spectrum (K, n, n//2+1) of the patch of `side_px` at center.

        With `deep_channels` the first frame learns a fixed PCA basis, kept in the state."""
        patch = sample_patch(image, center_yx, (side_px, side_px), (self.patch_px, self.patch_px))
        cells = self.extractor.extract(patch)[self.layer]  # (n, n, C)
        if self.config.deep_channels:
            if first:
                arrays[self.name("basis")] = pca_basis(cells, self.K)
            cells = cells @ arrays[self.name("basis")]
        cells = power_normalise(cells)
        windowed = cells.transpose(2, 0, 1) * self.window
        return rfft2(windowed).astype(np.complex64)

    def response_on_hc_grid(self, arrays: dict, x_hat: np.ndarray) -> np.ndarray:
        """The deep response spectrum on the HC grid, (M, N//2+1) complex64."""
        r_hat = inner(self.detection_filter(arrays), x_hat)
        return resize_dft2(r_hat, self.grid, self.hc_grid)
