"""The one per-frequency ridge solver every sub-problem uses (ALGORITHM.md §0.1).

At each frequency j, with x_j in C^K (the K channel spectra of a sample), solve

    (x x^H + A I) z = c x + A v

by Sherman-Morrison (a rank-1 update of A I, so no K x K inverse):

    z = v + x (c - x^H v) / (A + x^H x)

Arrays are channel-first: x, v are (K, ...) and c, A broadcast against the trailing axes.
Works on half spectra (rfft2 output) because it is purely per-frequency.
"""

from __future__ import annotations

import numpy as np


def energy(x: np.ndarray) -> np.ndarray:
    """S_xx = x^H x = sum_k |x_k|^2 per frequency (real, float32 for complex64 input)."""
    return np.einsum("k...,k...->...", x.real, x.real) + np.einsum("k...,k...->...", x.imag, x.imag)


def inner(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """x^H v = sum_k conj(x_k) v_k per frequency."""
    return np.einsum("k...,k...->...", x.conj(), v)


def solve(x: np.ndarray, c: np.ndarray, A, v: np.ndarray, sxx: np.ndarray | None = None) -> np.ndarray:
    """Return z with (x x^H + A I) z = c x + A v at every frequency.

    ``sxx`` (= energy(x)) may be passed in when the same x is solved against many times.
    """
    if sxx is None:
        sxx = energy(x)
    scale = (c - inner(x, v)) / (A + sxx)
    return v + x * scale
