"""The per-frame compute, run inside a worker process.

    step(state_bytes | None, jpeg_bytes, params) -> (state_bytes | None, result_dict)

is the pure function: the tracker state goes in and comes out as core's versioned binary blob, so
any worker of any replica can serve any frame of any session. What a worker runs is `advance`,
the same computation that also accepts and returns the live Tracker: the worker keeps the
trackers it produced last (`service.worker.TrackerCache`), and a session's next frame that comes
back to it starts from that tracker instead of `Tracker.from_state(blob)`. Both give the same
results and state bytes (tests/test_service_pool.py). Only bytes and plain dicts of numbers and
strings cross the process boundary; failures come back as `{"error": {"code", "detail"}}` data
(with a stable problem code) instead of exception objects.

A session with several targets steps them on one frame together (`advance_frame`): the JPEG is
decoded once, then each target's tracker runs on it.

params:
    op        "init" | "update" | "reinit"
    box       [x, y, w, h]           (init, reinit)
    config    dict (TrackerConfig)   (init, reinit with a new frame size)
    emit_state  False: do not serialise the new state when the live tracker was stepped
              (durability `checkpoint` between checkpoints: the worker keeps the live tracker,
              the store keeps the last checkpoint); the blob comes back empty. A tracker
              restored from a blob emits its state whatever this says. Default True.
    recenter  [x, y, w, h]: the blob is a checkpoint older than the session's last frame; when
              the tracker has to be restored from it (the live one is gone), move it to this
              box, the last one committed, before the update. The result then says
              `resumed: true`.
    submitted perf_counter() in the parent when the task was queued (CLOCK_MONOTONIC is shared
              by all processes on Linux, so the difference is the pool's queueing time)
    delay_ms  test-only fault injection (api.faults): sleep this long inside the worker first
    fail_learning  test-only: the learning after an early answer fails (`service.worker`); the
              API process never sends it (tests/test_service_pool.py does)
    learn_delay_ms  test-only, the same way: the worker sleeps this long before that learning
"""

from __future__ import annotations

import os
import time

import cv2
import numpy as np
import orjson
import simplejpeg

from service.jpeg import read_headers
from service.worker import PIXEL_CAP_ENV


def _error(code: str, detail: str) -> tuple[None, dict, None]:
    return None, {"error": {"code": code, "detail": detail}}, None


def decode_jpeg(jpeg: bytes) -> np.ndarray | None:
    """BGR uint8 frame exactly as a library user gets it from cv2.imdecode (None if corrupt).

    A JPEG without an EXIF block (a video frame, anything cv2.imencode wrote) is decoded by
    simplejpeg: the same libjpeg-turbo with the same defaults (accurate DCT, fancy upsampling),
    the same bytes (tests/test_jpeg_decode.py), about 12 % faster. It is strict, so anything it
    objects to, a corrupt or truncated file, a CMYK one, goes to OpenCV as before, and so does
    one past the pixel cap or with an EXIF block: OpenCV turns the pixels by its orientation,
    by rules of its own on odd blocks, and simplejpeg does not turn them at all."""
    headers = read_headers(jpeg)
    if not headers.exif and 0 < headers.width * headers.height <= int(os.environ.get(PIXEL_CAP_ENV, 1 << 30)):
        try:
            return simplejpeg.decode_jpeg(jpeg, colorspace="BGR")
        except ValueError:
            pass  # OpenCV decides: its error, None, or what it makes of the file
    return cv2.imdecode(np.frombuffer(jpeg, dtype=np.uint8), cv2.IMREAD_COLOR)


def step(state: bytes | None, jpeg: bytes, params: dict) -> tuple[bytes | None, dict]:
    """The pure function: state blob in, state blob out."""
    new_state, result, _tracker = advance(state, jpeg, params)
    return new_state, result


