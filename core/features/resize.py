"""Shrinking resize, bit-identical to OpenCV's `resize(..., INTER_AREA)` and about 2x faster.

For a non-integer shrink factor OpenCV's area resampling runs a generic scalar loop (about
0.3 ms for 240x240x3 -> 200x200, the tracker's most common case). The same arithmetic is done
here with vectorisable row operations: each output pixel is the coverage-weighted mean of the
source pixels under it, computed as OpenCV does - a horizontal pass, then a vertical pass, float32
weights from the same table (`computeResizeAreaTab`), the same summation order, round half to
even - so the results are identical byte for byte (tests/test_features.py checks this). The
horizontal pass runs on the transposed image so that it, too, combines whole contiguous rows.
Integer factors and enlarging keep OpenCV's own code paths.

resize_area_windows resamples windows with replicated borders (the tracker's search windows,
which for large targets reach far past the frame) straight from the frame: only the part of
the frame they overlap is transposed, once for all the windows, and rows or columns past the
edge are read as repeated indices, so no bordered copy of the window is ever built.
"""

from __future__ import annotations

import math
import threading
from functools import lru_cache

import cv2
import numpy as np
from numba import njit

_EPS = float(np.finfo(np.float64).eps)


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


@njit(cache=True, nogil=True, fastmath=False, inline="always")
def _source_row(i, first, lo, hi, base):
    """Row of src_rows holding window index i: the window starts at `first`, indices clamp to
    [lo, hi) (replicated borders) and src_rows starts at `base`."""
    return min(max(first + i, lo), hi - 1) - base


@njit(cache=True, nogil=True, fastmath=False)
def _combine_rows(src_rows, rows, start, count, weight, out_rows):
    """out_rows[d] = sum_t weight[d, t] * src_rows[source row of window index start[d] + t],
    accumulated in increasing t in float32 (OpenCV's order). `rows` = (first, lo, hi, base) of
    _source_row: clamped (replicated) borders are read as repeated rows, never copied."""
    first, lo, hi, base = rows
    n = src_rows.shape[1]
    for d in range(out_rows.shape[0]):
        s0 = start[d]
        w = weight[d]
        out = out_rows[d]
        src = src_rows[_source_row(s0, first, lo, hi, base)]
        w0 = w[0]
        for j in range(n):
            out[j] = np.float32(src[j]) * w0
        for t in range(1, count[d]):
            src = src_rows[_source_row(s0 + t, first, lo, hi, base)]
            wt = w[t]
            for j in range(n):
                out[j] += np.float32(src[j]) * wt


@njit(cache=True, nogil=True, fastmath=False)
def _combine_rows_to_uint8(src_rows, rows, start, count, weight, out_rows):
    """_combine_rows, then saturate_cast<uchar> (round half to even, clamp to 0..255), one output
    row at a time so the float row stays in cache."""
    n = src_rows.shape[1]
    acc = np.empty((1, n), np.float32)
    for d in range(out_rows.shape[0]):
        _combine_rows(src_rows, rows, start[d : d + 1], count[d : d + 1], weight[d : d + 1], acc)
        row = acc[0]
        out = out_rows[d]
        for j in range(n):
            out[j] = np.uint8(min(max(np.rint(row[j]), 0.0), 255.0))


def is_integer_factor(src: int, dst: int) -> bool:
    """Whether OpenCV treats src -> dst as an integer shrink (its own, different, code path)."""
    scale = 1.0 / (dst / src)
    return abs(scale - round(scale)) < _EPS


