"""One correlation-filter feature block (ALGORITHM.md §3.0): what the hand-crafted and the deep
block share.

A block owns one feature grid and everything that lives on it: the grid and crop geometry, the
cosine window, the Gaussian label, the number of channels K, the feature-model learning rate and
the attention keep-rate, and the names of its arrays in the tracker state (all under one prefix).
It detects with its own filter and learns with the one ASTABSCF training step
(`core.filters.astabscf.train_block`). What differs between blocks is only how features are
extracted (subclasses: `HandCraftedBlock`, `DeepBlock`) and, for the hand-crafted block, the extra
scale filter.

Persistent arrays are kept by the caller (the tracker) in one dict; a block reads and writes its
own names there and is otherwise derived from the tracker's scalars and the config, so a restored
tracker rebuilds it exactly.
"""

from __future__ import annotations

import math

import numpy as np

from core.config import TrackerConfig
from core.filters.astabscf import train_block
from core.filters.bacf import Grid, crop_forward
from core.filters.spectrum import gaussian_label, shift_spectrum

ArrayShapes = dict[str, tuple[np.dtype, tuple[int, ...]]]
COMPLEX = np.dtype(np.complex64)
REAL = np.dtype(np.float32)


class FeatureBlock:
    """Grid, label, window, state arrays, detection and training of one feature block.

    grid: the M x N feature grid and the D_h x D_w crop of the filter support;
    channels: K, the number of feature channels;
    cell_px: pixels per cell at scale 1 (the displacement of one cell);
    target_cells: the target size in cells (the spatial-weight bowl and the attention prior);
    sigma: the label's standard deviation in cells;
    learning_rate / attention_rate: η and ρ of this block (§3.8);
    prefix: the names of this block's arrays in the tracker state start with it.
    """

    def __init__(
        self,
        config: TrackerConfig,
        *,
        grid: Grid,
        channels: int,
        cell_px: float,
        target_cells: tuple[float, float],
        sigma: float,
        learning_rate: float,
        attention_rate: float,
        prefix: str,
    ):
        self.config = config
        self.grid = grid
        self.K = channels
        self.cell_px = cell_px
        self.target_cells = target_cells
        self.learning_rate = learning_rate
        self.attention_rate = attention_rate
        self.prefix = prefix
        self.window = np.outer(np.hanning(grid.M), np.hanning(grid.N)).astype(np.float32)
        self.label = gaussian_label(grid, sigma)
        self.last_mask: np.ndarray | None = None  # the saliency mask of the last training (diagnostics)

    @staticmethod
    def label_sigma(target_cells: tuple[float, float], factor: float) -> float:
        """σ = sqrt(prod(max(target cells, 1))) · factor (§1.6)."""
        return math.sqrt(max(target_cells[0], 1) * max(target_cells[1], 1)) * factor

    # ------------------------------------------------------------------ state layout

    def name(self, array: str) -> str:
        return self.prefix + array

    def array_shapes(self) -> ArrayShapes:
        """dtype and shape of every state array of this block, by its full name."""
        cfg, g = self.config, self.grid
        spectrum = (self.K, g.M, g.N // 2 + 1)
        crop = (self.K, g.crop_h, g.crop_w)
        shapes: ArrayShapes = {self.name("model"): (COMPLEX, spectrum)}
        if cfg.detect_with == "g":
            shapes[self.name("g_det")] = (COMPLEX, spectrum)
        else:
            shapes[self.name("h_det")] = (REAL, crop)
        shapes.update(self.extra_array_shapes())
        if cfg.attention:
            shapes[self.name("h_prev")] = (REAL, crop)
        if cfg.adaptive_weight:
            shapes[self.name("w_ref")] = (REAL, (g.crop_h, g.crop_w))
        return shapes

    def extra_array_shapes(self) -> ArrayShapes:
        """Arrays a subclass keeps besides the common ones."""
        return {}

    # ------------------------------------------------------------------ detection

    def detection_filter(self, arrays: dict) -> np.ndarray:
        """The detector's spectrum (K, M, N//2+1): g, or h brought back to the full grid."""
        g_det = arrays.get(self.name("g_det"))
        if g_det is not None:
            return g_det
        return crop_forward(arrays[self.name("h_det")], self.grid)

    def training_sample(self, x_hat: np.ndarray, move_y_px: float, move_x_px: float, scale: float):
        """The detection sample `x_hat`, taken at `scale`, Fourier-shifted by the target's move."""
        step = self.cell_px * scale
        return shift_spectrum(x_hat, move_y_px / step, move_x_px / step, self.grid)

    # ------------------------------------------------------------------ training

    def learn(
        self,
        arrays: dict,
        sample: np.ndarray,
        *,
        first: bool,
        frame_no: int,
        mask: np.ndarray | None,
        rate_scale: float = 1.0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One training step (§3.9): update the feature model, train, keep the detector.

        frame_no counts frames since (re)init, this one included (1 = the init frame); mask is
        the saliency mask on this block's crop (None: no background suppression); rate_scale
        scales the learning rate (the tracker lowers it on frames of poorer quality). Returns the
        updated feature model and the trained (unconstrained) filter spectrum g.
        """
        if first:
            model = sample
        else:
            eta = np.float32(self.learning_rate * rate_scale if rate_scale != 1.0 else self.learning_rate)
            model = ((1 - eta) * arrays[self.name("model")] + eta * sample).astype(np.complex64)
        arrays[self.name("model")] = model
        g, h = train_block(
            model,
            self.label,
            self.grid,
            self.config,
            arrays,
            self.prefix,
            first=first,
            frame_no=frame_no,
            mask=mask,
            target_cells=self.target_cells,
            attention_rate=self.attention_rate,
        )
        if self.config.detect_with == "g":
            arrays[self.name("g_det")] = g
        else:
            arrays[self.name("h_det")] = h
        return model, g