def advance(state, jpeg: bytes, params: dict):
    """`step` that also accepts, and hands back, the live Tracker (a worker's cache of the
    state it produced last, which spares `from_state`). Returns (state blob, result, tracker);
    on failure (None, {"error": ...}, None). A tracker passed in may be left half-updated by a
    failure: callers must not reuse it then."""
    outs, frame = advance_frame(jpeg, [(state, params)], params)
    if outs is None:
        return None, frame, None
    new_state, out, tracker = outs[0]
    out["frame_size"] = frame["frame_size"]
    out["latency_ms"] = {**frame["latency_ms"], **out["latency_ms"]}
    return new_state, out, tracker


def advance_frame(jpeg: bytes, targets: list[tuple[object, dict]], params: dict, *, early: bool = False):
    """Several targets of one session on one frame, the JPEG decoded once: `targets` is a list
    of (state blob | live Tracker | None, target params {op, box, config}); `params` the frame's
    (submitted, delay_ms). Returns ([(state blob, result, tracker)] in order, frame dict with
    `frame_size` and `latency_ms` {queue, decode, worker}); on failure of the frame or of any
    target (None, {"error": ...}): nothing of a frame is applied unless all of it is.

    `early` (every target a live tracker, op update, emit_state false): each target is only
    located (`Tracker.locate`), its learning left pending for the caller to finish after it
    has answered (`Tracker.finish_update`); `latency_ms.track` then times the locating."""
    started = time.perf_counter()
    queue_ms = (started - params["submitted"]) * 1000.0 if "submitted" in params else 0.0
    if params.get("delay_ms"):
        time.sleep(params["delay_ms"] / 1000.0)
    t0 = time.perf_counter()
    try:
        frame = decode_jpeg(jpeg)
    except cv2.error as exc:  # e.g. over OPENCV_IO_MAX_IMAGE_PIXELS
        return None, _error("image_too_large", f"decoder refused the image: {exc}")[1]
    if frame is None:
        return None, _error("invalid_image", "the JPEG could not be decoded (truncated or corrupt)")[1]
    decode_ms = (time.perf_counter() - t0) * 1000.0
    outs = []
    for state, target_params in targets:
        new_state, out, tracker = _advance_target(frame, state, target_params, early=early)
        if new_state is None:
            return None, out
        outs.append((new_state, out, tracker))
    info = {
        "frame_size": {"w": int(frame.shape[1]), "h": int(frame.shape[0])},
        "latency_ms": {
            "queue": queue_ms,
            "decode": decode_ms,
            "worker": (time.perf_counter() - started) * 1000.0,
        },
    }
    return outs, info


def answers_early(states: list, params: list[dict]) -> bool:
    """Whether a request's result can go back before its learning (`advance_frame(early=True)`):
    every target is a live tracker updated without emitting its state (durability `checkpoint`
    between checkpoints), so nothing of the answer waits for the model."""
    from core import Tracker

    return bool(states) and all(
        isinstance(st, Tracker) and p.get("op") == "update" and p.get("emit_state", True) is False
        for st, p in zip(states, params)
    )


