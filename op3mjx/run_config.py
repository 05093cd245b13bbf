"""A training run's configuration: `RunConfig` (what a user sets), `validate` (every input check, nothing
built or compiled) and the resolved `Plan`; `to_argv` gives the `op3mjx.train` command line of a config.

`--set` keys: a bare key (or `algo.<key>`) is a field of the algorithm's config dataclass
(`ALGORITHMS[algo].config_cls`); `env.<field>[.<field>]` an EnvConfig field (nested: `env.reward.forward`,
`env.sim.iterations`; preprocessing parameters: `env.preprocess_params.<field>`); `net.<field>` a
`NetworkConfig` field. Values are parsed by the field's type (`op3mjx.typed_config`). `terrain`,
`preprocess` and `episode_steps` have their own flags.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import os
import typing
from pathlib import Path
from typing import Any

from op3mjx import env as env_lib
from op3mjx import preprocess as preprocess_lib
from op3mjx import gait, networks, scene
from op3mjx.algos import ALGORITHMS
from op3mjx.algos.base import MIN_STD
from op3mjx.networks import NetworkConfig
from op3mjx.typed_config import RunConfigError, apply_overrides, convert, field_keys, pairs

EVAL_SEED = 2_024_06_01  # fixed eval seed: every run is evaluated on the same episode starts
LOOP_ALGOS = ("ppo", "a2c", "trpo")  # algorithms on the resumable shared loop (ppo_brax is brax's own)
ENV_FLAG_FIELDS = {"terrain": "--terrain", "preprocess": "--preprocess", "episode_steps": "--episode-steps"}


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
      train_eval_envs or eval_episodes envs). With `course` the evaluator walks the terrain's own course
      (`paper_x4`: the reference), the training episodes the drawn ones.
    eval_episodes / eval_seed: the final deterministic evaluation (`op3mjx.rollout.evaluate`), on the terrain's
      own course, with `course` too.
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
    course: bool = False  # a new course every episode (op3mjx.course), default ranges; implies a staircase terrain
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


def preprocessor_class(name: str) -> type:
    return type(preprocess_lib.make_preprocessor(name))


def resolve_env(cfg: RunConfig) -> env_lib.EnvConfig:
    from op3mjx.course import CourseConfig
    from op3mjx.randomize import RandomizationConfig
    base = env_lib.EnvConfig(terrain=cfg.terrain, preprocess=cfg.preprocess, episode_steps=cfg.episode_steps,
                             randomization=RandomizationConfig() if cfg.randomize else None,
                             course=CourseConfig() if cfg.course else None)
    pre_params = {}
    plain = []
    pre_cls = preprocessor_class(cfg.preprocess)
    pre_hints = typing.get_type_hints(pre_cls)
    for key, value in pairs(cfg.env_overrides, "env_overrides"):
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
    env_cfg = apply_overrides(base, plain, "env")
    if pre_params:
        try:
            preprocess_lib.make_preprocessor(cfg.preprocess, **pre_params)
        except (TypeError, ValueError) as e:
            raise RunConfigError(f"invalid preprocessing parameters for {cfg.preprocess!r}: {e}") from e
        env_cfg = dataclasses.replace(env_cfg, preprocess_params=tuple(sorted(pre_params.items())))
    return env_cfg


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


def _validate_ppo_brax(acfg, num_envs: int, ndev: int) -> int:
    """ppo_brax's hyperparameters and batching checked; returns its minibatch size (envs)."""
    from op3mjx.algos import base, ppo_brax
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
        batch = ppo_brax.minibatch_size(acfg, num_envs)
    except ValueError as e:
        raise RunConfigError(f"ppo_brax: {e}") from e
    if batch % ndev:
        raise RunConfigError(f"ppo_brax: batch_size={batch} must be divisible by the device count ({ndev})")
    return batch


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
    if not isinstance(cfg.course, bool):
        raise RunConfigError(f"course must be a bool, got {cfg.course!r}")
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
    for key, value in pairs(cfg.algo_overrides, "algo_overrides"):
        key = key[5:] if key.startswith("algo.") else key
        if key not in hints:
            env_keys = {k for k, _, _ in field_keys(env_lib.EnvConfig)}
            hint = f" (did you mean env.{key}?)" if key in env_keys else ""
            raise RunConfigError(f"unknown {algo} hyperparameter {key!r}{hint}; valid keys: "
                                 f"{', '.join(sorted(hints))}; env.<EnvConfig field> and net.<NetworkConfig "
                                 "field> are also accepted (see --list-keys)")
        algo_kwargs[key] = convert(value, hints[key], key)
    try:
        algo_config = config_cls(**algo_kwargs)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {algo} hyperparameters: {e}") from e

    net = apply_overrides(NetworkConfig(), [(k[4:].split(".") if k.startswith("net.") else k.split("."), v)
                                             for k, v in pairs(cfg.net_overrides, "net_overrides")], "net")
    if cfg.freeze_normalizer and not net.normalize_observations:
        raise RunConfigError("--freeze-normalizer needs the observation normaliser (net.normalize_observations=true)")
    try:
        env_config = resolve_env(cfg)
    except RunConfigError:
        raise
    except (TypeError, ValueError) as e:
        raise RunConfigError(str(e)) from e

    # sizes (what loop.train / brax check, done here before any env is built)
    ndev = jax.local_device_count() * jax.process_count()  # all processes' devices (op3mjx.distributed)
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
        batch = _validate_ppo_brax(algo_config, num_envs, ndev)
        steps_per_update = batch * algo_config.num_minibatches * unroll
        brax_num_evals = max(2, min(num_evals, math.ceil(timesteps / steps_per_update) + 1))
        epochs = brax_num_evals - 1
        total_updates = epochs * math.ceil(timesteps / (epochs * steps_per_update))
        planned = total_updates * steps_per_update

    if cfg.init_from is not None:
        networks.check_init_from(Path(cfg.init_from), net, env_lib.observation_size(env_config))

    normalized = dataclasses.replace(
        cfg, out_dir=str(cfg.out_dir), init_from=None if cfg.init_from is None else str(cfg.init_from),
        num_envs=num_envs, timesteps=timesteps, seed=seed,
        episode_steps=episode_steps, eval_episodes=eval_episodes, checkpoint_every=checkpoint_every,
        num_evals=num_evals, train_eval_envs=train_eval_envs, eval_seed=eval_seed,
        algo_overrides=tuple(sorted(algo_kwargs.items())),
        env_overrides=tuple((k[4:] if k.startswith("env.") else k, v) for k, v in pairs(cfg.env_overrides, "")),
        net_overrides=tuple((k[4:] if k.startswith("net.") else k, v) for k, v in pairs(cfg.net_overrides, "")))
    return Plan(config=normalized, algo_config=algo_config, env_config=env_config, network=net,
                num_devices=ndev, steps_per_update=steps_per_update, total_updates=total_updates,
                planned_env_steps=planned, brax_num_evals=brax_num_evals)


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
    for prefix, overrides in (("", c.algo_overrides), ("env.", c.env_overrides), ("net.", c.net_overrides)):
        for k, v in overrides:
            argv += ["--set", f"{prefix}{k}={_cli_value(v)}"]
    if c.randomize:
        argv.append("--randomize")
    if c.course:
        argv.append("--course")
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

