"""The one patch-sampling rule used for both training and detection (ALGORITHM.md §1.3, P20).

BACF's `get_pixels`: a window of `window_hw` pixels around the target centre, taken by index
clamping (pixels outside the frame repeat the nearest border pixel), then resized to the
feature-grid size with OpenCV: INTER_AREA when shrinking, INTER_LINEAR when enlarging
(`mexResize(..., 'auto')`). Non-integer shrinking goes through resize.resize_area_windows,
which gives OpenCV's INTER_AREA bytes faster and reads the replicated border straight from the
frame instead of building the window first (large targets' windows reach far past the frame);
sample_patches samples several windows around one centre (the scales) from one shared read.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .resize import is_integer_factor, resize_area, resize_area_windows


def window_origin(center: float, size: int) -> int:
    """0-based index of the first row (or column) of a window of `size` pixels centred at `center`.

    MATLAB: idx = floor(pos1) + (1:size) - floor(size/2) with 1-based pos1 = center + 1; back in
    0-based indices that is floor(center) - floor(size/2) + 1 + i for i = 0..size-1.
    """
    return math.floor(center) - size // 2 + 1


def read_region(frame_hw, center_yx: tuple[float, float], window_hw) -> tuple[int, int, int, int]:
    """Rows [r_start, r_stop) and columns [c_start, c_stop) of the frame that the window of
    `window_hw` pixels centred at `center_yx` reads, border clamping included. A pointwise
    conversion (BGR to grey) of just this region, sampled with the centre moved by
    (-r_start, -c_start), gives the same patch as converting the whole frame."""
    H, W = frame_hw
    wh, ww = max(1, int(window_hw[0])), max(1, int(window_hw[1]))
    r0, c0 = window_origin(center_yx[0], wh), window_origin(center_yx[1], ww)
    r_start, c_start = max(min(r0, H - 1), 0), max(min(c0, W - 1), 0)
    r_stop, c_stop = min(max(r0 + wh - 1, 0), H - 1) + 1, min(max(c0 + ww - 1, 0), W - 1) + 1
    return r_start, r_stop, c_start, c_stop


def _crop_clamped(frame: np.ndarray, r0: int, c0: int, wh: int, ww: int) -> np.ndarray:
    """frame[clip(r0 + i), clip(c0 + j)] for i < wh, j < ww: a view when the window is inside."""
    H, W = frame.shape[:2]
    r1, c1 = r0 + wh, c0 + ww  # exclusive ends
    if r0 >= 0 and c0 >= 0 and r1 <= H and c1 <= W:
        return frame[r0:r1, c0:c1]
    # Part of the window lies outside the frame. When it still overlaps the frame, replicate the
    # overlap's border (copyMakeBorder is much faster than fancy indexing); otherwise every pixel
    # clamps onto one border row/column and plain index clamping is simplest.
    rs, re = max(r0, 0), min(r1, H)
    cs, ce = max(c0, 0), min(c1, W)
    if rs < re and cs < ce:
        inner = frame[rs:re, cs:ce]
        return cv2.copyMakeBorder(inner, rs - r0, r1 - re, cs - c0, c1 - ce, cv2.BORDER_REPLICATE)
    rows = np.clip(np.arange(r0, r1), 0, H - 1)
    cols = np.clip(np.arange(c0, c1), 0, W - 1)
    return frame[rows][:, cols]


def _checked_sizes(frame: np.ndarray, window_hw, out_hw) -> tuple[int, int, int, int]:
    if frame.ndim not in (2, 3):
        raise ValueError(f"frame must be HxW or HxWxC, got shape {frame.shape}")
    wh, ww = max(1, int(window_hw[0])), max(1, int(window_hw[1]))  # get_pixels: sz(sz < 1) = 1
    oh, ow = int(out_hw[0]), int(out_hw[1])
    if oh < 1 or ow < 1:
        raise ValueError(f"out_hw must be positive, got {out_hw}")
    return wh, ww, oh, ow


def _fused_shrink(frame: np.ndarray, r0: int, c0: int, wh: int, ww: int, oh: int, ow: int) -> bool:
    """Whether resize_area_windows handles this window: a non-integer INTER_AREA shrink of a
    uint8 window that overlaps the frame (integer factors and enlarging keep OpenCV's paths)."""
    H, W = frame.shape[:2]
    return (
        oh * ow < wh * ww
        and oh <= wh
        and ow <= ww
        and frame.dtype == np.uint8
        and not (is_integer_factor(wh, oh) and is_integer_factor(ww, ow))
        and r0 < H
        and c0 < W
        and r0 + wh > 0
        and c0 + ww > 0
    )


def _sample_one(frame: np.ndarray, r0: int, c0: int, wh: int, ww: int, oh: int, ow: int) -> np.ndarray:
    """The window by index clamping, then OpenCV's resize (the cases _fused_shrink leaves out)."""
    window = _crop_clamped(frame, r0, c0, wh, ww)
    if (wh, ww) == (oh, ow):
        return window.copy()  # never hand out a view into the caller's frame
    # Square windows scale both sides alike; for the general case decide by area, which is what
    # "shrinking" means for the anti-aliasing INTER_AREA provides.
    if oh * ow < wh * ww:
        return resize_area(window, (oh, ow))  # = cv2.resize INTER_AREA
    return cv2.resize(window, (ow, oh), interpolation=cv2.INTER_LINEAR)


def sample_patch(
    frame: np.ndarray, center_yx: tuple[float, float], window_hw: tuple[int, int], out_hw: tuple[int, int]
) -> np.ndarray:
    """The window of `window_hw` pixels centred at `center_yx` (0-based image coordinates), with
    replicated borders, resized to `out_hw`. Works for HxW and HxWx3 uint8; returns a new uint8
    array of shape `out_hw` (+ channels)."""
    return sample_patches(frame, center_yx, [window_hw], out_hw)[0]


def sample_patches(
    frame: np.ndarray, center_yx: tuple[float, float], windows_hw, out_hw: tuple[int, int]
) -> list[np.ndarray]:
    """[sample_patch(frame, center_yx, w, out_hw) for w in windows_hw], the same bytes, faster
    for several windows around one centre (a tracker's scales): the frame region they overlap
    is read and transposed once for all of them."""
    fused, patches = [], {}
    for i, window_hw in enumerate(windows_hw):
        wh, ww, oh, ow = _checked_sizes(frame, window_hw, out_hw)
        r0, c0 = window_origin(center_yx[0], wh), window_origin(center_yx[1], ww)
        if _fused_shrink(frame, r0, c0, wh, ww, oh, ow):
            fused.append((i, (r0, c0), (wh, ww)))
        else:
            patches[i] = _sample_one(frame, r0, c0, wh, ww, oh, ow)
    if fused:
        outs = resize_area_windows(
            frame, [f[1] for f in fused], [f[2] for f in fused], (int(out_hw[0]), int(out_hw[1]))
        )
        patches.update((f[0], out) for f, out in zip(fused, outs))
    return [patches[i] for i in range(len(patches))]
