"""core.features: fHOG against its known properties and a slow reference written here, the
ColorNames / intensity tables, grey-frame detection on the real sequences, and the patch rule."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from core.features import (
    HC_CHANNELS,
    colornames,
    extract_hc,
    extract_hc_windowed,
    fhog,
    gray_cells,
    hc_channel_count,
    intensity_channels,
    is_grey_frame,
    sample_patch,
    sample_patches,
)
from core.features.color import CN_TABLE, IC_TABLE, to_gray
from core.features.hog import fhog_windowed
from core.features.patch import read_region
from core.features.resize import resize_area, resize_area_window

from helpers.data import DATA_DIR
from helpers.warmup import first_frames_after

SENS = slice(0, 18)
INSENS = slice(18, 27)
TEXTURE = slice(27, 31)


def need_data() -> Path:
    if not (DATA_DIR / "manifest.json").is_file():
        pytest.skip(f"shared data not found at {DATA_DIR} (clone shared/ beside the repo)")
    return DATA_DIR


def first_frame(name: str) -> np.ndarray:
    frames = sorted((need_data() / "sequences" / name / "img").glob("*.jpg"))
    frame = cv2.imread(str(frames[0]), cv2.IMREAD_COLOR)
    assert frame is not None, frames[0]
    return frame


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(20261213)


# --------------------------------------------------------------------------- slow reference fHOG


def reference_fhog(image: np.ndarray, cell: int) -> np.ndarray:
    """fHOG written plainly from the definition (hog.py's module docstring), in float64 loops,
    sharing no code with core.features.hog: atan2 for the orientation instead of tangent
    comparisons, per-pixel bilinear weights, explicit block sums."""
    img = image.astype(np.float64)
    if img.ndim == 2:
        img = img[:, :, None]
    H, W, C = img.shape
    hb, wb = H // cell, W // cell
    hist = np.zeros((hb, wb, 18))
    channel_order = [2, 1, 0] if C == 3 else [0]
    for y in range(hb * cell):
        for x in range(wb * cell):
            best = None
            for c in channel_order:
                if x == 0:
                    gx = img[y, min(1, W - 1), c] - img[y, 0, c]
                elif x == W - 1:
                    gx = img[y, W - 1, c] - img[y, W - 2, c]
                else:
                    gx = (img[y, x + 1, c] - img[y, x - 1, c]) / 2
                if y == 0:
                    gy = img[min(1, H - 1), x, c] - img[0, x, c]
                elif y == H - 1:
                    gy = img[H - 1, x, c] - img[H - 2, x, c]
                else:
                    gy = (img[y + 1, x, c] - img[y - 1, x, c]) / 2
                if best is None or gx * gx + gy * gy > best[0]:
                    best = (gx * gx + gy * gy, gx, gy)
            m2, gx, gy = best
            if m2 == 0:
                continue
            degrees = math.degrees(math.atan2(gy, gx)) % 360.0
            o = int(math.floor(degrees / 20.0 + 0.5)) % 18
            pos_y = (y + 0.5) / cell - 0.5
            pos_x = (x + 0.5) / cell - 0.5
            for cy in (math.floor(pos_y), math.floor(pos_y) + 1):
                for cx in (math.floor(pos_x), math.floor(pos_x) + 1):
                    if 0 <= cy < hb and 0 <= cx < wb:
                        weight = (1 - abs(pos_y - cy)) * (1 - abs(pos_x - cx))
                        hist[cy, cx, o] += math.sqrt(m2) / cell**2 * weight
    for cy in range(hb):
        for cx in range(wb):
            borders = (cy == 0) + (cy == hb - 1) + (cx == 0) + (cx == wb - 1)
            hist[cy, cx] *= (8 / 7) ** borders
    insensitive = hist[:, :, :9] + hist[:, :, 9:]
    energy = (insensitive**2).sum(axis=2)
    eps = 1e-4 / 4 / cell**4

    def block_norm(top: int, left: int) -> float:
        # blocks off the grid are replaced by the nearest one; a grid 1 cell wide has 1-cell blocks
        top = min(max(top, 0), max(hb - 2, 0))
        left = min(max(left, 0), max(wb - 2, 0))
        return 1 / math.sqrt(energy[top : top + 2, left : left + 2].sum() + eps)

    out = np.zeros((hb, wb, 31))
    for cy in range(hb):
        for cx in range(wb):
            # blocks by top-left cell: down-right, up-right, down-left, up-left of the cell
            norms = [
                block_norm(cy, cx),
                block_norm(cy - 1, cx),
                block_norm(cy, cx - 1),
                block_norm(cy - 1, cx - 1),
            ]
            for k, n in enumerate(norms):
                t_sens = np.minimum(hist[cy, cx] * n, 0.2)
                t_insens = np.minimum(insensitive[cy, cx] * n, 0.2)
                out[cy, cx, :18] += 0.5 * t_sens
                out[cy, cx, 18:27] += 0.5 * t_insens
                out[cy, cx, 27 + k] = 0.2357 * t_sens.sum()
    return out


@pytest.mark.parametrize(
    "shape, cell", [((16, 16, 3), 4), ((16, 16), 4), ((18, 14, 3), 4), ((15, 17, 3), 3), ((12, 10), 2)]
)
def test_fhog_equals_slow_reference(rng, shape, cell):
    image = rng.integers(0, 256, shape, dtype=np.uint8)
    # a few flat patches and exact horizontal/vertical edges exercise the zero-gradient and
    # exactly-90-degree (rounding tie) paths that random noise never hits
    image[2:7, 3:9] = 17
    image[9:, :5] = 200
    fast = fhog(image, cell)
    slow = reference_fhog(image, cell)
    assert fast.shape == slow.shape
    np.testing.assert_allclose(fast, slow, atol=1e-5, rtol=0)


@settings(max_examples=30, deadline=None)
@given(
    h=st.integers(1, 14),
    w=st.integers(1, 14),
    colour=st.booleans(),
    cell=st.integers(1, 4),
    seed=st.integers(0, 2**32 - 1),
    levels=st.sampled_from([2, 5, 256]),
)
def test_fhog_equals_slow_reference_on_random_images(h, w, colour, cell, seed, levels):
    assume(h >= cell and w >= cell)
    shape = (h, w, 3) if colour else (h, w)
    # few grey levels make ties, flat regions and exact 0/90-degree gradients common
    image = (np.random.default_rng(seed).integers(0, levels, shape) * (255 // (levels - 1))).astype(np.uint8)
    np.testing.assert_allclose(fhog(image, cell), reference_fhog(image, cell), atol=1e-5, rtol=0)


def test_fhog_reference_on_a_real_patch():
    frame = first_frame("Couple")
    patch = frame[60:96, 120:156]
    np.testing.assert_allclose(fhog(patch, 4), reference_fhog(patch, 4), atol=1e-5, rtol=0)


# --------------------------------------------------------------------------- fHOG properties


@pytest.mark.parametrize(
    "shape, cell, grid",
    [
        ((200, 200, 3), 4, (50, 50)),
        ((37, 53), 4, (9, 13)),
        ((30, 31, 3), 1, (30, 31)),
        ((7, 9, 3), 3, (2, 3)),
        ((3, 50, 3), 4, (0, 12)),
    ],
)
def test_fhog_shape_and_dtype(rng, shape, cell, grid):
    out = fhog(rng.integers(0, 256, shape, dtype=np.uint8), cell)
    assert out.shape == (*grid, 31)
    assert out.dtype == np.float32
    assert out.flags.c_contiguous


def test_fhog_constant_image_is_all_zero():
    for value in (0, 93, 255):
        assert not fhog(np.full((40, 44, 3), value, np.uint8), 4).any()
        assert not fhog(np.full((40, 44), value, np.uint8), 4).any()


def test_vertical_step_edge_goes_to_horizontal_gradient_bins():
    image = np.zeros((32, 32), np.uint8)
    image[:, 16:] = 200  # dark -> bright along +x: gradient angle 0 degrees
    out = fhog(image, 4)
    edge_cells = out[:, 3:5]  # cells whose support touches columns 15/16
    assert (edge_cells[:, :, 0] > 0.1).all()  # sensitive bin 0 (0 degrees)
    assert (edge_cells[:, :, 18] > 0.1).all()  # insensitive bin 0
    assert not edge_cells[:, :, 1:18].any()  # nearest-bin orientation: nothing elsewhere
    assert not edge_cells[:, :, 19:27].any()
    # the opposite contrast (bright -> dark) is 180 degrees: sensitive bin 9, same insensitive bin
    flipped = fhog(255 - image, 4)
    np.testing.assert_array_equal(flipped[:, 3:5, 9], edge_cells[:, :, 0])
    np.testing.assert_array_equal(flipped[:, 3:5, 18], edge_cells[:, :, 18])
    assert not flipped[:, 3:5, 0].any()


def test_horizontal_edge_rounds_half_up_like_fhog():
    # gx == 0 exactly: 90 degrees lies on the 4|5 bin border; fhog's float32 arithmetic gives 5
    image = np.zeros((32, 32), np.uint8)
    image[16:, :] = 200  # dark -> bright downwards: +y, 90 degrees
    out = fhog(image, 4)
    assert (out[3:5, :, 5] > 0.1).all() and not out[3:5, :, 4].any()
    out_up = fhog(255 - image, 4)  # 270 degrees -> bin 14
    assert (out_up[3:5, :, 14] > 0.1).all() and not out_up[3:5, :, 13].any()


@pytest.mark.parametrize("source", ["random", "real"])
def test_rotation_by_180_degrees_swaps_contrast(rng, source):
    if source == "random":
        image = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    else:
        image = np.ascontiguousarray(first_frame("Crossing")[40:120, 100:196])
    out = fhog(image, 4)
    rot = fhog(np.ascontiguousarray(image[::-1, ::-1]), 4)[::-1, ::-1]  # back on the same cells
    # gradients flip sign: sensitive bin o <-> o + 9, the insensitive channels do not change, and
    # the four blocks around a cell map down-right <-> up-left, up-right <-> down-left
    np.testing.assert_allclose(rot[:, :, SENS], np.roll(out[:, :, SENS], 9, axis=2), atol=1e-6)
    np.testing.assert_allclose(rot[:, :, INSENS], out[:, :, INSENS], atol=1e-6)
    np.testing.assert_allclose(rot[:, :, TEXTURE], out[:, :, TEXTURE][:, :, ::-1], atol=1e-6)


def check_value_bounds(out: np.ndarray) -> None:
    """The exact bounds and orderings the fHOG definition implies."""
    assert (out >= 0).all()
    # each orientation channel sums 4 normalisations clipped at 0.2, weighted 0.5
    assert out[:, :, :27].max() <= 4 * 0.2 * 0.5 + 1e-6
    # texture: 0.2357 * sum_o min(R1[o] n, 0.2) <= 0.2357 * sum_o R2[o] n, and by
    # Cauchy-Schwarz sum_o R2[o] <= 3 |R2| while |R2| n <= 1 (n normalises a block containing
    # this cell), so the bound is 0.2357 * 3 (tighter than 0.2357 * 18 * 0.2)
    assert out[:, :, TEXTURE].max() <= 0.2357 * 3 + 1e-6
    # min(a n, c) <= min((a + b) n, c) <= min(a n, c) + min(b n, c)
    assert (out[:, :, 0:9] <= out[:, :, INSENS] + 1e-6).all()
    assert (out[:, :, 9:18] <= out[:, :, INSENS] + 1e-6).all()
    assert (out[:, :, INSENS] <= out[:, :, 0:9] + out[:, :, 9:18] + 1e-6).all()


def test_value_bounds(rng):
    for image in (
        rng.integers(0, 256, (64, 64, 3), dtype=np.uint8),
        np.kron(rng.integers(0, 2, (8, 8)), np.ones((8, 8))).astype(np.uint8) * 255,
        rng.integers(0, 2, (30, 34), dtype=np.uint8) * 255,
    ):
        check_value_bounds(fhog(image, 4))
    # the orientation bound is reached: a clean step edge saturates its bin at 0.4
    step = np.zeros((32, 32), np.uint8)
    step[:, 16:] = 255
    assert fhog(step, 4)[:, 3:5, 0].max() == pytest.approx(0.4, abs=1e-6)


def test_value_bounds_on_real_frames():
    for name in ("Girl", "Dog1", "MotorRolling"):
        check_value_bounds(fhog(first_frame(name), 4))


def test_invariant_to_global_brightness_scaling(rng):
    image = rng.integers(10, 246, (60, 72, 3)).astype(np.float32)
    base = fhog(image, 4)
    for gain in (0.5, 0.25, 3.0):  # exact in float32, so only the normalisation eps can differ
        np.testing.assert_allclose(fhog(image * np.float32(gain), 4), base, atol=1e-5)


def test_uint8_and_float32_inputs_agree(rng):
    image = rng.integers(0, 256, (40, 36, 3), dtype=np.uint8)
    np.testing.assert_allclose(fhog(image, 4), fhog(image.astype(np.float32), 4), atol=1e-7)
    np.testing.assert_allclose(fhog(image, 4), fhog(image.astype(np.float64), 4), atol=1e-7)


def test_texture_channels_are_sums_of_the_clipped_histograms(rng):
    out = fhog(rng.integers(0, 256, (48, 48, 3), dtype=np.uint8), 4)
    # sensitive[o] = 0.5 sum_k t[o, k] and texture[k] = 0.2357 sum_o t[o, k], so both are the
    # same total of the clipped, normalised sensitive histogram
    np.testing.assert_allclose(
        out[:, :, TEXTURE].sum(axis=2) / 0.2357, 2 * out[:, :, SENS].sum(axis=2), rtol=1e-5
    )


def test_grey_image_equals_three_equal_channels(rng):
    grey = rng.integers(0, 256, (40, 40), dtype=np.uint8)
    np.testing.assert_array_equal(fhog(grey, 4), fhog(np.dstack([grey] * 3), 4))


def test_strongest_colour_channel_wins():
    image = np.zeros((32, 32, 3), np.uint8)
    image[:, 16:, 0] = 60  # weak blue edge along x
    image[16:, :, 2] = 250  # strong red edge along y
    out = fhog(image, 4)
    # on the red edge's rows the red gradient (90 degrees, bin 5) beats blue's (bin 0)
    assert (out[3:5, :, 5] > 0).all()
    assert not out[3:5, :2, 0].any()


def test_fhog_rejects_bad_input():
    with pytest.raises(ValueError):
        fhog(np.zeros((8, 8, 4), np.uint8), 4)
    with pytest.raises(ValueError):
        fhog(np.zeros((8, 8), np.uint8), 0)


# --------------------------------------------------------------------------- colour features


def solid(bgr: tuple[int, int, int], shape=(8, 12)) -> np.ndarray:
    return np.full((*shape, 3), bgr, np.uint8)


@pytest.mark.parametrize(
    "bgr, index",
    [
        ((0, 0, 255), 31),  # pure red: R//8 = 31
        ((0, 255, 0), 32 * 31),  # pure green
        ((255, 0, 0), 1024 * 31),  # pure blue
        ((10, 100, 200), 200 // 8 + 32 * (100 // 8) + 1024 * (10 // 8)),
        ((0, 0, 0), 0),
        ((255, 255, 255), 32767),
    ],
)
def test_colornames_index_is_rgb_order(bgr, index):
    out = colornames(solid(bgr), 4)
    assert out.shape == (2, 3, 10) and out.dtype == np.float32
    np.testing.assert_allclose(out, np.broadcast_to(CN_TABLE[index], out.shape), atol=1e-7)


def test_colornames_red_and_blue_differ():
    # the BGR/RGB mix-up (P15) would swap these two
    assert not np.allclose(colornames(solid((0, 0, 255)), 4), colornames(solid((255, 0, 0)), 4))


def test_colornames_cell_average(rng):
    patch = rng.integers(0, 256, (14, 19, 3), dtype=np.uint8)  # leftover rows/cols are ignored
    p = patch.astype(np.int64)
    index = p[:, :, 2] // 8 + 32 * (p[:, :, 1] // 8) + 1024 * (p[:, :, 0] // 8)
    per_pixel = CN_TABLE[index][:12, :16].astype(np.float64)
    expected = per_pixel.reshape(3, 4, 4, 4, 10).mean(axis=(1, 3))
    np.testing.assert_allclose(colornames(patch, 4), expected, atol=1e-6)


def test_intensity_channels_and_gray_cells(rng):
    gray = rng.integers(0, 256, (13, 10), dtype=np.uint8)
    ic = intensity_channels(gray, 2)
    expected = IC_TABLE[gray[:12, :10]].astype(np.float64).reshape(6, 2, 5, 2, 5).mean(axis=(1, 3))
    assert ic.shape == (6, 5, 5) and ic.dtype == np.float32
    np.testing.assert_allclose(ic, expected, atol=1e-6)
    g = gray_cells(gray, 2)
    expected = (gray[:12, :10] / 255.0 - 0.5).reshape(6, 2, 5, 2).mean(axis=(1, 3))
    assert g.shape == (6, 5, 1) and g.dtype == np.float32
    np.testing.assert_allclose(g[:, :, 0], expected, atol=1e-6)
    for value in (0, 77, 255):
        np.testing.assert_allclose(
            intensity_channels(np.full((4, 4), value, np.uint8), 4)[0, 0], IC_TABLE[value], atol=1e-7
        )
        assert gray_cells(np.full((4, 4), value, np.uint8), 4)[0, 0, 0] == pytest.approx(value / 255 - 0.5)


def test_tables_have_the_documented_shapes():
    assert CN_TABLE.shape == (32768, 10) and IC_TABLE.shape == (256, 5)  # P18


def test_is_grey_frame_synthetic(rng):
    grey = rng.integers(0, 256, (120, 160), dtype=np.uint8)
    assert is_grey_frame(grey)
    assert is_grey_frame(np.dstack([grey] * 3))
    assert not is_grey_frame(rng.integers(0, 256, (120, 160, 3), dtype=np.uint8))
    tinted = np.dstack([grey] * 3)
    tinted[40:60, 50:80, 2] = np.minimum(tinted[40:60, 50:80, 2].astype(int) + 30, 255)
    tinted[40:60, 50:80, 2] ^= 1  # make sure every pixel of the region differs
    assert not is_grey_frame(tinted)


def test_is_grey_frame_agrees_with_the_manifest():
    manifest = json.loads((need_data() / "manifest.json").read_text())
    seen = set()
    for seq in manifest["sequences"]:
        frame = first_frame(seq["name"])
        assert frame.ndim == 3  # decoded as colour, as the service decodes JPEGs
        assert is_grey_frame(frame) == (seq["colour"] == "grayscale"), seq["name"]
        seen.add(seq["colour"])
    assert seen == {"colour", "grayscale"}  # both kinds really were checked


# --------------------------------------------------------------------------- patch sampling


def clamped_window(frame, center_yx, window_hw):
    """get_pixels by hand: rows floor(cy) - floor(h/2) + 1 + i clipped to the frame."""
    rows = [
        min(max(math.floor(center_yx[0]) - window_hw[0] // 2 + 1 + i, 0), frame.shape[0] - 1)
        for i in range(window_hw[0])
    ]
    cols = [
        min(max(math.floor(center_yx[1]) - window_hw[1] // 2 + 1 + j, 0), frame.shape[1] - 1)
        for j in range(window_hw[1])
    ]
    return frame[np.ix_(rows, cols)] if frame.ndim == 2 else frame[np.ix_(rows, cols, [0, 1, 2])]


def test_window_inside_equals_plain_slice(rng):
    frame = rng.integers(0, 256, (90, 120, 3), dtype=np.uint8)
    out = sample_patch(frame, (40.7, 60.2), (21, 30), (21, 30))
    # rows floor(40.7) - 10 + 1 = 31 ..., cols floor(60.2) - 15 + 1 = 46 ...
    np.testing.assert_array_equal(out, frame[31:52, 46:76])
    out[:] = 0
    assert frame[31:52, 46:76].any()  # a copy, never a view into the frame


@pytest.mark.parametrize(
    "center", [(2.0, 3.0), (88.5, 117.9), (-30.0, 50.0), (200.0, -80.0), (45.0, 300.0), (-500.0, -500.0)]
)
@pytest.mark.parametrize("channels", [1, 3])
def test_clamping_replicates_the_border(rng, center, channels):
    shape = (90, 120) if channels == 1 else (90, 120, 3)
    frame = rng.integers(0, 256, shape, dtype=np.uint8)
    out = sample_patch(frame, center, (40, 33), (40, 33))
    np.testing.assert_array_equal(out, clamped_window(frame, center, (40, 33)))


def test_resize_uses_area_when_shrinking_and_linear_when_enlarging(rng):
    smooth = cv2.GaussianBlur(rng.integers(0, 256, (240, 360, 3), dtype=np.uint8), (9, 9), 3)
    frame = cv2.add(smooth, rng.integers(0, 40, smooth.shape, dtype=np.uint8))  # edges + texture
    center, window = (100.3, 180.6), (120, 120)
    reference = clamped_window(frame, center, window)
    small = sample_patch(frame, center, window, (50, 50))
    np.testing.assert_array_equal(small, cv2.resize(reference, (50, 50), interpolation=cv2.INTER_AREA))
    assert not np.array_equal(small, cv2.resize(reference, (50, 50), interpolation=cv2.INTER_LINEAR))
    large = sample_patch(frame, center, window, (200, 200))
    np.testing.assert_array_equal(large, cv2.resize(reference, (200, 200), interpolation=cv2.INTER_LINEAR))
    assert not np.array_equal(large, cv2.resize(reference, (200, 200), interpolation=cv2.INTER_AREA))
    grey = sample_patch(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY), center, window, (50, 50))
    assert grey.shape == (50, 50) and grey.dtype == np.uint8


def test_resize_area_is_bit_identical_to_opencv(rng):
    cases = [
        ((240, 240), (200, 200)),
        ((239, 241), (50, 50)),
        ((100, 100), (50, 50)),  # integer
        ((90, 200), (90, 120)),
        ((7, 300), (3, 299)),
        ((1, 40), (1, 17)),
        ((64, 64), (64, 64)),
        ((50, 40), (80, 20)),
    ]  # one side enlarging: OpenCV's own path
    cases += [
        ((int(h), int(w)), (int(rng.integers(1, h + 1)), int(rng.integers(1, w + 1))))
        for h, w in rng.integers(2, 260, (40, 2))
    ]
    for i, ((h, w), (oh, ow)) in enumerate(cases):
        shape = (h + 3, w + 5, 3) if i % 2 else (h + 3, w + 5)
        image = rng.integers(0, 256, shape, dtype=np.uint8)[1 : h + 1, 2 : w + 2]  # a view, as sampled
        expected = cv2.resize(image, (ow, oh), interpolation=cv2.INTER_AREA)
        np.testing.assert_array_equal(
            resize_area(image, (oh, ow)), expected, err_msg=f"{(h, w)} -> {(oh, ow)}"
        )


def test_windows_past_the_border_are_bit_identical_to_opencv(rng):
    """Large targets' windows reach far past the frame: the border is read in place, never built,
    and the bytes still equal INTER_AREA of the explicitly replicated window."""
    cases = [((200, 200), (90.0, 60.0), (3, 3))]  # fully inside, integer-free shrink
    for _ in range(60):
        side_h, side_w = (int(v) for v in rng.integers(2, 400, 2))
        out_h, out_w = int(rng.integers(1, side_h + 1)), int(rng.integers(1, side_w + 1))
        center = (float(rng.uniform(-60, 150)), float(rng.uniform(-60, 180)))
        cases.append(((side_h, side_w), center, (out_h, out_w)))
    for i, (window, center, out_hw) in enumerate(cases):
        shape = (90, 120, 3) if i % 2 else (90, 120)
        frame = rng.integers(0, 256, shape, dtype=np.uint8)
        if i % 3 == 0:
            frame = np.ascontiguousarray(np.pad(frame, [(4, 4), (3, 3)] + [(0, 0)] * (frame.ndim - 2)))[
                4:-4, 3:-3
            ]
        expected = cv2.resize(
            clamped_window(frame, center, window), out_hw[::-1], interpolation=cv2.INTER_AREA
        )
        np.testing.assert_array_equal(
            sample_patch(frame, center, window, out_hw), expected, err_msg=f"{window} at {center} -> {out_hw}"
        )


@pytest.mark.parametrize("grey", [False, True])
def test_large_target_window_on_a_real_frame(grey):
    # bag's first box is 146x132: its search window (5x) is about 695 pixels on a 480x360 frame
    frame = first_frame("bag")
    if grey:
        frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    center = (128.36 - 1 + 132 // 2, 292.23 - 1 + 146 // 2)
    for side in (688, 695, 702, 303):
        expected = cv2.resize(
            clamped_window(frame, center, (side, side)), (200, 200), interpolation=cv2.INTER_AREA
        )
        np.testing.assert_array_equal(sample_patch(frame, center, (side, side), (200, 200)), expected)


def test_resize_area_window_needs_an_overlap(rng):
    frame = rng.integers(0, 256, (20, 30, 3), dtype=np.uint8)
    with pytest.raises(ValueError):
        resize_area_window(frame, (20, 0), (9, 9), (4, 4))
    with pytest.raises(ValueError):
        resize_area_window(frame, (0, -9), (9, 9), (4, 4))
    # a window wholly outside the frame is still sampled (every pixel clamps to one border pixel)
    out = sample_patch(frame, (-50.0, 10.0), (9, 9), (4, 4))
    np.testing.assert_array_equal(
        out, cv2.resize(clamped_window(frame, (-50.0, 10.0), (9, 9)), (4, 4), interpolation=cv2.INTER_AREA)
    )


@pytest.mark.parametrize("channels", [1, 3])
def test_sample_patches_equals_one_call_per_window(rng, channels):
    shape = (90, 120) if channels == 1 else (90, 120, 3)
    frame = rng.integers(0, 256, shape, dtype=np.uint8)
    scales_around = [(round(150 * 1.01**k), round(150 * 1.01**k)) for k in (-2, -1, 0, 1, 2)]
    mixed = [(150, 150), (100, 100), (40, 40), (33, 61), (300, 17), (1, 1), (50, 50), (149, 152)]
    for center in [(45.0, 60.0), (-20.5, 130.2), (88.0, 3.0), (-300.0, 40.0)]:
        for windows in (scales_around, mixed):
            patches = sample_patches(frame, center, windows, (50, 50))
            assert len(patches) == len(windows)
            for window, patch in zip(windows, patches):
                np.testing.assert_array_equal(patch, sample_patch(frame, center, window, (50, 50)))
                reference = clamped_window(frame, center, window)
                method = cv2.INTER_AREA if 50 * 50 < window[0] * window[1] else cv2.INTER_LINEAR
                if window != (50, 50):
                    np.testing.assert_array_equal(
                        patch, cv2.resize(reference, (50, 50), interpolation=method)
                    )
    assert sample_patches(frame, (45.0, 60.0), [], (50, 50)) == []


def test_tiny_window_is_at_least_one_pixel(rng):
    frame = rng.integers(0, 256, (20, 20), dtype=np.uint8)
    out = sample_patch(frame, (5.0, 7.0), (0, 0), (3, 3))
    # a 1-pixel window starts at floor(c) - 0 + 1: get_pixels' odd windows sit one pixel past c
    np.testing.assert_array_equal(out, np.full((3, 3), frame[6, 8]))


def test_grey_of_the_read_region_samples_like_the_grey_frame(rng):
    """The saliency mask converts only the region its window reads: sampled with the centre moved
    by the region's corner, that gives the patch of the whole converted frame, byte for byte,
    for windows inside, across and wholly outside the frame."""
    cases = 0
    for _ in range(400):
        H, W = (int(v) for v in rng.integers(5, 90, 2))
        frame = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        center = (float(rng.uniform(-40, H + 40)), float(rng.uniform(-40, W + 40)))
        window = tuple(int(v) for v in rng.integers(1, 160, 2))
        out = tuple(int(v) for v in rng.integers(4, 40, 2))
        r0, r1, c0, c1 = read_region((H, W), center, window)
        assert 0 <= r0 < r1 <= H and 0 <= c0 < c1 <= W
        region = to_gray(frame[r0:r1, c0:c1])
        np.testing.assert_array_equal(
            sample_patch(region, (center[0] - r0, center[1] - c0), window, out),
            sample_patch(to_gray(frame), center, window, out),
        )
        cases += (r1 - r0, c1 - c0) != (H, W)
    assert cases > 300  # most cases really read a smaller region


def test_gray_cells_are_the_exact_cell_sums(rng):
    """Integer cell totals (exact in any summation order), then one rounding to float32."""
    gray = rng.integers(0, 256, (41, 37), dtype=np.uint8)
    for cell in (1, 2, 4, 5):
        hb, wb = 41 // cell, 37 // cell
        totals = gray[: hb * cell, : wb * cell].astype(np.int64).reshape(hb, cell, wb, cell).sum(axis=(1, 3))
        expected = (totals * (1.0 / (cell * cell * 255.0)) - 0.5).astype(np.float32)
        np.testing.assert_array_equal(gray_cells(gray, cell)[:, :, 0], expected)


# --------------------------------------------------------------------------- extract_hc


def test_extract_hc_concatenates_in_the_given_order(rng):
    patch = rng.integers(0, 256, (40, 48, 3), dtype=np.uint8)
    gray = cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY)
    out = extract_hc(patch, 4, ("hog", "cn", "gray"))
    assert out.shape == (10, 12, 42) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, :, :31], fhog(patch, 4))
    np.testing.assert_array_equal(out[:, :, 31:41], colornames(patch, 4))
    np.testing.assert_array_equal(out[:, :, 41:], gray_cells(gray, 4))
    swapped = extract_hc(patch, 4, ("cn", "hog"))
    np.testing.assert_array_equal(swapped[:, :, :10], colornames(patch, 4))
    grey_out = extract_hc(gray, 4, ("hog", "ic"))
    assert grey_out.shape == (10, 12, 36)
    np.testing.assert_array_equal(grey_out[:, :, 31:], intensity_channels(gray, 4))


def test_extract_hc_errors_and_counts(rng):
    gray = rng.integers(0, 256, (16, 16), dtype=np.uint8)
    with pytest.raises(ValueError):
        extract_hc(gray, 4, ("hog", "cn"))  # CN needs colour
    with pytest.raises(ValueError):
        extract_hc(gray, 4, ("hog", "sift"))
    assert hc_channel_count(("hog", "cn", "gray", "ic")) == 47
    assert hc_channel_count(()) == 0
    assert HC_CHANNELS == {"hog": 31, "cn": 10, "gray": 1, "ic": 5}
    with pytest.raises(ValueError):
        hc_channel_count(("deep",))


@pytest.mark.parametrize(
    "kinds,grey",
    [
        (("hog", "cn"), False),
        (("cn", "hog", "gray"), False),
        (("hog", "ic"), True),
        (("ic", "gray", "hog"), True),
        (("cn",), False),
        (("hog",), True),
    ],
)
@pytest.mark.parametrize("cell", [1, 3, 4])
def test_extract_hc_windowed_is_the_windowed_channel_first_extract_hc(rng, kinds, grey, cell):
    """What the tracker computes per scale, np.multiply(cells.transpose(2, 0, 1), window), byte
    for byte, on a real patch and on noise."""
    frame = (
        first_frame("Couple") if DATA_DIR.is_dir() else rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
    )
    for patch in (
        sample_patch(frame, (100.0, 150.0), (61, 86), (57, 82)),
        rng.integers(0, 256, (40, 52, 3), dtype=np.uint8),
    ):
        if grey:
            patch = cv2.cvtColor(patch, cv2.COLOR_BGR2GRAY)
        hb, wb = patch.shape[0] // cell, patch.shape[1] // cell
        window = np.outer(np.hanning(hb), np.hanning(wb)).astype(np.float32)
        expected = np.empty((hc_channel_count(kinds), hb, wb), np.float32)
        np.multiply(extract_hc(patch, cell, kinds).transpose(2, 0, 1), window, out=expected)
        out = np.full_like(expected, np.nan)
        assert extract_hc_windowed(patch, cell, kinds, window, out) is out
        np.testing.assert_array_equal(out, expected)
        assert not np.array_equal(out, extract_hc(patch, cell, kinds).transpose(2, 0, 1))  # windowed


def test_extract_hc_windowed_rejects_mismatched_arrays(rng):
    patch = rng.integers(0, 256, (40, 40, 3), dtype=np.uint8)
    window = np.ones((10, 10), np.float32)
    good = np.empty((41, 10, 10), np.float32)
    extract_hc_windowed(patch, 4, ("hog", "cn"), window, good)
    strided = np.empty((10, 10, 41), np.float32).transpose(2, 0, 1)
    for out, win in [
        (np.empty((41, 10, 9), np.float32), window),
        (np.empty((40, 10, 10), np.float32), window),
        (np.empty((41, 10, 10), np.float64), window),
        (strided, window),
        (good, np.ones((10, 10), np.float64)),
        (good, np.ones((9, 10), np.float32)),
    ]:
        with pytest.raises(ValueError):
            extract_hc_windowed(patch, 4, ("hog", "cn"), win, out)
    with pytest.raises(ValueError):
        extract_hc_windowed(patch[:, :, 0].copy(), 4, ("cn",), window, np.empty((10, 10, 10), np.float32))
    # a grid too small for one cell: fhog's zeros, still written
    empty = np.full((31, 0, 10), np.nan, np.float32)
    fhog_windowed(patch[:3], 4, np.ones((0, 10), np.float32), empty)
    assert empty.shape == (31, 0, 10)


def test_warmup_compiles_what_the_first_frames_need():
    """In a fresh process, warmup() compiles every numba kernel the hand-crafted presets use: the
    first init + update of each, on a colour and on a grey frame, compiles nothing more."""
    presets = ["baseline", "sr", "bs", "full"]
    got = first_frames_after("import core.features; core.features.warmup()", presets)
    assert not any(got["before"].values()), "a fresh process should start with nothing compiled"
    assert sum(got["warm"].values()) > 0
    assert got["after_first_frames"] == got["warm"]
