"""Felzenszwalb HOG (fHOG) as Piotr Dollár's `fhog(I, cell, 9, 0.2)` computes it, 31 channels.

What `fhog` does (ALGORITHM.md §1.4; facts from the toolbox, implemented here from scratch):

1. Gradient per pixel and colour channel: central differences (I[x+1] - I[x-1]) / 2, one-sided
   differences I[x+1] - I[x] / I[x] - I[x-1] on the first / last row and column. Of the colour
   channels the one with the largest squared magnitude wins (the first one on ties, in RGB order).
2. Orientation over the full circle, 18 contrast-sensitive bins of 20 degrees centred on multiples
   of 20 degrees. `fhog` passes softBin = -1: each pixel goes to its *nearest* orientation bin
   (no orientation interpolation) but is spread over the 4 nearest cells by bilinear spatial
   interpolation (cell centres at (i + 0.5) * cell - 0.5). Magnitudes are divided by cell**2,
   pixels beyond the floor(H/cell) x floor(W/cell) grid are ignored, contributions falling
   outside the grid are dropped, and the border cells are scaled by 8/7 once per border they touch
   (they receive 7/8 of an interior cell's weight when cell = 4).
3. Contrast-insensitive histogram R2[o] = R1[o] + R1[o + 9]; cell energy = sum_o R2[o]**2;
   each 2x2 block of cells gets n = 1 / sqrt(sum of its four energies + 1e-4 / (4 cell**4)); the
   grid of block values is padded by replicating its border, so every cell sees the four blocks
   it belongs to (down-right, up-right, down-left, up-left).
4. Channels per cell, t = min(R * n_k, 0.2) for the four block values n_k:
   0..17  sensitive     0.5 * sum_k t(R1[o], n_k)
   18..26 insensitive   0.5 * sum_k t(R2[o], n_k)
   27..30 texture       0.2357 * sum_o t(R1[o], n_k), one channel per block k
   The toolbox's 32nd channel (all zeros) is not produced.

Deliberate differences from the MEX code: exact sqrt / orientation comparisons instead of its
SSE reciprocal-sqrt and acos lookup table (those move values by ~1e-4 relative); exactly zero
gradients contribute exactly zero (the MEX code adds 1e-10).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

FHOG_CHANNELS = 31
N_INSENSITIVE = 9
N_SENSITIVE = 2 * N_INSENSITIVE
CLIP = 0.2
TEXTURE_WEIGHT = 0.2357  # the toolbox's constant (about 1/sqrt(18))

# The sensitive bins are 20 degrees wide and centred on multiples of 20 degrees, so folded into
# the first quadrant their edges sit at 10, 30, 50 and 70 degrees; comparing |gy| with |gx| * tan
# of those angles finds the bin without atan2.
_TAN_10 = math.tan(math.radians(10.0))
_TAN_30 = math.tan(math.radians(30.0))
_TAN_50 = math.tan(math.radians(50.0))
_TAN_70 = math.tan(math.radians(70.0))


# Speed notes for the kernels below (numba): loops index views with the bare loop variable, and
# computed indices are unsigned, so that numba emits no negative-index wraparound code and LLVM can
# vectorise the per-row loops; that alone is worth about 8x on the gradient pass.


@njit(cache=True, nogil=True, fastmath=False)
def _row_differences(row, up, dn, ry, C, dx, dy):
    """x and y differences of one image row, all channels, interleaved as in the image
    (element x*C + c): central differences / 2 inside, one-sided differences at the first and
    last column; `up` / `dn` are the neighbouring rows and `ry` is 0.5, or 1 at the first/last row."""
    n = row.size
    inner = n - 2 * C
    left = row[:inner]
    right = row[2 * C :]
    mid = dx[C : n - C]
    for j in range(inner):
        mid[j] = (np.float32(right[j]) - np.float32(left[j])) * np.float32(0.5)
    if n > C:
        for c in range(C):
            dx[c] = np.float32(row[C + c]) - np.float32(row[c])
            dx[n - C + c] = np.float32(row[n - C + c]) - np.float32(row[n - 2 * C + c])
    else:  # a single column has no x gradient
        dx[:] = 0.0
    for j in range(n):
        dy[j] = (np.float32(dn[j]) - np.float32(up[j])) * ry


@njit(cache=True, nogil=True, fastmath=False)
def _strongest_of_3(dx, dy, gx, gy):
    """Per pixel, the (dx, dy) of the channel with the largest squared magnitude, from the
    interleaved differences of a 3-channel row. Channels are visited in the order 2, 1, 0 (R, G,
    B of a BGR frame) and a later one must be strictly larger, so ties go to R, then G, as `fhog`
    does on MATLAB's RGB images. (Unsigned flat indices let LLVM see the stride-3 pattern.)"""
    three = np.uint64(3)
    one = np.uint64(1)
    two = np.uint64(2)
    for x in range(np.uint64(gx.size)):
        j = x * three
        bx = dx[j + two]
        by = dy[j + two]
        best = bx * bx + by * by
        cx = dx[j + one]
        cy = dy[j + one]
        m = cx * cx + cy * cy
        take = m > best
        best = m if take else best
        bx = cx if take else bx
        by = cy if take else by
        cx = dx[j]
        cy = dy[j]
        m = cx * cx + cy * cy
        take = m > best
        gx[x] = cx if take else bx
        gy[x] = cy if take else by


