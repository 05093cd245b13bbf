"""Training CLI and Python API: train one algorithm on one OP3 env setup, evaluate, write a run directory.

CLI::

    python -m op3mjx.train --algo ppo --preprocess wavelet --terrain paper --num-envs 2048 \\
        --timesteps 20000000 --seed 0 --out runs/ppo_wavelet_paper_s0 \\
        [--set learning_rate=1e-3 --set env.step_length=0.02 --set net.policy_hidden_layer_sizes=64,64] \\
        [--episode-steps 50] [--eval-episodes 64] [--checkpoint-every 10] [--num-evals 20] [--resume] \\
        [--randomize [--set env.randomization.kp_scale=0.8,1.2]] [--set env.scenario=vibrating] \\
        [--time-budget 300] [--init-std 0.1] \\
        [--init-from runs/earlier_stage | --start-at-default-gait | --start-at-action 0.3,0,0,0,-0.3,-0.3]

    python -m op3mjx.train --algo trpo --list-keys      # every --set key with its type and default

Python API (what the sweep calls)::

    from op3mjx.train import RunConfig, run, load_policy, validate
    cfg = RunConfig(algo="ppo", preprocess="raw", terrain="flat", num_envs=2048, timesteps=10_000_000,
                    seed=0, out_dir="runs/x", algo_overrides=(("learning_rate", 1e-3),))
    validate(cfg)                    # all input checks, no env built, nothing compiled
    summary = run(cfg)               # train + evaluate + write out_dir; returns summary.json's content
    policy, env_config = load_policy("runs/x")   # policy(obs, key) -> (action, {}), deterministic

`--set` keys: a bare key (or `algo.<key>`) is a field of the algorithm's config dataclass
(`ALGORITHMS[algo].config_cls`); `env.<field>[.<field>]` an EnvConfig field (nested: `env.reward.forward`,
`env.sim.iterations`; preprocessing parameters: `env.preprocess_params.<field>`); `net.<field>` a
`NetworkConfig` field. Values are parsed by the field's type (tuples as comma lists, `none` for optional
fields, booleans as true/false). `terrain`, `preprocess` and `episode_steps` have their own flags.

`--randomize` turns on per-env domain randomisation (`op3mjx.randomize`: friction, link masses, servo kp and
damping, platform heights, IMU noise and bias) with `RandomizationConfig`'s default ranges, for every
algorithm (through brax's `randomization_fn`); `--set env.randomization.<field>=...` changes a range.
`--set env.scenario=NAME` trains in a robustness scenario (`op3mjx.scenarios.SCENARIOS`).

Run directory (`out_dir`)::

    config.json        everything needed to rerun (RunConfig, resolved algo/env/network configs, the CLI
                       line, versions, device, git commit) + one entry per session (fresh start / resume)
    metrics.csv        one row per progress call (env steps, time, steps/s, episode return, success,
                       reward terms ...); rewritten atomically; on resume rows past the checkpoint are dropped
    tb/                TensorBoard event files (tensorboardX), step = env steps
    checkpoints/       the algos loop's orbax checkpoints (exact resume; not for ppo_brax)
    params.msgpack     trained (normalizer, policy, value) params, flax msgpack of their state dict
    policy.json        what load_policy needs to rebuild the networks (obs/action size, network config,
                       env config)
    policy_check.npz   observations and the trained policy's deterministic actions on them (reload check)
    eval_record.npz    the final evaluation's episode 0, step by step (`EvalResult.episode_record_npz`)
    summary.json       written last, only when the run completed: timings, throughput, final eval

Every JSON/CSV/params file is written atomically (tmp + os.replace). Units: one env step = one gait step =
128 physics steps (`PHYSICS_STEPS_PER_ENV_STEP`).

Exit codes: 0 done; 2 bad input, out-dir conflict, corrupt or mismatched checkpoint (message on stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import importlib.metadata
import io
import json
import math
import numbers
import os
import platform
import shlex
import socket
import subprocess
import sys
import time
import types
import typing
from pathlib import Path
from typing import Any, Callable

import numpy as np

from op3mjx import env as env_lib
from op3mjx import preprocess as preprocess_lib
from op3mjx import gait, run_io, scene
from op3mjx.algos import ALGORITHMS, CheckpointError, CheckpointMismatchError
from op3mjx.algos.base import MIN_STD

FORMAT = "op3mjx.train/1"
PHYSICS_STEPS_PER_ENV_STEP = env_lib.WINDOW  # 128 physics steps per gait (env) step
EVAL_SEED = 2_024_06_01  # fixed eval seed: every run is evaluated on the same episode starts
LOOP_ALGOS = ("ppo", "a2c", "trpo")  # algorithms on the resumable shared loop (ppo_brax is brax's own)
CHECKPOINT_SUBDIR = "checkpoints"
MAX_CHECKPOINTS = 3
CONFIG_FILE, METRICS_FILE, SUMMARY_FILE = "config.json", "metrics.csv", "summary.json"
PREVIOUS_SUMMARY_FILE = "summary.previous.json"  # the summary of a complete run that --resume extends
PARAMS_FILE, POLICY_FILE, POLICY_CHECK_FILE, TB_DIR = "params.msgpack", "policy.json", "policy_check.npz", "tb"
EVAL_RECORD_FILE = "eval_record.npz"
ENV_FLAG_FIELDS = {"terrain": "--terrain", "preprocess": "--preprocess", "episode_steps": "--episode-steps"}

ACTIVATIONS = ("swish", "relu", "tanh", "elu", "gelu", "silu")

METRIC_COLUMNS = (
    "session", "env_steps", "update_step", "physics_steps", "timestamp", "session_time_s", "steps_per_s",
    "physics_steps_per_s", "source", "episodes", "episode_return", "episode_length", "success_rate",
    "fall_rate", "timeout_rate", "nonfinite_rate", "distance_m", "reward_forward", "reward_lateral",
    "reward_descent", "reward_acc_std", "reward_fall_remaining", "reward_success_bonus",
    "eval_episode_return", "eval_success_rate", "eval_distance_m",
)
REWARD_TERMS = env_lib.REWARD_TERMS


class RunConfigError(ValueError):
    """Bad input or an out-dir conflict, detected before anything is built or compiled (CLI exit code 2)."""


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """brax PPO networks (the same policy/value networks for every algorithm); brax's defaults."""

    policy_hidden_layer_sizes: tuple[int, ...] = (32, 32, 32, 32)
    value_hidden_layer_sizes: tuple[int, ...] = (256, 256, 256, 256, 256)
    activation: str = "swish"  # one of ACTIVATIONS (flax.linen functions)
    normalize_observations: bool = True  # running mean/std normaliser (part of the params)

    def __post_init__(self):
        for name in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes"):
            sizes = getattr(self, name)
            if not sizes or any(int(s) < 1 for s in sizes):
                raise ValueError(f"net.{name} must be a non-empty list of positive ints, got {sizes!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"net.activation must be one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One training run. Sizes: env steps (= gait steps); `checkpoint_every` in updates.

    algo_overrides: ((key, value), ...) fields of `ALGORITHMS[algo].config_cls`.
    env_overrides: ((key, value), ...) EnvConfig paths without the `env.` prefix (`step_length`,
      `reward.forward`, `preprocess_params.num_subwindows`).
    net_overrides: ((key, value), ...) NetworkConfig fields.
    Values may be typed or strings (parsed by the field's type).
    num_evals: progress points over training (brax's meaning: with train evals, one more at step 0);
      checkpoints are written at them when checkpoint_every is None.
    train_eval_envs: envs of brax's Evaluator run at each progress point during training (0: none; the
      learning curve then comes from the training episodes). ppo_brax always evaluates (with
      train_eval_envs or eval_episodes envs).
    eval_episodes / eval_seed: the final deterministic evaluation (`op3mjx.rollout.evaluate`).
    time_budget_s: the training loop stops (with a checkpoint) at its first stop after this many seconds and
      the run is then evaluated and saved as if complete, with `stopped_by_time_budget` in the summary;
      `--resume` continues it towards `timesteps`. Not part of the run's identity.
    init_from: a finished run dir (policy.json + params.msgpack) whose trained (normalizer, policy, value)
      params start this run instead of a fresh init: a warm start, for curriculum stages (e.g. `paper`, then
      `paper_x4`) or fine-tuning in a scenario. Same network and observation size required; optimiser state
      and step count start fresh. A resumed run continues from its checkpoint instead. Not for ppo_brax;
      not part of the run's identity.
    init_std: the exploration std (pre-tanh) the policy starts with, the same in every state
      (`algos.base.with_exploration_std`), of the warm start or of a fresh init (whose std is otherwise softplus(0) ~ 0.69,
      enough to topple the open-loop gait); None keeps the one it has. Not for ppo_brax; a resumed run
      continues from its checkpoint (so it is not part of the run's identity).
    init_action: the fresh policy starts at this mean action in every state (one value in (-1, 1) per
      `gait.POLICY_PARAM_NAMES`; all zeros is the default gait, `algos.base.with_constant_mean`) and learns
      adjustments from there (with init_std, a narrow exploration around it), e.g. at a constant gait found
      by search. Not with init_from or ppo_brax; not part of the run's identity.
    freeze_normalizer: the observation normaliser stays as the run starts (a warm start's statistics, e.g.
      a clone's of its teacher's states) instead of taking in every rollout: on-policy rollouts with
      exploration noise visit other states (falls), and their statistics move the clone's inputs (at 256
      envs the update alone cost a paper_x4 clone 16 of 128 crossings,
      results/warm_start/paper_x4_dagger3_ppo256_cpu/README.md). Part
      of the run's identity; needs normalize_observations; not ppo_brax.
    """

    algo: str
    preprocess: str
    terrain: str
    num_envs: int
    timesteps: int
    seed: int
    out_dir: str
    resume: bool = False
    algo_overrides: tuple[tuple[str, Any], ...] = ()
    env_overrides: tuple[tuple[str, Any], ...] = ()
    net_overrides: tuple[tuple[str, Any], ...] = ()
    episode_steps: int = env_lib.EnvConfig.episode_steps
    eval_episodes: int = 16
    checkpoint_every: int | None = None
    num_evals: int = 20
    train_eval_envs: int = 0
    eval_seed: int = EVAL_SEED
    randomize: bool = False  # per-env domain randomisation (op3mjx.randomize), default ranges
    time_budget_s: float | None = None  # stop training after this wall-clock (s, compile included); not ppo_brax
    init_from: str | None = None  # warm start from this finished run dir's params; not ppo_brax
    init_std: float | None = None  # the starting exploration std (pre-tanh); not ppo_brax
    init_action: tuple[float, ...] | None = None  # a fresh policy's constant mean action (zeros: default gait)
    freeze_normalizer: bool = False  # keep the start's observation normaliser fixed; not ppo_brax


@dataclasses.dataclass(frozen=True)
class Plan:
    """A validated RunConfig with everything resolved (no env built yet)."""

    config: RunConfig
    algo_config: Any
    env_config: env_lib.EnvConfig
    network: NetworkConfig
    num_devices: int
    steps_per_update: int  # env steps per update (num_envs x unroll_length)
    total_updates: int
    planned_env_steps: int  # env steps the run will have done at the end (>= timesteps)
    brax_num_evals: int | None  # ppo_brax: num_evals passed to brax


# ----------------------------------------------------------------------------------- typed values ---

def _is_union(hint) -> bool:
    return typing.get_origin(hint) is typing.Union or isinstance(hint, types.UnionType)


def _type_name(hint) -> str:
    return getattr(hint, "__name__", None) if not typing.get_args(hint) else str(hint).replace("typing.", "")


def convert(value: Any, hint: Any, name: str) -> Any:
    """`value` (typed, or a string from the command line) as type `hint`; ValueError names `name`."""
    original = value

    def fail(why=""):
        raise RunConfigError(f"{name}: cannot use {original!r} as {_type_name(hint) or hint}{why}")

    if hint is Any:
        if isinstance(value, str):
            try:
                return json.loads(value)
            except ValueError:
                return value
        return value
    if _is_union(hint):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
            if len(args) < len(typing.get_args(hint)):
                return None
            fail()
        for a in args:
            try:
                return convert(value, a, name)
            except RunConfigError:
                continue
        fail()
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if isinstance(value, str):
            text = value.strip().strip("()[]").strip()
            value = [v.strip() for v in text.split(",")] if text else []
        if not isinstance(value, (list, tuple)):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(v, args[0], name) for v in value)
        if len(args) != len(value):
            fail(f" (needs {len(args)} values)")
        return tuple(convert(v, a, name) for v, a in zip(value, args))
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, dict):
            return from_dict(hint, value, name)
        fail(f" (set its fields one by one: {name}.<field>)")
    if hint is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.strip().lower() in ("false", "0", "no", "off"):
            return False
        fail(" (use true or false)")
    if hint is int:
        if isinstance(value, (bool, np.bool_)):
            fail()
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    fail()
                value = f
        if isinstance(value, numbers.Real) and float(value).is_integer():
            return int(value)
        fail()
    if hint is float:
        if isinstance(value, (bool, np.bool_)):
            fail()
        if isinstance(value, numbers.Real):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                fail()
        fail()
    if hint is str:
        if isinstance(value, str):
            return value
        fail()
    return value


def from_dict(cls: type, data: dict, name: str = "") -> Any:
    """Dataclass `cls` from a (JSON) dict, converting every field by its type; unknown keys raise.
    Fields an old file lacks take `cls.LEGACY_FIELDS`' values where it has them (scene.SimConfig)."""
    hints = typing.get_type_hints(cls)
    data = {**getattr(cls, "LEGACY_FIELDS", {}), **data}
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise RunConfigError(f"unknown field(s) {unknown} for {cls.__name__}; valid: {sorted(hints)}")
    prefix = f"{name}." if name else ""
    kwargs = {k: convert(v, hints[k], prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {cls.__name__}: {e}") from e


def _field_keys(cls: type, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """[(dotted key, type, default)] of `cls`'s fields, nested dataclasses expanded."""
    hints, out = typing.get_type_hints(cls), []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(hints[f.name]):
            out += _field_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, hints[f.name], default))
    return out


def _apply_overrides(obj: Any, overrides: list[tuple[list[str], Any]], name: str) -> Any:
    """`obj` (a dataclass) with nested overrides ([path components], value) applied by type."""
    hints = typing.get_type_hints(type(obj))
    direct, nested = {}, {}
    for path, value in overrides:
        head = path[0]
        if head not in hints:
            valid = ", ".join(k for k, _, _ in _field_keys(type(obj), f"{name}."))
            raise RunConfigError(f"unknown key {name}.{'.'.join(path)}; valid keys: {valid}")
        if len(path) == 1:
            direct[head] = convert(value, hints[head], f"{name}.{head}")
        elif dataclasses.is_dataclass(hints[head]) or dataclasses.is_dataclass(getattr(obj, head)):
            nested.setdefault(head, []).append((path[1:], value))
        else:
            raise RunConfigError(f"{name}.{head} has no sub-fields (got {name}.{'.'.join(path)})")
    for head, sub in nested.items():
        direct[head] = _apply_overrides(direct.get(head, getattr(obj, head)), sub, f"{name}.{head}")
    try:
        return dataclasses.replace(obj, **direct)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {name} settings: {e}") from e


def _pairs(overrides: Any, what: str) -> list[tuple[str, Any]]:
    if isinstance(overrides, dict):
        overrides = list(overrides.items())
    out = []
    for item in overrides:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str) and item[0]):
            raise RunConfigError(f"{what} must be (key, value) pairs, got {item!r}")
        out.append((item[0], item[1]))
    return out


def _preprocessor_class(name: str) -> type:
    return type(preprocess_lib.make_preprocessor(name))


def _resolve_env(cfg: RunConfig) -> env_lib.EnvConfig:
    from op3mjx.randomize import RandomizationConfig
    base = env_lib.EnvConfig(terrain=cfg.terrain, preprocess=cfg.preprocess, episode_steps=cfg.episode_steps,
                             randomization=RandomizationConfig() if cfg.randomize else None)
    pre_params = {}
    plain = []
    pre_cls = _preprocessor_class(cfg.preprocess)
    pre_hints = typing.get_type_hints(pre_cls)
    for key, value in _pairs(cfg.env_overrides, "env_overrides"):
        key = key[4:] if key.startswith("env.") else key
        path = key.split(".")
        if path[0] in ENV_FLAG_FIELDS:
            raise RunConfigError(f"env.{path[0]} is set by {ENV_FLAG_FIELDS[path[0]]}, not --set")
        if path[0] == "preprocess_params":
            if len(path) != 2 or path[1] not in pre_hints:
                raise RunConfigError(
                    f"unknown key env.{key} for preprocessing {cfg.preprocess!r}; valid: "
                    + ", ".join(f"env.preprocess_params.{k}" for k in pre_hints))
            pre_params[path[1]] = convert(value, pre_hints[path[1]], f"env.{key}")
        else:
            plain.append((path, value))
    env_cfg = _apply_overrides(base, plain, "env")
    if pre_params:
        try:
            preprocess_lib.make_preprocessor(cfg.preprocess, **pre_params)
        except (TypeError, ValueError) as e:
            raise RunConfigError(f"invalid preprocessing parameters for {cfg.preprocess!r}: {e}") from e
        env_cfg = dataclasses.replace(env_cfg, preprocess_params=tuple(sorted(pre_params.items())))
    return env_cfg


# ----------------------------------------------------------------------------------- validation ---

def _check_int(name: str, flag: str, value: Any, minimum: int, optional: bool = False) -> int | None:
    if optional and value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise RunConfigError(f"{name} ({flag}) must be {what}, got {value!r}")
    return int(value)


def _choice(name: str, flag: str, value: Any, valid) -> str:
    if value not in valid:
        raise RunConfigError(f"unknown {name} {value!r} ({flag}); valid choices: {', '.join(valid)}")
    return value


def _validate_ppo_brax(acfg, num_envs: int, ndev: int) -> None:
    from op3mjx.algos import base
    try:
        base.check_positive(learning_rate=acfg.learning_rate, num_minibatches=acfg.num_minibatches,
                            num_updates_per_batch=acfg.num_updates_per_batch, unroll_length=acfg.unroll_length,
                            clipping_epsilon=acfg.clipping_epsilon, reward_scaling=acfg.reward_scaling)
        base.check_unit_interval(discounting=acfg.discounting, gae_lambda=acfg.gae_lambda)
        base.check_nonnegative(entropy_cost=acfg.entropy_cost, vf_loss_coefficient=acfg.vf_loss_coefficient)
        if acfg.max_grad_norm is not None:
            base.check_positive(max_grad_norm=acfg.max_grad_norm)
        if acfg.batch_size is not None:
            base.check_positive(batch_size=acfg.batch_size)
    except ValueError as e:
        raise RunConfigError(f"ppo_brax: {e}") from e
    batch = acfg.batch_size
    if batch is None:
        if num_envs % acfg.num_minibatches:
            raise RunConfigError(f"ppo_brax: num_envs={num_envs} must be divisible by num_minibatches="
                                 f"{acfg.num_minibatches} (or set batch_size)")
        batch = num_envs // acfg.num_minibatches
    if (batch * acfg.num_minibatches) % num_envs:
        raise RunConfigError(f"ppo_brax: batch_size x num_minibatches = {batch} x {acfg.num_minibatches} "
                             f"must be divisible by num_envs={num_envs}")
    if batch % ndev:
        raise RunConfigError(f"ppo_brax: batch_size={batch} must be divisible by the device count ({ndev})")


def validate(config: RunConfig) -> Plan:
    """All input checks (nothing is built or compiled); returns the resolved Plan or raises RunConfigError."""
    import jax

    if not isinstance(config, RunConfig):
        raise RunConfigError(f"expected a RunConfig, got {type(config).__name__}")
    cfg = config
    algo = _choice("algorithm", "--algo", cfg.algo, tuple(ALGORITHMS))
    _choice("preprocessing", "--preprocess", cfg.preprocess, preprocess_lib.PREPROCESSINGS)
    _choice("terrain", "--terrain", cfg.terrain, tuple(scene.TERRAIN_PRESETS))
    num_envs = _check_int("num_envs", "--num-envs", cfg.num_envs, 1)
    timesteps = _check_int("timesteps", "--timesteps", cfg.timesteps, 1)
    seed = _check_int("seed", "--seed", cfg.seed, 0)
    episode_steps = _check_int("episode_steps", "--episode-steps", cfg.episode_steps, 1)
    eval_episodes = _check_int("eval_episodes", "--eval-episodes", cfg.eval_episodes, 1)
    checkpoint_every = _check_int("checkpoint_every", "--checkpoint-every", cfg.checkpoint_every, 1, optional=True)
    num_evals = _check_int("num_evals", "--num-evals", cfg.num_evals, 1)
    train_eval_envs = _check_int("train_eval_envs", "--train-eval-envs", cfg.train_eval_envs, 0)
    eval_seed = _check_int("eval_seed", "--eval-seed", cfg.eval_seed, 0)
    if not isinstance(cfg.out_dir, (str, os.PathLike)) or not str(cfg.out_dir):
        raise RunConfigError("out_dir (--out) must be a non-empty path")
    if not isinstance(cfg.resume, bool):
        raise RunConfigError(f"resume must be a bool, got {cfg.resume!r}")
    if not isinstance(cfg.randomize, bool):
        raise RunConfigError(f"randomize must be a bool, got {cfg.randomize!r}")
    budget = cfg.time_budget_s
    if budget is not None and (isinstance(budget, bool) or not isinstance(budget, numbers.Real)
                               or not math.isfinite(budget) or budget <= 0):
        raise RunConfigError(f"time_budget_s (--time-budget) must be a positive number of seconds, got {budget!r}")
    if budget is not None and algo not in LOOP_ALGOS:
        raise RunConfigError(f"--time-budget needs one of our training loops ({', '.join(LOOP_ALGOS)}); "
                             f"brax's ppo.train ({algo}) cannot stop early")

    if cfg.init_from is not None:
        if not isinstance(cfg.init_from, (str, os.PathLike)) or not str(cfg.init_from):
            raise RunConfigError("init_from (--init-from) must be a non-empty path")
        if algo not in LOOP_ALGOS:
            raise RunConfigError(f"--init-from needs one of our training loops ({', '.join(LOOP_ALGOS)}), "
                                 f"not {algo}")
    if cfg.init_std is not None:
        if algo not in LOOP_ALGOS:
            raise RunConfigError(f"--init-std needs one of our training loops ({', '.join(LOOP_ALGOS)}), not {algo}")
        if not isinstance(cfg.init_std, numbers.Real) or not MIN_STD < cfg.init_std < 100:
            raise RunConfigError(f"init_std (--init-std) must be a number in ({MIN_STD}, 100), got {cfg.init_std!r}")
    if cfg.freeze_normalizer is not False:
        if cfg.freeze_normalizer is not True:
            raise RunConfigError(f"freeze_normalizer must be true or false, got {cfg.freeze_normalizer!r}")
        if algo not in LOOP_ALGOS:
            raise RunConfigError(f"--freeze-normalizer needs one of our training loops ({', '.join(LOOP_ALGOS)}), "
                                 f"not {algo}")
    if cfg.init_action is not None:
        names = gait.POLICY_PARAM_NAMES
        if (not isinstance(cfg.init_action, tuple) or len(cfg.init_action) != len(names)
                or not all(isinstance(v, numbers.Real) and -1 < v < 1 for v in cfg.init_action)):
            raise RunConfigError(f"init_action (--start-at-action) must be {len(names)} numbers in (-1, 1), one "
                                 f"per {', '.join(names)}; got {cfg.init_action!r}")
        if cfg.init_from is not None or algo not in LOOP_ALGOS:
            raise RunConfigError("--start-at-default-gait / --start-at-action start a fresh policy of one of our "
                                 f"training loops ({', '.join(LOOP_ALGOS)}); not with --init-from or ppo_brax")

    # algorithm hyperparameters
    config_cls = ALGORITHMS[algo].config_cls
    hints = typing.get_type_hints(config_cls)
    algo_kwargs = {}
    for key, value in _pairs(cfg.algo_overrides, "algo_overrides"):
        key = key[5:] if key.startswith("algo.") else key
        if key not in hints:
            env_keys = {k for k, _, _ in _field_keys(env_lib.EnvConfig)}
            hint = f" (did you mean env.{key}?)" if key in env_keys else ""
            raise RunConfigError(f"unknown {algo} hyperparameter {key!r}{hint}; valid keys: "
                                 f"{', '.join(sorted(hints))}; env.<EnvConfig field> and net.<NetworkConfig "
                                 "field> are also accepted (see --list-keys)")
        algo_kwargs[key] = convert(value, hints[key], key)
    try:
        algo_config = config_cls(**algo_kwargs)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {algo} hyperparameters: {e}") from e

    net = _apply_overrides(NetworkConfig(), [(k[4:].split(".") if k.startswith("net.") else k.split("."), v)
                                             for k, v in _pairs(cfg.net_overrides, "net_overrides")], "net")
    if cfg.freeze_normalizer and not net.normalize_observations:
        raise RunConfigError("--freeze-normalizer needs the observation normaliser (net.normalize_observations=true)")
    try:
        env_config = _resolve_env(cfg)
    except RunConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise RunConfigError(str(e)) from e

    # sizes (what loop.train / brax check, done here before any env is built)
    ndev = jax.local_device_count()
    if num_envs % ndev:
        raise RunConfigError(f"num_envs={num_envs} (--num-envs) is not divisible by the number of devices "
                             f"({ndev}); each device must get the same number of envs")
    unroll = algo_config.unroll_length
    steps_per_update = num_envs * unroll
    brax_num_evals = None
    if algo in LOOP_ALGOS:
        from op3mjx.algos import loop
        try:
            loop.ALGORITHM_SPECS[algo].validate(algo_config, num_envs // ndev, unroll)
        except ValueError as e:
            raise RunConfigError(f"{algo}: {e}") from e
        total_updates = math.ceil(timesteps / steps_per_update)
        planned = total_updates * steps_per_update
    else:  # ppo_brax: brax runs num_evals - 1 epochs of ceil(T / ((num_evals - 1) * spu)) updates
        _validate_ppo_brax(algo_config, num_envs, ndev)
        batch = algo_config.batch_size or num_envs // algo_config.num_minibatches
        steps_per_update = batch * algo_config.num_minibatches * unroll
        brax_num_evals = max(2, min(num_evals, math.ceil(timesteps / steps_per_update) + 1))
        epochs = brax_num_evals - 1
        total_updates = epochs * math.ceil(timesteps / (epochs * steps_per_update))
        planned = total_updates * steps_per_update

    if cfg.init_from is not None:
        _check_init_from(Path(cfg.init_from), net, env_lib.observation_size(env_config))

    normalized = dataclasses.replace(
        cfg, out_dir=str(cfg.out_dir), init_from=None if cfg.init_from is None else str(cfg.init_from), num_envs=num_envs, timesteps=timesteps, seed=seed,
        episode_steps=episode_steps, eval_episodes=eval_episodes, checkpoint_every=checkpoint_every,
        num_evals=num_evals, train_eval_envs=train_eval_envs, eval_seed=eval_seed,
        algo_overrides=tuple(sorted(algo_kwargs.items())),
        env_overrides=tuple((k[4:] if k.startswith("env.") else k, v) for k, v in _pairs(cfg.env_overrides, "")),
        net_overrides=tuple((k[4:] if k.startswith("net.") else k, v) for k, v in _pairs(cfg.net_overrides, "")))
    return Plan(config=normalized, algo_config=algo_config, env_config=env_config, network=net,
                num_devices=ndev, steps_per_update=steps_per_update, total_updates=total_updates,
                planned_env_steps=planned, brax_num_evals=brax_num_evals)


def _check_init_from(run_dir: Path, network: NetworkConfig, obs_size: int) -> None:
    """--init-from must name a finished run whose params fit this run's networks (checked on policy.json)."""
    for name in (POLICY_FILE, PARAMS_FILE):
        if not (run_dir / name).is_file():
            raise RunConfigError(f"--init-from {run_dir}: {name} not found (a finished op3mjx.train run dir "
                                 "is needed: params are written when training ends)")
    try:
        info = run_io.read_json(run_dir / POLICY_FILE)
        theirs = from_dict(NetworkConfig, info["network"], "net")
        their_obs, their_act = int(info["observation_size"]), int(info["action_size"])
    except (ValueError, KeyError, TypeError) as e:
        raise RunConfigError(f"--init-from {run_dir}: unreadable {POLICY_FILE} ({e})") from e
    differ = [f"{k} {a!r} there, {b!r} here" for k, a, b in (
        ("network", theirs, network), ("observation size", their_obs, obs_size),
        ("action size", their_act, len(gait.POLICY_PARAM_NAMES))) if a != b]
    if differ:
        raise RunConfigError(f"--init-from {run_dir}: its params do not fit this run (" + "; ".join(differ) + ")")


# ----------------------------------------------------------------------------------- run directory ---

def _identity(plan: Plan) -> dict:
    """What must match for a resume to continue the same run (JSON form)."""
    c = plan.config
    return run_io.jsonable({
        "algo": c.algo, "preprocess": c.preprocess, "terrain": c.terrain, "num_envs": c.num_envs,
        "seed": c.seed, "episode_steps": c.episode_steps, "algo_config": plan.algo_config,
        "env_config": plan.env_config, "network": plan.network, "freeze_normalizer": c.freeze_normalizer,
    })


def _sim_changes(there: scene.SimConfig, here: scene.SimConfig) -> str:
    """'iterations 2 there, 1 here; ...' for the SimConfig fields that differ."""
    return "; ".join(f"{f.name} {getattr(there, f.name)!r} there, {getattr(here, f.name)!r} here"
                     for f in dataclasses.fields(here) if getattr(there, f.name) != getattr(here, f.name))


def _with_legacy_fields(identity: dict) -> dict:
    """A stored identity with the sim fields it predates at the values it ran with (SimConfig.LEGACY_FIELDS)."""
    sim = identity.get("env_config", {}).get("sim")
    if not isinstance(sim, dict):
        return identity
    return {**identity, "env_config": {**identity["env_config"], "sim": {**scene.SimConfig.LEGACY_FIELDS, **sim}}}


def _flatten(d: Any, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _checkpoint_steps(ckpt_dir: Path) -> list[int]:
    if not ckpt_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit())


@dataclasses.dataclass
class _DirState:
    previous: dict | None  # the stored config.json
    start_update: int
    start_env_steps: int
    complete_summary: dict | None  # summary.json of an already complete, identical run


def _inspect_out_dir(plan: Plan) -> _DirState:
    """Checks `out_dir` against the plan (fresh / resume / conflict); raises RunConfigError on conflicts."""
    cfg, out = plan.config, Path(plan.config.out_dir)
    if out.exists() and not out.is_dir():
        raise RunConfigError(f"--out {out} exists and is not a directory")
    previous = None
    if (out / CONFIG_FILE).is_file():
        try:
            previous = run_io.read_json(out / CONFIG_FILE)
            if previous.get("format") != FORMAT:
                raise ValueError(f"format {previous.get('format')!r}")
        except (OSError, ValueError, AttributeError) as e:
            raise RunConfigError(f"{out / CONFIG_FILE} is not a readable op3mjx.train config ({e}); "
                                 "use another --out") from e
        old = _flatten(_with_legacy_fields(previous.get("identity", {})))
        new = _flatten(_identity(plan))
        diffs = [f"{k}: {old[k]!r} in the run dir, {new[k]!r} now" for k in sorted(new) if k in old and old[k] != new[k]]
        if diffs:
            raise RunConfigError(f"{out} holds a run with a different config ({'; '.join(diffs)}); "
                                 "use another --out for a different config")
    steps = _checkpoint_steps(out / CHECKPOINT_SUBDIR)
    if not cfg.resume:
        if steps:
            raise RunConfigError(f"{out} already holds checkpoints (latest update {steps[-1]}); pass --resume "
                                 "to continue that run, or use another --out (nothing is overwritten)")
        if previous is not None:
            raise RunConfigError(f"{out} already holds a run ({CONFIG_FILE}); pass --resume to continue it, "
                                 "or use another --out (nothing is overwritten)")
        return _DirState(None, 0, 0, None)
    summary = None
    if previous is not None and (out / SUMMARY_FILE).is_file():
        try:
            summary = run_io.read_json(out / SUMMARY_FILE)
        except (OSError, ValueError):
            summary = None
    if cfg.algo not in LOOP_ALGOS:
        if summary is not None and summary.get("requested_timesteps") == cfg.timesteps:
            return _DirState(previous, 0, 0, summary)
        if previous is not None:
            raise RunConfigError(f"{out} holds an unfinished {cfg.algo} run and {cfg.algo} cannot resume "
                                 "(brax's ppo.train has no exact resume); use --algo ppo for resumable runs, "
                                 "or another --out")
        return _DirState(None, 0, 0, None)
    if not steps:
        return _DirState(previous, 0, 0, None)
    from op3mjx.algos import checkpoint as ckpt_lib
    checkpointer = ckpt_lib.Checkpointer(str(out / CHECKPOINT_SUBDIR), MAX_CHECKPOINTS)
    try:
        latest = checkpointer.latest_step()
        # CheckpointError if unreadable: surfaced before anything is built or compiled
        meta = None if latest is None else checkpointer.read_meta(latest)
    finally:
        if hasattr(checkpointer, "close"):
            checkpointer.close()
    if latest is None:
        return _DirState(previous, 0, 0, None)
    if meta.get("algorithm") != cfg.algo:
        raise CheckpointMismatchError(f"checkpoint {out / CHECKPOINT_SUBDIR / str(latest)} was written by "
                                      f"{meta.get('algorithm')!r}, this run is {cfg.algo!r}")
    env_steps = int(meta.get("env_steps", latest * plan.steps_per_update))
    if latest > plan.total_updates:
        raise RunConfigError(f"the latest checkpoint in {out} is at update {latest} ({env_steps} env steps), "
                             f"beyond the requested --timesteps {cfg.timesteps} ({plan.total_updates} updates)")
    if summary is not None and latest == plan.total_updates and summary.get("requested_timesteps") == cfg.timesteps:
        return _DirState(previous, latest, env_steps, summary)
    return _DirState(previous, latest, env_steps, None)


def _git_commit() -> dict:
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return {"commit": commit or None, "dirty": bool(dirty)}
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}


def environment_info() -> dict:
    """Versions of the stack and the device(s) jax uses."""
    import jax

    versions = {"python": platform.python_version()}
    for pkg in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint",
                "numpy", "tensorboardX", "jax-cuda12-plugin"):
        try:
            versions[pkg] = importlib.metadata.version(pkg)
        except importlib.metadata.PackageNotFoundError:
            pass
    devices = jax.local_devices()
    return {
        "versions": versions,
        "device": {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices),
                   "backend": jax.default_backend()},
        "host": socket.gethostname(),
        "git": _git_commit(),
    }