def _advance_target(frame, state, params: dict, *, early: bool = False):
    """One target's init / update / reinit on a decoded frame: (state blob, result, tracker),
    or (None, {"error": ...}, None)."""
    from pydantic import ValidationError

    from core import Tracker, TrackerConfig
    from core.errors import (
        FrameSizeMismatchError,
        InvalidBoxError,
        InvalidFrameError,
        StateFormatError,
        TrackerError,
    )
    from core.result import TrackState

    op = params["op"]
    codec_ms = 0.0
    config_out = None
    resumed = False
    try:
        t1 = time.perf_counter()
        if op == "init":
            try:
                config = TrackerConfig(**(params.get("config") or {}))
            except ValidationError as exc:
                return _error("invalid_config", _validation_detail(exc))
            tracker = Tracker(config)
            track_t0 = time.perf_counter()
            result = tracker.init(frame, tuple(params["box"]))
            config_out = config.model_dump(mode="json")
        else:
            tracker = state if isinstance(state, Tracker) else Tracker.from_state(state)
            if op == "update" and params.get("recenter") is not None and not isinstance(state, Tracker):
                tracker.recenter(tuple(params["recenter"]))
                resumed = True
            track_t0 = time.perf_counter()
            codec_ms += (track_t0 - t1) * 1000.0
            if op == "update":
                result = tracker.locate(frame) if early else tracker.update(frame)
            elif op == "reinit":
                try:
                    result = tracker.reinit(frame, tuple(params["box"]))
                except FrameSizeMismatchError:
                    # A re-init may change the resolution: start a fresh tracker, same config.
                    tracker = Tracker(TrackerConfig(**params["config"]))
                    result = tracker.init(frame, tuple(params["box"]))
            else:
                return _error("bad_request", f"unknown op {op!r}")
        track_ms = (time.perf_counter() - track_t0) * 1000.0
        t2 = time.perf_counter()
        # A tracker restored from a blob always hands its state back: the store then holds
        # the latest state of whichever worker restored last, so sessions whose frames do not
        # come back to the same worker stay exact, at every_frame's cost.
        emit = params.get("emit_state", True) or not isinstance(state, Tracker)
        new_state = tracker.state_bytes() if emit else b""
        codec_ms += (time.perf_counter() - t2) * 1000.0
    except InvalidBoxError as exc:
        return _error("invalid_box", str(exc))
    except FrameSizeMismatchError as exc:
        return _error("frame_size_mismatch", str(exc))
    except InvalidFrameError as exc:
        return _error("invalid_image", str(exc))
    except StateFormatError as exc:
        return _error("internal", f"stored tracker state is unreadable: {exc}")
    except TrackerError as exc:
        from core.deep.errors import DeepConfigError, ModelFileError

        if isinstance(exc, (ModelFileError, DeepConfigError)):  # a deep preset this install cannot run
            return _error("invalid_config", str(exc))
        return _error("internal", f"{type(exc).__name__}: {exc}")

    out = result.to_dict()
    if op == "reinit":
        out["state"] = str(TrackState.REINITIALIZED)
    out["latency_ms"] = {"track": track_ms, "state_codec": codec_ms}
    out["state_bytes"] = len(new_state)
    if resumed:
        out["resumed"] = True
    if config_out is not None:
        out["config"] = config_out
    return new_state, out, tracker


def _validation_detail(exc) -> str:
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ())) or "config"
        parts.append(f"{where}: {err.get('msg')}")
    return "; ".join(parts)


def validate_config(config: dict | None) -> dict:
    """Check a config in the API process (fast 422) and return the effective config."""
    from pydantic import ValidationError

    from core import TrackerConfig
    from service.errors import ServiceError

    if config is not None and not isinstance(config, dict):
        raise ServiceError("invalid_config", "config must be a JSON object")
    try:
        effective = TrackerConfig(**(config or {})).model_dump(mode="json")
    except ValidationError as exc:
        raise ServiceError("invalid_config", _validation_detail(exc)) from None
    except TypeError as exc:
        raise ServiceError("invalid_config", str(exc)) from None
    try:  # it travels to the workers and the store as JSON (an integer past 64 bits does not)
        orjson.dumps(effective)
    except TypeError as exc:
        raise ServiceError("invalid_config", f"config cannot be encoded: {exc}") from None
    return effective


def warm_worker() -> None:
    """A worker's start: OpenCV on one thread, every compiled path of the tracker warmed. (The
    worker's environment, set before this module loads, is `service.worker.worker_environment`.)"""
    cv2.setNumThreads(1)
    import core.features

    core.features.warmup()
    # One init + update of the default tracker on a synthetic frame compiles and caches every
    # numba path now, so the first real session does not pay for it.
    from core import Tracker

    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    tracker = Tracker()
    tracker.init(frame, (60.0, 40.0, 24.0, 30.0))
    tracker.update(frame)
    # The most accurate preset's backbone is opened once here too (one onnxruntime session per
    # process), so the first full-deep session does not pay for it. Without built models the
    # deep presets answer 422 invalid_config naming `make models`; the worker still starts.
    from core import TrackerConfig
    from core.errors import TrackerError

    try:
        deep = Tracker(TrackerConfig(preset="full-deep"))
        deep.init(frame, (60.0, 40.0, 24.0, 30.0))
        deep.update(frame)
    except TrackerError:
        pass
