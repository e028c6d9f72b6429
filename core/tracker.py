"""The ASTABSCF tracker: BACF baseline (ALGORITHM.md §1) plus the switchable additions of §2-§3.

Persistent state is exactly what ``state_bytes()`` writes (a handful of scalars and the arrays
named in ``_ARRAYS``); everything else (window, label, grid) is derived from those scalars by the
same code path in ``init`` and ``from_state``, so a restored tracker continues bit-for-bit.

Confidence (documented mapping): the peak-to-sidelobe ratio of the final response,
``psr = (peak - mean(sidelobe)) / std(sidelobe)`` where the sidelobe excludes an 11 x 11-cell
window around the peak, is mapped linearly to [0, 1]:
``confidence = clip((psr - psr_floor) / (psr_full - psr_floor), 0, 1)``.

State machine (hysteresis): from tracking, a frame with confidence < min_confidence makes the
state 'uncertain'; from uncertain/lost, only confidence >= recover_confidence returns to
'tracking'; more than max_uncertain_frames consecutive non-tracking frames make it 'lost'.

Feature blocks: the hand-crafted (HC) features on the BACF grid, and, when the config names a
``deep_backbone``, a deep block (ALGORITHM.md §4.3 design A, core/filters/deep_block.py) with its
own grid, label, filters and state arrays (prefix ``deep_``). Its one CNN forward per frame runs at
the centre scale; its response spectrum is resized onto the HC grid and fused into the HC response
of every scale before Newton (§3.7), and its training sample is that detection sample
Fourier-shifted to the new position.

Learning policy: the model (feature model and filters) is updated only on frames whose confidence
is >= min_confidence, so the tracker does not learn the occluder or the background while the
target is lost; it keeps searching around the last confident position.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from core import state as state_codec
from core.config import TrackerConfig
from core.errors import (
    FrameSizeMismatchError,
    InvalidBoxError,
    InvalidFrameError,
    NotInitializedError,
    StateFormatError,
)
from core.features import extract_hc_windowed, hc_channel_count
from core.features.color import is_grey_frame
from core.features.patch import sample_patches
from core.filters.astabscf import train_block
from core.filters.bacf import AdmmSchedule, Grid, crop_forward, irfft2, rfft2, train_filter
from core.filters.deep_block import DeepBlock
from core.filters.newton import refine_peaks
from core.filters.saliency import saliency_mask

PSR_EXCLUDE = 5  # sidelobe excludes +-5 cells around the peak (an 11 x 11 window)
STATES = ("initialized", "reinitialized", "tracking", "uncertain", "lost")


@dataclass(frozen=True)
class TrackResult:
    box: tuple[float, float, float, float]
    confidence: float
    psr: float
    state: str
    scale: float
    model_updated: bool
    age: int
    frames_since_confident: int

    def to_dict(self) -> dict:
        out = asdict(self)
        x, y, w, h = self.box
        out["box"] = {"x": float(x), "y": float(y), "w": float(w), "h": float(h)}
        return out


# ----------------------------------------------------------------------------- input checks


def _check_frame(frame) -> np.ndarray:
    if not isinstance(frame, np.ndarray):
        raise InvalidFrameError(f"frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise InvalidFrameError(f"frame must be uint8, got {frame.dtype}")
    if frame.ndim == 3 and frame.shape[2] == 1:
        frame = frame[:, :, 0]
    if not (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3)):
        raise InvalidFrameError(f"frame must be HxW or HxWx3, got shape {frame.shape}")
    if frame.shape[0] < 1 or frame.shape[1] < 1:
        raise InvalidFrameError(f"frame is empty: shape {frame.shape}")
    return frame


def _check_box(box, frame_hw) -> tuple[float, float, float, float]:
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError):
        raise InvalidBoxError(f"box must be four numbers (x, y, w, h), got {box!r}") from None
    if len(values) != 4:
        raise InvalidBoxError(f"box must be four numbers (x, y, w, h), got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise InvalidBoxError(f"box has NaN or infinite values: {values}")
    x, y, w, h = values
    if w <= 0 or h <= 0:
        raise InvalidBoxError(f"box must have positive width and height, got w={w}, h={h}")
    if w < 1 or h < 1:
        raise InvalidBoxError(f"box must be at least 1x1 pixel, got w={w}, h={h}")
    H, W = frame_hw
    if x >= W or y >= H or x + w <= 0 or y + h <= 0:
        raise InvalidBoxError(f"box {values} lies outside the {W}x{H} frame")
    return x, y, w, h


# ----------------------------------------------------------------------------- the tracker

_SCALARS = (
    "frame_h",
    "frame_w",
    "grey",
    "cell",
    "window_px",
    "M",
    "N",
    "crop_h",
    "crop_w",
    "base_h",
    "base_w",
    "scale_min",
    "scale_max",
    "pos_y",
    "pos_x",
    "scale",
    "init_scale",
    "age",
    "frames_since_confident",
    "non_tracking_run",
    "state",
)


class Tracker:
    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        # open the backbone now, so a missing model fails at construction (ModelFileError)
        self._extractor = _open_backbone(self.config)
        self.deep: DeepBlock | None = None
        self._initialized = False
        self._s: dict = {}
        self._a: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ public interface

    def init(self, frame, box) -> TrackResult:
        return self._start(frame, box, "initialized")

    def reinit(self, frame, box) -> TrackResult:
        return self._start(frame, box, "reinitialized")

    def update(self, frame) -> TrackResult:
        if not self._initialized:
            raise NotInitializedError("update() called before init()")
        frame = _check_frame(frame)
        s = self._s
        if frame.shape[:2] != (s["frame_h"], s["frame_w"]):
            raise FrameSizeMismatchError(
                f"frame size changed from {s['frame_w']}x{s['frame_h']} to {frame.shape[1]}x{frame.shape[0]}"
            )
        return self._track(self._working_image(frame))

    def state_bytes(self) -> bytes:
        if not self._initialized:
            raise NotInitializedError("state_bytes() called before init()")
        header = {"config": self.config.model_dump(mode="json"), "scalars": dict(self._s)}
        return state_codec.encode(header, self._a)

    @classmethod
    def from_state(cls, blob: bytes) -> Tracker:
        header, arrays = state_codec.decode(blob)
        try:
            config = TrackerConfig(**header["config"])
            scalars = {name: header["scalars"][name] for name in _SCALARS}
        except Exception as exc:  # missing keys or a config that no longer validates
            raise StateFormatError(f"state header is incomplete or invalid: {exc}") from None
        _check_scalars(scalars)
        tracker = cls(config)
        tracker._s = scalars
        tracker._derive()
        expected = tracker._array_shapes()
        if set(arrays) != set(expected):
            raise StateFormatError(f"state arrays {sorted(arrays)} do not match {sorted(expected)}")
        for name, (dtype, shape) in expected.items():
            arr = arrays[name]
            if arr.dtype != dtype or arr.shape != shape:
                raise StateFormatError(
                    f"state array {name!r} is {arr.dtype}{arr.shape}, expected {dtype}{shape}"
                )
        tracker._a = {name: arr.copy() for name, arr in arrays.items()}
        tracker._initialized = True
        return tracker

    # ------------------------------------------------------------------ geometry

    def _start(self, frame, box, state: str) -> TrackResult:
        frame = _check_frame(frame)
        x, y, w, h = _check_box(box, frame.shape[:2])
        cfg = self.config
        grey = frame.ndim == 2 or bool(is_grey_frame(frame))
        # §1.2: smaller cells for small targets, then cap the grid at filter_max_area cells
        cell = cfg.cell_size
        sa = cfg.search_area_scale
        area_cells = (h / cell * sa) * (w / cell * sa)
        if area_cells < cfg.cell_selection_thresh * cfg.filter_max_area:
            cell = min(
                cfg.cell_size,
                max(
                    1,
                    math.ceil(math.sqrt(h * w * sa * sa / (cfg.cell_selection_thresh * cfg.filter_max_area))),
                ),
            )
            area_cells = (h / cell * sa) * (w / cell * sa)
        s0 = math.sqrt(area_cells / cfg.filter_max_area) if area_cells > cfg.filter_max_area else 1.0
        base_h, base_w = h / s0, w / s0
        M = max(int(round(math.sqrt(base_h * sa * base_w * sa) / cell)), 2)
        if cfg.fast_fft_grid:
            M = _nearest_fast_size(M)
        window_px = M * cell
        N = M
        crop_h = min(max(int(base_h // cell), 1), M)
        crop_w = min(max(int(base_w // cell), 1), N)
        step = cfg.scale_step
        if step > 1.0:
            scale_min = step ** math.ceil(math.log(5.0 / window_px) / math.log(step))
            scale_max = step ** math.floor(
                math.log(min(frame.shape[0] / base_h, frame.shape[1] / base_w)) / math.log(step)
            )
        else:
            scale_min = scale_max = 1.0
        self._s = {
            "frame_h": int(frame.shape[0]),
            "frame_w": int(frame.shape[1]),
            "grey": grey,
            "cell": int(cell),
            "window_px": int(window_px),
            "M": int(M),
            "N": int(N),
            "crop_h": crop_h,
            "crop_w": crop_w,
            "base_h": float(base_h),
            "base_w": float(base_w),
            "scale_min": float(scale_min),
            "scale_max": float(max(scale_max, scale_min)),
            "pos_y": float(y + h / 2),
            "pos_x": float(x + w / 2),
            "scale": float(s0),
            "init_scale": float(s0),
            "age": 0,
            "frames_since_confident": 0,
            "non_tracking_run": 0,
            "state": state,
        }
        self._a = {}
        self._derive()
        image = self._working_image(frame)
        sample = self._features(image, [self._s["scale"]])[0]
        deep_sample = self._deep_features(image, first=True) if self.deep is not None else None
        self._learn(image, sample, first=True, deep_sample=deep_sample)
        self._initialized = True
        return TrackResult(
            box=(x, y, w, h),
            confidence=1.0,
            psr=0.0,
            state=state,
            scale=1.0,
            model_updated=True,
            age=0,
            frames_since_confident=0,
        )

    def _derive(self) -> None:
        """Everything computable from the scalars and the config (never serialised)."""
        s, cfg = self._s, self.config
        self.grid = Grid(s["M"], s["N"], s["crop_h"], s["crop_w"])
        kinds = list(cfg.features)
        if s["grey"]:
            kinds = ["ic" if k == "cn" else k for k in kinds]
        else:
            kinds = [k for k in kinds if k != "ic"]
        self.kinds = tuple(dict.fromkeys(kinds))
        self.K = hc_channel_count(self.kinds)
        M, N = self.grid.M, self.grid.N
        self.window = np.outer(np.hanning(M), np.hanning(N)).astype(np.float32)
        target_cells = (math.floor(s["base_h"] / s["cell"]), math.floor(s["base_w"] / s["cell"]))
        self.target_cells = target_cells
        sigma = math.sqrt(max(target_cells[0], 1) * max(target_cells[1], 1)) * cfg.output_sigma_factor
        rows = np.roll(np.arange(M) - (M - 1) // 2, -((M - 1) // 2))  # FFT order, peak at index 0
        cols = np.roll(np.arange(N) - (N - 1) // 2, -((N - 1) // 2))
        label = np.exp(-(rows[:, None] ** 2 + cols[None, :] ** 2) / (2 * sigma**2)).astype(np.float32)
        self.label = rfft2(label).astype(np.complex64)
        half = cfg.num_scales // 2
        self.scale_factors = cfg.scale_step ** np.arange(-half, half + 1, dtype=np.float64)
        if self._extractor is not None:
            self.deep = DeepBlock(cfg, self._extractor, s["window_px"], (s["base_h"], s["base_w"]), self.grid)

    def _array_shapes(self) -> dict[str, tuple[np.dtype, tuple]]:
        cfg, g = self.config, self.grid
        spectrum = (self.K, g.M, g.N // 2 + 1)
        crop = (self.K, g.crop_h, g.crop_w)
        shapes: dict[str, tuple[np.dtype, tuple[int, ...]]] = {"model": (np.dtype(np.complex64), spectrum)}
        if cfg.detect_with == "g":
            shapes["g_det"] = (np.dtype(np.complex64), spectrum)
        else:
            shapes["h_det"] = (np.dtype(np.float32), crop)
        if cfg.scale_filter:
            shapes["g_scale"] = (np.dtype(np.complex64), spectrum)
        if cfg.attention:
            shapes["h_prev"] = (np.dtype(np.float32), crop)
        if cfg.adaptive_weight:
            shapes["w_ref"] = (np.dtype(np.float32), (g.crop_h, g.crop_w))
        if self.deep is not None:
            shapes.update(self.deep.array_shapes())
        return shapes

    # ------------------------------------------------------------------ features

    def _working_image(self, frame: np.ndarray) -> np.ndarray:
        if self._s["grey"] and frame.ndim == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if not self._s["grey"] and frame.ndim == 2:
            return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        return frame

    def _features(self, image: np.ndarray, scales) -> np.ndarray:
        """Windowed feature spectra (S, K, M, N//2+1) complex64 of patches at the given scales."""
        s = self._s
        out_hw = (s["window_px"], s["window_px"])
        center = (s["pos_y"], s["pos_x"])
        windowed = np.empty((len(scales), self.K, self.grid.M, self.grid.N), dtype=np.float32)
        sides = [int(round(s["window_px"] * scale)) for scale in scales]
        # one shared read of the frame region for all scales; features land channel-first, windowed
        patches = sample_patches(image, center, [(side, side) for side in sides], out_hw)
        for i, patch in enumerate(patches):
            extract_hc_windowed(patch, s["cell"], self.kinds, self.window, windowed[i])
        return rfft2(windowed)  # (S, K, M, N//2+1)

    def _deep_features(self, image: np.ndarray, first: bool = False) -> np.ndarray:
        """The deep block's spectrum at the current position and scale (one CNN forward)."""
        s = self._s
        side = int(round(s["window_px"] * s["scale"]))
        assert self.deep is not None
        return self.deep.features(image, (s["pos_y"], s["pos_x"]), side, self._a, first)

    # ------------------------------------------------------------------ detection

    def _detection_filter(self, name_g: str, name_h: str) -> np.ndarray:
        if name_g in self._a:
            return self._a[name_g]
        return crop_forward(self._a[name_h], self.grid)

    def _respond(self, filt: np.ndarray, x: np.ndarray, deep_r_hat: np.ndarray | None = None):
        r_hat = np.einsum("kmn,skmn->smn", filt.conj(), x)
        if deep_r_hat is not None:
            # §3.7: r = beta r_HC + (1 - beta) r_DEEP, the deep spectrum already on the HC grid
            weight = np.float32(self.config.deep_weight)
            r_hat = ((1 - weight) * r_hat + weight * deep_r_hat).astype(np.complex64)
        return r_hat, irfft2(r_hat, self.grid)

    def _track(self, image: np.ndarray) -> TrackResult:
        s, cfg = self._s, self.config
        scales = s["scale"] * self.scale_factors
        x = self._features(image, scales)
        detector = self._detection_filter("g_det", "h_det")
        deep_x = deep_r_hat = None
        if self.deep is not None:
            # one forward at the centre scale; its response joins every HC scale (they differ by
            # 1 %, and the scale choice stays with the HC responses)
            deep_x = self._deep_features(image)
            deep_r_hat = self.deep.response_on_hc_grid(self._a, deep_x)
            detect_pos, detect_scale = (s["pos_y"], s["pos_x"]), s["scale"]
        if cfg.scale_filter:
            r_hat, r = self._respond(self._a["g_scale"], x)
            _, _, values = refine_peaks(r_hat, r, cfg.newton_iterations)
            best = int(np.argmax(values))
            centre = len(scales) // 2
            r_hat, r = self._respond(detector, x[centre : centre + 1], deep_r_hat)
            dys, dxs, _ = refine_peaks(r_hat, r, cfg.newton_iterations)
            dy, dx, response = float(dys[0]), float(dxs[0]), r[0]
            translation_scale, measured = scales[centre], centre
        else:
            r_hat, r = self._respond(detector, x, deep_r_hat)
            dys, dxs, values = refine_peaks(r_hat, r, cfg.newton_iterations)
            best = int(np.argmax(values))
            dy, dx, response = float(dys[best]), float(dxs[best]), r[best]
            translation_scale, measured = scales[best], best
        psr = _psr(response)
        confidence = float(np.clip((psr - cfg.psr_floor) / (cfg.psr_full - cfg.psr_floor), 0.0, 1.0))

        # BACF rounds the displacement to whole pixels
        step_px = s["cell"] * translation_scale
        move_y, move_x = round(dy * step_px), round(dx * step_px)
        s["pos_y"] = float(min(max(s["pos_y"] + move_y, 0.0), s["frame_h"] - 1.0))
        s["pos_x"] = float(min(max(s["pos_x"] + move_x, 0.0), s["frame_w"] - 1.0))
        s["scale"] = float(min(max(s["scale"] * self.scale_factors[best], s["scale_min"]), s["scale_max"]))
        s["age"] += 1

        state = self._next_state(confidence)
        confident = confidence >= cfg.min_confidence
        s["frames_since_confident"] = 0 if confident else s["frames_since_confident"] + 1
        # ASRCF's update_interval: learn on every k-th frame only (k = 1: every frame, as BACF)
        updated = confident and cfg.learning_rate > 0 and s["age"] % cfg.update_interval == 0
        if updated:
            if cfg.fourier_shift_training:
                sample = _shift_spectrum(x[measured], move_y / step_px, move_x / step_px, self.grid)
            else:
                sample = self._features(image, [s["scale"]])[0]
            deep_sample = None
            if self.deep is not None:
                if cfg.fourier_shift_training:
                    assert deep_x is not None
                    deep_sample = self.deep.training_sample(
                        deep_x, s["pos_y"] - detect_pos[0], s["pos_x"] - detect_pos[1], detect_scale
                    )
                else:
                    deep_sample = self._deep_features(image)
            self._learn(image, sample, first=False, deep_sample=deep_sample)
        return TrackResult(
            box=self._box(),
            confidence=confidence,
            psr=float(psr),
            state=state,
            scale=float(s["scale"] / s["init_scale"]),
            model_updated=updated,
            age=s["age"],
            frames_since_confident=s["frames_since_confident"],
        )

    def _box(self) -> tuple[float, float, float, float]:
        s = self._s
        h, w = s["base_h"] * s["scale"], s["base_w"] * s["scale"]
        return (s["pos_x"] - w / 2, s["pos_y"] - h / 2, w, h)

    def _next_state(self, confidence: float) -> str:
        s, cfg = self._s, self.config
        previous = s["state"]
        if previous in ("uncertain", "lost"):
            good = confidence >= cfg.recover_confidence
        else:
            good = confidence >= cfg.min_confidence
        if good:
            s["non_tracking_run"] = 0
            state = "tracking"
        else:
            s["non_tracking_run"] += 1
            state = "lost" if s["non_tracking_run"] > cfg.max_uncertain_frames else "uncertain"
        s["state"] = state
        return state

    # ------------------------------------------------------------------ learning

    def _learn(
        self, image: np.ndarray, sample: np.ndarray, first: bool, deep_sample: np.ndarray | None = None
    ) -> None:
        self._learn_hc(image, sample, first)
        if self.deep is not None:
            assert deep_sample is not None
            deep_mask = None
            if self.config.background_suppression:
                deep_mask = self._mask(image, self.deep.grid, self.deep.target_cells)
            self.deep.learn(self._a, deep_sample, first, self._s["age"] + 1, deep_mask)

    def _learn_hc(self, image: np.ndarray, sample: np.ndarray, first: bool) -> None:
        cfg, s, grid = self.config, self._s, self.grid
        if first:
            model = sample
        else:
            eta = np.float32(cfg.learning_rate)
            model = ((1 - eta) * self._a["model"] + eta * sample).astype(np.complex64)
        self._a["model"] = model
        mask = self._mask(image) if cfg.background_suppression else None
        g, h = train_block(
            model,
            self.label,
            grid,
            cfg,
            self._a,
            "",
            first=first,
            frame_no=s["age"] + 1,
            mask=mask,
            target_cells=self.target_cells,
            attention_rate=cfg.attention_rate,
        )
        self._store_detector(g, h)
        if cfg.scale_filter:
            if cfg.adaptive_weight or cfg.background_suppression or cfg.attention:
                plain = AdmmSchedule(cfg.admm_iterations, cfg.mu_init, cfg.mu_beta, cfg.mu_max)
                g, _ = train_filter(model, self.label, grid, plain, np.float32(cfg.admm_lambda))
            self._a["g_scale"] = g  # plain BACF on the same features picks the scale

    def _store_detector(self, g: np.ndarray, h: np.ndarray) -> None:
        if self.config.detect_with == "g":
            self._a["g_det"] = g
        else:
            self._a["h_det"] = h

    def _mask(self, image: np.ndarray, grid: Grid | None = None, cells=None) -> np.ndarray:
        """Saliency mask on a block's crop (default: the HC block, target size in HC cells)."""
        s = self._s
        gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        target_px = (s["base_h"] * s["scale"], s["base_w"] * s["scale"])
        if grid is None:
            grid = self.grid
            cells = (target_px[0] / (s["scale"] * s["cell"]), target_px[1] / (s["scale"] * s["cell"]))
        return saliency_mask(
            gray, (s["pos_y"], s["pos_x"]), target_px, cells, grid, self.config.saliency_threshold
        )


_INT_SCALARS = (
    "frame_h",
    "frame_w",
    "cell",
    "window_px",
    "M",
    "N",
    "crop_h",
    "crop_w",
    "age",
    "frames_since_confident",
    "non_tracking_run",
)
_FLOAT_SCALARS = ("base_h", "base_w", "scale_min", "scale_max", "pos_y", "pos_x", "scale", "init_scale")


def _check_scalars(s: dict) -> None:
    """Reject state scalars of the wrong type or range before they size any array."""
    for name in _INT_SCALARS:
        if not isinstance(s[name], int) or isinstance(s[name], bool) or s[name] < 0:
            raise StateFormatError(f"state scalar {name!r} must be a non-negative integer")
    for name in _FLOAT_SCALARS:
        value = s[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise StateFormatError(f"state scalar {name!r} must be a finite number")
    if not isinstance(s["grey"], bool) or s["state"] not in STATES:
        raise StateFormatError("state scalars 'grey'/'state' are invalid")
    if not (
        2 <= s["M"] <= 512
        and 2 <= s["N"] <= 512
        and 1 <= s["crop_h"] <= s["M"]
        and 1 <= s["crop_w"] <= s["N"]
        and s["cell"] >= 1
        and s["window_px"] == s["M"] * s["cell"]
        and min(s["frame_h"], s["frame_w"]) >= 1
    ):
        raise StateFormatError("state geometry is inconsistent")
    if min(s["base_h"], s["base_w"], s["scale"], s["init_scale"], s["scale_min"], s["scale_max"]) <= 0:
        raise StateFormatError("state sizes and scales must be positive")


def _open_backbone(config: TrackerConfig):
    """The process's extractor for the config's deep backbone (None without a deep block).

    A missing or corrupt model raises core.deep.ModelFileError (a TrackerError naming `make models`).
    """
    if config.deep_backbone is None:
        return None
    from core.deep import DeepConfigError, get_extractor

    extractor = get_extractor(config.deep_backbone, threads=config.deep_threads)
    layers = [o.name for o in extractor.spec.outputs]
    if config.deep_layer is not None and config.deep_layer not in layers:  # a user's own spec
        raise DeepConfigError(
            f"backbone {config.deep_backbone} has no output {config.deep_layer!r} (outputs: {layers})"
        )
    return extractor


def _nearest_fast_size(n: int) -> int:
    """The grid size closest to n whose prime factors are all <= 7 (ties: the larger one).

    pocketfft is several times slower on sizes with large prime factors (47x47: 2.4 ms for 42
    channels against 0.36 ms at 48x48), so the grid moves by at most a cell or two.
    """

    def smooth(m: int) -> bool:
        for p in (2, 3, 5, 7):
            while m % p == 0:
                m //= p
        return m == 1

    for distance in range(n):
        for candidate in (n + distance, n - distance):
            if candidate >= 2 and smooth(candidate):
                return candidate
    return n


def _psr(response: np.ndarray) -> float:
    """Peak-to-sidelobe ratio of one (M, N) response, sidelobe = outside +-PSR_EXCLUDE cells."""
    M, N = response.shape
    peak_index = int(np.argmax(response))
    py, px = divmod(peak_index, N)
    centred = np.roll(response, (M // 2 - py, N // 2 - px), axis=(0, 1))
    keep = np.ones((M, N), dtype=bool)
    keep[
        max(M // 2 - PSR_EXCLUDE, 0) : M // 2 + PSR_EXCLUDE + 1,
        max(N // 2 - PSR_EXCLUDE, 0) : N // 2 + PSR_EXCLUDE + 1,
    ] = False
    sidelobe = centred[keep]
    if sidelobe.size < 2:
        return 0.0
    std = float(sidelobe.std())
    if not math.isfinite(std) or std <= 1e-12:
        return 0.0
    return float((response.flat[peak_index] - sidelobe.mean()) / std)


def _shift_spectrum(x_hat: np.ndarray, dy_cells: float, dx_cells: float, grid: Grid) -> np.ndarray:
    """Fourier-shift a (K, M, N//2+1) sample so that content at (dy, dx) moves to the centre (ASRCF)."""
    ky = np.fft.fftfreq(grid.M) * grid.M
    kx = np.arange(grid.N // 2 + 1)
    phase = np.exp(2j * np.pi * (ky[:, None] * dy_cells / grid.M + kx[None, :] * dx_cells / grid.N))
    return (x_hat * phase.astype(np.complex64)).astype(np.complex64)
