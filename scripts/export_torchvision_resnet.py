"""Export torchvision's ImageNet ResNet-50 to ONNX for the tracker's deep features.

For users who already hold the weights file (e.g. ``resnet50-0676ba61.pth`` or
``resnet50-11ad3fa6.pth``): this project never downloads weights. Needs ``torch`` and
``torchvision`` (not project dependencies; install them yourself). Writes
``<out-dir>/<name>.onnx`` and ``<out-dir>/<name>.json`` (a BackboneSpec), which the extractor
then uses like any shipped backbone: ``FeatureExtractor("<name>")`` or by the JSON's path.

    python scripts/export_torchvision_resnet.py --weights ~/resnet50-0676ba61.pth --out-dir models
    python scripts/export_torchvision_resnet.py --random-init --out-dir /tmp/x   # shapes only

Outputs: ``layer2`` (512 ch, stride 8) and ``layer3`` (1024 ch, stride 16). ``--layer3-blocks 5``
stops layer3 after its 5th bottleneck, the ``res4ex`` layer that A3DCF / GFS-DCF use.
Preprocessing (in the spec, done by the extractor): RGB, x / 255, mean (0.485, 0.456, 0.406),
std (0.229, 0.224, 0.225).
"""

from __future__ import annotations

import argparse
import inspect
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from core.deep.spec import BackboneSpec, OutputSpec, sha256_of, write_spec  # noqa: E402

CHANNELS = {"layer2": 512, "layer3": 1024}
STRIDES = {"layer2": 8, "layer3": 16}


def make_trunk(torch, net, layer3_blocks: int):
    class Trunk(torch.nn.Module):
        """conv1 .. layer3 of a torchvision ResNet, returning (layer2, layer3)."""

        def __init__(self):
            super().__init__()
            self.stem = torch.nn.Sequential(net.conv1, net.bn1, net.relu, net.maxpool)
            self.layer1, self.layer2 = net.layer1, net.layer2
            self.layer3 = torch.nn.Sequential(*list(net.layer3.children())[:layer3_blocks])

        def forward(self, x):
            layer2 = self.layer2(self.layer1(self.stem(x)))
            return layer2, self.layer3(layer2)

    return Trunk().eval()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--weights", type=Path, help="torchvision ResNet-50 state_dict (.pth) you hold")
    source.add_argument("--random-init", action="store_true", help="random weights (tests: shapes only)")
    parser.add_argument("--out-dir", type=Path, default=REPO / "models")
    parser.add_argument("--name", default="torchvision_resnet50_layer3")
    parser.add_argument("--layer3-blocks", type=int, default=6, choices=range(1, 7))
    parser.add_argument("--opset", type=int, default=17)
    args = parser.parse_args(argv)

    import torch
    import torchvision

    net = torchvision.models.resnet50(weights=None)
    if args.weights is not None:
        # weights_only: torch's own allow-listed unpickler; a weights file must not run code
        net.load_state_dict(torch.load(args.weights, map_location="cpu", weights_only=True))
    trunk = make_trunk(torch, net, args.layer3_blocks)

    args.out_dir.mkdir(parents=True, exist_ok=True)
    onnx_path = args.out_dir / f"{args.name}.onnx"
    example = torch.zeros(1, 3, 224, 224)
    export_kwargs = dict(
        input_names=["input"],
        output_names=["layer2", "layer3"],
        dynamic_axes={
            "input": {0: "N", 2: "H", 3: "W"},
            "layer2": {0: "N", 2: "h8", 3: "w8"},
            "layer3": {0: "N", 2: "h16", 3: "w16"},
        },
        opset_version=args.opset,
    )
    if "dynamo" in inspect.signature(torch.onnx.export).parameters:
        export_kwargs["dynamo"] = False  # the TorchScript exporter honours dynamic_axes on every torch 2.x
    with torch.no_grad():
        torch.onnx.export(trunk, (example,), str(onnx_path), **export_kwargs)

    spec = BackboneSpec(
        name=args.name,
        model_file=onnx_path.name,
        sha256=sha256_of(onnx_path),
        input_name="input",
        input_layout="NCHW",
        colour_order="RGB",
        scale=1 / 255,
        mean=(0.485, 0.456, 0.406),
        std=(0.229, 0.224, 0.225),
        outputs=tuple(
            OutputSpec(name=layer, tensor=layer, stride=STRIDES[layer], channels=CHANNELS[layer])
            for layer in ("layer2", "layer3")
        ),
        description=f"torchvision ResNet-50 to layer3[:{args.layer3_blocks}] "
        + ("(random init)" if args.random_init else f"({args.weights.name})"),
        source="torchvision.models.resnet50 exported by scripts/export_torchvision_resnet.py",
    )
    write_spec(spec, args.out_dir / f"{args.name}.json")

    # Check the export against torch on a size other than the example's (the axes really are free).
    import onnxruntime as ort

    x = torch.from_numpy(np.random.default_rng(0).standard_normal((1, 3, 200, 232)).astype(np.float32))
    with torch.no_grad():
        expected = [t.numpy() for t in trunk(x)]
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = session.run(["layer2", "layer3"], {"input": x.numpy()})
    worst = max(float(np.abs(a - b).max() / (np.abs(a).max() + 1e-12)) for a, b in zip(expected, got))
    print(
        f"wrote {onnx_path} and {args.name}.json; shapes {[g.shape for g in got]}, max relative diff vs torch {worst:.2e}"
    )
    return 0 if worst < 1e-3 else 1


if __name__ == "__main__":
    sys.exit(main())