@njit(cache=True, nogil=True, fastmath=False)
def _magnitudes_and_bins(gx, gy, mag, bins):
    """Gradient magnitude and nearest of the 18 contrast-sensitive orientation bins.

    The angle is folded into the upper half plane (the lower half adds 9 bins), then into the
    first quadrant (mirroring about 90 degrees), where four tangent comparisons find the bin.
    Rounding is half up as in `fhog`: exactly 90 degrees (gx == 0) lands in bin 5, 270 degrees
    in bin 14. The bin of (-gx, -gy) is always the bin of (gx, gy) + 9 (mod 18).
    """
    t10 = np.float32(_TAN_10)
    t30 = np.float32(_TAN_30)
    t50 = np.float32(_TAN_50)
    t70 = np.float32(_TAN_70)
    for x in range(mag.size):
        ax = gx[x]
        ay = gy[x]
        mag[x] = math.sqrt(ax * ax + ay * ay)
        lower = ay < 0.0
        xp = -ax if lower else ax
        yp = -ay if lower else ay
        a = abs(xp)
        q = (
            np.int32(yp >= a * t10)
            + np.int32(yp >= a * t30)
            + np.int32(yp >= a * t50)
            + np.int32(yp >= a * t70)
        )  # 0..4: bin of the angle folded into [0, 90]
        half = np.int32(9) - q if xp <= 0.0 else q  # 0..9 over [0, 180]; 9 is 180 degrees
        b = half + np.int32(N_INSENSITIVE) if lower else half
        bins[x] = b - np.int32(N_SENSITIVE) if b >= N_SENSITIVE else b


@njit(cache=True, nogil=True, fastmath=False)
def _spatial_weights(n_pixels, cell):
    """Per pixel along one axis: padded index of the lower of its two cells, and the weight of
    the upper one (bilinear, cell centres at (i + 0.5) * cell - 0.5)."""
    lower = np.empty(n_pixels, np.int64)
    upper_weight = np.empty(n_pixels, np.float64)
    for p in range(n_pixels):
        pos = (p + 0.5) / cell - 0.5
        c0 = math.floor(pos)
        lower[p] = c0 + 1  # +1: the histogram has one cell of padding on each side
        upper_weight[p] = pos - c0
    return lower, upper_weight