@lru_cache(maxsize=256)
def _taps(src_size: int, dst_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """_area_taps, remembered: a tracker asks for the same few window sizes frame after frame."""
    tables = _area_taps(src_size, dst_size)
    for table in tables:
        table.flags.writeable = False
    return tables


_scratch = threading.local()


def _scratch_array(name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
    """A reused per-thread work array of `shape`. The intermediate images of a large window run
    to about a megabyte; allocating them afresh on every call costs page faults (the allocator
    hands such blocks back to the system), which measured as much as the arithmetic."""
    size = math.prod(shape)
    buf = getattr(_scratch, name, None)
    if buf is None or buf.size < size or buf.dtype != dtype:
        buf = np.empty(size, dtype)
        setattr(_scratch, name, buf)
    return buf[:size].reshape(shape)


def _overlap(frame_hw, origin_yx, window_hw) -> tuple[int, int, int, int]:
    """Rows [rs, re) and columns [cs, ce) of the frame that a window covers."""
    (H, W), (r0, c0), (wh, ww) = frame_hw, origin_yx, window_hw
    rs, re, cs, ce = max(r0, 0), min(r0 + wh, H), max(c0, 0), min(c0 + ww, W)
    if rs >= re or cs >= ce:
        raise ValueError("the window does not overlap the frame")
    return rs, re, cs, ce


def resize_area_windows(
    frame: np.ndarray, origins_yx, windows_hw, out_hw: tuple[int, int]
) -> list[np.ndarray]:
    """INTER_AREA shrink of each window (`windows_hw[i]` pixels starting at `origins_yx[i]`, with
    replicated borders: rows and columns outside the frame repeat the nearest border) to
    `out_hw`, i.e. cv2.resize(copyMakeBorder-ed window, INTER_AREA) byte for byte, without
    building the windows.

    The part of the frame the windows overlap is transposed once (the transpose lets the
    horizontal pass combine whole contiguous rows, as in resize_area) and shared by all windows,
    e.g. a tracker's scales around one centre; window rows and columns past the frame edge
    become repeated indices into it. Each window must shrink (non-integer factor on at least
    one side, no side enlarging) and overlap the frame.
    """
    H, W = frame.shape[:2]
    C = 1 if frame.ndim == 2 else frame.shape[2]
    oh, ow = out_hw
    boxes = [_overlap((H, W), o, w) for o, w in zip(origins_yx, windows_hw)]
    RS, RE = min(b[0] for b in boxes), max(b[1] for b in boxes)
    CS, CE = min(b[2] for b in boxes), max(b[3] for b in boxes)
    rh, cw = RE - RS, CE - CS
    transposed = cv2.transpose(
        frame[RS:RE, CS:CE], dst=_scratch_array("transposed", (cw, rh, C) if C > 1 else (cw, rh), np.uint8)
    )
    transposed = transposed.reshape(cw, rh * C)
    outs = []
    for (r0, c0), (wh, ww), (rs, re, cs, ce) in zip(origins_yx, windows_hw, boxes):
        xs, xn, xw = _taps(ww, ow)
        ys, yn, yw = _taps(wh, oh)
        horiz_t = _scratch_array("horiz_t", (ow, rh * C), np.float32)
        _combine_rows(transposed, (c0, cs, ce, CS), xs, xn, xw, horiz_t)
        horiz = cv2.transpose(
            horiz_t.reshape(ow, rh, C) if C > 1 else horiz_t,
            dst=_scratch_array("horiz", (rh, ow, C) if C > 1 else (rh, ow), np.float32),
        )
        out = np.empty((oh, ow, C) if frame.ndim == 3 else (oh, ow), np.uint8)
        _combine_rows_to_uint8(
            horiz.reshape(rh, ow * C), (r0, rs, re, RS), ys, yn, yw, out.reshape(oh, ow * C)
        )
        outs.append(out)
    return outs


def resize_area_window(
    frame: np.ndarray, origin_yx: tuple[int, int], window_hw: tuple[int, int], out_hw: tuple[int, int]
) -> np.ndarray:
    """resize_area_windows for one window."""
    return resize_area_windows(frame, [origin_yx], [window_hw], out_hw)[0]


def resize_area(image: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """cv2.resize(image, (out_w, out_h), interpolation=INTER_AREA) for uint8 HxW or HxWxC."""
    oh, ow = int(out_hw[0]), int(out_hw[1])
    H, W = image.shape[:2]
    shrinking = oh <= H and ow <= W and (oh, ow) != (H, W)
    if image.dtype != np.uint8 or not shrinking or (is_integer_factor(H, oh) and is_integer_factor(W, ow)):
        return cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
    return resize_area_window(image, (0, 0), (H, W), (oh, ow))
