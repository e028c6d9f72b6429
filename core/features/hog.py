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


@njit(cache=True, nogil=True, fastmath=False)
def _sensitive_bin(gx, gy):
    """Nearest of the 18 contrast-sensitive orientation bins of the gradient (gx, gy).

    Rounding half up as `fhog` does: a gradient at exactly 90 degrees (gx == 0) lands in bin 5,
    at 270 degrees in bin 14. The result for (-gx, -gy) is always this bin + 9 (mod 18).
    """
    # Fold into the upper half plane (angle in [0, 180]); the lower half adds 9 bins.
    if gy < 0.0:
        xp = -gx
        yp = -gy
    else:
        xp = gx
        yp = gy
    a = abs(xp)
    q = 0  # bin of the angle folded into [0, 90] degrees: 0..4
    if yp >= a * _TAN_10:
        q += 1
    if yp >= a * _TAN_30:
        q += 1
    if yp >= a * _TAN_50:
        q += 1
    if yp >= a * _TAN_70:
        q += 1
    half = 9 - q if xp <= 0.0 else q  # mirror into [90, 180]; bin 9 is 180 degrees
    b = half + 9 if gy < 0.0 else half
    if b >= N_SENSITIVE:
        b -= N_SENSITIVE
    return b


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
    """Unnormalised 18-bin histograms, shape (H//cell, W//cell, 18) float32 (steps 1-2)."""
    H, W, C = img.shape
    hb, wb = H // cell, W // cell
    h0, w0 = hb * cell, wb * cell
    hist = np.zeros((hb + 2, wb + 2, N_SENSITIVE), np.float32)
    col_cell, col_w1 = _spatial_weights(w0, cell)
    row_cell, row_w1 = _spatial_weights(h0, cell)
    inv_area = 1.0 / (cell * cell)
    for y in range(h0):
        y_up = y - 1 if y > 0 else y
        y_dn = y + 1 if y < H - 1 else y
        ry = 0.5 if y_dn - y_up == 2 else 1.0
        cy = row_cell[y]
        wy1 = row_w1[y] * inv_area
        wy0 = inv_area - wy1
        for x in range(w0):
            x_lf = x - 1 if x > 0 else x
            x_rt = x + 1 if x < W - 1 else x
            rx = 0.5 if x_rt - x_lf == 2 else 1.0
            best = -1.0
            gx = 0.0
            gy = 0.0
            for k in range(C):
                c = C - 1 - k  # BGR frames: visit R, G, B so the first one wins ties, as in MATLAB
                dx = (np.float64(img[y, x_rt, c]) - np.float64(img[y, x_lf, c])) * rx
                dy = (np.float64(img[y_dn, x, c]) - np.float64(img[y_up, x, c])) * ry
                m2 = dx * dx + dy * dy
                if m2 > best:
                    best = m2
                    gx = dx
                    gy = dy
            if best <= 0.0:
                continue
            mag = math.sqrt(best)
            b = _sensitive_bin(gx, gy)
            cx = col_cell[x]
            wx1 = col_w1[x]
            wx0 = 1.0 - wx1
            m0 = mag * wy0
            m1 = mag * wy1
            hist[cy, cx, b] += m0 * wx0
            hist[cy, cx + 1, b] += m0 * wx1
            hist[cy + 1, cx, b] += m1 * wx0
            hist[cy + 1, cx + 1, b] += m1 * wx1
    return hist[1:hb + 1, 1:wb + 1, :]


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
def _fhog_channels(hist, cell):
    """Block-normalised, clipped fHOG channels from the 18-bin histograms (steps 2-4)."""
    hb, wb, _ = hist.shape
    r1 = np.empty((hb, wb, N_SENSITIVE), np.float32)
    r2 = np.empty((hb, wb, N_INSENSITIVE), np.float32)
    energy = np.empty((hb, wb), np.float32)
    border_gain = np.float32(8.0 / 7.0)
    for y in range(hb):
        for x in range(wb):
            gain = np.float32(1.0)
            if y == 0:
                gain *= border_gain
            if y == hb - 1:
                gain *= border_gain
            if x == 0:
                gain *= border_gain
            if x == wb - 1:
                gain *= border_gain
            for o in range(N_SENSITIVE):
                r1[y, x, o] = hist[y, x, o] * gain
            e = np.float32(0.0)
            for o in range(N_INSENSITIVE):
                v = r1[y, x, o] + r1[y, x, o + N_INSENSITIVE]
                r2[y, x, o] = v
                e += v * v
            energy[y, x] = e
    eps = 1e-4 / 4.0 / cell ** 4
    norms = _block_corner_norms(energy, eps)

    clip = np.float32(CLIP)
    half = np.float32(0.5)
    out = np.empty((hb, wb, FHOG_CHANNELS), np.float32)
    for y in range(hb):
        for x in range(wb):
            # the four blocks containing cell (y, x): down-right, up-right, down-left, up-left
            n0 = norms[y + 1, x + 1]
            n1 = norms[y, x + 1]
            n2 = norms[y + 1, x]
            n3 = norms[y, x]
            s0 = np.float32(0.0)
            s1 = np.float32(0.0)
            s2 = np.float32(0.0)
            s3 = np.float32(0.0)
            for o in range(N_SENSITIVE):
                v = r1[y, x, o]
                t0 = min(v * n0, clip)
                t1 = min(v * n1, clip)
                t2 = min(v * n2, clip)
                t3 = min(v * n3, clip)
                out[y, x, o] = half * (t0 + t1 + t2 + t3)
                s0 += t0
                s1 += t1
                s2 += t2
                s3 += t3
            for o in range(N_INSENSITIVE):
                v = r2[y, x, o]
                out[y, x, N_SENSITIVE + o] = half * (min(v * n0, clip) + min(v * n1, clip)
                                                     + min(v * n2, clip) + min(v * n3, clip))
            base = N_SENSITIVE + N_INSENSITIVE
            w = np.float32(TEXTURE_WEIGHT)
            out[y, x, base + 0] = w * s0
            out[y, x, base + 1] = w * s1
            out[y, x, base + 2] = w * s2
            out[y, x, base + 3] = w * s3
    return out


def fhog(image: np.ndarray, cell: int) -> np.ndarray:
    """fHOG of an HxW or HxWx3 image (uint8, or float32 on the 0..255 scale; colour in BGR
    order): (H // cell, W // cell, 31) float32."""
    img = np.asarray(image)
    if img.ndim == 2:
        img = img[:, :, None]
    if img.ndim != 3 or img.shape[2] < 1:
        raise ValueError(f"image must be HxW or HxWxC, got shape {np.shape(image)}")
    if img.dtype != np.uint8 and img.dtype != np.float32:
        img = img.astype(np.float32)
    cell = int(cell)
    if cell < 1:
        raise ValueError(f"cell must be >= 1, got {cell}")
    hb, wb = img.shape[0] // cell, img.shape[1] // cell
    if hb == 0 or wb == 0:
        return np.zeros((hb, wb, FHOG_CHANNELS), np.float32)
    hist = _orientation_histograms(np.ascontiguousarray(img), cell)
    return _fhog_channels(hist, cell)