@njit(cache=True, nogil=True, fastmath=False)
def _orientation_histograms(img, cell):
    """Unnormalised 18-bin histograms, shape (H//cell, 18, W//cell) float32 - orientation before
    column, so the normalisation pass works on contiguous rows of cells (steps 1-2).
    img is C-contiguous HxWxC with C = 1 or 3."""
    H, W, C = img.shape
    hb, wb = H // cell, W // cell
    h0, w0 = hb * cell, wb * cell
    n = W * C
    # one padding cell on each side takes the contributions that fall outside the grid
    stride = wb + 2
    hist = np.zeros((hb + 2, N_SENSITIVE * stride), np.float32)
    col_cell, col_w1 = _spatial_weights(w0, cell)
    row_cell, row_w1 = _spatial_weights(h0, cell)
    col_index = col_cell.astype(np.uint64)
    col_w1_f = col_w1.astype(np.float32)
    col_w0_f = (1.0 - col_w1).astype(np.float32)
    inv_area = np.float32(1.0 / (cell * cell))
    bin_stride = np.uint64(stride)
    next_cell = np.uint64(1)
    rows = img.reshape(H, n)
    dx = np.empty(n, np.float32)
    dy = np.empty(n, np.float32)
    gx = np.empty(W, np.float32)
    gy = np.empty(W, np.float32)
    mag = np.empty(w0, np.float32)
    bins = np.empty(w0, np.uint32)
    for y in range(h0):
        y_up = y - 1 if y > 0 else y
        y_dn = y + 1 if y < H - 1 else y
        ry = np.float32(0.5) if y_dn - y_up == 2 else np.float32(1.0)
        _row_differences(rows[y], rows[y_up], rows[y_dn], ry, C, dx, dy)
        if C == 3:
            _strongest_of_3(dx, dy, gx, gy)
            _magnitudes_and_bins(gx[:w0], gy[:w0], mag, bins)
        else:
            _magnitudes_and_bins(dx[:w0], dy[:w0], mag, bins)
        # bilinear split over the 2 x 2 nearest cells; the 1/cell**2 scaling rides on the row weights
        wy1 = np.float32(row_w1[y]) * inv_area
        wy0 = inv_area - wy1
        top = hist[row_cell[y]]
        bottom = hist[row_cell[y] + 1]
        for x in range(w0):
            k = np.uint64(bins[x]) * bin_stride + col_index[x]
            m0 = mag[x] * wy0
            m1 = mag[x] * wy1
            w0x = col_w0_f[x]
            w1x = col_w1_f[x]
            top[k] += m0 * w0x
            top[k + next_cell] += m0 * w1x
            bottom[k] += m1 * w0x
            bottom[k + next_cell] += m1 * w1x
    return hist.reshape(hb + 2, N_SENSITIVE, stride)[1 : hb + 1, :, 1 : wb + 1]


@njit(cache=True, nogil=True, fastmath=False)
def _block_corner_norms(energy, eps):
    """(hb+1, wb+1) grid: entry [j, i] is 1/sqrt(energy of the 2x2 block whose top-left cell is
    (j-1, i-1) + eps), with indices clamped so the border replicates the nearest block. Grids
    narrower than 2 cells (never used by the tracker) normalise by the cells that exist."""
    hb, wb = energy.shape
    norms = np.empty((hb + 1, wb + 1), np.float32)
    for j in range(hb + 1):
        j0 = min(max(j - 1, 0), max(hb - 2, 0))
        j1 = min(j0 + 1, hb - 1)
        for i in range(wb + 1):
            i0 = min(max(i - 1, 0), max(wb - 2, 0))
            i1 = min(i0 + 1, wb - 1)
            e = energy[j0, i0]
            if i1 != i0:
                e += energy[j0, i1]
            if j1 != j0:
                e += energy[j1, i0]
                if i1 != i0:
                    e += energy[j1, i1]
            norms[j, i] = 1.0 / math.sqrt(e + eps)
    return norms