def to_argv(config: RunConfig) -> list[str]:
    """The CLI arguments that reproduce `config`."""
    c = config
    argv = ["--algo", c.algo, "--preprocess", c.preprocess, "--terrain", c.terrain, "--num-envs", str(c.num_envs),
            "--timesteps", str(c.timesteps), "--seed", str(c.seed), "--out", str(c.out_dir),
            "--episode-steps", str(c.episode_steps), "--eval-episodes", str(c.eval_episodes),
            "--num-evals", str(c.num_evals), "--train-eval-envs", str(c.train_eval_envs),
            "--eval-seed", str(c.eval_seed)]
    if c.checkpoint_every is not None:
        argv += ["--checkpoint-every", str(c.checkpoint_every)]
    for prefix, pairs in (("", c.algo_overrides), ("env.", c.env_overrides), ("net.", c.net_overrides)):
        for k, v in pairs:
            argv += ["--set", f"{prefix}{k}={_cli_value(v)}"]
    if c.randomize:
        argv.append("--randomize")
    if c.time_budget_s is not None:
        argv += ["--time-budget", repr(float(c.time_budget_s))]
    if c.init_from is not None:
        argv += ["--init-from", str(c.init_from)]
    if c.init_std is not None:
        argv += ["--init-std", repr(float(c.init_std))]
    if c.freeze_normalizer:
        argv.append("--freeze-normalizer")
    if c.init_action is not None and not any(c.init_action):
        argv.append("--start-at-default-gait")
    elif c.init_action is not None:
        argv += ["--start-at-action", ",".join(repr(float(v)) for v in c.init_action)]
    if c.resume:
        argv.append("--resume")
    return argv


