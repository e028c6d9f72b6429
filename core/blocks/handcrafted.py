"""The hand-crafted (HC) feature block: fHOG, ColorNames, grey or intensity channels on the BACF
grid (ALGORITHM.md §1.2-1.4), sampled at every scale of the search.

Besides the common block arrays it can keep `g_scale`, a plain BACF filter on the same features
that picks the scale when `scale_filter` is on (ASRCF's scheme, §3.7).
"""

from __future__ import annotations

import math

import numpy as np

from core.blocks.base import COMPLEX, ArrayShapes, FeatureBlock
from core.config import TrackerConfig
from core.features import extract_hc_windowed, hc_channel_count
from core.features.patch import sample_patches
from core.filters.bacf import AdmmSchedule, Grid, rfft2, train_filter


def feature_kinds(config: TrackerConfig, grey: bool) -> tuple[str, ...]:
    """The configured kinds for this video: ColorNames become intensity channels on grey video
    (P19: they are exclusive by colour mode), and intensity channels are dropped on colour video."""
    kinds = list(config.features)
    if grey:
        kinds = ["ic" if k == "cn" else k for k in kinds]
    else:
        kinds = [k for k in kinds if k != "ic"]
    return tuple(dict.fromkeys(kinds))


class HandCraftedBlock(FeatureBlock):
    def __init__(self, config: TrackerConfig, grid: Grid, *, cell: int, window_px: int, base_hw, grey: bool):
        self.kinds = feature_kinds(config, grey)
        self.window_px = window_px
        target_cells = (math.floor(base_hw[0] / cell), math.floor(base_hw[1] / cell))
        super().__init__(
            config,
            grid=grid,
            channels=hc_channel_count(self.kinds),
            cell_px=cell,
            target_cells=target_cells,
            sigma=self.label_sigma(target_cells, config.output_sigma_factor),
            learning_rate=config.learning_rate,
            attention_rate=config.attention_rate,
            prefix="",
        )
        self.cell = cell

    def extra_array_shapes(self) -> ArrayShapes:
        if not self.config.scale_filter:
            return {}
        return {"g_scale": (COMPLEX, (self.K, self.grid.M, self.grid.N // 2 + 1))}

    def features(self, image: np.ndarray, center_yx, scales) -> np.ndarray:
        """Windowed feature spectra (S, K, M, N//2+1) complex64 of the patches at the given scales."""
        windowed = np.empty((len(scales), self.K, self.grid.M, self.grid.N), dtype=np.float32)
        sides = [int(round(self.window_px * scale)) for scale in scales]
        # one shared read of the frame region for all scales; features land channel-first, windowed
        patches = sample_patches(
            image, center_yx, [(side, side) for side in sides], (self.window_px, self.window_px)
        )
        for i, patch in enumerate(patches):
            extract_hc_windowed(patch, self.cell, self.kinds, self.window, windowed[i])
        return rfft2(windowed)  # (S, K, M, N//2+1)

    def mask_cells(self, target_px: tuple[float, float], scale: float) -> tuple[float, float]:
        """The target's size in cells of this block, for the saliency mask."""
        return (target_px[0] / (scale * self.cell), target_px[1] / (scale * self.cell))

    def learn(self, arrays: dict, sample: np.ndarray, *, first: bool, frame_no: int, mask, rate_scale=1.0):
        model, g = super().learn(
            arrays, sample, first=first, frame_no=frame_no, mask=mask, rate_scale=rate_scale
        )
        cfg = self.config
        if cfg.scale_filter:
            # plain BACF on the same features picks the scale; without any ASTABSCF extra the
            # block's own g already is that filter
            g_scale = g
            if cfg.adaptive_weight or cfg.background_suppression or cfg.attention:
                plain = AdmmSchedule(cfg.admm_iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
                g_scale, _ = train_filter(model, self.label, self.grid, plain, np.float32(cfg.admm_lambda))
            arrays["g_scale"] = g_scale
        return model, g