@njit(cache=True, nogil=True, fastmath=False)
def _fhog_channels(hist, cell, out, window, channel_first):
    """Block-normalised, clipped fHOG channels from the (hb, 18, wb) histograms (steps 2-4) into
    `out`: (hb, wb, 31), or with `channel_first` (31, hb, wb) multiplied by the (hb, wb) `window`
    (the tracker's cosine window; one float32 product per value, as numpy's). Each row of cells
    is computed channel-plane by channel-plane (contiguous, so it vectorises), then interleaved
    into (or, channel-first, written plane by plane to) the output."""
    hb, _, wb = hist.shape
    border_gain = np.float32(8.0 / 7.0)
    col_gain = np.ones(wb, np.float32)
    col_gain[0] *= border_gain
    col_gain[wb - 1] *= border_gain
    r1 = np.empty((hb, N_SENSITIVE, wb), np.float32)
    energy = np.zeros((hb, wb), np.float32)
    for y in range(hb):
        row_gain = np.float32(1.0)
        if y == 0:
            row_gain *= border_gain
        if y == hb - 1:
            row_gain *= border_gain
        for o in range(N_SENSITIVE):
            src = hist[y, o]
            dst = r1[y, o]
            for x in range(wb):
                dst[x] = src[x] * (row_gain * col_gain[x])
        e = energy[y]
        for o in range(N_INSENSITIVE):
            a = r1[y, o]
            b = r1[y, o + N_INSENSITIVE]
            for x in range(wb):
                v = a[x] + b[x]
                e[x] += v * v
    norms = _block_corner_norms(energy, 1e-4 / 4.0 / cell**4)

    clip = np.float32(CLIP)
    half = np.float32(0.5)
    texture_weight = np.float32(TEXTURE_WEIGHT)
    first_texture = N_SENSITIVE + N_INSENSITIVE
    planes = np.empty((FHOG_CHANNELS, wb), np.float32)  # one row of cells, channel-first
    for y in range(hb):
        # per cell x of this row, the four blocks containing it: down-right, up-right,
        # down-left, up-left
        n0 = norms[y + 1, 1:]
        n1 = norms[y, 1:]
        n2 = norms[y + 1, :wb]
        n3 = norms[y, :wb]
        tex0 = planes[first_texture]
        tex1 = planes[first_texture + 1]
        tex2 = planes[first_texture + 2]
        tex3 = planes[first_texture + 3]
        tex0[:] = 0.0
        tex1[:] = 0.0
        tex2[:] = 0.0
        tex3[:] = 0.0
        for o in range(N_SENSITIVE):
            r = r1[y, o]
            plane = planes[o]
            for x in range(wb):
                v = r[x]
                t0 = min(v * n0[x], clip)
                t1 = min(v * n1[x], clip)
                t2 = min(v * n2[x], clip)
                t3 = min(v * n3[x], clip)
                plane[x] = half * (t0 + t1 + t2 + t3)
                tex0[x] += t0
                tex1[x] += t1
                tex2[x] += t2
                tex3[x] += t3
        for o in range(N_INSENSITIVE):
            a = r1[y, o]
            b = r1[y, o + N_INSENSITIVE]
            plane = planes[N_SENSITIVE + o]
            for x in range(wb):
                v = a[x] + b[x]
                plane[x] = half * (
                    min(v * n0[x], clip) + min(v * n1[x], clip) + min(v * n2[x], clip) + min(v * n3[x], clip)
                )
        for k in range(first_texture, FHOG_CHANNELS):
            plane = planes[k]
            for x in range(wb):
                plane[x] *= texture_weight
        if channel_first:
            window_row = window[y]
            for c in range(FHOG_CHANNELS):
                plane = planes[c]
                dst = out[c, y]
                for x in range(wb):
                    dst[x] = plane[x] * window_row[x]
        else:
            out_row = out[y]
            for x in range(wb):
                cell_out = out_row[x]
                for c in range(FHOG_CHANNELS):
                    cell_out[c] = planes[c, x]


def _histograms(image: np.ndarray, cell: int):
    """Checked input -> (hist or None when the grid is empty, hb, wb)."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] not in (1, 3):
        raise ValueError(f"image must be HxW, HxWx1 or HxWx3, got shape {np.shape(image)}")
    if img.dtype != np.uint8 and img.dtype != np.float32:
        img = img.astype(np.float32)
    cell = int(cell)
    if cell < 1:
        raise ValueError(f"cell must be >= 1, got {cell}")
    hb, wb = img.shape[0] // cell, img.shape[1] // cell
    if hb == 0 or wb == 0:
        return None, hb, wb
    return _orientation_histograms(np.ascontiguousarray(img), cell), hb, wb


NO_WINDOW = np.ones((1, 1), np.float32)  # the window argument when a kernel writes (hb, wb, K)


def fhog(image: np.ndarray, cell: int) -> np.ndarray:
    """fHOG of an HxW or HxWx3 image (uint8, or float32 on the 0..255 scale; colour in BGR
    order, which only decides ties between channels): (H // cell, W // cell, 31) float32."""
    hist, hb, wb = _histograms(image, cell)
    if hist is None:
        return np.zeros((hb, wb, FHOG_CHANNELS), np.float32)
    out = np.empty((hb, wb, FHOG_CHANNELS), np.float32)
    _fhog_channels(hist, int(cell), out, NO_WINDOW, False)
    return out


def fhog_windowed(image: np.ndarray, cell: int, window: np.ndarray, out: np.ndarray) -> np.ndarray:
    """fhog(image, cell).transpose(2, 0, 1) * window written into `out` (31, hb, wb) float32,
    the same bytes without the interleaved intermediate. `window` is (hb, wb) float32."""
    hist, hb, wb = _histograms(image, cell)
    check_planes(out, FHOG_CHANNELS, hb, wb, window)
    if hist is None:
        out[...] = 0.0
    else:
        _fhog_channels(hist, int(cell), out, window, True)
    return out


def check_planes(out: np.ndarray, channels: int, hb: int, wb: int, window: np.ndarray) -> None:
    """Channel-first outputs must be exactly what the kernels write into."""
    if out.shape != (channels, hb, wb) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(
            f"out must be C-contiguous float32 {(channels, hb, wb)}, got {out.dtype} {out.shape}"
        )
    if window.shape != (hb, wb) or window.dtype != np.float32:
        raise ValueError(f"window must be float32 {(hb, wb)}, got {window.dtype} {window.shape}")
