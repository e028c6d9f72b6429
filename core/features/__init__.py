"""Hand-crafted features on the cell grid: fHOG, ColorNames, intensity channels, grey cells.

`extract_hc(patch, cell, kinds)` concatenates the requested kinds, in the given order, into one
(H//cell, W//cell, K) float32 array. 'hog' uses the patch as given (colour: the strongest channel
per pixel), 'cn' needs a colour patch, 'gray' and 'ic' use its grey version.
`extract_hc_windowed(patch, cell, kinds, window, out)` writes the same values channel-first and
multiplied by a window, i.e. extract_hc(...).transpose(2, 0, 1) * window, straight into `out`.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .color import (
    colornames,
    colornames_windowed,
    gray_cells,
    gray_cells_windowed,
    intensity_channels,
    is_grey_frame,
    to_gray,
)
from .hog import fhog, fhog_windowed
from .patch import sample_patch, sample_patches

HC_CHANNELS = {"hog": 31, "cn": 10, "gray": 1, "ic": 5}

__all__ = [
    "HC_CHANNELS",
    "colornames",
    "extract_hc",
    "extract_hc_windowed",
    "fhog",
    "gray_cells",
    "hc_channel_count",
    "intensity_channels",
    "is_grey_frame",
    "sample_patch",
    "sample_patches",
    "to_gray",
    "warmup",
]


def hc_channel_count(kinds: Iterable[str]) -> int:
    """Number of channels extract_hc returns for `kinds`."""
    total = 0
    for kind in kinds:
        if kind not in HC_CHANNELS:
            raise ValueError(f"unknown feature kind {kind!r}; known: {sorted(HC_CHANNELS)}")
        total += HC_CHANNELS[kind]
    return total


def extract_hc(patch: np.ndarray, cell: int, kinds: tuple[str, ...]) -> np.ndarray:
    """The requested kinds of a uint8 HxWx3 (BGR) or HxW patch, concatenated along channels in
    the given order: (H//cell, W//cell, hc_channel_count(kinds)) float32."""
    if not kinds:
        raise ValueError("kinds must name at least one feature")
    hc_channel_count(kinds)  # validates the names before any work
    if patch.dtype != np.uint8 or patch.ndim not in (2, 3):
        raise ValueError(f"patch must be uint8 HxW or HxWx3, got {patch.dtype} {patch.shape}")
    gray = None
    parts = []
    for kind in kinds:
        if kind == "hog":
            parts.append(fhog(patch, cell))
        elif kind == "cn":
            if patch.ndim != 3:
                raise ValueError("'cn' needs a colour (HxWx3) patch; grey sequences use 'ic'")
            parts.append(colornames(patch, cell))
        else:
            if gray is None:
                gray = to_gray(patch)
            parts.append(gray_cells(gray, cell) if kind == "gray" else intensity_channels(gray, cell))
    if len(parts) == 1:
        return parts[0]
    return np.concatenate(parts, axis=2)


def extract_hc_windowed(
    patch: np.ndarray, cell: int, kinds: tuple[str, ...], window: np.ndarray, out: np.ndarray
) -> np.ndarray:
    """extract_hc(patch, cell, kinds).transpose(2, 0, 1) * window, byte for byte, written into
    `out`: C-contiguous float32 (hc_channel_count(kinds), H//cell, W//cell); `window` is float32
    (H//cell, W//cell). What a correlation filter wants per scale (channel-first, windowed),
    without the interleaved (H, W, K) intermediate and its transposed read: 'hog' and 'cn' write
    their planes directly, and so does 'gray'; 'ic' (5 channels, grey video) goes through
    extract_hc."""
    if not kinds:
        raise ValueError("kinds must name at least one feature")
    K = hc_channel_count(kinds)
    if patch.dtype != np.uint8 or patch.ndim not in (2, 3):
        raise ValueError(f"patch must be uint8 HxW or HxWx3, got {patch.dtype} {patch.shape}")
    cell = int(cell)
    hb, wb = patch.shape[0] // cell, patch.shape[1] // cell
    if out.shape != (K, hb, wb) or out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ValueError(f"out must be C-contiguous float32 {(K, hb, wb)}, got {out.dtype} {out.shape}")
    window = np.asarray(window)
    if window.shape != (hb, wb) or window.dtype != np.float32:
        raise ValueError(f"window must be float32 {(hb, wb)}, got {window.dtype} {window.shape}")
    window = np.ascontiguousarray(window)
    k0 = 0
    for kind in kinds:
        planes = out[k0 : k0 + HC_CHANNELS[kind]]  # a C-contiguous block of whole planes
        if kind == "hog":
            fhog_windowed(patch, cell, window, planes)
        elif kind == "cn":
            if patch.ndim != 3:
                raise ValueError("'cn' needs a colour (HxWx3) patch; grey sequences use 'ic'")
            colornames_windowed(patch, cell, window, planes)
        elif kind == "gray":
            gray_cells_windowed(to_gray(patch), cell, window, planes)
        else:
            cells = extract_hc(patch, cell, (kind,))
            np.multiply(cells.transpose(2, 0, 1), window, out=planes)
        k0 += HC_CHANNELS[kind]
    return out


def warmup() -> None:
    """Compile (or load from the numba cache) every kernel on a tiny input, so a worker pays the
    compile cost at start rather than on its first frame."""
    rng = np.random.default_rng(0)
    colour = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    for frame in (colour, colour[:, :, 1].copy()):
        sample_patch(frame, (8.0, 8.0), (15, 15), (12, 12))  # non-integer shrink: resize kernels
        sample_patch(frame, (8.0, 8.0), (6, 6), (12, 12))
    extract_hc(colour, 4, ("hog", "cn", "gray", "ic"))
    window = np.ones((4, 4), np.float32)
    extract_hc_windowed(colour, 4, ("hog", "cn", "gray", "ic"), window, np.empty((47, 4, 4), np.float32))
    extract_hc_windowed(colour[:, :, 1].copy(), 4, ("hog", "ic"), window, np.empty((36, 4, 4), np.float32))
    extract_hc(colour[:, :, 1].copy(), 4, ("hog", "gray", "ic"))
    # fhog is warmed on uint8 only, the only input the tracker gives it (sample_patches' output),
    # through extract_hc above. A float32 specialisation, once compiled in a process, slowed
    # every later full update there by about 20 % (13.6 -> 16.6 ms on bag 640x480, measured with
    # the specialisation compiled or not, nothing else changed), so warming it cost the service.
