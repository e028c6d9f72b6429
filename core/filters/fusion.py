"""A3DCF's per-frame fusion weight of the hand-crafted and deep responses (ALGORITHM.md §3.7).

For each hand-crafted share β on A3DCF's grid {0.30, 0.31, ..., 0.99} the fused map is
r = β r_HC + (1 - β) r_DEEP. Its margin ε(β) is the smallest, over the map, of
(r_max - r(p)) / (r_max d(p)) with d(p) = 1 - exp(-|p - p*|² / N) around the peak p*: a second
peak almost as high as the first, far from it, makes ε small. The chosen β minimises
0.1 (β² + (1 - β)²) - ε(β), so the fusion that leaves the clearest single peak wins, with a mild
pull towards equal shares. Our reading of the unspecified parts: N is the number of cells of the
map, distances wrap around (the maps are circular correlations), and the peak itself is left out
of the minimum (MATLAB's min skips its 0/0).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

HC_SHARES = np.round(np.arange(30, 100) / 100.0, 2)  # β of A3DCF's resp_newton.m
BALANCE = 0.1  # weight of the pull towards β = 0.5


@lru_cache(maxsize=32)
def _inverse_distance(M: int, N: int) -> np.ndarray:
    """1 / d(p) for a peak at (0, 0) of an (M, N) circular map; 0 at the peak itself."""
    dy = np.minimum(np.arange(M), M - np.arange(M)) ** 2
    dx = np.minimum(np.arange(N), N - np.arange(N)) ** 2
    d = 1.0 - np.exp(-(dy[:, None] + dx[None, :]) / float(M * N))
    d[0, 0] = np.inf
    return (1.0 / d).astype(np.float32)


def margins(maps: np.ndarray) -> np.ndarray:
    """ε of each (M, N) map of a (B, M, N) stack; 0 where a map has no positive peak."""
    B, M, N = maps.shape
    flat = maps.reshape(B, -1)
    peaks = np.argmax(flat, axis=1)
    r_max = flat[np.arange(B), peaks]
    inverse = _inverse_distance(M, N)
    eps = np.zeros(B)
    # the maps of neighbouring shares mostly peak at the same cell: one shifted table per peak
    for peak in np.unique(peaks):
        rows = np.flatnonzero((peaks == peak) & (r_max > 0))
        if rows.size == 0:
            continue
        py, px = divmod(int(peak), N)
        shifted = np.roll(inverse, (py, px), axis=(0, 1))
        drop = r_max[rows, None, None] - maps[rows]
        ratio = drop * shifted / r_max[rows, None, None]
        ratio[:, py, px] = np.inf  # the peak: MATLAB's min skips its 0/0
        eps[rows] = ratio.reshape(rows.size, -1).min(axis=1)
    return eps


def a3dcf_deep_weight(r_hc: np.ndarray, r_deep: np.ndarray) -> float:
    """The deep response's share 1 - β chosen for this frame's centre-scale maps."""
    beta = HC_SHARES
    b32 = beta.astype(np.float32)[:, None, None]
    r_hc, r_deep = r_hc.astype(np.float32), r_deep.astype(np.float32)
    maps = r_deep[None] + b32 * (r_hc - r_deep)[None]
    cost = BALANCE * (beta**2 + (1 - beta) ** 2) - margins(maps)
    return float(1.0 - beta[int(np.argmin(cost))])