def _cli_value(v: Any) -> str:
    if v is None:
        return "none"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return ",".join(_cli_value(x) for x in v)
    return str(v)


# ----------------------------------------------------------------------------------- networks ---

def _activation(name: str):
    from flax import linen
    return getattr(linen, name)


def network_factory(network: NetworkConfig) -> Callable:
    """`(obs_size, action_size, preprocess_observations_fn) -> PPONetworks` for `network`."""
    from brax.training.agents.ppo import networks as ppo_networks
    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(network.policy_hidden_layer_sizes),
                             value_hidden_layer_sizes=tuple(network.value_hidden_layer_sizes),
                             activation=_activation(network.activation))


def build_networks(network: NetworkConfig, obs_size: int, action_size: int):
    """brax PPONetworks of `network` for (obs_size,) observations and action_size actions."""
    from brax.training.acme import running_statistics
    from brax.training import types as brax_types
    normalize = running_statistics.normalize if network.normalize_observations else brax_types.identity_observation_preprocessor
    return network_factory(network)((obs_size,), action_size, preprocess_observations_fn=normalize)


def params_template(networks, obs_size: int):
    """Freshly initialised (normalizer, policy, value) params of `networks` (seed 0): the layout of params.msgpack."""
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics, specs
    key = jax.random.PRNGKey(0)
    return (running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32"))),
            networks.policy_network.init(key), networks.value_network.init(key))


