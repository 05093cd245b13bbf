"""The exported policy as an ONNX graph (`policy.onnx`): normaliser + MLP + tanh(loc), opset 17."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def write_onnx(path: Path, layers, normalizer, activation: str, action_size: int) -> dict | None:
    """Writes the policy's ONNX graph to `path` (observation (N, obs_size) float32 -> action (N, action_size)).

    layers: [(kernel (in, out), bias (out,))] float32 (`op3mjx.policy_arrays.mlp_layers`); normalizer: (mean,
    std, count) or None (`normalizer_arrays`); activation: brax's hidden activation name. Returns policy.json's
    "onnx" entry, or None (nothing written) if the onnx package is not importable."""
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        return None
    opset = 17
    nodes, inits = [], []
    obs_size = layers[0][0].shape[0]

    def const(name, value):
        inits.append(numpy_helper.from_array(np.asarray(value, np.float32), name))
        return name

    h = "observation"
    if normalizer is not None:
        nodes.append(helper.make_node("Sub", [h, const("norm_mean", normalizer[0])], ["centred"]))
        nodes.append(helper.make_node("Div", ["centred", const("norm_std", normalizer[1])], ["normalised"]))
        h = "normalised"
    for i, (kernel, bias) in enumerate(layers):
        nodes.append(helper.make_node("MatMul", [h, const(f"kernel_{i}", kernel)], [f"mm_{i}"]))
        nodes.append(helper.make_node("Add", [f"mm_{i}", const(f"bias_{i}", bias)], [f"pre_{i}"]))
        h = f"pre_{i}"
        if i == len(layers) - 1:
            break
        out = f"h_{i}"
        if activation in ("swish", "silu"):
            nodes.append(helper.make_node("Sigmoid", [h], [f"sig_{i}"]))
            nodes.append(helper.make_node("Mul", [h, f"sig_{i}"], [out]))
        elif activation == "identity":
            out = h
        elif activation == "gelu":  # tanh approximation, as flax.linen.gelu
            c = const(f"gelu_c_{i}", [math.sqrt(2.0 / math.pi)])
            k = const(f"gelu_k_{i}", [0.044715])
            half, one = const(f"half_{i}", [0.5]), const(f"one_{i}", [1.0])
            nodes += [helper.make_node("Mul", [h, h], [f"x2_{i}"]), helper.make_node("Mul", [f"x2_{i}", h], [f"x3_{i}"]),
                      helper.make_node("Mul", [f"x3_{i}", k], [f"kx3_{i}"]),
                      helper.make_node("Add", [h, f"kx3_{i}"], [f"inner_{i}"]),
                      helper.make_node("Mul", [f"inner_{i}", c], [f"scaled_{i}"]),
                      helper.make_node("Tanh", [f"scaled_{i}"], [f"t_{i}"]),
                      helper.make_node("Add", [f"t_{i}", one], [f"t1_{i}"]),
                      helper.make_node("Mul", [h, f"t1_{i}"], [f"xt_{i}"]),
                      helper.make_node("Mul", [f"xt_{i}", half], [out])]
        else:
            op = {"relu": "Relu", "tanh": "Tanh", "elu": "Elu", "softplus": "Softplus"}[activation]
            nodes.append(helper.make_node(op, [h], [out]))
        h = out
    inits.append(numpy_helper.from_array(np.array([0], np.int64), "loc_start"))
    inits.append(numpy_helper.from_array(np.array([action_size], np.int64), "loc_end"))
    inits.append(numpy_helper.from_array(np.array([1], np.int64), "loc_axis"))
    nodes.append(helper.make_node("Slice", [h, "loc_start", "loc_end", "loc_axis"], ["loc"]))
    nodes.append(helper.make_node("Tanh", ["loc"], ["action"]))
    graph = helper.make_graph(
        nodes, "op3mjx_policy",
        [helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["N", obs_size])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N", action_size])],
        initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", opset)], producer_name="op3mjx")
    model.ir_version = min(model.ir_version, 8)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return {"file": path.name, "input": "observation", "output": "action", "opset": opset,
            "computes": "(observation - mean) / std -> MLP -> tanh(loc); observation built as in 'observation'"}
