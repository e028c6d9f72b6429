"""Build EfficientNet-Lite0 as an ONNX graph from its state_dict, without PyTorch.

Architecture facts (Google's EfficientNet-Lite, as the ``efficientnet-lite-pytorch`` port names
its weights): a 3x3 stride-2 stem with 32 channels, 16 MBConv blocks, a 1x1 head with 1280
channels, global average pooling and a 1000-way fully connected layer. "Lite" means ReLU6
everywhere, no squeeze-and-excitation, and TensorFlow's "SAME" padding (extra pixel at the
bottom/right = ONNX ``auto_pad=SAME_UPPER``), so any input size works and the output of a
stride-s stage is ``ceil(size / s)`` cells. BatchNorm (eps 1e-3) is folded into the preceding
convolution here, in float64, so the graph is just Conv / Clip / Add.

Input: NCHW float32 RGB normalised as ``(x - 127) / 128`` (done by the extractor, per the spec).
"""

from __future__ import annotations

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

BN_EPS = 1e-3
OPSET = 13
# TensorFlow "SAME": when the total padding is odd the extra pixel goes bottom/right.
PAD = "SAME_UPPER"

# Per block: (stride, expand ratio). Kernel sizes and channel counts are read off the weights.
# Stages of EfficientNet-B0/Lite0: repeats 1,2,2,3,3,4,1; strides 1,2,2,2,1,2,1; expand 1,6,...
BLOCK_STRIDES = (1, 2, 1, 2, 1, 2, 1, 1, 1, 1, 1, 2, 1, 1, 1, 1)
NUM_BLOCKS = len(BLOCK_STRIDES)


def block_output_stride(index: int) -> int:
    """Total stride of block ``index``'s output (the stem adds a factor 2)."""
    stride = 2
    for s in BLOCK_STRIDES[: index + 1]:
        stride *= s
    return stride


def _fold_bn(weight: np.ndarray, state: dict, prefix: str) -> tuple[np.ndarray, np.ndarray]:
    gamma = state[f"{prefix}.weight"].astype(np.float64)
    beta = state[f"{prefix}.bias"].astype(np.float64)
    mean = state[f"{prefix}.running_mean"].astype(np.float64)
    var = state[f"{prefix}.running_var"].astype(np.float64)
    scale = gamma / np.sqrt(var + BN_EPS)
    folded_w = weight.astype(np.float64) * scale.reshape(-1, *([1] * (weight.ndim - 1)))
    folded_b = beta - mean * scale
    return folded_w.astype(np.float32), folded_b.astype(np.float32)


class _GraphWriter:
    """Accumulates nodes and initializers with stable, readable names (so builds are byte-identical)."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        relu6_min = numpy_helper.from_array(np.array(0.0, np.float32), "relu6_min")
        relu6_max = numpy_helper.from_array(np.array(6.0, np.float32), "relu6_max")
        self.initializers += [relu6_min, relu6_max]

    def conv_bn(self, x: str, state: dict, conv: str, bn: str, out: str, stride: int, groups: int = 1) -> str:
        weight, bias = _fold_bn(state[f"{conv}.weight"], state, bn)
        self.initializers.append(numpy_helper.from_array(weight, f"{out}.w"))
        self.initializers.append(numpy_helper.from_array(bias, f"{out}.b"))
        kernel = list(weight.shape[2:])
        self.nodes.append(
            helper.make_node(
                "Conv",
                [x, f"{out}.w", f"{out}.b"],
                [out],
                name=out,
                kernel_shape=kernel,
                strides=[stride, stride],
                group=groups,
                auto_pad=PAD,
            )
        )
        return out

    def relu6(self, x: str, out: str) -> str:
        self.nodes.append(helper.make_node("Clip", [x, "relu6_min", "relu6_max"], [out], name=out))
        return out

    def add(self, a: str, b: str, out: str) -> str:
        self.nodes.append(helper.make_node("Add", [a, b], [out], name=out))
        return out


def _mbconv(g: _GraphWriter, x: str, state: dict, i: int) -> str:
    """MBConv: [1x1 expand + ReLU6] -> kxk depthwise (stride) + ReLU6 -> 1x1 linear projection,
    plus the identity when the block keeps size and width (no drop-connect at inference)."""
    p = f"_blocks.{i}"
    stride = BLOCK_STRIDES[i]
    h = x
    if f"{p}._expand_conv.weight" in state:
        h = g.relu6(
            g.conv_bn(h, state, f"{p}._expand_conv", f"{p}._bn0", f"block{i}.expand", 1),
            f"block{i}.expand_act",
        )
    dw_ch = state[f"{p}._depthwise_conv.weight"].shape[0]
    h = g.relu6(
        g.conv_bn(h, state, f"{p}._depthwise_conv", f"{p}._bn1", f"block{i}.depthwise", stride, groups=dw_ch),
        f"block{i}.depthwise_act",
    )
    out_ch = state[f"{p}._project_conv.weight"].shape[0]
    in_ch = state[f"{p}._expand_conv.weight"].shape[1] if f"{p}._expand_conv.weight" in state else dw_ch
    if stride == 1 and in_ch == out_ch:
        h = g.conv_bn(h, state, f"{p}._project_conv", f"{p}._bn2", f"block{i}.project", 1)
        return g.add(h, x, f"block{i}")
    return g.conv_bn(h, state, f"{p}._project_conv", f"{p}._bn2", f"block{i}", 1)


def build_efficientnet_lite0(state: dict[str, np.ndarray], outputs: list[int] | None) -> onnx.ModelProto:
    """The network up to ``max(outputs)`` with block outputs ``block{i}`` as graph outputs,
    or the full classifier (output ``logits``, 1000 ImageNet classes) when ``outputs`` is None."""
    if outputs is not None and (not outputs or min(outputs) < 0 or max(outputs) >= NUM_BLOCKS):
        raise ValueError(f"block indices must lie in 0..{NUM_BLOCKS - 1}")
    g = _GraphWriter()
    x = g.relu6(g.conv_bn("input", state, "_conv_stem", "_bn0", "stem", 2), "stem_act")
    last = NUM_BLOCKS - 1 if outputs is None else max(outputs)
    channels = {}
    for i in range(last + 1):
        x = _mbconv(g, x, state, i)
        channels[i] = state[f"_blocks.{i}._project_conv.weight"].shape[0]
    if outputs is None:
        x = g.relu6(g.conv_bn(x, state, "_conv_head", "_bn1", "head", 1), "head_act")
        g.nodes.append(helper.make_node("GlobalAveragePool", [x], ["pooled"], name="pooled"))
        g.nodes.append(helper.make_node("Flatten", ["pooled"], ["pooled_flat"], name="pooled_flat", axis=1))
        g.initializers.append(numpy_helper.from_array(state["_fc.weight"].astype(np.float32), "fc.w"))
        g.initializers.append(numpy_helper.from_array(state["_fc.bias"].astype(np.float32), "fc.b"))
        g.nodes.append(
            helper.make_node("Gemm", ["pooled_flat", "fc.w", "fc.b"], ["logits"], name="logits", transB=1)
        )
        graph_outputs = [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", 1000])]
    else:
        graph_outputs = [
            helper.make_tensor_value_info(f"block{i}", TensorProto.FLOAT, ["N", channels[i], None, None])
            for i in sorted(set(outputs))
        ]
    graph = helper.make_graph(
        g.nodes,
        "efficientnet_lite0",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        graph_outputs,
        initializer=g.initializers,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="astabscf-build"
    )
    model.ir_version = 8  # fixed (not the installed onnx's default) so every machine writes the same bytes
    onnx.checker.check_model(model)
    return model
