"""Shrinking resize, bit-identical to OpenCV's `resize(..., INTER_AREA)` and about 2x faster.

For a non-integer shrink factor OpenCV's area resampling runs a generic scalar loop (about
0.3 ms for 240x240x3 -> 200x200, the tracker's most common case). The same arithmetic is done
here with vectorisable row operations: each output pixel is the coverage-weighted mean of the
source pixels under it, computed as OpenCV does - a horizontal pass, then a vertical pass, float32
weights from the same table (`computeResizeAreaTab`), the same summation order, round half to
even - so the results are identical byte for byte (tests/test_features.py checks this). The
horizontal pass runs on the transposed image so that it, too, combines whole contiguous rows.
Integer factors and enlarging keep OpenCV's own code paths.
"""
from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit


@njit(cache=True, nogil=True, fastmath=False)
def _area_taps(src_size, dst_size):
    """For each output index: first source index, number of taps, and float32 tap weights, as
    OpenCV's area table defines them (partial first pixel, whole pixels, partial last pixel,
    each divided by the cell width; partial overlaps under 1e-3 are dropped)."""
    scale = 1.0 / (dst_size / src_size)  # OpenCV's scale_x = 1 / inv_scale_x, to the last bit
    max_taps = int(math.ceil(scale)) + 1
    start = np.empty(dst_size, np.int64)
    count = np.zeros(dst_size, np.int64)
    weight = np.zeros((dst_size, max_taps), np.float32)
    for d in range(dst_size):
        f1 = d * scale
        f2 = f1 + scale
        cell_width = min(scale, src_size - f1)
        s2 = min(int(math.floor(f2)), src_size - 1)
        s1 = min(int(math.ceil(f1)), s2)
        t = 0
        if s1 - f1 > 1e-3:
            start[d] = s1 - 1
            weight[d, 0] = np.float32((s1 - f1) / cell_width)
            t = 1
        else:
            start[d] = s1
        for _ in range(s1, s2):
            weight[d, t] = np.float32(1.0 / cell_width)
            t += 1
        if f2 - s2 > 1e-3:
            weight[d, t] = np.float32(min(min(f2 - s2, 1.0), cell_width) / cell_width)
            t += 1
        count[d] = t
    return start, count, weight


@njit(cache=True, nogil=True, fastmath=False)
def _combine_rows(src_rows, row_of, start, count, weight, out_rows):
    """out_rows[d] = sum_t weight[d, t] * src_rows[row_of[start[d] + t]], accumulated in
    increasing t in float32 (OpenCV's order). `row_of` maps window indices to rows of
    `src_rows`, which is how clamped (replicated) borders are read without being copied."""
    n = src_rows.shape[1]
    for d in range(out_rows.shape[0]):
        s0 = start[d]
        w = weight[d]
        out = out_rows[d]
        first = src_rows[row_of[s0]]
        w0 = w[0]
        for j in range(n):
            out[j] = np.float32(first[j]) * w0
        for t in range(1, count[d]):
            row = src_rows[row_of[s0 + t]]
            wt = w[t]
            for j in range(n):
                out[j] += np.float32(row[j]) * wt


@njit(cache=True, nogil=True, fastmath=False)
def _combine_rows_to_uint8(src_rows, row_of, start, count, weight, out_rows):
    """_combine_rows, then saturate_cast<uchar> (round half to even, clamp to 0..255), one output
    row at a time so the float row stays in cache."""
    n = src_rows.shape[1]
    acc = np.empty((1, n), np.float32)
    for d in range(out_rows.shape[0]):
        _combine_rows(src_rows, row_of, start[d:d + 1], count[d:d + 1], weight[d:d + 1], acc)
        row = acc[0]
        out = out_rows[d]
        for j in range(n):
            out[j] = np.uint8(min(max(np.rint(row[j]), 0.0), 255.0))


def is_integer_factor(src: int, dst: int) -> bool:
    """Whether OpenCV treats src -> dst as an integer shrink (its own, different, code path)."""
    scale = 1.0 / (dst / src)
    return abs(scale - round(scale)) < np.finfo(np.float64).eps


def _clamped_index(first: int, size: int, lo: int, hi: int) -> np.ndarray:
    """clip(first + i, lo, hi - 1) - lo for i < size: window index -> index into frame[lo:hi]."""
    return np.clip(np.arange(first, first + size), lo, hi - 1) - lo


def resize_area_window(frame: np.ndarray, origin_yx: tuple[int, int], window_hw: tuple[int, int],
                       out_hw: tuple[int, int]) -> np.ndarray:
    """INTER_AREA shrink of the window of `window_hw` pixels starting at `origin_yx` with
    replicated borders (rows and columns outside the frame repeat the nearest border), i.e.
    cv2.resize(copyMakeBorder-ed window, INTER_AREA) byte for byte, without building the window.

    Only the part of the frame the window overlaps is read (and transposed); window rows and
    columns past the frame edge become repeated indices into it. Needs a non-integer shrink on
    at least one side, both sides not enlarging, and a window that overlaps the frame.
    """
    (r0, c0), (wh, ww), (oh, ow) = origin_yx, window_hw, out_hw
    H, W = frame.shape[:2]
    rs, re = max(r0, 0), min(r0 + wh, H)
    cs, ce = max(c0, 0), min(c0 + ww, W)
    if rs >= re or cs >= ce:
        raise ValueError("the window does not overlap the frame")
    inner = frame[rs:re, cs:ce]  # a view
    rh, cw = re - rs, ce - cs
    C = 1 if frame.ndim == 2 else frame.shape[2]
    xs, xn, xw = _area_taps(ww, ow)
    ys, yn, yw = _area_taps(wh, oh)
    # horizontal pass on the transposed overlap so that it combines whole contiguous rows
    transposed = cv2.transpose(inner)  # (cw, rh[, C]), contiguous
    horiz_t = np.empty((ow, rh * C), np.float32)
    _combine_rows(transposed.reshape(cw, rh * C), _clamped_index(c0, ww, cs, ce), xs, xn, xw, horiz_t)
    horiz = cv2.transpose(horiz_t.reshape(ow, rh, C) if C > 1 else horiz_t)  # (rh, ow[, C])
    out = np.empty((oh, ow, C) if frame.ndim == 3 else (oh, ow), np.uint8)
    _combine_rows_to_uint8(horiz.reshape(rh, ow * C), _clamped_index(r0, wh, rs, re), ys, yn, yw,
                           out.reshape(oh, ow * C))
    return out


def resize_area(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """cv2.resize(image, (out_w, out_h), interpolation=INTER_AREA) for uint8 HxW or HxWxC."""
    oh, ow = int(out_hw[0]), int(out_hw[1])
    H, W = image.shape[:2]
    shrinking = oh <= H and ow <= W and (oh, ow) != (H, W)
    if (image.dtype != np.uint8 or not shrinking
            or (is_integer_factor(H, oh) and is_integer_factor(W, ow))):
        return cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
    return resize_area_window(image, (0, 0), (H, W), (oh, ow))
