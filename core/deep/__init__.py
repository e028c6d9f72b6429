"""Deep features: declarative ONNX backbone specs, the onnxruntime extractor, the offline builds.

from core.deep import get_extractor
features = get_extractor("resnet50_1by2_layer3", threads=1).extract(patch_bgr_uint8)
features["layer3"].shape  # (ceil(H/16), ceil(W/16), 512)
"""

from core.deep.errors import BUILD_COMMAND, DeepConfigError, ModelFileError
from core.deep.extractor import FeatureExtractor, get_extractor
from core.deep.registry import SHIPPED, available, models_dir, resolve_backbone
from core.deep.spec import BackboneSpec, OutputSpec, load_spec

__all__ = [
    "BUILD_COMMAND",
    "SHIPPED",
    "BackboneSpec",
    "DeepConfigError",
    "FeatureExtractor",
    "ModelFileError",
    "OutputSpec",
    "available",
    "get_extractor",
    "load_spec",
    "models_dir",
    "resolve_backbone",
]
