"""Declarative description of an ONNX backbone: how to feed it and what comes out.

One JSON file per backbone sits next to its ``.onnx`` file. The spec says everything the
extractor needs and nothing about the network's insides, so any exporter's model (ours, or a
user's torchvision export) plugs in by writing one JSON file:

* input: tensor name, layout (NCHW / NHWC), colour order (RGB / BGR), and normalisation
  ``(x * scale - mean) / std`` per channel in the network's colour order, ``x`` in 0..255;
* size: free (any H, W: fully convolutional) or one fixed (H, W);
* outputs: ``name -> (tensor, stride, channels, layout)``. The grid of an output for an input of
  ``H x W`` pixels is ``ceil(H / stride) x ceil(W / stride)`` (TF "SAME" networks and the usual
  ResNet paddings both obey it); the extractor checks that on every call.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from core.deep.errors import ModelFileError

SPEC_FORMAT_VERSION: Literal[1] = 1
IDENTIFIER = r"^[A-Za-z][A-Za-z0-9_\-]*$"


class OutputSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=IDENTIFIER, description="feature name the extractor returns")
    tensor: str = Field(min_length=1, description="graph output tensor name")
    stride: int = Field(gt=0, description="input pixels per output cell")
    channels: int = Field(gt=0)
    layout: Literal["NCHW", "NHWC"] = "NCHW"

    def cells(self, pixels: int) -> int:
        return math.ceil(pixels / self.stride)


class BackboneSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    format_version: Literal[1] = SPEC_FORMAT_VERSION
    name: str = Field(pattern=IDENTIFIER)
    model_file: str = Field(min_length=1, description="path of the .onnx, relative to the spec file")
    sha256: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$", description="checked on load")
    input_name: str = Field(min_length=1)
    input_layout: Literal["NCHW", "NHWC"]
    colour_order: Literal["RGB", "BGR"]
    scale: float = Field(default=1.0, gt=0)
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    std: tuple[float, float, float] = (1.0, 1.0, 1.0)
    fixed_input_size: tuple[int, int] | None = Field(default=None, description="(H, W), or None = any size")
    outputs: tuple[OutputSpec, ...] = Field(min_length=1)
    description: str = ""
    source: str = ""

    @field_validator("std")
    @classmethod
    def _std_positive(cls, std):
        if any(s <= 0 for s in std):
            raise ValueError("std must be > 0 for every channel")
        return std

    @field_validator("fixed_input_size")
    @classmethod
    def _size_positive(cls, size):
        if size is not None and min(size) <= 0:
            raise ValueError("fixed_input_size must be positive")
        return size

    @model_validator(mode="after")
    def _outputs_distinct(self):
        names = [o.name for o in self.outputs]
        tensors = [o.tensor for o in self.outputs]
        if len(set(names)) != len(names) or len(set(tensors)) != len(tensors):
            raise ValueError("output names and tensors must be distinct")
        return self

    def output(self, name: str) -> OutputSpec:
        for o in self.outputs:
            if o.name == name:
                return o
        raise KeyError(
            f"backbone {self.name} has no output {name!r}; it has {[o.name for o in self.outputs]}"
        )

    def grid(self, name: str, height: int, width: int) -> tuple[int, int]:
        """Cells of output ``name`` for an input patch of ``height x width`` pixels."""
        o = self.output(name)
        return o.cells(height), o.cells(width)


def load_spec(path: str | Path) -> tuple[BackboneSpec, Path]:
    """Read a spec JSON; returns the spec and the resolved path of its model file."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(f"backbone spec {path} does not exist")
    try:
        spec = BackboneSpec.model_validate_json(path.read_bytes())
    except ValidationError as exc:
        raise ModelFileError(f"backbone spec {path} is invalid: {exc}") from exc
    return spec, (path.parent / spec.model_file).resolve()


def write_spec(spec: BackboneSpec, path: str | Path) -> None:
    # Sorted keys and a fixed indent: the same spec always gives the same bytes (checksummed).
    text = json.dumps(spec.model_dump(mode="json"), indent=2, sort_keys=True) + "\n"
    Path(path).write_text(text)


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()
