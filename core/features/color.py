"""Colour and intensity features on the cell grid (ALGORITHM.md §1.4, P15, P18, P19).

* ColorNames: the 32768 x 10 `CNnorm` table indexed by R//8 + 32*(G//8) + 1024*(B//8) in RGB order
  (our frames are BGR, as OpenCV decodes them), averaged over cells. Colour sequences only.
* Intensity channels: the 256 x 5 table (`intensityChannelNorm6`) indexed by the grey value,
  averaged over cells. Grey sequences only (P19: CN and IC are exclusive by colour mode).
* Grey cells: gray / 255 - 0.5 averaged over cells.

"Averaged over cells" means the mean over each cell x cell block of the floor(H/cell) x
floor(W/cell) grid, which is what the MATLAB integral-image averaging computes on that grid.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numba import njit

from .hog import NO_WINDOW, check_planes

_DATA = Path(__file__).resolve().parent / "data"
CN_TABLE = np.load(_DATA / "colornames_cnnorm_32768x10.npy", allow_pickle=False)
IC_TABLE = np.load(_DATA / "intensity_channels_256x5.npy", allow_pickle=False)
if (
    CN_TABLE.shape != (32768, 10)
    or IC_TABLE.shape != (256, 5)
    or CN_TABLE.dtype != np.float32
    or IC_TABLE.dtype != np.float32
):
    raise RuntimeError(f"lookup tables in {_DATA} are damaged: {CN_TABLE.shape}, {IC_TABLE.shape}")

# Pixels compared by is_grey_frame: about this many along each axis.
_GREY_SAMPLES_PER_AXIS = 64


def is_grey_frame(frame: np.ndarray) -> bool:
    """True for HxW frames and for HxWx3 frames whose three channels are equal (grey video stored
    as colour, P19). Compares a regular grid of about 64 x 64 pixels, which is enough to catch any
    colour region larger than a few pixels and keeps the check in the tens of microseconds."""
    if frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 1):
        return True
    if frame.ndim != 3 or frame.shape[2] < 3:
        raise ValueError(f"frame must be HxW or HxWx3, got shape {frame.shape}")
    step_y = max(1, frame.shape[0] // _GREY_SAMPLES_PER_AXIS)
    step_x = max(1, frame.shape[1] // _GREY_SAMPLES_PER_AXIS)
    grid = frame[::step_y, ::step_x]
    return bool(np.array_equal(grid[..., 0], grid[..., 1]) and np.array_equal(grid[..., 1], grid[..., 2]))


def to_gray(patch: np.ndarray) -> np.ndarray:
    """HxW uint8 grey version of an HxW or HxWx3 (BGR) uint8 patch."""
    if patch.ndim == 2:
        return patch
    if patch.ndim == 3 and patch.shape[2] == 1:
        return patch[:, :, 0]
    return cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY)


# The cell sums are kept in scalar accumulators (registers) and table rows are addressed with
# unsigned indices (no negative-index wraparound code): about 2x faster than accumulating into
# the output array. The tables are read flat (row * width + column) rather than as a row view
# per pixel: the view costs numba a struct per pixel, and the flat reads made the ColorNames
# kernel 2.3x faster again (345 -> 150 us on a 200 x 200 patch), with the same sums.
CN_FLAT = CN_TABLE.reshape(-1)
IC_FLAT = IC_TABLE.reshape(-1)


@njit(cache=True, nogil=True, fastmath=False)
def _colornames_cells(patch_bgr, cell, table, out, window, channel_first):
    """Cell means of the rows of the flat 32768 x 10 `table` into `out`: (hb, wb, 10), or with `channel_first`
    (10, hb, wb) multiplied by the (hb, wb) `window` (one float32 product, as numpy's)."""
    H, W, _ = patch_bgr.shape
    hb, wb = H // cell, W // cell
    scale = np.float32(1.0 / (cell * cell))
    three = np.uint64(3)
    ten = np.uint64(10)
    for cy in range(hb):
        for cx in range(wb):
            a0 = a1 = a2 = a3 = a4 = a5 = a6 = a7 = a8 = a9 = np.float32(0.0)
            for y in range(cy * cell, cy * cell + cell):
                for x in range(cx * cell, cx * cell + cell):
                    # index in 64-bit arithmetic on the shifted values (the uint8 product 32*g
                    # overflows, P15), RGB order from the BGR pixel
                    b = np.uint64(patch_bgr[y, x, 0]) >> three
                    g = np.uint64(patch_bgr[y, x, 1]) >> three
                    r = np.uint64(patch_bgr[y, x, 2]) >> three
                    i = (r + np.uint64(32) * g + np.uint64(1024) * b) * ten
                    a0 += table[i]
                    a1 += table[i + np.uint64(1)]
                    a2 += table[i + np.uint64(2)]
                    a3 += table[i + np.uint64(3)]
                    a4 += table[i + np.uint64(4)]
                    a5 += table[i + np.uint64(5)]
                    a6 += table[i + np.uint64(6)]
                    a7 += table[i + np.uint64(7)]
                    a8 += table[i + np.uint64(8)]
                    a9 += table[i + np.uint64(9)]
            if channel_first:
                w = window[cy, cx]
                out[0, cy, cx] = (a0 * scale) * w
                out[1, cy, cx] = (a1 * scale) * w
                out[2, cy, cx] = (a2 * scale) * w
                out[3, cy, cx] = (a3 * scale) * w
                out[4, cy, cx] = (a4 * scale) * w
                out[5, cy, cx] = (a5 * scale) * w
                out[6, cy, cx] = (a6 * scale) * w
                out[7, cy, cx] = (a7 * scale) * w
                out[8, cy, cx] = (a8 * scale) * w
                out[9, cy, cx] = (a9 * scale) * w
            else:
                o = out[cy, cx]
                o[0] = a0 * scale
                o[1] = a1 * scale
                o[2] = a2 * scale
                o[3] = a3 * scale
                o[4] = a4 * scale
                o[5] = a5 * scale
                o[6] = a6 * scale
                o[7] = a7 * scale
                o[8] = a8 * scale
                o[9] = a9 * scale


@njit(cache=True, nogil=True, fastmath=False)
def _intensity_cells(gray, cell, table):
    H, W = gray.shape
    hb, wb = H // cell, W // cell
    out = np.empty((hb, wb, 5), np.float32)
    scale = np.float32(1.0 / (cell * cell))
    for cy in range(hb):
        for cx in range(wb):
            a0 = a1 = a2 = a3 = a4 = np.float32(0.0)
            for y in range(cy * cell, cy * cell + cell):
                for x in range(cx * cell, cx * cell + cell):
                    i = np.uint64(gray[y, x]) * np.uint64(5)
                    a0 += table[i]
                    a1 += table[i + np.uint64(1)]
                    a2 += table[i + np.uint64(2)]
                    a3 += table[i + np.uint64(3)]
                    a4 += table[i + np.uint64(4)]
            o = out[cy, cx]
            o[0] = a0 * scale
            o[1] = a1 * scale
            o[2] = a2 * scale
            o[3] = a3 * scale
            o[4] = a4 * scale
    return out


@njit(cache=True, nogil=True, fastmath=False)
def _gray_mean_cells(gray, cell, out, window, channel_first):
    """gray / 255 - 0.5 averaged over cells into `out`: (hb, wb, 1), or with `channel_first`
    (1, hb, wb) multiplied by the (hb, wb) `window` (one float32 product, as numpy's).
    The cell totals are integers, exact in any order, so the rows of a band of cells are added
    column-wise first (a loop LLVM vectorises) and the columns of each cell after."""
    H, W = gray.shape
    hb, wb = H // cell, W // cell
    scale = 1.0 / (cell * cell * 255.0)
    columns = np.empty(wb * cell, np.int32)
    for cy in range(hb):
        columns[:] = 0
        for y in range(cy * cell, cy * cell + cell):
            row = gray[y]
            for x in range(wb * cell):
                columns[x] += np.int32(row[x])
        for cx in range(wb):
            total = 0
            for x in range(cx * cell, cx * cell + cell):
                total += np.int64(columns[x])
            value = np.float32(total * scale - 0.5)
            if channel_first:
                out[0, cy, cx] = value * window[cy, cx]
            else:
                out[cy, cx, 0] = value


def _check(patch: np.ndarray, ndim: int, cell: int, what: str) -> np.ndarray:
    if patch.dtype != np.uint8:
        raise TypeError(f"{what}: patch must be uint8, got {patch.dtype}")
    if patch.ndim != ndim or (ndim == 3 and patch.shape[2] != 3):
        want = "HxWx3 (BGR)" if ndim == 3 else "HxW"
        raise ValueError(f"{what}: patch must be {want}, got shape {patch.shape}")
    if int(cell) < 1:
        raise ValueError(f"{what}: cell must be >= 1, got {cell}")
    return np.ascontiguousarray(patch)


def colornames(patch_bgr: np.ndarray, cell: int) -> np.ndarray:
    """ColorNames of an HxWx3 BGR uint8 patch: (H//cell, W//cell, 10) float32."""
    patch = _check(patch_bgr, 3, cell, "colornames")
    cell = int(cell)
    out = np.empty((patch.shape[0] // cell, patch.shape[1] // cell, 10), np.float32)
    _colornames_cells(patch, cell, CN_FLAT, out, NO_WINDOW, False)
    return out


def colornames_windowed(patch_bgr: np.ndarray, cell: int, window: np.ndarray, out: np.ndarray) -> np.ndarray:
    """colornames(patch_bgr, cell).transpose(2, 0, 1) * window written into `out` (10, hb, wb)
    float32, the same bytes without the interleaved intermediate."""
    patch = _check(patch_bgr, 3, cell, "colornames")
    cell = int(cell)
    check_planes(out, 10, patch.shape[0] // cell, patch.shape[1] // cell, window)
    _colornames_cells(patch, cell, CN_FLAT, out, window, True)
    return out


def intensity_channels(patch_gray: np.ndarray, cell: int) -> np.ndarray:
    """Intensity channels of an HxW uint8 patch: (H//cell, W//cell, 5) float32."""
    gray = _check(patch_gray, 2, cell, "intensity_channels")
    return _intensity_cells(gray, int(cell), IC_FLAT)


def gray_cells(patch_gray: np.ndarray, cell: int) -> np.ndarray:
    """gray / 255 - 0.5 averaged over cells of an HxW uint8 patch: (H//cell, W//cell, 1) float32."""
    gray = _check(patch_gray, 2, cell, "gray_cells")
    cell = int(cell)
    out = np.empty((gray.shape[0] // cell, gray.shape[1] // cell, 1), np.float32)
    _gray_mean_cells(gray, cell, out, NO_WINDOW, False)
    return out


def gray_cells_windowed(patch_gray: np.ndarray, cell: int, window: np.ndarray, out: np.ndarray) -> np.ndarray:
    """gray_cells(patch_gray, cell).transpose(2, 0, 1) * window written into `out` (1, hb, wb)
    float32, the same bytes without the intermediate."""
    gray = _check(patch_gray, 2, cell, "gray_cells")
    cell = int(cell)
    check_planes(out, 1, gray.shape[0] // cell, gray.shape[1] // cell, window)
    _gray_mean_cells(gray, cell, out, window, True)
    return out
