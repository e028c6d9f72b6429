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
def _combine_rows(src_rows, start, count, weight, out_rows):
    """out_rows[d] = sum_t weight[d, t] * src_rows[start[d] + t], accumulated in increasing t
    in float32 (OpenCV's order)."""
    n = src_rows.shape[1]
    for d in range(out_rows.shape[0]):
        s0 = start[d]
        w = weight[d]
        out = out_rows[d]
        first = src_rows[s0]
        w0 = w[0]
        for j in range(n):
            out[j] = np.float32(first[j]) * w0
        for t in range(1, count[d]):
            row = src_rows[s0 + t]
            wt = w[t]
            for j in range(n):
                out[j] += np.float32(row[j]) * wt


@njit(cache=True, nogil=True, fastmath=False)
def _combine_rows_to_uint8(src_rows, start, count, weight, out_rows):
    """_combine_rows, then saturate_cast<uchar> (round half to even, clamp to 0..255), one output
    row at a time so the float row stays in cache."""
    n = src_rows.shape[1]
    acc = np.empty((1, n), np.float32)
    for d in range(out_rows.shape[0]):
        _combine_rows(src_rows, start[d:d + 1], count[d:d + 1], weight[d:d + 1], acc)
        row = acc[0]
        out = out_rows[d]
        for j in range(n):
            out[j] = np.uint8(min(max(np.rint(row[j]), 0.0), 255.0))


def _is_integer_factor(src: int, dst: int) -> bool:
    scale = 1.0 / (dst / src)
    return abs(scale - round(scale)) < np.finfo(np.float64).eps


def resize_area(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """cv2.resize(image, (out_w, out_h), interpolation=INTER_AREA) for uint8 HxW or HxWxC."""
    oh, ow = int(out_hw[0]), int(out_hw[1])
    H, W = image.shape[:2]
    shrinking = oh <= H and ow <= W and (oh, ow) != (H, W)
    if (image.dtype != np.uint8 or not shrinking
            or (_is_integer_factor(H, oh) and _is_integer_factor(W, ow))):
        return cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
    C = 1 if image.ndim == 2 else image.shape[2]
    xs, xn, xw = _area_taps(W, ow)
    ys, yn, yw = _area_taps(H, oh)
    # horizontal pass on the transposed image: output column d combines whole source columns
    transposed = cv2.transpose(image)  # (W, H[, C]), contiguous even when image is a view
    horiz_t = np.empty((ow, H * C), np.float32)
    _combine_rows(transposed.reshape(W, H * C), xs, xn, xw, horiz_t)
    horiz = cv2.transpose(horiz_t.reshape(ow, H, C) if C > 1 else horiz_t)  # (H, ow[, C])
    out = np.empty((oh, ow, C) if image.ndim == 3 else (oh, ow), np.uint8)
    _combine_rows_to_uint8(horiz.reshape(H, ow * C), ys, yn, yw, out.reshape(oh, ow * C))
    return out
