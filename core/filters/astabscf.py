"""One ASTABSCF training step of a feature block (ALGORITHM.md §3.9).

The hand-crafted block and the deep block learn in exactly the same order; only their grid,
label, attention keep-rate and the key prefix of their arrays in the tracker state differ, so
both call this one function.
"""

from __future__ import annotations

import numpy as np

from core.filters.attention import ChannelAttention
from core.filters.bacf import AdmmSchedule, Grid, crop_forward, crop_inverse, train_filter
from core.filters.solver import energy, inner
from core.filters.spatial_weight import reference_bowl, update_weight


def train_block(
    model: np.ndarray,
    label: np.ndarray,
    grid: Grid,
    cfg,
    arrays: dict,
    prefix: str,
    *,
    first: bool,
    frame_no: int,
    mask: np.ndarray | None,
    target_cells,
    attention_rate: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Train the block's detectors on its feature model; returns (g, h).

    model: windowed feature-model spectrum (K, M, N//2+1); label: its Gaussian label spectrum;
    mask: the saliency mask on the crop (None: no background suppression for this block);
    arrays: the tracker state, updated in place under `prefix` (w_ref, h_prev);
    frame_no: frames since (re)init counting this one (1 = the init frame).
    With every ASTABSCF switch off this is plain BACF (§1.8).
    """
    iterations = cfg.admm_iterations_early if frame_no <= cfg.early_frames else cfg.admm_iterations
    schedule = AdmmSchedule(iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
    plain = AdmmSchedule(cfg.admm_iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
    lam = np.float32(cfg.admm_lambda)
    sxx = energy(model)

    if not (cfg.adaptive_weight or cfg.background_suppression or cfg.attention):
        return train_filter(model, label, grid, plain, lam, sxx=sxx)

    # §3.2-3.3: target filter on the masked model, its response blended into the label
    blended, label_weight = label, 1.0
    g_mask = h_mask = None
    if cfg.background_suppression and mask is not None:
        x_mask = crop_forward(crop_inverse(model, grid) * mask, grid)
        g_mask, h_mask = train_filter(x_mask, label, grid, plain, lam)
        coupled = inner(x_mask, g_mask)  # x_m^H g_m = conj(s_hat), s_hat = g_m^H x_m
        blended = ((label + np.float32(cfg.gamma) * coupled) / np.float32(1 + cfg.gamma)).astype(np.complex64)
        label_weight = 1.0 / (1.0 + cfg.gamma)

    def h_run(ridge):
        attention = None
        if cfg.attention:
            attention = ChannelAttention(
                model,
                blended,
                grid,
                sxx,
                cfg.lambda_j,
                label_weight,
                attention_rate,
                cfg.eta_j,
                None if first else arrays[prefix + "h_prev"],
                cfg.attention_every_iter,
            )
        return train_filter(model, blended, grid, schedule, ridge, label_weight, attention, sxx)

    if cfg.adaptive_weight:  # §3.6
        if first:
            arrays[prefix + "w_ref"] = reference_bowl(grid, target_cells)
        if cfg.weight_alternations == 2:
            # ASRCF schedule: h with w = w_init, then w, then h again
            w = np.full((grid.crop_h, grid.crop_w), cfg.w_init, dtype=np.float32)
            g, h = h_run(lam + np.float32(cfg.lambda_w) * w * w)
            w = update_weight(
                h, arrays[prefix + "w_ref"], grid, cfg.lambda_w, cfg.lambda_ref, cfg.w_init, cfg.w_mode
            )
            g, h = h_run(lam + np.float32(cfg.lambda_w) * w * w)
        else:
            # one alternation per frame: h with last frame's w (the bowl at frame 1), then w
            w = arrays[prefix + "w_ref"]
            g, h = h_run(lam + np.float32(cfg.lambda_w) * w * w)
            w = update_weight(h, w, grid, cfg.lambda_w, cfg.lambda_ref, cfg.w_init, cfg.w_mode)
        arrays[prefix + "w_ref"] = w
    else:
        g, h = h_run(lam)
    if cfg.attention:
        arrays[prefix + "h_prev"] = h
    if (
        g_mask is not None and h_mask is not None
    ):  # §3.7: the target filter joins the detector with weight kappa
        kappa = np.float32(cfg.kappa)
        g = (g + kappa * g_mask).astype(np.complex64)
        h = (h + kappa * h_mask).astype(np.float32)
    return g, h
