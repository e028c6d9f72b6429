"""Hand-crafted features on the cell grid: fHOG, ColorNames, intensity channels, grey cells.

`extract_hc(patch, cell, kinds)` concatenates the requested kinds, in the given order, into one
(H//cell, W//cell, K) float32 array. 'hog' uses the patch as given (colour: the strongest channel
per pixel), 'cn' needs a colour patch, 'gray' and 'ic' use its grey version.
"""
from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .color import colornames, gray_cells, intensity_channels, is_grey_frame, to_gray
from .hog import fhog
from .patch import sample_patch, sample_patches

HC_CHANNELS = {"hog": 31, "cn": 10, "gray": 1, "ic": 5}

__all__ = ["HC_CHANNELS", "colornames", "extract_hc", "fhog", "gray_cells", "hc_channel_count",
           "intensity_channels", "is_grey_frame", "sample_patch", "sample_patches", "to_gray", "warmup"]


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


def warmup() -> None:
    """Compile (or load from the numba cache) every kernel on a tiny input, so a worker pays the
    compile cost at start rather than on its first frame."""
    rng = np.random.default_rng(0)
    colour = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
    for frame in (colour, colour[:, :, 1].copy()):
        sample_patch(frame, (8.0, 8.0), (15, 15), (12, 12))  # non-integer shrink: resize kernels
        sample_patch(frame, (8.0, 8.0), (6, 6), (12, 12))
    extract_hc(colour, 4, ("hog", "cn", "gray", "ic"))
    extract_hc(colour[:, :, 1].copy(), 4, ("hog", "gray", "ic"))
    fhog(colour.astype(np.float32), 4)
    fhog(colour[:, :, 1].astype(np.float32), 4)