def serialize_params(params) -> bytes:
    import jax
    from flax import serialization
    return serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(params)))


def write_params(out: Path, params, algo: str, env_steps: int, network: NetworkConfig,
                 env_config: env_lib.EnvConfig, obs_size: int, action_size: int) -> None:
    """params.msgpack + policy.json in `out`: what `load_run` (and `--init-from`, `op3mjx.export`) read."""
    run_io.atomic_write_bytes(out / PARAMS_FILE, serialize_params(params))
    run_io.write_json(out / POLICY_FILE, {
        "format": FORMAT, "algo": algo, "env_steps": env_steps, "observation_size": obs_size,
        "action_size": action_size, "network": network, "env_config": env_config,
        "params_file": PARAMS_FILE, "params_layout": "(normalizer_params, policy_params, value_params) state dict",
    })


@functools.lru_cache(maxsize=None)
def deterministic_policy(make_policy: Callable) -> Callable:
    """`policy(params, obs, key)` of brax's `make_policy`; params: (normalizer_params, policy_params)."""
    return lambda params, obs, key: make_policy(params, deterministic=True)(obs, key)


def default_gait_policy(network: NetworkConfig, obs_size: int, action_size: int) -> tuple[Callable, Any]:
    """`(policy(params, obs, key), params)`: the policy network of `network` with its weights zeroed, so
    every action is exactly 0 (the default gait), evaluated by the same compiled program as a trained policy."""
    import jax
    from brax.training.agents.ppo import networks as ppo_networks
    networks = build_networks(network, obs_size, action_size)
    normalizer, policy_params, _ = params_template(networks, obs_size)
    zeros = jax.tree_util.tree_map(np.zeros_like, jax.device_get(policy_params))
    return deterministic_policy(ppo_networks.make_inference_fn(networks)), (jax.device_get(normalizer), zeros)


