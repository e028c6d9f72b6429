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
from collections.abc import Callable
from dataclasses import dataclass, replace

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
from core.filters.fusion import a3dcf_deep_weight
from core.filters.newton import refine_peaks
from core.filters.saliency import mask_on_cells, target_saliency
from core.filters.scale_dsst import ScaleFilter
from core.filters.solver import inner, inner_stack
from core.result import Box, TrackResult, TrackState
from core.scalars import TrackerScalars, initial_scalars

PSR_EXCLUDE = 5  # sidelobe excludes +-5 cells around the peak (an 11 x 11 window)


def _best_scale(values: np.ndarray) -> int:
    """The scale whose refined peak is highest; among equal peaks, the one nearest the centre
    (no change of scale). `argmax` alone takes the first, the smallest scale: on frames with
    nothing to respond to (black, constant) every peak is 0, and the box shrank by 2 % a frame
    to below a pixel, for good."""
    top = np.flatnonzero(values == values.max())
    centre = len(values) // 2
    return int(top[np.argmin(np.abs(top - centre))])


_NO_SCALE_CHANGE = np.ones(1)  # re-detection candidates keep the scale


@dataclass(frozen=True)
class Detection:
    """Where the filter puts the target in the windows centred at `center`."""

    center: tuple[float, float]  # the search windows' centre (y, x) in pixels
    scale: float  # the tracker's scale the windows were sampled around
    dy: float  # peak displacement from the centre, in cells of the measured scale
    dx: float
    scale_factor: float  # the scale change the detection chose
    measured: int  # index of the scale the translation was read from
    translation_scale: float  # that scale
    psr: float
    x: np.ndarray  # HC feature spectra of every scale (S, K, M, N//2+1)
    deep_x: np.ndarray | None  # the deep block's spectrum at the centre scale
    response: np.ndarray  # the (fused) response the translation was read from, (M, N)
    deep_weight: float  # the deep block's share of that response (0 without one)
    # its half spectrum, kept only while the peak is not located yet (see Tracker._located)
    response_hat: np.ndarray | None = None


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
        # set record_diagnostics to keep, after every update, what the tracker saw and decided
        # (`diagnostics`: scalars and maps; core.eval's inspect command renders them)
        self.record_diagnostics = False
        self.diagnostics: dict | None = None
        # the learning of the last `locate`, until `finish_update` (or anything that needs the model) runs it
        self._pending_learn: Callable[[], None] | None = None

    # ------------------------------------------------------------------ public interface

    def init(self, frame, box) -> TrackResult:
        return self._start(frame, box, TrackState.INITIALIZED)

    def reinit(self, frame, box) -> TrackResult:
        return self._start(frame, box, TrackState.REINITIALIZED)

    def update(self, frame) -> TrackResult:
        result = self.locate(frame)
        self.finish_update()
        return result

    def locate(self, frame) -> TrackResult:
        """`update` in two steps: this one finds the target and returns the frame's result;
        the model's learning from the frame is left pending, for `finish_update`. A service can
        answer between the two (the learning is a third of `full`'s update in steady tracking).
        Anything that reads or moves the model (`update`, `locate`, `state_bytes`, `recenter`)
        finishes a pending update first, so the results and states are always `update`'s."""
        s = self._require_scalars("update()")
        frame = _check_frame(frame)
        if frame.shape[:2] != (s.frame_h, s.frame_w):
            raise FrameSizeMismatchError(
                f"frame size changed from {s.frame_w}x{s.frame_h} to {frame.shape[1]}x{frame.shape[0]}"
            )
        self.finish_update()
        return self._track(s, self._working_image(frame))

    def finish_update(self) -> None:
        """Run the learning the last `locate` left pending (nothing when there is none). If it
        raises, the tracker's model is half-updated: do not use the tracker after that."""
        learn, self._pending_learn = self._pending_learn, None
        if learn is not None:
            learn()

    def recenter(self, box) -> None:
        """Move the target to `box` without learning anything: the filters, the appearance
        model and the state machine stay as they are. A service that restores a checkpoint a
        few frames old (a failover in `checkpoint` durability) calls this with the last box it
        committed, so the next search starts where the stream really is. The size sets the
        scale (clamped to the tracker's range); the aspect ratio stays the init's."""
        s = self._require_scalars("recenter()")
        self.finish_update()  # it learns at the position the frame found, not the new one
        x, y, w, h = check_box(box, (s.frame_h, s.frame_w))
        s.pos_y, s.pos_x = self._clamped(s, y + h / 2.0, x + w / 2.0)
        scale = float(np.sqrt((w * h) / (s.base_w * s.base_h)))
        s.scale = float(min(max(scale, s.scale_min), s.scale_max))
        if s.state == TrackState.TRACKING:
            s.anchor_y, s.anchor_x = s.pos_y, s.pos_x

    def state_bytes(self) -> bytes:
        s = self._require_scalars("state_bytes()")
        self.finish_update()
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
        self._pending_learn = None  # a new target: the last frame's learning no longer matters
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
        if self.scale_filter is not None:
            self.scale_filter.learn(
                self._arrays, self.scale_filter.sample(image, (s.pos_y, s.pos_x), s.scale), True
            )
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
        self.scale_filter = None
        if cfg.scale_estimator == "dsst":
            # the translation filter searches one window; the scale filter picks the scale
            self.scale_factors = _NO_SCALE_CHANGE
            self.scale_filter = ScaleFilter(base_hw, cfg.dsst_scales, cfg.dsst_step, cfg.dsst_learning_rate)
        if self._extractor is not None:
            self.deep = DeepBlock(cfg, self._extractor, s.window_px, base_hw, grid)
        return self.hc, self.deep

    def _array_shapes(self) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
        assert self.hc is not None
        shapes = self.hc.array_shapes()
        if self.scale_filter is not None:
            shapes.update(self.scale_filter.array_shapes())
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

    def _deep_features(
        self, s: TrackerScalars, deep: DeepBlock, image: np.ndarray, first: bool = False, center=None
    ):
        """The deep block's spectrum at `center` (default: the target) and the current scale (one CNN forward)."""
        side = int(round(s.window_px * s.scale))
        center = (s.pos_y, s.pos_x) if center is None else center
        return deep.features(image, center, side, self._arrays, first)

    # ------------------------------------------------------------------ detection

    def _respond(self, filt: np.ndarray, x: np.ndarray, deep_r_hat: np.ndarray | None = None, weight=0.0):
        assert self.hc is not None
        r_hat = inner_stack(filt, x)
        if deep_r_hat is not None:
            # §3.7: r = beta r_HC + (1 - beta) r_DEEP, the deep spectrum already on the HC grid
            w = np.float32(weight)
            r_hat = ((1 - w) * r_hat + w * deep_r_hat).astype(np.complex64)
        return r_hat, irfft2(r_hat, self.hc.grid)

    def _deep_weight(self, detector: np.ndarray, x_centre: np.ndarray, deep_r_hat: np.ndarray) -> float:
        """1 - β of §3.7: the configured weight, tilted per frame towards the block whose own
        response is sharper (PSR ** deep_fusion_power; power 0 keeps the weight fixed), or with
        deep_fusion_rule "a3dcf" chosen per frame by A3DCF's margin rule (core/filters/fusion.py)."""
        cfg = self.config
        power = cfg.deep_fusion_power
        if power <= 0 and cfg.deep_fusion_rule == "psr":
            return cfg.deep_weight
        assert self.hc is not None
        grid = self.hc.grid
        hc_r = irfft2(inner(detector, x_centre), grid)
        deep_r = irfft2(deep_r_hat, grid)
        if cfg.deep_fusion_rule == "a3dcf":
            return a3dcf_deep_weight(hc_r, deep_r)
        hc_psr, deep_psr = _psr(hc_r), _psr(deep_r)
        a = cfg.deep_weight * max(deep_psr, 1e-3) ** power
        b = (1 - cfg.deep_weight) * max(hc_psr, 1e-3) ** power
        return float(np.clip(a / (a + b), cfg.deep_weight_min, cfg.deep_weight_max))

    def _deep_gain(self, detector: np.ndarray, deep: DeepBlock) -> np.float32:
        """How much weaker the deep response is than the hand-crafted one at their usual strength:
        the ratio of each filter's peak on its own feature model (the appearance it was trained
        to answer). Derived from the state, so it follows the models as they learn."""
        assert self.hc is not None
        arrays, grid = self._arrays, self.hc.grid
        hc_peak = irfft2(inner(detector, arrays[self.hc.name("model")]), grid).max()
        deep_peak = irfft2(deep.response_on_hc_grid(arrays, arrays[deep.name("model")]), grid).max()
        if not (hc_peak > 0 and deep_peak > 0):
            return np.float32(1.0)
        return np.float32(hc_peak / deep_peak)

    def _detect(
        self,
        s: TrackerScalars,
        image: np.ndarray,
        center: tuple[float, float],
        factors,
        with_deep=True,
        locate=True,
    ) -> Detection:
        """Search the windows centred at `center` at the scales s.scale * factors (HC) and at
        s.scale (deep, unless with_deep is False). With `locate` False (one scale only) the
        response is computed but its peak is not refined and its PSR not measured: dy, dx and
        psr stay 0 until `_located` fills them in, for the re-detection candidates that need
        them."""
        cfg, hc, deep, arrays = self.config, self.hc, self.deep, self._arrays
        assert hc is not None
        scales = s.scale * factors
        x = hc.features(image, center, scales)
        detector = hc.detection_filter(arrays)
        deep_x = deep_r_hat = None
        weight = 0.0
        if deep is not None and with_deep:
            # one forward at the centre scale; its response joins every HC scale (they differ by
            # 1 %, and the scale choice stays with the HC responses)
            deep_x = self._deep_features(s, deep, image, center=center)
            deep_r_hat = deep.response_on_hc_grid(arrays, deep_x)
            if cfg.deep_fusion_normalise:
                deep_r_hat = (deep_r_hat * self._deep_gain(detector, deep)).astype(np.complex64)
            weight = self._deep_weight(detector, x[len(scales) // 2], deep_r_hat)
        if cfg.scale_filter and len(scales) > 1:
            r_hat, r = self._respond(arrays["g_scale"], x)
            _, _, values = refine_peaks(r_hat, r, cfg.newton_iterations)
            best = _best_scale(values)
            centre = len(scales) // 2
            r_hat, r = self._respond(detector, x[centre : centre + 1], deep_r_hat, weight)
            dys, dxs, _ = refine_peaks(r_hat, r, cfg.newton_iterations)
            dy, dx, response = float(dys[0]), float(dxs[0]), r[0]
            measured = centre
        else:
            r_hat, r = self._respond(detector, x, deep_r_hat, weight)
            if not locate:
                assert len(scales) == 1, "an unlocated detection has one scale"
                return Detection(
                    center=center,
                    scale=s.scale,
                    dy=0.0,
                    dx=0.0,
                    scale_factor=float(factors[0]),
                    measured=0,
                    translation_scale=float(scales[0]),
                    psr=0.0,
                    x=x,
                    deep_x=deep_x,
                    response=r[0],
                    deep_weight=weight,
                    response_hat=r_hat[0],
                )
            dys, dxs, values = refine_peaks(r_hat, r, cfg.newton_iterations)
            best = _best_scale(values)
            dy, dx, response = float(dys[best]), float(dxs[best]), r[best]
            measured = best
        return Detection(
            center=center,
            scale=s.scale,
            dy=dy,
            dx=dx,
            scale_factor=float(factors[best]),
            measured=measured,
            translation_scale=float(scales[measured]),
            psr=_psr(response),
            x=x,
            deep_x=deep_x,
            response=response,
            deep_weight=weight,
        )

    def _redetect(self, s: TrackerScalars, image: np.ndarray, current: Detection) -> Detection | None:
        """The best candidate around the last confident position, if it beats `current`.

        Coarse pass: the anchor and the 8 windows offset from it by `redetect_offset` of the
        search window side, at the current scale, hand-crafted block only (BACF's window sees
        about +-1.5 target sizes, so the ring reaches about three times as far). The cosine window
        damps a target seen off-centre, so the `redetect_refine` candidates with the highest
        peaks are searched again centred on their peak, with every block; the best of those is
        accepted if its PSR reaches `redetect_min_quality` of the reference and the higher of the
        recovery confidence and `redetect_min_confidence` (the reference falls with a target that
        fades, and a jump onto background must not pass a faded reference), and beats the normal
        detection."""
        cfg = self.config
        step = cfg.redetect_offset * s.window_px * s.scale
        coarse = []
        for oy in (-1, 0, 1):
            for ox in (-1, 0, 1):
                center = self._clamped(s, s.anchor_y + oy * step, s.anchor_x + ox * step)
                coarse.append(self._detect(s, image, center, _NO_SCALE_CHANGE, with_deep=False, locate=False))
        coarse.sort(key=lambda d: float(d.response.max()), reverse=True)
        best: Detection | None = None
        for candidate in map(self._located, coarse[: cfg.redetect_refine]):
            cell_px = self._cell_px(candidate)
            peak = self._clamped(
                s, candidate.center[0] + candidate.dy * cell_px, candidate.center[1] + candidate.dx * cell_px
            )
            refined = self._detect(s, image, peak, _NO_SCALE_CHANGE)
            if best is None or refined.psr > best.psr:
                best = refined
        assert best is not None
        floor = max(cfg.recover_confidence, cfg.redetect_min_confidence)
        floor_psr = cfg.psr_floor + floor * (cfg.psr_full - cfg.psr_floor)
        if best.psr > current.psr and best.psr >= max(cfg.redetect_min_quality * s.psr_ref, floor_psr):
            return best
        return None

    def _located(self, det: Detection) -> Detection:
        """An unlocated one-scale detection with its peak refined and its PSR measured, the
        values _detect gives it when it locates at once."""
        if det.response_hat is None:
            return det
        dys, dxs, _ = refine_peaks(det.response_hat[None], det.response[None], self.config.newton_iterations)
        return replace(det, dy=float(dys[0]), dx=float(dxs[0]), psr=_psr(det.response), response_hat=None)

    def _cell_px(self, det: Detection) -> float:
        assert self.hc is not None
        return self.hc.cell_px * det.translation_scale

    @staticmethod
    def _clamped(s: TrackerScalars, y: float, x: float) -> tuple[float, float]:
        return (min(max(y, 0.0), s.frame_h - 1.0), min(max(x, 0.0), s.frame_w - 1.0))

    def _track(self, s: TrackerScalars, image: np.ndarray) -> TrackResult:
        cfg, hc, deep = self.config, self.hc, self.deep
        assert hc is not None
        det = self._detect(s, image, (s.pos_y, s.pos_x), self.scale_factors)
        redetected = False
        if (
            cfg.redetect
            and s.psr_ref > 0
            and s.state in (TrackState.UNCERTAIN, TrackState.LOST)
            and s.non_tracking_run >= cfg.redetect_after
        ):
            found = self._redetect(s, image, det)
            if found is not None:
                det, redetected = found, True
        psr = det.psr
        confidence = float(np.clip((psr - cfg.psr_floor) / (cfg.psr_full - cfg.psr_floor), 0.0, 1.0))
        quality = psr / s.psr_ref if s.psr_ref > 0 else 1.0

        # BACF rounds the displacement to whole pixels
        step_px = hc.cell_px * det.translation_scale
        move_y, move_x = round(det.dy * step_px), round(det.dx * step_px)
        held = psr < cfg.psr_floor and not redetected
        if held:
            # No peak to follow (confidence 0: a black or constant frame, say): the box stays
            # where it was instead of sliding with the noise of a flat response. On the 26 dev
            # sequences this is 22 frames of one `deep` pass, with the target lost anyway
            # (BENCHMARKS); `baseline`, `full` and `full-deep` give the same boxes.
            move_y = move_x = 0
            det = replace(det, center=(s.pos_y, s.pos_x), scale_factor=1.0)
        s.pos_y = float(min(max(det.center[0] + move_y, 0.0), s.frame_h - 1.0))
        s.pos_x = float(min(max(det.center[1] + move_x, 0.0), s.frame_w - 1.0))
        factor = det.scale_factor
        scale_sample = scale_steps = None
        if self.scale_filter is not None and not redetected and not held:
            scale_sample = self.scale_filter.sample(image, (s.pos_y, s.pos_x), s.scale)
            scale_steps = self.scale_filter.detect(self._arrays, scale_sample)
            factor = self.scale_filter.step**scale_steps
        s.scale = float(min(max(s.scale * factor, s.scale_min), s.scale_max))
        s.age += 1

        state = self._next_state(s, confidence, quality)
        if state == TrackState.TRACKING:
            s.anchor_y, s.anchor_x = s.pos_y, s.pos_x
        confident = confidence >= cfg.min_confidence
        s.frames_since_confident = 0 if confident else s.frames_since_confident + 1
        # ASRCF's update_interval: learn on every k-th frame only (k = 1: every frame, as BACF)
        rate_scale = 1.0
        if cfg.learn_quality_ramp > 0:  # the rate rises from 0 at learn_min_quality to 1 a ramp above
            rate_scale = min(max((quality - cfg.learn_min_quality) / cfg.learn_quality_ramp, 0.0), 1.0)
        updated = (
            confident
            and quality >= cfg.learn_min_quality
            and rate_scale > 0
            and (state == TrackState.TRACKING or not cfg.learn_only_tracking)
            and not redetected
            and cfg.learning_rate > 0
            and s.age % cfg.update_interval == 0
        )
        if updated:
            if s.psr_ref <= 0:
                s.psr_ref = psr
            elif quality >= cfg.quality_ref_min:  # marginal frames must not drag the reference down
                s.psr_ref = (1 - cfg.quality_rate) * s.psr_ref + cfg.quality_rate * psr

            def learn() -> None:  # nothing of the result below depends on it (`locate`)
                deep_sample = None
                if cfg.fourier_shift_training:
                    sample = hc.training_sample(det.x[det.measured], move_y, move_x, det.translation_scale)
                    if deep is not None:
                        assert det.deep_x is not None
                        deep_sample = deep.training_sample(
                            det.deep_x,
                            s.pos_y - det.center[0],
                            s.pos_x - det.center[1],
                            det.scale,
                        )
                else:
                    sample = hc.features(image, (s.pos_y, s.pos_x), [s.scale])[0]
                    if deep is not None:
                        deep_sample = self._deep_features(s, deep, image)
                self._learn(s, image, sample, deep_sample, first=False, rate_scale=rate_scale)
                if self.scale_filter is not None and scale_sample is not None and scale_steps is not None:
                    # the detection sample moved onto the scale just chosen (DSST samples again)
                    self.scale_filter.learn(
                        self._arrays, self.scale_filter.shifted(scale_sample, scale_steps), False
                    )

            self._pending_learn = learn
        if self.record_diagnostics:  # they show the model after this frame's learning
            self.finish_update()
            self.diagnostics = self._diagnose(det, quality, confidence, state, updated, redetected)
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

    def _diagnose(self, det: Detection, quality, confidence, state, updated, redetected) -> dict:
        """What this frame's detection and learning looked like (maps centred on the window)."""
        s = self._require_scalars("diagnostics")
        out: dict = {
            "psr": det.psr,
            "quality": quality,
            "psr_ref": s.psr_ref,
            "confidence": confidence,
            "state": str(state),
            "learned": updated,
            "redetected": redetected,
            "deep_share": det.deep_weight,
            "search_center": det.center,
            "response": np.fft.fftshift(det.response).astype(np.float32),
        }
        for block in (self.hc, self.deep):
            if block is None:
                continue
            name = block.prefix or "hc_"
            w = self._arrays.get(block.name("w_ref"))
            if w is not None:
                out[name + "weight"] = w.copy()
            h = self._arrays.get(block.name("h_prev"))
            if h is not None:
                out[name + "attention_share"] = (h != 0).mean(axis=0).astype(np.float32)
            if block.last_mask is not None:
                out[name + "mask"] = block.last_mask.copy()
        return out

    @staticmethod
    def _box(s: TrackerScalars) -> Box:
        h, w = Tracker._target_px(s)
        return (s.pos_x - w / 2, s.pos_y - h / 2, w, h)

    def _next_state(self, s: TrackerScalars, confidence: float, quality: float) -> TrackState:
        cfg = self.config
        if s.state in (TrackState.UNCERTAIN, TrackState.LOST):
            good = confidence >= cfg.recover_confidence
        else:
            good = confidence >= cfg.min_confidence
        good = good and quality >= cfg.track_min_quality
        if good:
            s.non_tracking_run = 0
            state = TrackState.TRACKING
        else:
            s.non_tracking_run += 1
            state = TrackState.LOST if s.non_tracking_run > cfg.max_uncertain_frames else TrackState.UNCERTAIN
        s.state = state
        return state

    # ------------------------------------------------------------------ learning

    def _learn(
        self, s: TrackerScalars, image, sample, deep_sample, *, first: bool, rate_scale: float = 1.0
    ) -> None:
        """Train every block on its sample at the current position (frame_no counts this frame)."""
        frame_no = s.age + 1
        blocks: list[tuple[HandCraftedBlock | DeepBlock, np.ndarray]] = []
        assert self.hc is not None
        blocks.append((self.hc, sample))
        if self.deep is not None:
            assert deep_sample is not None
            blocks.append((self.deep, deep_sample))
        suppress = self.config.background_suppression
        # one saliency map per frame, each block takes its own cells of it
        saliency = target_saliency(image, (s.pos_y, s.pos_x), self._target_px(s)) if suppress else None
        for block, block_sample in blocks:
            mask = self._mask(s, saliency, block) if suppress else None
            block.learn(
                self._arrays, block_sample, first=first, frame_no=frame_no, mask=mask, rate_scale=rate_scale
            )
            block.last_mask = mask

    @staticmethod
    def _target_px(s: TrackerScalars) -> tuple[float, float]:
        """The target's (height, width) in pixels at the current scale."""
        return (s.base_h * s.scale, s.base_w * s.scale)

    def _mask(self, s: TrackerScalars, saliency, block: HandCraftedBlock | DeepBlock) -> np.ndarray:
        """The saliency mask (§3.1) on a block's crop, at the current position and scale, from
        the frame's target_saliency."""
        cells = block.mask_cells(self._target_px(s), s.scale)
        return mask_on_cells(saliency, cells, block.grid, self.config.saliency_threshold)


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
