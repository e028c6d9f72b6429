"""Run an ONNX backbone on an image patch: ``extract(patch_bgr_uint8) -> {name: (h, w, C) float32}``.

One onnxruntime session per process and model file (sessions are expensive to create and hold the
weights; a tracker per session must not each load their own). The cache is keyed by process id
too, because an onnxruntime session must not be shared across ``fork``: a worker process that
inherits the parent's cache builds its own session on first use.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
import onnxruntime as ort

from core.deep.errors import ModelFileError
from core.deep.registry import resolve_backbone
from core.deep.spec import BackboneSpec, sha256_of

_sessions: dict[tuple[int, str, int], ort.InferenceSession] = {}
_sessions_lock = threading.Lock()


def _open_session(model_path: Path, spec: BackboneSpec, threads: int) -> ort.InferenceSession:
    if not model_path.is_file():
        raise ModelFileError(f"deep model file {model_path} (backbone {spec.name}) does not exist")
    if spec.sha256 is not None and sha256_of(model_path) != spec.sha256:
        raise ModelFileError(f"deep model file {model_path} is corrupt (sha256 differs from its spec)")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    # Idle worker threads must not spin: the tracker's other work (FFTs, ADMM) and the other
    # worker processes share the same few cores.
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    try:
        session = ort.InferenceSession(str(model_path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own non-standard exception types
        raise ModelFileError(f"deep model file {model_path} cannot be loaded ({exc})") from exc
    return session


def _check_spec_matches(session: ort.InferenceSession, model_path: Path, spec: BackboneSpec) -> None:
    # Per spec, not per session: two specs may share one model file (and so one cached session).
    graph_outputs = {o.name for o in session.get_outputs()}
    missing = [o.tensor for o in spec.outputs if o.tensor not in graph_outputs]
    if missing or spec.input_name not in {i.name for i in session.get_inputs()}:
        raise ModelFileError(
            f"deep model file {model_path} does not match spec {spec.name} "
            f"(missing outputs {missing} or input {spec.input_name!r})"
        )


def session_for(model_path: Path, spec: BackboneSpec, threads: int) -> ort.InferenceSession:
    key = (os.getpid(), str(model_path), threads)
    with _sessions_lock:
        session = _sessions.get(key)
        if session is None:
            session = _sessions[key] = _open_session(model_path, spec, threads)
        return session


class FeatureExtractor:
    """Preprocesses a patch as the spec says, runs the backbone, returns ``(h, w, C)`` maps."""

    def __init__(self, backbone: str | Path, threads: int = 1, models_dir: str | Path | None = None):
        if threads < 1:
            raise ValueError("threads must be >= 1")
        self.spec, self.model_path = resolve_backbone(backbone, models_dir)
        self.threads = threads
        self._session = session_for(self.model_path, self.spec, threads)
        _check_spec_matches(self._session, self.model_path, self.spec)
        # (x * scale - mean) / std  ==  x * gain + offset, per channel in the network's colour order
        self._gain = (self.spec.scale / np.asarray(self.spec.std, np.float32)).astype(np.float32)
        self._offset = (
            -np.asarray(self.spec.mean, np.float32) / np.asarray(self.spec.std, np.float32)
        ).astype(np.float32)
        self._tensors = [o.tensor for o in self.spec.outputs]

    def network_input(self, patch: np.ndarray) -> np.ndarray:
        """The float32 batch of one the network takes, from a BGR (or grey) uint8 patch."""
        if patch.dtype != np.uint8 or patch.ndim not in (2, 3) or (patch.ndim == 3 and patch.shape[2] != 3):
            raise ValueError(f"patch must be HxWx3 BGR or HxW grey uint8, got {patch.dtype} {patch.shape}")
        if patch.ndim == 2:
            patch = np.repeat(patch[:, :, None], 3, axis=2)  # grey frames: replicate to three channels
        fixed = self.spec.fixed_input_size
        if fixed is not None and patch.shape[:2] != tuple(fixed):
            raise ValueError(
                f"backbone {self.spec.name} takes {fixed[0]}x{fixed[1]} patches, got {patch.shape[:2]}"
            )
        if self.spec.colour_order == "RGB":
            patch = patch[:, :, ::-1]
        x = patch.astype(np.float32) * self._gain + self._offset
        if self.spec.input_layout == "NCHW":
            x = x.transpose(2, 0, 1)
        return np.ascontiguousarray(x[None])

    def extract(self, patch: np.ndarray) -> dict[str, np.ndarray]:
        """``{output name: (h, w, C) float32}`` with ``h = ceil(H / stride)``, ``w = ceil(W / stride)``."""
        height, width = patch.shape[:2]
        results = self._session.run(self._tensors, {self.spec.input_name: self.network_input(patch)})
        features = {}
        for out, value in zip(self.spec.outputs, results):
            value = value[0].transpose(1, 2, 0) if out.layout == "NCHW" else value[0]
            expected = (out.cells(height), out.cells(width), out.channels)
            if value.shape != expected:
                raise ValueError(
                    f"backbone {self.spec.name} output {out.name}: got {value.shape}, spec says {expected} "
                    f"for a {height}x{width} patch"
                )
            features[out.name] = np.ascontiguousarray(value, dtype=np.float32)
        return features


_extractors: dict[tuple[int, str, int, str], FeatureExtractor] = {}


def get_extractor(
    backbone: str | Path, threads: int = 1, models_dir: str | Path | None = None
) -> FeatureExtractor:
    """The process's extractor for ``backbone`` (created on first use, then reused)."""
    key = (os.getpid(), str(backbone), threads, str(models_dir))
    extractor = _extractors.get(key)
    if extractor is None:
        extractor = _extractors[key] = FeatureExtractor(backbone, threads, models_dir)
    return extractor