def policy_actions(inference_fn: Callable, obs: np.ndarray) -> np.ndarray:
    """Deterministic actions of `inference_fn` on a batch of observations (the reload check).

    Computed at full float32 matmul precision: on GPUs jax's default (TF32) moves actions by ~4e-3,
    which the exported float32 numpy policy would then fail to reproduce."""
    import jax
    with jax.default_matmul_precision("highest"):
        act = jax.jit(lambda o: inference_fn(o, jax.random.PRNGKey(0))[0])
        return np.asarray(act(np.asarray(obs, np.float32)))


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    make_policy: Callable  # brax make_policy(params, deterministic=False)
    params: Any  # (normalizer_params, policy_params, value_params)
    env_config: env_lib.EnvConfig
    network: NetworkConfig
    observation_size: int
    action_size: int
    info: dict  # policy.json


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Rebuilds the networks of a run dir and loads its trained params."""
    from brax.training.agents.ppo import networks as ppo_networks
    from flax import serialization

    run_dir = Path(run_dir)
    for name in (POLICY_FILE, PARAMS_FILE):
        if not (run_dir / name).is_file():
            raise FileNotFoundError(f"{run_dir / name} not found: not a finished op3mjx.train run dir "
                                    "(params are written when training ends)")
    info = run_io.read_json(run_dir / POLICY_FILE)
    network = from_dict(NetworkConfig, info["network"], "net")
    env_config = from_dict(env_lib.EnvConfig, info["env_config"], "env")
    obs_size, action_size = int(info["observation_size"]), int(info["action_size"])
    networks = build_networks(network, obs_size, action_size)
    state = serialization.msgpack_restore((run_dir / PARAMS_FILE).read_bytes())
    params = serialization.from_state_dict(params_template(networks, obs_size), state)
    return LoadedRun(ppo_networks.make_inference_fn(networks), params, env_config, network, obs_size,
                     action_size, info)


def load_policy(run_dir: str | os.PathLike) -> tuple[Callable, env_lib.EnvConfig]:
    """(inference_fn, env_config) of a run dir: `inference_fn(obs, key) -> (action, {})`, deterministic,
    jitted; use with `op3mjx.rollout.evaluate(env_lib.OP3Env(env_config), inference_fn, ...)`."""
    import jax
    loaded = load_run(run_dir)
    return jax.jit(loaded.make_policy(loaded.params, deterministic=True)), loaded.env_config


# ----------------------------------------------------------------------------------- env adapter ---

FIRST_INFO_KEY = "op3mjx_first_info"


class PackedState:
    """A pytree (e.g. mjx.Data) stored without its zero-size leaves; their shapes/dtypes are static aux data.

    mjx.Data of the OP3 has 16 zero-size arrays (act, mocap_pos, eq_active, ten_* ...): orbax refuses to
    save zero-size arrays ("Cannot save arrays with zero size") and the loop's host reshape
    `reshape((-1,) + shape[2:])` cannot infer -1 for them, so the training loop could not start or
    checkpoint an OP3 run. Packing drops them from the env state the loop sees; `unpack` rebuilds them (zeros:
    they hold no data, so it is exact).
    """

    def __init__(self, leaves, treedef, empty):
        self.leaves, self.treedef, self.empty = list(leaves), treedef, empty

    @classmethod
    def pack(cls, tree) -> "PackedState":
        import jax
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        empty = tuple((i, tuple(x.shape), np.dtype(x.dtype).name) for i, x in enumerate(leaves) if x.size == 0)
        drop = {i for i, _, _ in empty}
        return cls([x for i, x in enumerate(leaves) if i not in drop], treedef, empty)

    def unpack(self):
        import jax
        import jax.numpy as jnp
        kept, empty = iter(self.leaves), {i: (shape, dtype) for i, shape, dtype in self.empty}
        leaves = [jnp.zeros(*empty[i]) if i in empty else next(kept) for i in range(self.treedef.num_leaves)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def tree_flatten(self):
        return tuple(self.leaves), (self.treedef, self.empty)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(leaves, *aux)


def _register_packed_state():
    import jax
    try:
        jax.tree_util.register_pytree_node_class(PackedState)
    except ValueError:  # already registered (module reloaded)
        pass


_register_packed_state()


def randomization_fn(environment) -> Callable | None:
    """brax-style `randomization_fn` for the env's `EnvConfig.randomization` (None: no model randomisation)."""
    from op3mjx import randomize
    config = environment.config.randomization
    if config is None or not config.randomizes_model:
        return None
    return randomize.make_randomization_fn(environment.mj_model, config)


