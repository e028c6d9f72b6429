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
from numba import njit

# The channel sums below run in numba kernels for complex64, the tracker's dtype. They add the
# channels in order k = 0, 1, ..., as numpy's einsum does for these layouts (bytes checked
# equal in tests/test_solver.py), 4-6x faster: einsum's complex path works through a
# conjugated copy, one frequency at a time. Other dtypes keep einsum.


@njit(cache=True, nogil=True, fastmath=False)
def _energy_kernel(x, out):
    """out[p] = sum_k re(x[k, p])**2 + sum_k im(x[k, p])**2, the two sums kept apart."""
    K, P = x.shape
    re = np.zeros(P, np.float32)
    im = np.zeros(P, np.float32)
    for k in range(K):
        row = x[k]
        for p in range(P):
            a = row[p].real
            b = row[p].imag
            re[p] += a * a
            im[p] += b * b
    for p in range(P):
        out[p] = re[p] + im[p]


@njit(cache=True, nogil=True, fastmath=False)
def _inner_kernel(x, v, out):
    """out[p] = sum_k conj(x[k, p]) v[k, p]."""
    K, P = x.shape
    for p in range(P):
        out[p] = 0
    for k in range(K):
        xk = x[k]
        vk = v[k]
        for p in range(P):
            out[p] += np.conj(xk[p]) * vk[p]


def _as_channels(a: np.ndarray) -> np.ndarray:
    """(K, ...) -> C-contiguous (K, P)."""
    return np.ascontiguousarray(a).reshape(a.shape[0], -1)


def energy(x: np.ndarray) -> np.ndarray:
    """S_xx = x^H x = sum_k |x_k|^2 per frequency (real, float32 for complex64 input)."""
    if x.dtype != np.complex64:
        return np.einsum("k...,k...->...", x.real, x.real) + np.einsum("k...,k...->...", x.imag, x.imag)
    out = np.empty(x.shape[1:], np.float32)
    _energy_kernel(_as_channels(x), out.reshape(-1))
    return out


def inner(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """x^H v = sum_k conj(x_k) v_k per frequency."""
    if x.dtype != np.complex64 or v.dtype != np.complex64 or x.shape != v.shape:
        return np.einsum("k...,k...->...", x.conj(), v)
    out = np.empty(x.shape[1:], np.complex64)
    _inner_kernel(_as_channels(x), _as_channels(v), out.reshape(-1))
    return out


def inner_stack(f: np.ndarray, x: np.ndarray) -> np.ndarray:
    """f^H x_s for each sample of a stack: f (K, ...), x (S, K, ...) -> (S, ...); a filter's
    response spectra at several scales."""
    if f.dtype != np.complex64 or x.dtype != np.complex64 or x.shape[1:] != f.shape:
        return np.einsum("k...,sk...->s...", f.conj(), x)
    out = np.empty((x.shape[0],) + f.shape[1:], np.complex64)
    fk = _as_channels(f)
    for s in range(x.shape[0]):
        _inner_kernel(fk, _as_channels(x[s]), out[s].reshape(-1))
    return out


def solve(x: np.ndarray, c: np.ndarray, A, v: np.ndarray, sxx: np.ndarray | None = None) -> np.ndarray:
    """Return z with (x x^H + A I) z = c x + A v at every frequency.

    ``sxx`` (= energy(x)) may be passed in when the same x is solved against many times.
    """
    if sxx is None:
        sxx = energy(x)
    scale = (c - inner(x, v)) / (A + sxx)
    return v + x * scale
