"""The ASTABSCF tracker: BACF (ALGORITHM.md §1) plus the switchable additions of §2-§3.

`Tracker` orchestrates feature blocks (`core.blocks`): the hand-crafted block on the BACF grid,
and, when the config names a `deep_backbone`, a deep block with its own grid (design A of §4.3).
Per frame it samples the HC block at every scale and the deep block once at the centre scale,
fuses the deep response into the HC response of every scale before Newton (§3.7), moves the
target, runs the state machine and, on confident frames, trains every block on its detection
sample Fourier-shifted onto the new position.

Persistent state is exactly what `state_bytes()` writes: the scalars (`core.scalars`) and the
blocks' arrays. Everything else (grids, windows, labels) is derived from the scalars and the
config by the same code in `init` and `from_state`, so a restored tracker continues bit-for-bit.

Confidence (documented mapping): the peak-to-sidelobe ratio of the final response,
`psr = (peak - mean(sidelobe)) / std(sidelobe)` where the sidelobe excludes an 11 x 11-cell
window around the peak, is mapped linearly to [0, 1]:
`confidence = clip((psr - psr_floor) / (psr_full - psr_floor), 0, 1)`.

State machine (hysteresis): from tracking, a frame with confidence < min_confidence makes the
state 'uncertain'; from uncertain/lost, only confidence >= recover_confidence returns to
'tracking'; more than max_uncertain_frames consecutive non-tracking frames make it 'lost'.

Learning policy: the model (feature models and filters) is updated only on frames whose
confidence is >= min_confidence, so the tracker does not learn the occluder or the background
while the target is lost; it keeps searching around the last confident position.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from core import state as state_codec
from core.blocks.deep import DeepBlock
from core.blocks.handcrafted import HandCraftedBlock
from core.boxes import check_box
from core.config import TrackerConfig
from core.errors import FrameSizeMismatchError, InvalidFrameError, NotInitializedError, StateFormatError
from core.features.color import is_grey_frame
from core.filters.bacf import Grid, irfft2
from core.filters.newton import refine_peaks
from core.filters.saliency import saliency_mask
from core.result import Box, TrackResult, TrackState
from core.scalars import TrackerScalars, initial_scalars

PSR_EXCLUDE = 5  # sidelobe excludes +-5 cells around the peak (an 11 x 11 window)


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


class Tracker:
    """One target: `init(frame, box)`, then `update(frame)` per frame (`core.SingleObjectTracker`)."""

    def __init__(self, config: TrackerConfig | None = None):
        self.config = config if config is not None else TrackerConfig()
        # open the backbone now, so a missing model fails at construction (ModelFileError)
        self._extractor = _open_backbone(self.config)
        self.hc: HandCraftedBlock | None = None
        self.deep: DeepBlock | None = None
        self._scalars: TrackerScalars | None = None
        self._arrays: dict[str, np.ndarray] = {}

    # ------------------------------------------------------------------ public interface

    def init(self, frame, box) -> TrackResult:
        return self._start(frame, box, TrackState.INITIALIZED)

    def reinit(self, frame, box) -> TrackResult:
        return self._start(frame, box, TrackState.REINITIALIZED)

    def update(self, frame) -> TrackResult:
        s = self._require_scalars("update()")
        frame = _check_frame(frame)
        if frame.shape[:2] != (s.frame_h, s.frame_w):
            raise FrameSizeMismatchError(
                f"frame size changed from {s.frame_w}x{s.frame_h} to {frame.shape[1]}x{frame.shape[0]}"
            )
        return self._track(s, self._working_image(frame))

    def state_bytes(self) -> bytes:
        s = self._require_scalars("state_bytes()")
        header = {"config": self.config.model_dump(mode="json"), "scalars": s.to_header()}
        return state_codec.encode(header, self._arrays)

    @classmethod
    def from_state(cls, blob: bytes) -> Tracker:
        header, arrays = state_codec.decode(blob)
        try:
            config = TrackerConfig(**header["config"])
        except Exception as exc:  # a missing key, or a config that no longer validates
            raise StateFormatError(f"state header is incomplete or invalid: {exc}") from None
        scalars = TrackerScalars.from_header(header.get("scalars"))
        tracker = cls(config)
        tracker._scalars = scalars
        tracker._derive_blocks(scalars)
        expected = tracker._array_shapes()
        if set(arrays) != set(expected):
            raise StateFormatError(f"state arrays {sorted(arrays)} do not match {sorted(expected)}")
        for name, (dtype, shape) in expected.items():
            arr = arrays[name]
            if arr.dtype != dtype or arr.shape != shape:
                raise StateFormatError(
                    f"state array {name!r} is {arr.dtype}{arr.shape}, expected {dtype}{shape}"
                )
        tracker._arrays = {name: arr.copy() for name, arr in arrays.items()}
        return tracker

    # ------------------------------------------------------------------ set-up

    def _require_scalars(self, what: str) -> TrackerScalars:
        if self._scalars is None:
            raise NotInitializedError(f"{what} called before init()")
        return self._scalars

    def _start(self, frame, box, state: TrackState) -> TrackResult:
        frame = _check_frame(frame)
        x, y, w, h = check_box(box, frame.shape[:2])
        grey = frame.ndim == 2 or bool(is_grey_frame(frame))
        s = initial_scalars(frame.shape[:2], (x, y, w, h), self.config, grey, state)
        self._scalars = s
        self._arrays = {}
        hc, deep = self._derive_blocks(s)
        image = self._working_image(frame)
        sample = hc.features(image, (s.pos_y, s.pos_x), [s.scale])[0]
        deep_sample = self._deep_features(s, deep, image, first=True) if deep is not None else None
        self._learn(s, image, sample, deep_sample, first=True)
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

    def _derive_blocks(self, s: TrackerScalars) -> tuple[HandCraftedBlock, DeepBlock | None]:
        """The blocks, from the scalars and the config (never serialised)."""
        cfg = self.config
        grid = Grid(s.M, s.N, s.crop_h, s.crop_w)
        base_hw = (s.base_h, s.base_w)
        self.hc = HandCraftedBlock(
            cfg, grid, cell=s.cell, window_px=s.window_px, base_hw=base_hw, grey=s.grey
        )
        half = cfg.num_scales // 2
        self.scale_factors = cfg.scale_step ** np.arange(-half, half + 1, dtype=np.float64)
        if self._extractor is not None:
            self.deep = DeepBlock(cfg, self._extractor, s.window_px, base_hw, grid)
        return self.hc, self.deep

    def _array_shapes(self) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
        assert self.hc is not None
        shapes = self.hc.array_shapes()
        if self.deep is not None:
            shapes.update(self.deep.array_shapes())
        return shapes

    def _working_image(self, frame: np.ndarray) -> np.ndarray:
        grey = self._require_scalars("tracking").grey
        if grey and frame.ndim == 3:
            return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        if not grey and frame.ndim == 2:
            return cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        return frame

    def _deep_features(self, s: TrackerScalars, deep: DeepBlock, image: np.ndarray, first: bool = False):
        """The deep block's spectrum at the current position and scale (one CNN forward)."""
        side = int(round(s.window_px * s.scale))
        return deep.features(image, (s.pos_y, s.pos_x), side, self._arrays, first)

    # ------------------------------------------------------------------ detection

    def _respond(self, filt: np.ndarray, x: np.ndarray, deep_r_hat: np.ndarray | None = None):
        assert self.hc is not None
        r_hat = np.einsum("kmn,skmn->smn", filt.conj(), x)
        if deep_r_hat is not None:
            # §3.7: r = beta r_HC + (1 - beta) r_DEEP, the deep spectrum already on the HC grid
            weight = np.float32(self.config.deep_weight)
            r_hat = ((1 - weight) * r_hat + weight * deep_r_hat).astype(np.complex64)
        return r_hat, irfft2(r_hat, self.hc.grid)

    def _track(self, s: TrackerScalars, image: np.ndarray) -> TrackResult:
        cfg, hc, deep, arrays = self.config, self.hc, self.deep, self._arrays
        assert hc is not None
        scales = s.scale * self.scale_factors
        detect_pos, detect_scale = (s.pos_y, s.pos_x), s.scale
        x = hc.features(image, detect_pos, scales)
        detector = hc.detection_filter(arrays)
        deep_x = deep_r_hat = None
        if deep is not None:
            # one forward at the centre scale; its response joins every HC scale (they differ by
            # 1 %, and the scale choice stays with the HC responses)
            deep_x = self._deep_features(s, deep, image)
            deep_r_hat = deep.response_on_hc_grid(arrays, deep_x)
        if cfg.scale_filter:
            r_hat, r = self._respond(arrays["g_scale"], x)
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
        step_px = hc.cell_px * translation_scale
        move_y, move_x = round(dy * step_px), round(dx * step_px)
        s.pos_y = float(min(max(s.pos_y + move_y, 0.0), s.frame_h - 1.0))
        s.pos_x = float(min(max(s.pos_x + move_x, 0.0), s.frame_w - 1.0))
        s.scale = float(min(max(s.scale * self.scale_factors[best], s.scale_min), s.scale_max))
        s.age += 1

        state = self._next_state(s, confidence)
        confident = confidence >= cfg.min_confidence
        s.frames_since_confident = 0 if confident else s.frames_since_confident + 1
        # ASRCF's update_interval: learn on every k-th frame only (k = 1: every frame, as BACF)
        updated = confident and cfg.learning_rate > 0 and s.age % cfg.update_interval == 0
        if updated:
            deep_sample = None
            if cfg.fourier_shift_training:
                sample = hc.training_sample(x[measured], move_y, move_x, translation_scale)
                if deep is not None:
                    assert deep_x is not None
                    deep_sample = deep.training_sample(
                        deep_x, s.pos_y - detect_pos[0], s.pos_x - detect_pos[1], detect_scale
                    )
            else:
                sample = hc.features(image, (s.pos_y, s.pos_x), [s.scale])[0]
                if deep is not None:
                    deep_sample = self._deep_features(s, deep, image)
            self._learn(s, image, sample, deep_sample, first=False)
        return TrackResult(
            box=self._box(s),
            confidence=confidence,
            psr=float(psr),
            state=state,
            scale=float(s.scale / s.init_scale),
            model_updated=updated,
            age=s.age,
            frames_since_confident=s.frames_since_confident,
        )

    @staticmethod
    def _box(s: TrackerScalars) -> Box:
        h, w = s.base_h * s.scale, s.base_w * s.scale
        return (s.pos_x - w / 2, s.pos_y - h / 2, w, h)

    def _next_state(self, s: TrackerScalars, confidence: float) -> TrackState:
        cfg = self.config
        if s.state in (TrackState.UNCERTAIN, TrackState.LOST):
            good = confidence >= cfg.recover_confidence
        else:
            good = confidence >= cfg.min_confidence
        if good:
            s.non_tracking_run = 0
            state = TrackState.TRACKING
        else:
            s.non_tracking_run += 1
            state = TrackState.LOST if s.non_tracking_run > cfg.max_uncertain_frames else TrackState.UNCERTAIN
        s.state = state
        return state

    # ------------------------------------------------------------------ learning

    def _learn(self, s: TrackerScalars, image, sample, deep_sample, *, first: bool) -> None:
        """Train every block on its sample at the current position (frame_no counts this frame)."""
        frame_no = s.age + 1
        blocks: list[tuple[HandCraftedBlock | DeepBlock, np.ndarray]] = []
        assert self.hc is not None
        blocks.append((self.hc, sample))
        if self.deep is not None:
            assert deep_sample is not None
            blocks.append((self.deep, deep_sample))
        gray = None
        for block, block_sample in blocks:
            mask = None
            if self.config.background_suppression:
                if gray is None:
                    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
                mask = self._mask(s, gray, block)
            block.learn(self._arrays, block_sample, first=first, frame_no=frame_no, mask=mask)

    def _mask(self, s: TrackerScalars, gray: np.ndarray, block: HandCraftedBlock | DeepBlock) -> np.ndarray:
        """The saliency mask (§3.1) on a block's crop, at the current position and scale."""
        target_px = (s.base_h * s.scale, s.base_w * s.scale)
        cells = block.mask_cells(target_px, s.scale)
        return saliency_mask(
            gray, (s.pos_y, s.pos_x), target_px, cells, block.grid, self.config.saliency_threshold
        )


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