def training_env(environment):
    """`environment` adapted for brax's training wrappers (what loop.train / ppo_brax get).

    Four workarounds, all in this innermost wrapper around the un-batched env:

    1. Episode info on auto-reset: brax's AutoResetWrapper (used by loop.train and brax's ppo.train)
       restores only `pipeline_state` and `obs` of the first state when an episode ends, but OP3Env keeps
       episode state in `state.info` (phase, gait_step, last_x, start_x, gait, acc_window, the balls'
       launch state), which would otherwise carry over from the finished episode (OP3Env.step takes its
       clock and progress origin from the restored physics state; the balls' ages and next ball would
       still be the old episode's). The wrapper stores the reset info and restores it at the first step of every episode,
       recognised by EpisodeWrapper's step counter being 0 (AutoReset zeroes it for envs that were done; on
       the very first step this restores the same values). Assumes action_repeat = 1 (what run() uses).
       So, as in brax generally, every episode of an env replays that env's first reset: its start offset,
       IMU bias and vibration signal are drawn once per env (num_envs distinct draws per run), not per
       episode.
    2. `pipeline_state` is a PackedState (no zero-size arrays; see there).
    3. Metrics added by outer wrappers: OP3Env.step returns a new metrics dict, dropping keys a wrapper put in
       (brax's EvalWrapper adds 'reward' at reset), so brax's Evaluator (ppo_brax, train evals) fails with
       "scan body function carry input and carry output must have the same pytree structure". The wrapper
       keeps the incoming keys (the env's own values win; EvalWrapper then overwrites 'reward').
    4. Domain randomisation: brax's DomainRandomizationVmapWrapper swaps in each env's model on
       `env.unwrapped` and calls ITS reset/step, which would skip this wrapper; so this wrapper is its own
       `unwrapped` and forwards `sys` to the env. The info rng is not restored at an episode start, so
       per-step random draws (ball launches, IMU noise) differ between an env's episodes.
    """
    import jax.numpy as jnp
    from brax.envs.base import Wrapper

    class TrainingEnv(Wrapper):
        @property
        def unwrapped(self):
            return self

        @property
        def sys(self):
            return self.env.sys

        @sys.setter
        def sys(self, value):
            self.env.sys = value

        def reset(self, rng):
            state = self.env.reset(rng)
            state.info[FIRST_INFO_KEY] = dict(state.info)
            return state.replace(pipeline_state=PackedState.pack(state.pipeline_state))

        def step(self, state, action):
            info = dict(state.info)
            steps = info.get("steps")
            if steps is not None:
                new_episode = steps == 0
                info.update({k: jnp.where(new_episode, v, info[k]) for k, v in info[FIRST_INFO_KEY].items()
                             if k != "rng"})
            state = state.replace(pipeline_state=state.pipeline_state.unpack(), info=info)
            out = self.env.step(state, action)
            metrics = {**state.metrics, **out.metrics}  # keep metrics added by outer wrappers (see 3.)
            return out.replace(pipeline_state=PackedState.pack(out.pipeline_state), metrics=metrics)

    return TrainingEnv(environment)


# ----------------------------------------------------------------------------------- metrics ---

