"""A3DCF's per-frame fusion weight (core/filters/fusion.py) on small hand-made maps."""

import numpy as np
import pytest

from core.filters.fusion import HC_SHARES, a3dcf_deep_weight, margins


def _map(M=16, N=20, peaks=((0, 0, 1.0),)):
    r = np.zeros((M, N), dtype=np.float32)
    for y, x, v in peaks:
        r[y, x] = v
    return r


def test_a_single_peak_has_the_margin_of_the_farthest_cell():
    M, N = 16, 20
    eps = margins(_map(M, N)[None])
    # r is 0 off the peak, so each ratio is 1 / d(p); the smallest is at the farthest cell, which
    # wraps around to (M/2, N/2)
    d_far = 1 - np.exp(-((M // 2) ** 2 + (N // 2) ** 2) / (M * N))
    assert eps[0] == pytest.approx(1 / d_far, rel=1e-5)


def test_the_margin_does_not_depend_on_where_the_peak_is():
    a = margins(_map(peaks=((0, 0, 1.0),))[None])
    b = margins(_map(peaks=((7, 13, 1.0),))[None])
    assert a[0] == pytest.approx(b[0], rel=1e-6)


def test_a_far_second_peak_shrinks_the_margin_and_a_near_one_less():
    alone = margins(_map(peaks=((0, 0, 1.0),))[None])[0]
    far = margins(_map(peaks=((0, 0, 1.0), (8, 10, 0.9)))[None])[0]
    near = margins(_map(peaks=((0, 0, 1.0), (1, 0, 0.9)))[None])[0]
    assert far < alone
    assert far == pytest.approx(0.1 / (1 - np.exp(-(64 + 100) / 320)), rel=1e-5)
    assert near > far


def test_a_map_without_a_positive_peak_has_no_margin():
    assert margins(-np.ones((1, 8, 8), dtype=np.float32))[0] == 0.0


def test_the_deep_share_goes_to_the_block_without_a_distractor():
    clean = _map(peaks=((0, 0, 1.0),))
    distracted = _map(peaks=((0, 0, 1.0), (8, 10, 0.95)))
    # A3DCF's grid: the hand-crafted share β runs 0.30 ... 0.99, so the deep share 0.01 ... 0.70
    assert a3dcf_deep_weight(distracted, clean) == pytest.approx(0.70)
    assert a3dcf_deep_weight(clean, distracted) == pytest.approx(0.01)


def test_equal_maps_split_evenly():
    # every β gives the same map and margin, so the pull towards 0.5 decides
    r = _map(peaks=((0, 0, 1.0), (5, 3, 0.5)))
    assert a3dcf_deep_weight(r, r) == pytest.approx(0.5)


def test_the_grid_is_a3dcfs():
    assert HC_SHARES[0] == 0.30 and HC_SHARES[-1] == 0.99 and len(HC_SHARES) == 70
