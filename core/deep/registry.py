"""Where the built backbones live and what they are called.

``python -m core.deep.build --out models`` writes, for every shipped backbone, ``<name>.onnx`` and
``<name>.json`` (its :class:`~core.deep.spec.BackboneSpec`) into the models directory. The
directory is ``$ASTABSCF_MODELS_DIR`` when set, else ``models/`` at the repository root.
A user's own backbone (e.g. an exported torchvision ResNet-50) is any other ``<name>.json`` there,
or a spec file passed by path.
"""

from __future__ import annotations

import os
from pathlib import Path

from core.deep.errors import ModelFileError
from core.deep.spec import BackboneSpec, load_spec

REPO_ROOT = Path(__file__).resolve().parents[2]
MODELS_ENV = "ASTABSCF_MODELS_DIR"

# name -> (output names, one line on what it is). The build writes exactly these.
SHIPPED = {
    "resnet50_1by2_layer2": (("layer2",), "ResNet-50-1by2 (OpenNSFW trunk) to layer2: 256 ch, stride 8"),
    "resnet50_1by2_layer3": (
        ("layer2", "layer3"),
        "ResNet-50-1by2 to layer3: layer2 256 ch /8 + layer3 512 ch /16",
    ),
    "efficientnet_lite0_s8": (("block4",), "EfficientNet-Lite0 to block 4: 40 ch, stride 8"),
    "efficientnet_lite0_s16": (
        ("block4", "block10"),
        "EfficientNet-Lite0 to block 10: block4 40 ch /8 + block10 112 ch /16",
    ),
}


def models_dir(override: str | Path | None = None) -> Path:
    if override is not None:
        return Path(override)
    return Path(os.environ.get(MODELS_ENV, REPO_ROOT / "models"))


def resolve_backbone(
    name_or_path: str | Path, directory: str | Path | None = None
) -> tuple[BackboneSpec, Path]:
    """A backbone by registry name (``<models dir>/<name>.json``) or by the path of a spec JSON."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".json":
        return load_spec(candidate)
    path = models_dir(directory) / f"{name_or_path}.json"
    if not path.is_file():
        known = ", ".join(sorted(SHIPPED))
        raise ModelFileError(
            f"backbone {name_or_path!r} is not built ({path} missing; shipped backbones: {known})"
        )
    return load_spec(path)


def available(directory: str | Path | None = None) -> list[str]:
    """Names of the backbones whose spec is present in the models directory."""
    return sorted(p.stem for p in models_dir(directory).glob("*.json") if p.name != "MANIFEST.json")
