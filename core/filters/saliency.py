"""Saliency target mask m by spectral residual (ALGORITHM.md §3.1; Hou & Zhang 2007, as DRCF).

The mask marks the cells of the target box that stand out from their surroundings; the target
filter is trained on the features multiplied by it. Result: a binary (D_h, D_w) map on the crop
block of the feature grid (everything outside the box is zero by construction).
"""

from __future__ import annotations

import cv2
import numpy as np

from core.features.color import to_gray
from core.features.patch import read_region, sample_patch
from core.filters.bacf import Grid

SALIENCY_SIZE = 32
MIN_TARGET_PX = 20  # DRCF: smaller targets use the whole box
MIN_MASK_FRACTION = 0.05  # CSRT: a mask this sparse is not trusted


def spectral_residual(gray32: np.ndarray) -> np.ndarray:
    """Saliency map of a small grey image, min-max normalised to [0, 1] (float32)."""
    spectrum = np.fft.fft2(gray32.astype(np.float64))
    log_amplitude = np.log(np.abs(spectrum) + 1e-8)
    phase = np.angle(spectrum)
    residual = log_amplitude - cv2.blur(log_amplitude, (3, 3), borderType=cv2.BORDER_REPLICATE)
    saliency = np.abs(np.fft.ifft2(np.exp(residual + 1j * phase))) ** 2
    saliency = cv2.GaussianBlur(saliency, (11, 11), 2.5, borderType=cv2.BORDER_REPLICATE)
    lo, hi = saliency.min(), saliency.max()
    if hi - lo <= 1e-12:
        return np.zeros_like(saliency, dtype=np.float32)
    return ((saliency - lo) / (hi - lo)).astype(np.float32)


def _paste_centred(values: np.ndarray, grid: Grid) -> np.ndarray:
    """Place a map centred on the M x N grid (clipped where it is larger than the grid)."""
    out = np.zeros((grid.M, grid.N), dtype=np.float32)
    h, w = values.shape
    r0 = int(round(grid.M / 2 - h / 2))
    c0 = int(round(grid.N / 2 - w / 2))
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + h, grid.M), min(c0 + w, grid.N)
    out[rs:re, cs:ce] = values[rs - r0 : re - r0, cs - c0 : ce - c0]
    return out


def target_saliency(
    image: np.ndarray, center_yx: tuple[float, float], target_px: tuple[float, float]
) -> np.ndarray | None:
    """Spectral-residual saliency (SALIENCY_SIZE x SALIENCY_SIZE, in [0, 1]) of the window twice
    the target's size around it, or None for a target too small to mask (the box is used).
    `image` is the frame, grey (HxW) or BGR; only the region the window reads is converted to
    grey. It does not depend on a block's grid, so the blocks of a tracker share it."""
    if min(target_px) <= MIN_TARGET_PX:
        return None
    window = (max(int(round(2 * target_px[0])), 1), max(int(round(2 * target_px[1])), 1))
    r_start, r_stop, c_start, c_stop = read_region(image.shape[:2], center_yx, window)
    gray = to_gray(image[r_start:r_stop, c_start:c_stop])
    center = (center_yx[0] - r_start, center_yx[1] - c_start)
    patch = sample_patch(gray, center, window, (SALIENCY_SIZE, SALIENCY_SIZE))
    return spectral_residual(patch.astype(np.float32) / 255.0)


def mask_on_cells(
    saliency: np.ndarray | None, target_cells: tuple[float, float], grid: Grid, threshold: float
) -> np.ndarray:
    """Binary mask (D_h, D_w) float32 of the salient cells of the target box, from
    `target_saliency` (None, or a mask too sparse to trust: the whole box)."""
    box = np.ones((grid.crop_h, grid.crop_w), dtype=np.float32)
    if saliency is None:
        return box
    cells = (max(int(round(2 * target_cells[0])), 1), max(int(round(2 * target_cells[1])), 1))
    on_cells = cv2.resize(saliency, (cells[1], cells[0]), interpolation=cv2.INTER_LINEAR)
    on_cells = on_cells * np.outer(np.hanning(cells[0]), np.hanning(cells[1])).astype(np.float32)
    rows, cols = grid.crop
    mask = (_paste_centred(on_cells, grid)[rows, cols] > threshold).astype(np.uint8)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    mask = cv2.dilate(mask, cross).astype(np.float32)
    if mask.sum() < MIN_MASK_FRACTION * mask.size:
        return box
    return mask


def saliency_mask(
    image: np.ndarray,
    center_yx: tuple[float, float],
    target_px: tuple[float, float],
    target_cells: tuple[float, float],
    grid: Grid,
    threshold: float,
) -> np.ndarray:
    """Binary mask (D_h, D_w) float32 of the salient cells of the target box: mask_on_cells of
    target_saliency."""
    return mask_on_cells(target_saliency(image, center_yx, target_px), target_cells, grid, threshold)
