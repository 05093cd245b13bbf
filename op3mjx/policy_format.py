"""The exported policy folder's format: `policy.json` (the schema below) + `weights.npz`, and its checked
reading (NumPy only, like `op3mjx.deploy`, which loads a folder with it; `op3mjx.export` writes it).

The policy folder (`policy.json` + `weights.npz`, schema version 1) is validated on load: a missing
or truncated file, bad JSON, a missing key, another schema version, or weights whose shapes do not
match the stated architecture raise `PolicyFormatError` (a ValueError) naming the file and the key.

policy.json, schema version 1 (all lengths m, angles rad, times s, accelerations m/s^2):

    format            "op3mjx-policy"
    schema_version    1
    algo              training algorithm name (informational)
    network           type "mlp"; input_size; hidden_sizes [..]; output_size (= 2 x action size);
                      activation (swish|silu|relu|tanh|elu|gelu (tanh approximation)|softplus|identity); activate_final false;
                      layers [{kernel, bias, in, out}] (weights.npz keys; h = act(h @ kernel + bias),
                      no activation after the last); output {distribution "tanh_normal",
                      loc [0, A], scale [A, 2A] (pre-softplus), deterministic_action "tanh(loc)"}
    normalizer        type "mean_std" (obs -> (obs - mean) / std, keys `mean`, `std` in weights.npz,
                      `count` informational) or "identity"
    observation       size; clip (every entry clipped to [-clip, clip] after non-finite -> 0);
                      segments [{name, offset, size}]: features (the preprocessing output),
                      [feature_history: the K-1 earlier windows' features, newest first, zeros before
                      the first; the segment states windows = K-1], previous_action (clipped to [-1, 1]),
                      swing_flag (+1 / -1), optionally gait_step (2 k / episode_steps - 1; the segment
                      states episode_steps), optionally proprio (size 20; the segment states its names,
                      op3mjx.proprio.PROPRIO_NAMES, and contact_height_m)
    preprocessing     name (raw|wavelet|fuzzy_a|fuzzy_b), params {field: value} of its dataclass in
                      op3mjx.preprocess, output_size
    window            length 128, axes [x, y, z], units "m/s^2", sensor, sample_period_s
    action            size 6; names; units; default, lower, upper (SI); rule "piecewise_linear":
                      a = clip(nan_to_num(a), -1, 1); value = default + a (upper - default) for a >= 0,
                      default + a (default - lower) for a < 0 (a = 0 is the default gait)
    gait              base {all 18 GaitParams fields, SI}: the fields the policy does not set keep
                      these values; units {field: unit}
    timing            period_time_s, gait_step_s, physics_dt_s, physics_steps_per_gait_step (128),
                      step_start_phases_s [T/4, 3T/4], first_step_phase_s, start_sequence (text)
    env               the training EnvConfig (terrain, preprocess, step_length, episode_steps,
                      start_x_noise, walking/fall heights, fall_tilt_deg, obs_clip, reward, sim)
    weights           file "weights.npz", sha256 of it
    onnx              null, or {file, input, output, opset}: normaliser + MLP + tanh(loc), float32
    provenance        created (UTC), op3mjx commit, source (run dir or "params"), package versions
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FORMAT = "op3mjx-policy"
SCHEMA_VERSION = 1
POLICY_FILE = "policy.json"
WEIGHTS_FILE = "weights.npz"
ONNX_FILE = "policy.onnx"


class PolicyFormatError(ValueError):
    """The policy folder is missing, truncated, of another schema version or inconsistent."""


def _sigmoid(x):
    return 0.5 * (1.0 + np.tanh(0.5 * x))


ACTIVATIONS = {
    "swish": lambda x: x * _sigmoid(x),
    "silu": lambda x: x * _sigmoid(x),
    "relu": lambda x: np.maximum(x, 0.0),
    "tanh": np.tanh,
    "elu": lambda x: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "softplus": lambda x: np.logaddexp(x, 0.0),
    # flax.linen.gelu / jax.nn.gelu default: the tanh approximation.
    "gelu": lambda x: 0.5 * x * (1.0 + np.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x ** 3))),
    "identity": lambda x: x,
}


def format_error(where: str, message: str) -> PolicyFormatError:
    return PolicyFormatError(f"{where}: {message}")


class Spec:
    """Typed access to policy.json with errors that name the key."""

    def __init__(self, data: Any, where: str):
        self.data, self.where = data, where

    def get(self, dotted: str, kind=None):
        node = self.data
        walked = []
        for part in dotted.split("."):
            walked.append(part)
            if not isinstance(node, Mapping):
                raise format_error(self.where, f"key '{'.'.join(walked[:-1])}' must be an object")
            if part not in node:
                raise format_error(self.where, f"missing key '{'.'.join(walked)}'")
            node = node[part]
        if kind is not None and not is_kind(node, kind):
            raise format_error(self.where, f"key '{dotted}' must be {kind_name(kind)}, got {node!r:.80}")
        return node

    def floats(self, dotted: str, size: int | None = None) -> np.ndarray:
        value = self.get(dotted, list)
        if not all(is_kind(v, float) for v in value):
            raise format_error(self.where, f"key '{dotted}' must be a list of numbers")
        if size is not None and len(value) != size:
            raise format_error(self.where, f"key '{dotted}' must have {size} entries, got {len(value)}")
        arr = np.asarray(value, np.float64)
        if not np.all(np.isfinite(arr)):
            raise format_error(self.where, f"key '{dotted}' has non-finite entries")
        return arr


def is_kind(value, kind) -> bool:
    if kind is int:
        return isinstance(value, numbers.Integral) and not isinstance(value, bool)
    if kind is float:
        return isinstance(value, numbers.Real) and not isinstance(value, bool)
    return isinstance(value, kind)


def kind_name(kind) -> str:
    return {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "an object",
            bool: "true or false"}.get(kind, str(kind))


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def read_spec(directory: Path) -> dict:
    if not directory.exists():
        raise PolicyFormatError(f"policy folder {directory} does not exist")
    if not directory.is_dir():
        raise PolicyFormatError(f"{directory} is not a folder (expected a policy folder with {POLICY_FILE})")
    path = directory / POLICY_FILE
    if not path.is_file():
        raise PolicyFormatError(f"{path}: missing (not a policy folder written by op3mjx.export?)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise format_error(str(path), f"not valid JSON ({err}); the file is truncated or corrupt") from None
    if not isinstance(data, dict):
        raise format_error(str(path), "must hold a JSON object")
    return data


def read_weights(path: Path, expected_sha: str | None) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise PolicyFormatError(f"{path}: missing")
    if expected_sha is not None and sha256(path) != expected_sha:
        raise format_error(str(path), "sha256 does not match policy.json 'weights.sha256' "
                           "(truncated, corrupt or from another export)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            return {k: np.asarray(npz[k]) for k in npz.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as err:
        raise format_error(str(path), f"cannot be read as .npz ({err}); truncated or corrupt") from None
