"""Export a trained policy to a self-describing folder that the NumPy runtime (`op3mjx.deploy`) loads.

    python -m op3mjx.export RUN_DIR --out POLICY_DIR [--no-onnx] [--overwrite]

    from op3mjx.export import export_policy
    export_policy(params, env_config, "POLICY_DIR", hidden_sizes=(32, 32, 32, 32), algo="ppo")

POLICY_DIR gets `policy.json` (schema: `op3mjx.deploy` module docstring) and `weights.npz` (the MLP's
kernels/biases `hidden_<i>/kernel`, `hidden_<i>/bias` and the normaliser's `normalizer/mean`,
`normalizer/std`, float32), plus `policy.onnx` (normaliser + MLP + tanh(loc); input `observation`
(N, obs_size) float32, output `action` (N, 6)) when the `onnx` package is importable. The folder is
written whole or not at all (filled under a temporary name beside it, then renamed into place), and only
where nothing is: POLICY_DIR must not exist or be empty, unless `overwrite` (`--overwrite`) replaces an
earlier export there (never a folder that is not one, such as a training run dir). Params with NaN or
infinite values are refused.

`params` is brax's PPO layout `(normalizer_params, policy_params[, value_params])`: a brax
`running_statistics` state (mean, std, count) or None, and the flax params of brax's policy MLP
(`ppo_networks.make_ppo_networks`, tanh-normal head: the last layer outputs loc and pre-softplus
scale; the deterministic action is tanh(loc)).

RUN_DIR: either the documented layout below (used when RUN_DIR/params.pkl exists), or an op3mjx.train run
dir, read with `op3mjx.networks.load_run(RUN_DIR)` (policy.json with env_config + network, params.msgpack).
In both, RUN_DIR/policy_check.npz (observations + the trained policy's deterministic actions), when
present, must be reproduced by the exported NumPy policy. The documented layout:
    RUN_DIR/config.json   {"algo": "ppo", "env": {EnvConfig fields, as `env_config_to_dict` writes},
                           "network": {"policy_hidden_layer_sizes": [32, 32, 32, 32],
                                       "activation": "swish"}}
                          ("env_config", "algorithm", "policy_hidden_layer_sizes" / "hidden_sizes"
                          are accepted as alternative key names; network is optional: brax's
                          defaults, swish and sizes read from the params)
    RUN_DIR/params.pkl    brax `brax.io.model.save_params` pickle of the params tuple above

The params are read into float32 arrays by `op3mjx.policy_arrays`; `op3mjx.onnx_export` writes policy.onnx.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from op3mjx import deploy, gait, preprocess, proprio, run_io
from op3mjx import provenance as provenance_lib
from op3mjx.env import WINDOW, EnvConfig, observation_size
from op3mjx.onnx_export import write_onnx
from op3mjx.policy_arrays import mlp_layers, normalizer_arrays
from op3mjx.typed_config import from_dict

DEFAULT_ACTIVATION = "swish"             # brax make_ppo_networks' default (linen.swish)
PARAMS_FILES = ("params.pkl", "params")
EXPORT_VERSIONS = ("op3mjx", "numpy", "jax", "jaxlib", "flax", "brax", "mujoco", "mujoco-mjx")  # in the provenance
_GAIT_UNITS = {
    "period_time": "s", "dsp_ratio": "-", "step_fb_ratio": "-", "x_move": "m", "y_move": "m",
    "angle_move": "rad", "foot_height": "m", "swing_right_left": "m", "swing_top_down": "m",
    "x_offset": "m", "y_offset": "m", "z_offset": "m", "roll_offset": "rad", "pitch_offset": "rad",
    "yaw_offset": "rad", "hip_pitch_offset": "rad", "pelvis_offset": "rad", "arm_swing_gain": "rad/m",
}


# ----- EnvConfig <-> JSON -----
def env_config_to_dict(config: EnvConfig) -> dict:
    """JSON-ready EnvConfig (preprocess_params as an object)."""
    out = dataclasses.asdict(config)
    out["preprocess_params"] = {k: list(v) if isinstance(v, tuple) else v for k, v in config.preprocess_params}
    return out


def env_config_from_dict(data: Mapping[str, Any]) -> EnvConfig:
    """Inverse of `env_config_to_dict` (and the reader of a run dir's form): `typed_config.from_dict`, the one
    reader of stored configs; unknown keys or bad values raise `RunConfigError` (a ValueError)."""
    return from_dict(EnvConfig, dict(data), "env")


# ----- the spec -----
def _f32(x) -> float:
    """The float32 value of x as its shortest round-tripping decimal (0.6, not 0.6000000238)."""
    return float(str(np.float32(x)))


def build_spec(env_config: EnvConfig, layers, normalizer, activation: str, algo: str,
               weights_sha256: str, provenance: Mapping[str, Any] | None = None) -> dict:
    """policy.json content (see `op3mjx.deploy` for the schema)."""
    pre = preprocess.make_preprocessor(env_config.preprocess, **dict(env_config.preprocess_params))
    _, fixed = preprocess._REGISTRY[env_config.preprocess]
    pre_params = {f.name: getattr(pre, f.name) for f in dataclasses.fields(pre) if f.name not in fixed}
    pre_params = {k: list(v) if isinstance(v, tuple) else v for k, v in pre_params.items()}
    names = list(gait.POLICY_PARAM_NAMES)
    action_size = len(names)
    feature_size = pre.output_size
    earlier = env_config.memory_windows - 1  # windows of feature history
    history = earlier * feature_size
    obs_size = observation_size(env_config)

    base = gait.GaitParams.default().replace(x_move=np.float32(env_config.step_length))
    # float32 fields written as their shortest round-tripping decimals (0.6, not 0.6000000238).
    base_gait = {n: _f32(getattr(base, n)) for n in gait.GAIT_PARAM_NAMES}
    default = [base_gait[n] for n in names]
    lower = [_f32(gait.POLICY_PARAM_BOUNDS[n][0]) for n in names]  # float32, as the env holds them
    upper = [_f32(gait.POLICY_PARAM_BOUNDS[n][1]) for n in names]
    period = base_gait["period_time"]
    dt = float(env_config.sim.timestep)
    if abs(period / 2 - WINDOW * dt) > 1e-6:
        raise ValueError("the physics timestep must make one gait step exactly 128 physics steps")

    sizes = [obs_size] + [int(k.shape[1]) for k, _ in layers]
    git = provenance_lib.git_commit()
    spec = {
        "format": deploy.FORMAT,
        "schema_version": deploy.SCHEMA_VERSION,
        "algo": algo,
        "network": {
            "type": "mlp",
            "input_size": obs_size,
            "hidden_sizes": sizes[1:-1],
            "output_size": sizes[-1],
            "activation": activation,
            "activate_final": False,
            "layers": [{"kernel": f"hidden_{i}/kernel", "bias": f"hidden_{i}/bias", "in": sizes[i],
                        "out": sizes[i + 1]} for i in range(len(layers))],
            "output": {"distribution": "tanh_normal", "loc": [0, action_size], "scale": [action_size, 2 * action_size],
                       "scale_transform": "softplus(x) + 0.001 (brax NormalTanhDistribution)",
                       "deterministic_action": "tanh(loc)"},
        },
        "normalizer": ({"type": "identity"} if normalizer is None else
                       {"type": "mean_std", "mean": "normalizer/mean", "std": "normalizer/std",
                        "formula": "(obs - mean) / std", "count": normalizer[2]}),
        "observation": {
            "size": obs_size,
            "clip": float(env_config.obs_clip),
            "nonfinite_to": 0.0,
            "order": "features [++ feature_history] ++ previous_action ++ swing_flag [++ gait_step] [++ proprio]; "
                     "non-finite entries -> 0; all "
                     "clipped to [-clip, clip]",
            "segments": [
                {"name": "features", "offset": 0, "size": feature_size,
                 "source": f"preprocessing '{env_config.preprocess}' of the accelerometer window"},
            ] + ([{"name": "feature_history", "offset": feature_size, "size": history, "windows": earlier,
                   "source": "the features of the windows before, newest first (zeros before the first)"}]
                 if earlier else []) + [
                {"name": "previous_action", "offset": feature_size + history, "size": action_size, "clip": [-1.0, 1.0],
                 "source": "the action in force during the window (0 = default gait after the start)"},
                {"name": "swing_flag", "offset": feature_size + history + action_size, "size": 1,
                 "source": "+1 if the step about to start begins at P1 (phase < T/2), -1 if at P3"},
            ] + ([{"name": "gait_step", "offset": feature_size + history + action_size + 1, "size": 1,
                   "episode_steps": env_config.episode_steps,
                   "source": "2 k / episode_steps - 1 for the k-th gait step about to start (k = 0 at the "
                             "first act after the march in place)"}] if env_config.observe_gait_step else [])
            + ([{"name": "proprio", "offset": obs_size - proprio.PROPRIO_SIZE, "size": proprio.PROPRIO_SIZE,
                 "names": list(proprio.PROPRIO_NAMES), "contact_height_m": proprio.CONTACT_HEIGHT,
                 "source": "at the end of the window: gravity direction in the trunk (IMU) frame (unit, upright "
                           "(0, 0, -1)), gyro (rad/s), the 12 leg joint angles (rad), foot contact (1: the sole "
                           "within contact_height_m of the ground)"}] if env_config.proprio else []),
        },
        "preprocessing": {"name": env_config.preprocess, "params": pre_params, "output_size": feature_size},
        "window": {
            "length": WINDOW, "axes": ["x", "y", "z"], "units": "m/s^2",
            "sensor": "imu_acc: accelerometer at the trunk IMU site, IMU frame (upright at rest ~ (0, 0, +9.81))",
            "sample_period_s": dt,
            "samples": "one after each physics step of the gait step that just ended, oldest first",
        },
        "action": {
            "size": action_size, "names": names, "units": [_GAIT_UNITS[n] for n in names],
            "default": default, "lower": lower, "upper": upper, "rule": "piecewise_linear",
            "formula": "a = clip(nan_to_num(a), -1, 1); value = default + a * (upper - default) if a >= 0 "
                       "else default + a * (default - lower)",
        },
        "gait": {"base": base_gait, "units": dict(_GAIT_UNITS),
                 "note": "fields the policy does not set keep these values; x_move's default is the env's "
                         "step_length"},
        "timing": {
            "period_time_s": period,
            "gait_step_s": period / 2,
            "physics_dt_s": dt,
            "physics_steps_per_gait_step": WINDOW,
            "step_start_phases_s": [_f32(period / 4), _f32(3 * period / 4)],
            "step_start": "gait steps start at the swing apexes P1 = T/4 and P3 = 3T/4 and last T/2; the "
                          "new parameters apply from the step's start",
            "first_step_phase_s": _f32(period / 4),
            "start_sequence": "stance keyframe; hold it for 64 physics steps, then march in place "
                              "(x_move = 0, other parameters default) from phase 0 to P1 (64 steps): the "
                              "window of those 128 steps is the first observation, with previous action 0",
        },
        "env": env_config_to_dict(env_config),
        "weights": {"file": deploy.WEIGHTS_FILE, "sha256": weights_sha256},
        "onnx": None,
        "provenance": {
            "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
            "op3mjx_commit": git["commit"], "op3mjx_dirty": git["dirty"],
            "versions": provenance_lib.package_versions(EXPORT_VERSIONS),
            **dict(provenance or {}),
        },
    }
    return spec


def check_out_dir(out_dir: str | Path, overwrite: bool = False) -> Path:
    """`out_dir` as a Path if an export may be written there: a missing or empty folder, or with `overwrite`
    a folder holding an earlier op3mjx export; ValueError (one line) otherwise."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    if not out.is_dir() or not any(out.iterdir()):
        return out
    existing = out / deploy.POLICY_FILE
    try:
        ours = json.loads(existing.read_text()).get("format") == deploy.FORMAT
    except (OSError, ValueError, AttributeError):
        ours = False
    if not ours:
        raise ValueError(f"{out} is not empty and is not an op3mjx policy export (a training run dir?); "
                         "choose another output folder")
    if not overwrite:
        raise ValueError(f"{out} already holds an exported policy; pass --overwrite (overwrite=True) to replace "
                         "it, or choose another output folder")
    return out


def export_policy(params, env_config: EnvConfig, out_dir: str | Path, hidden_sizes: Sequence[int] | None = None,
                  algo: str = "ppo", activation: str = DEFAULT_ACTIVATION, normalize_observations: bool = True,
                  onnx: bool = True, provenance: Mapping[str, Any] | None = None, overwrite: bool = False) -> Path:
    """Writes POLICY_DIR = out_dir (policy.json, weights.npz[, policy.onnx]) atomically; returns its path.

    params: (normalizer_params, policy_params, ...) as brax PPO returns/saves them. hidden_sizes: the
    policy MLP's hidden layer sizes, checked against the params (None: read from them). activation:
    the MLP's hidden activation name (brax default swish). normalize_observations=False exports an
    identity normaliser (a run trained without one). overwrite: replace an earlier export in out_dir
    (`check_out_dir`).
    """
    out = check_out_dir(out_dir, overwrite)
    with run_io.atomic_folder(out, replace=overwrite) as tmp:
        _write_policy_folder(tmp, params, env_config, hidden_sizes, algo, activation, normalize_observations,
                             onnx, provenance)
    return out


def _write_policy_folder(out: Path, params, env_config: EnvConfig, hidden_sizes: Sequence[int] | None, algo: str,
                         activation: str, normalize_observations: bool, onnx: bool,
                         provenance: Mapping[str, Any] | None) -> None:
    """policy.json, weights.npz[, policy.onnx] of `export_policy`'s arguments, written into the empty folder `out`."""
    if activation not in deploy.ACTIVATIONS:
        raise ValueError(f"activation {activation!r} is not one of {sorted(deploy.ACTIVATIONS)}")
    if not isinstance(params, (tuple, list)) or len(params) < 2:
        raise ValueError("params must be (normalizer_params, policy_params[, value_params])")
    layers = mlp_layers(params[1])
    action_size = len(gait.POLICY_PARAM_NAMES)
    obs_size = observation_size(env_config)
    found_hidden = [int(k.shape[1]) for k, _ in layers[:-1]]
    if hidden_sizes is not None and list(hidden_sizes) != found_hidden:
        raise ValueError(f"hidden_sizes {list(hidden_sizes)} do not match the params' layers {found_hidden}")
    if layers[0][0].shape[0] != obs_size:
        raise ValueError(f"the policy's input size {layers[0][0].shape[0]} does not match the env's observation "
                         f"size {obs_size} (preprocessing {env_config.preprocess!r})")
    if layers[-1][0].shape[1] != 2 * action_size:
        raise ValueError(f"the policy's output size {layers[-1][0].shape[1]} is not 2 x {action_size} "
                         "(tanh-normal loc and scale)")
    normalizer = normalizer_arrays(params[0], obs_size) if normalize_observations else None
    arrays = {}
    for i, (kernel, bias) in enumerate(layers):
        arrays[f"hidden_{i}/kernel"], arrays[f"hidden_{i}/bias"] = kernel, bias
    if normalizer is not None:
        arrays["normalizer/mean"], arrays["normalizer/std"] = normalizer[0], normalizer[1]
    nonfinite = sum(int(np.sum(~np.isfinite(a))) for a in arrays.values())
    if nonfinite:
        raise ValueError(f"the params hold {nonfinite} NaN or infinite values (a diverged run?); nothing exported")
    weights_path = out / deploy.WEIGHTS_FILE
    with open(weights_path, "wb") as f:
        np.savez(f, **arrays)
    sha = hashlib.sha256(weights_path.read_bytes()).hexdigest()
    spec = build_spec(env_config, layers, normalizer, activation, algo, sha, provenance)
    if onnx:
        spec["onnx"] = write_onnx(out / deploy.ONNX_FILE, layers, normalizer, activation, action_size)
    run_io.write_json(out / deploy.POLICY_FILE, spec)


# ----- run dirs -----
@dataclasses.dataclass(frozen=True)
class RunContents:
    params: Any
    env_config: EnvConfig
    hidden_sizes: tuple[int, ...] | None
    activation: str
    algo: str
    normalize_observations: bool = True
    extra: dict = dataclasses.field(default_factory=dict)  # provenance from the run (format, env_steps)


def _first(mapping: Mapping, *keys, default=None):
    for key in keys:
        node = mapping
        for part in key.split("."):
            if not isinstance(node, Mapping) or part not in node:
                break
            node = node[part]
        else:
            return node
    return default


def _from_train_run(run_dir: Path) -> RunContents:
    """An op3mjx.train run dir, read with `op3mjx.networks.load_run` (FileNotFoundError if it is not one)."""
    from op3mjx import networks
    try:
        run = networks.load_run(run_dir)
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{run_dir}: cannot read the op3mjx.train run ({type(err).__name__}: {err})") from None
    return RunContents(params=run.params, env_config=run.env_config,
                       hidden_sizes=tuple(run.network.policy_hidden_layer_sizes), activation=run.network.activation,
                       algo=str(run.info.get("algo", "unknown")),
                       normalize_observations=run.network.normalize_observations,
                       extra={k: run.info[k] for k in ("format", "env_steps") if k in run.info})


def load_run(run_dir: str | Path) -> RunContents:
    """Params, env config and network description of a training run folder (see module docstring)."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run folder {run_dir} does not exist")
    params_path = next((run_dir / n for n in PARAMS_FILES if (run_dir / n).is_file()), None)
    config_path = run_dir / "config.json"
    if params_path is None:  # not the documented layout: an op3mjx.train run dir?
        try:
            return _from_train_run(run_dir)
        except FileNotFoundError as err:
            raise FileNotFoundError(f"{run_dir} is neither an op3mjx.train run dir ({err}) nor the documented "
                                    f"layout (config.json + {' or '.join(PARAMS_FILES)})") from None
    if not config_path.is_file():
        raise FileNotFoundError(f"{config_path} is missing (a run folder needs config.json and {params_path.name})")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{config_path}: not valid JSON ({err})") from None
    env = _first(config, "env", "env_config")
    if not isinstance(env, Mapping):
        raise ValueError(f"{config_path}: no 'env' (EnvConfig fields) object")
    from brax.io import model as brax_model

    try:
        params = brax_model.load_params(str(params_path))
    except Exception as err:  # pickle errors come in many types
        raise ValueError(f"{params_path}: cannot be loaded as brax params ({type(err).__name__}: {err})") from None
    hidden = _first(config, "network.policy_hidden_layer_sizes", "network.hidden_sizes",
                    "policy_hidden_layer_sizes", "hidden_sizes")
    normalize = _first(config, "normalize_observations", "network.normalize_observations", default=True)
    return RunContents(params=params, env_config=env_config_from_dict(env),
                       hidden_sizes=tuple(hidden) if hidden else None,
                       activation=_first(config, "network.activation", "activation", default=DEFAULT_ACTIVATION),
                       algo=str(_first(config, "algo", "algorithm", default="unknown")),
                       normalize_observations=bool(normalize))


def export_run(run_dir: str | Path, out_dir: str | Path, onnx: bool = True, check_tolerance: float = 1e-4,
               overwrite: bool = False) -> Path:
    """`export_policy` for a training run folder. If the run has `policy_check.npz` (observations and the
    trained policy's deterministic actions, written by op3mjx.train), the exported NumPy policy must
    reproduce those actions within `check_tolerance` before the folder lands; the result is recorded in
    the provenance."""
    run_dir = Path(run_dir)
    out = check_out_dir(out_dir, overwrite)  # before reading the run: a bad --out fails at once
    run = load_run(run_dir)
    provenance = {"source": "run_dir", "run_dir": str(run_dir.resolve()), **{f"run_{k}": v for k, v in run.extra.items()}}
    with run_io.atomic_folder(out, replace=overwrite) as tmp:
        _write_policy_folder(tmp, run.params, run.env_config, run.hidden_sizes, run.algo, run.activation,
                             run.normalize_observations, onnx, provenance)
        check_path = run_dir / "policy_check.npz"
        if check_path.is_file():
            with np.load(check_path) as npz:
                obs, actions = np.asarray(npz["obs"]), np.asarray(npz["actions"])
            diff = float(np.max(np.abs(deploy.Policy.load(tmp).action(obs) - actions)))
            if not diff <= check_tolerance:
                raise ValueError(f"the exported policy does not reproduce {check_path}: max |action diff| = "
                                 f"{diff:.3g} > {check_tolerance}; nothing exported")
            spec_path = tmp / deploy.POLICY_FILE
            spec = json.loads(spec_path.read_text())
            spec["provenance"]["reload_check"] = {"file": check_path.name, "observations": int(len(obs)),
                                                  "max_abs_action_diff": diff}
            run_io.write_json(spec_path, spec)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", help="training run folder")
    parser.add_argument("--out", required=True, help="policy folder to write")
    parser.add_argument("--no-onnx", action="store_true", help="skip policy.onnx even if onnx is installed")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier export in --out")
    args = parser.parse_args(argv)
    try:
        out = export_run(args.run_dir, args.out, onnx=not args.no_onnx, overwrite=args.overwrite)
        policy = deploy.Policy.load(out)  # proves the folder loads
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    onnx_note = " + policy.onnx" if policy.spec.get("onnx") else ""
    print(f"wrote {out}/policy.json + weights.npz{onnx_note}: {policy}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
