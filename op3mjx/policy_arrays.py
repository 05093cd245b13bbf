"""A trained brax PPO policy's parameters as plain float32 NumPy arrays: the MLP's layers and the
observation normaliser, checked (what `op3mjx.export` writes to weights.npz and ONNX)."""

from __future__ import annotations

import re
from typing import Mapping

import numpy as np


def _as_numpy(x) -> np.ndarray:
    return np.asarray(x, np.float32)


def mlp_layers(policy_params) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(kernel (in, out), bias (out,))] of brax's policy MLP (flax params {'params': {'hidden_<i>': ...}})."""
    p = policy_params
    if isinstance(p, Mapping) and "params" in p:
        p = p["params"]
    if not isinstance(p, Mapping):
        raise ValueError(f"policy params must be a flax params dict, got {type(policy_params).__name__}")
    index = {}
    for key in p:
        match = re.fullmatch(r"hidden_(\d+)", str(key))
        if not match:
            raise ValueError(f"unsupported policy network parameters {key!r}: only brax MLP Dense layers "
                             "'hidden_<i>' are exported (no layer norm, no separate std head)")
        index[int(match.group(1))] = key
    if sorted(index) != list(range(len(index))) or not index:
        raise ValueError(f"policy MLP layers must be hidden_0..hidden_<n-1>, got {sorted(p)}")
    layers = []
    for i in range(len(index)):
        layer = p[index[i]]
        if "kernel" not in layer or "bias" not in layer:
            raise ValueError(f"policy layer {index[i]} must have a kernel and a bias")
        kernel, bias = _as_numpy(layer["kernel"]), _as_numpy(layer["bias"])
        if kernel.ndim != 2 or bias.shape != (kernel.shape[1],):
            raise ValueError(f"policy layer {index[i]}: kernel {kernel.shape} / bias {bias.shape} mismatch")
        if layers and layers[-1][0].shape[1] != kernel.shape[0]:
            raise ValueError(f"policy layer {index[i]} input {kernel.shape[0]} != previous output "
                             f"{layers[-1][0].shape[1]}")
        layers.append((kernel, bias))
    return layers


def normalizer_arrays(normalizer_params, obs_size: int) -> tuple[np.ndarray, np.ndarray, float | None] | None:
    """(mean, std, count) of a brax running_statistics state (or a {'mean', 'std'} mapping); None for none."""
    if normalizer_params is None:
        return None
    get = (lambda k: normalizer_params.get(k)) if isinstance(normalizer_params, Mapping) \
        else (lambda k: getattr(normalizer_params, k, None))
    mean, std, count = get("mean"), get("std"), get("count")
    if mean is None or std is None:
        raise ValueError("normalizer params must have mean and std (brax running_statistics state)")
    if isinstance(mean, Mapping):
        raise ValueError("dict observations are not supported: the normaliser must be a single array")
    mean, std = _as_numpy(mean), _as_numpy(std)
    if mean.shape != (obs_size,) or std.shape != (obs_size,):
        raise ValueError(f"normaliser mean/std have shapes {mean.shape}/{std.shape}, the env's observation "
                         f"has {obs_size} entries")
    if not np.all(std > 0):
        raise ValueError("normaliser std must be > 0 everywhere")
    return mean, std, _count(count)


def _count(count) -> float | None:
    """brax's count (a UInt64 of two uint32 halves, or an array) as a float; None if unreadable."""
    if count is None:
        return None
    if hasattr(count, "hi") and hasattr(count, "lo"):
        return float(int(np.asarray(count.hi)) * 2**32 + int(np.asarray(count.lo)))
    try:
        return float(np.asarray(count, np.float64))
    except (TypeError, ValueError):
        return None