def _finite(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _metrics_row(metrics: dict, env_steps: int, plan: Plan, session: int, session_time: float,
                 sps: float | None) -> dict:
    m = metrics
    row = {"session": session, "env_steps": int(env_steps),
           "update_step": int(m.get("update_step", env_steps // plan.steps_per_update)),
           "physics_steps": int(env_steps) * PHYSICS_STEPS_PER_ENV_STEP, "timestamp": round(time.time(), 3),
           "session_time_s": session_time, "steps_per_s": sps,
           "physics_steps_per_s": None if sps is None else sps * PHYSICS_STEPS_PER_ENV_STEP}
    episodes = _finite(m.get("training/episodes"))
    if plan.config.algo in LOOP_ALGOS:  # means over the training episodes that ended since the last report
        row.update(source="train", episodes=episodes or 0.0)
    if plan.config.algo in LOOP_ALGOS and episodes:
        p = "training/episode_"
        row.update(episode_return=_finite(m.get(p + "sum_reward")),
                   episode_length=_finite(m.get(p + "length")), success_rate=_finite(m.get(p + "success")),
                   fall_rate=_finite(m.get(p + "fell")), timeout_rate=_finite(m.get(p + "timeout")),
                   nonfinite_rate=_finite(m.get(p + "nonfinite")), distance_m=_finite(m.get(p + "distance")),
                   **{f"reward_{t}": _finite(m.get(p + t)) for t in REWARD_TERMS})
    elif plan.config.algo not in LOOP_ALGOS and "eval/episode_reward" in m:  # ppo_brax: brax's evaluator
        p = "eval/episode_"
        row.update(source="eval", episodes=None, episode_return=_finite(m.get(p + "reward")),
                   episode_length=_finite(m.get("eval/avg_episode_length")),
                   success_rate=_finite(m.get(p + "success")), fall_rate=_finite(m.get(p + "fell")),
                   timeout_rate=_finite(m.get(p + "timeout")), nonfinite_rate=_finite(m.get(p + "nonfinite")),
                   distance_m=_finite(m.get(p + "distance")),
                   **{f"reward_{t}": _finite(m.get(p + t)) for t in REWARD_TERMS})
    if "eval/episode_reward" in m:  # brax's evaluator (ppo_brax, or --train-eval-envs > 0)
        row.update(eval_episode_return=_finite(m["eval/episode_reward"]),
                   eval_success_rate=_finite(m.get("eval/episode_success")),
                   eval_distance_m=_finite(m.get("eval/episode_distance")))
    return row


_TB_SKIP = ("acc_sum_", "acc_sq_sum_", "acc_count")


class _Reporter:
    """progress_fn of the training loop: metrics.csv, TensorBoard, tqdm bar, timings."""

    def __init__(self, plan: Plan, out: Path, session: int, rows: list[dict], start_env_steps: int,
                 t0: float, progress: bool, tb_purge_step: int | None):
        from tensorboardX import SummaryWriter

        self.plan, self.out, self.session, self.rows = plan, out, session, rows
        self.start_env_steps, self.t0 = start_env_steps, t0
        self.calls: list[tuple[float, int]] = []  # (time, env steps) of reports after training started
        self.last_env_steps = start_env_steps
        self.tb = SummaryWriter(logdir=str(out / TB_DIR), purge_step=tb_purge_step, flush_secs=30)
        self.bar = None
        if progress:
            from tqdm import tqdm
            c = plan.config
            self.bar = tqdm(total=plan.planned_env_steps, initial=start_env_steps, unit="step", unit_scale=True,
                            desc=f"{c.algo}/{c.preprocess}/{c.terrain}", dynamic_ncols=True, file=sys.stderr,
                            smoothing=0.3)
            self.bar.set_postfix_str("compiling...")

    def __call__(self, env_steps: int, metrics: dict) -> None:
        now, env_steps = time.time(), int(env_steps)
        sps = _finite(metrics.get("training/sps"))
        if sps is None and self.calls and env_steps > self.calls[-1][1]:
            sps = (env_steps - self.calls[-1][1]) / max(now - self.calls[-1][0], 1e-9)
        if env_steps > self.start_env_steps:
            self.calls.append((now, env_steps))
        row = _metrics_row(metrics, env_steps, self.plan, self.session, now - self.t0, sps)
        self.rows.append(row)
        run_io.write_csv(self.out / METRICS_FILE, METRIC_COLUMNS, self.rows)
        for k, v in metrics.items():
            x = _finite(v)
            if x is not None and not any(s in k for s in _TB_SKIP) and not isinstance(v, bool):
                self.tb.add_scalar(k, x, env_steps)
        for k in ("episode_return", "success_rate", "distance_m", "physics_steps_per_s"):
            if row.get(k) is not None:
                self.tb.add_scalar(f"run/{k}", row[k], env_steps)
        self.tb.flush()
        if self.bar is not None:
            self.bar.update(max(env_steps - self.last_env_steps, 0))
            ret = row.get("episode_return")
            self.bar.set_postfix_str(f"sps={sps or 0:,.0f} return={'-' if ret is None else f'{ret:.2f}'}")
        self.last_env_steps = max(self.last_env_steps, env_steps)

    def timings(self) -> dict:
        """Time to the first report after training started, steady throughput after it, compile estimate."""
        out = {"time_to_first_progress_s": None, "env_steps_per_s_steady": None, "compile_time_s": None}
        if not self.calls:
            return out
        (t1, s1), (tn, sn) = self.calls[0], self.calls[-1]
        out["time_to_first_progress_s"] = t1 - self.t0
        if len(self.calls) > 1 and tn > t1:
            steady = (sn - s1) / (tn - t1)
            out["env_steps_per_s_steady"] = steady
            out["compile_time_s"] = max((t1 - self.t0) - (s1 - self.start_env_steps) / steady, 0.0)
        return out

    def close(self):
        if self.bar is not None:
            self.bar.close()
        self.tb.close()


# ----------------------------------------------------------------------------------- run ---

def _log(msg: str) -> None:
    print(f"[op3mjx.train] {msg}", file=sys.stderr, flush=True)


def run(config: RunConfig, progress: bool = True, argv: list[str] | None = None) -> dict:
    """Trains, evaluates and writes `config.out_dir` (see the module docstring); returns the summary.

    Raises RunConfigError (bad input, out-dir conflict) before anything is built or compiled, and the algos
    loop's CheckpointError / CheckpointMismatchError for a corrupt / mismatched checkpoint on resume.
    """
    plan = validate(config)
    cfg = plan.config
    out = Path(cfg.out_dir)
    state = _inspect_out_dir(plan)
    if state.complete_summary is not None:
        _log(f"{out} already holds this run, complete ({SUMMARY_FILE}); nothing to do")
        return state.complete_summary

    import jax
    from op3mjx import rollout

    t_start = time.time()
    try:
        environment = env_lib.OP3Env(plan.env_config)  # builds the MuJoCo model; nothing compiled yet
    except ValueError as e:
        raise RunConfigError(f"invalid environment settings: {e}") from e
    obs_size, action_size = int(environment.observation_size), int(environment.action_size)
    out.mkdir(parents=True, exist_ok=True)
    for p in run_io.remove_stale_tmp_files(out):  # a killed run's half-written files
        _log(f"removed {p}, left by a killed writer")
    resuming = state.start_update > 0
    env_info = environment_info()
    sessions = list((state.previous or {}).get("sessions", []))
    session = len(sessions)
    sessions.append({"started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "resumed_from_update": state.start_update,
                     "resumed_from_env_steps": state.start_env_steps, "argv": argv, **env_info})
    run_io.write_json(out / CONFIG_FILE, {
        "format": FORMAT,
        "run_config": cfg,
        "cli": "python -m op3mjx.train " + shlex.join(to_argv(dataclasses.replace(cfg, resume=False))),
        "identity": _identity(plan),
        "resolved": {"algo_config": plan.algo_config, "env_config": plan.env_config, "network": plan.network},
        "derived": {"observation_size": obs_size, "action_size": action_size,
                    "steps_per_update": plan.steps_per_update, "total_updates": plan.total_updates,
                    "planned_env_steps": plan.planned_env_steps,
                    "physics_steps_per_env_step": PHYSICS_STEPS_PER_ENV_STEP, "num_devices": plan.num_devices,
                    "checkpoint_dir": CHECKPOINT_SUBDIR if cfg.algo in LOOP_ALGOS else None},
        "sessions": sessions,
        **env_info,
    })
    if (out / SUMMARY_FILE).exists():  # its presence means "finished": not any more (run extended)
        os.replace(out / SUMMARY_FILE, out / PREVIOUS_SUMMARY_FILE)

    rows: list[dict] = []
    if state.previous is not None and (out / METRICS_FILE).is_file():
        rows = [r for r in run_io.read_csv(out / METRICS_FILE)
                if r.get("env_steps") and int(r["env_steps"]) <= state.start_env_steps]
    run_io.write_csv(out / METRICS_FILE, METRIC_COLUMNS, rows)
    if resuming:
        _log(f"resuming {out} from update {state.start_update} ({state.start_env_steps} env steps)")

    t_train = time.time()
    reporter = _Reporter(plan, out, session, rows, state.start_env_steps, t_train, progress,
                         tb_purge_step=state.start_env_steps + 1 if state.previous is not None else None)
    entry = ALGORITHMS[cfg.algo]
    kwargs = dict(num_envs=cfg.num_envs, episode_length=cfg.episode_steps, seed=cfg.seed, config=plan.algo_config,
                  network_factory=network_factory(plan.network),
                  normalize_observations=plan.network.normalize_observations, progress_fn=reporter,
                  deterministic_eval=True, randomization_fn=randomization_fn(environment))
    if cfg.algo in LOOP_ALGOS:
        kwargs.update(num_evals=cfg.num_evals, run_evals=cfg.train_eval_envs > 0,
                      num_eval_envs=max(cfg.train_eval_envs, 1), checkpoint_dir=str(out / CHECKPOINT_SUBDIR),
                      checkpoint_every=cfg.checkpoint_every, resume=True, max_to_keep=MAX_CHECKPOINTS,
                      time_budget_s=cfg.time_budget_s, init_std=cfg.init_std, init_mean_action=cfg.init_action,
                      freeze_normalizer=cfg.freeze_normalizer)
        if cfg.init_from is not None and not resuming:
            warm = load_run(cfg.init_from)
            kwargs["init_params"] = warm.params
            if warm.env_config.sim != plan.env_config.sim:
                _log(f"note: {cfg.init_from} was trained in other physics ({_sim_changes(warm.env_config.sim, plan.env_config.sim)}); "
                     "to train in its physics, --set env.sim.FIELD=VALUE")
        if not resuming and (cfg.init_from is not None or cfg.init_std is not None or cfg.init_action is not None):
            start = "a fresh policy" if cfg.init_from is None else f"warm start from {cfg.init_from}"
            if cfg.init_action is not None:
                start += f" at the constant mean action {list(cfg.init_action)}"
            _log(start + ("" if cfg.init_std is None else f", exploration std {cfg.init_std}"))
    else:
        if cfg.checkpoint_every is not None:
            _log("ppo_brax does not checkpoint (no exact resume): --checkpoint-every is ignored")
        kwargs.update(num_evals=plan.brax_num_evals, num_eval_envs=cfg.train_eval_envs or cfg.eval_episodes)
    try:
        make_policy, params, final_metrics = entry.train(training_env(environment), cfg.timesteps, **kwargs)
    finally:
        reporter.close()
    train_time = time.time() - t_train
    env_steps = int(final_metrics.get("env_steps", reporter.last_env_steps)) if cfg.algo in LOOP_ALGOS \
        else reporter.last_env_steps
    params = jax.device_get(params)

    # trained params + what rebuilds the policy
    write_params(out, params, cfg.algo, env_steps, plan.network, plan.env_config, obs_size, action_size)
    policy = make_policy(params, deterministic=True)
    probe_obs = np.clip(np.random.default_rng(0).normal(size=(8, obs_size)), -plan.env_config.obs_clip,
                        plan.env_config.obs_clip).astype(np.float32)
    buf = io.BytesIO()
    np.savez(buf, obs=probe_obs, actions=policy_actions(policy, probe_obs))
    run_io.atomic_write_bytes(out / POLICY_CHECK_FILE, buf.getvalue())

    # final deterministic evaluation on held episodes
    t_eval = time.time()
    # the weights as an argument, not constants: runs with the same env and policy network (other algorithms,
    # seeds, a resumed run) share one compiled evaluation through the persistent compile cache
    result = rollout.evaluate(environment, deterministic_policy(make_policy), num_episodes=cfg.eval_episodes,
                              seed=cfg.eval_seed, record_episodes=1, params=(params[0], params[1]))
    eval_summary = result.summary()
    eval_time = time.time() - t_eval
    run_io.atomic_write_bytes(out / EVAL_RECORD_FILE, result.episode_record_npz())

    trained = env_steps - state.start_env_steps
    timings = reporter.timings()
    steady = timings.pop("env_steps_per_s_steady")
    summary = {
        "format": FORMAT, "completed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "algo": cfg.algo, "preprocess": cfg.preprocess, "terrain": cfg.terrain, "num_envs": cfg.num_envs,
        "seed": cfg.seed, "requested_timesteps": cfg.timesteps, "env_steps": env_steps,
        "time_budget_s": cfg.time_budget_s,
        "init_from": cfg.init_from,
        "stopped_by_time_budget": bool(final_metrics.get("stopped_by_time_budget", False)),
        "physics_steps": env_steps * PHYSICS_STEPS_PER_ENV_STEP, "updates": env_steps // plan.steps_per_update,
        "sessions": session + 1, "resumed_from_env_steps": state.start_env_steps,
        "env_steps_this_session": trained,
        "training_time_s": train_time,
        "env_steps_per_s": trained / train_time if train_time > 0 else None,
        "physics_steps_per_s": trained * PHYSICS_STEPS_PER_ENV_STEP / train_time if train_time > 0 else None,
        "env_steps_per_s_steady": steady,
        "physics_steps_per_s_steady": None if steady is None else steady * PHYSICS_STEPS_PER_ENV_STEP,
        **timings,
        "setup_time_s": t_train - t_start, "eval_time_s": eval_time, "total_time_s": time.time() - t_start,
        "final_train_metrics": {k: v if v is None or isinstance(v, (int, float)) else _finite(v)
                                for k, v in (rows[-1] if rows else {}).items()
                                if k not in ("session", "timestamp", "source")},
        "eval": eval_summary, "eval_episodes": cfg.eval_episodes, "eval_seed": cfg.eval_seed,
        "device": env_info["device"],
    }
    summary = run_io.jsonable(summary)
    _write_final_tb(out, eval_summary, env_steps)
    run_io.write_json(out / SUMMARY_FILE, summary)
    return summary


def _write_final_tb(out: Path, eval_summary: dict, env_steps: int) -> None:
    from tensorboardX import SummaryWriter
    w = SummaryWriter(logdir=str(out / TB_DIR))
    for k, v in eval_summary.items():
        if _finite(v) is not None:
            w.add_scalar(f"final_eval/{k}", float(v), env_steps)
    w.close()


# ----------------------------------------------------------------------------------- CLI ---

def _list_keys(algo: str, preprocess: str) -> str:
    def fmt(rows):
        return "\n".join(f"  {k:<42} {_type_name(t) or t!s:<28} default {d!r}" for k, t, d in rows)
    pre_cls = _preprocessor_class(preprocess)
    lines = [f"algorithm {algo} ({ALGORITHMS[algo].config_cls.__name__}):", fmt(_field_keys(ALGORITHMS[algo].config_cls)),
             "environment (EnvConfig):",
             fmt([r for r in _field_keys(env_lib.EnvConfig, "env.") if r[0][4:] not in ENV_FLAG_FIELDS
                  and r[0] != "env.preprocess_params"]),
             f"preprocessing {preprocess} ({pre_cls.__name__}):",
             fmt([r for r in _field_keys(pre_cls, "env.preprocess_params.") if r[0].split(".")[-1] != "family"]),
             "network (NetworkConfig):", fmt(_field_keys(NetworkConfig, "net."))]
    return "\n".join(lines)


def _action_values(text: str) -> tuple[float, ...]:
    """--start-at-action's comma-separated numbers (range and count are checked with the rest of the config)."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m op3mjx.train", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train one RL algorithm on the OP3 gait-adjustment env, evaluate it, write a run dir.",
        epilog="Run dir: config.json, metrics.csv, tb/, checkpoints/, params.msgpack, policy.json, "
               "policy_check.npz, eval_record.npz, summary.json (last, only when complete). Exit code 2: bad "
               "input, out-dir conflict, corrupt or mismatched checkpoint.")
    p.add_argument("--algo", default="ppo", choices=tuple(ALGORITHMS), help="algorithm (default ppo)")
    p.add_argument("--preprocess", default="wavelet", choices=preprocess_lib.PREPROCESSINGS,
                   help="accelerometer-window preprocessing (default wavelet)")
    p.add_argument("--terrain", default="paper", choices=tuple(scene.TERRAIN_PRESETS), help="terrain preset")
    p.add_argument("--num-envs", type=int, default=2048, help="parallel envs (divisible by the device count)")
    p.add_argument("--timesteps", type=int, help="env steps (gait steps) to train; rounded up to whole updates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="run directory")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its latest checkpoint (starts fresh if it has none)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter: KEY (algo config), env.KEY (EnvConfig), net.KEY "
                        "(NetworkConfig); repeatable; see --list-keys")
    p.add_argument("--episode-steps", type=int, default=env_lib.EnvConfig.episode_steps,
                   help="episode time limit in gait steps (0.3 s each)")
    p.add_argument("--eval-episodes", type=int, default=16, help="episodes of the final deterministic eval")
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED, help="seed of the final eval's episodes")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help="checkpoint every K updates (default: at each progress point)")
    p.add_argument("--num-evals", type=int, default=20, help="progress points (reports/evals) over training")
    p.add_argument("--train-eval-envs", type=int, default=0,
                   help="envs of brax's evaluator at each progress point (0: off; ppo_brax always evaluates)")
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop training after SECONDS of wall-clock (compile included), then evaluate and save "
                        "as usual; --resume continues it (not for ppo_brax)")
    p.add_argument("--init-from", default=None, metavar="RUN_DIR",
                   help="start from the trained params of this finished run (same network and observation "
                        "size; e.g. a curriculum stage); not for ppo_brax")
    p.add_argument("--init-std", type=float, default=None, metavar="STD",
                   help="start exploring with this pre-tanh action std in every state, from a fresh init or "
                        "--init-from (default: the warm start's own, a fresh init's ~0.69); not for ppo_brax")
    p.add_argument("--freeze-normalizer", action="store_true",
                   help="keep the starting observation normaliser (a warm start's) instead of updating it on "
                        "the rollouts; for fine-tuning a clone; not for ppo_brax")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--start-at-default-gait", action="store_true",
                       help="a fresh policy starts at mean action 0 in every state (the default gait) and learns "
                            "adjustments from there; not with --init-from or ppo_brax")
    start.add_argument("--start-at-action", type=_action_values, default=None, metavar="A1,...,A6",
                       help="like --start-at-default-gait, at this constant mean action (policy units in (-1, 1), "
                            f"in the order {', '.join(gait.POLICY_PARAM_NAMES)}; e.g. a gait found by search)")
    p.add_argument("--randomize", action="store_true",
                   help="per-env domain randomisation (op3mjx.randomize; ranges: --set env.randomization.<field>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--list-keys", action="store_true", help="list every --set key of --algo and exit")
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    algo, env, net = [], [], []
    for item in args.overrides:
        if "=" not in item:
            raise RunConfigError(f"--set needs KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if key.startswith("env."):
            env.append((key[4:], value))
        elif key.startswith("net."):
            net.append((key[4:], value))
        else:
            algo.append((key[5:] if key.startswith("algo.") else key, value))
    return RunConfig(algo=args.algo, preprocess=args.preprocess, terrain=args.terrain, num_envs=args.num_envs,
                     timesteps=args.timesteps, seed=args.seed, out_dir=args.out, resume=args.resume,
                     algo_overrides=tuple(algo), env_overrides=tuple(env), net_overrides=tuple(net),
                     episode_steps=args.episode_steps, eval_episodes=args.eval_episodes,
                     checkpoint_every=args.checkpoint_every, num_evals=args.num_evals,
                     train_eval_envs=args.train_eval_envs, eval_seed=args.eval_seed, randomize=args.randomize,
                     time_budget_s=args.time_budget, init_from=args.init_from, init_std=args.init_std,
                     freeze_normalizer=args.freeze_normalizer,
                     init_action=(0.0,) * len(gait.POLICY_PARAM_NAMES) if args.start_at_default_gait
                     else args.start_at_action)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_keys:
        print(_list_keys(args.algo, args.preprocess))
        return 0
    missing = [flag for flag, v in (("--timesteps", args.timesteps), ("--out", args.out)) if v is None]
    if missing:
        parser.error(f"the following arguments are required: {', '.join(missing)}")
    try:
        summary = run(config_from_args(args), progress=not args.no_progress, argv=argv)
    except (RunConfigError, CheckpointError, CheckpointMismatchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ev = summary["eval"]
    print(f"done: {args.out}: {summary['env_steps']} env steps in {summary['training_time_s']:.1f} s; eval "
          f"success {ev['success_rate']:.2f}, return {ev['mean_return']:.2f}, distance {ev['mean_distance_m']:.3f} m"
          + (f" (stopped by --time-budget {summary['time_budget_s']:g} s; --resume continues it)"
             if summary.get("stopped_by_time_budget") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
