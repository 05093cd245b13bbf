"""Closed-loop evaluation of an exported policy folder, in native MuJoCo or in MJX.

    python -m op3mjx.evaluate POLICY_DIR --backend mujoco|mjx --terrain NAME --episodes N
        [--scenario NAME] [--seed S] [--steps K] [--video out.mp4|out.gif] [--json]
        [--randomize [FIELD=LO,HI ...]] [--stochastic (mjx)]

--scenario: one of `op3mjx.scenarios.SCENARIOS` (default: the training env's, `staircase`). A scenario
with its own terrain walks on it (combining it with another --terrain is an error). The vibrating floor
and the balls exist in MJX only (`--backend mjx`); turning and the plain terrains run on both backends.

mujoco: the C engine, with the policy run by the NumPy runtime (`op3mjx.deploy.Policy.act`), in exactly
  the env's timing and scoring (`op3mjx.native_episode`, one episode).
mjx: `op3mjx.rollout.evaluate` on `OP3Env` with the exported weights wrapped as a jnp function
  (normaliser + MLP + tanh(loc)); the env builds the observation with its own preprocessing.

Both use the training env's settings stored in policy.json (time limit, fall thresholds, reward,
physics) with the terrain replaced and without training-time randomisation (no IMU noise/bias), and
start episode i at the same x offset (uniform in +-start_x_noise, drawn from the seed exactly as
`rollout.evaluate`'s resets draw it), so the two backends' episodes correspond. Reports `rollout.EvalResult.summary()` (success/fall rates, mean
distance, return, length, acc std x/y/z, reward terms) plus per-episode outcomes; with --json one
JSON object on the last line. --video renders the first episode offscreen (tracking camera, with the
current gait parameters overlaid), always in native MuJoCo (with --backend mjx the video episode is
a native replay of episode 0, marked "video_backend": "mujoco"); its path is checked before any episode
runs, and the file is written after the results are printed. An episode whose policy action is NaN or
infinite ends there as a failure, flagged `nonfinite_action` (per episode; `mean_nonfinite_action` in the
summary) with a warning: the runtime and the env would otherwise replace it by 0, the default gait's walk.

Two departures from that, to see what training sees: --stochastic (mjx) samples each action from the
policy's tanh-normal distribution (as exploration does) instead of tanh(loc); --randomize (both backends)
runs each episode in its own randomised robot (friction, masses, servo gains, platform heights; IMU noise and
bias) with the ranges the policy trained with (`op3mjx.randomize`'s defaults if none), FIELD=VALUE changing a
range. Episode i gets the same robot and platforms on both backends (`randomize.native_episodes` copies the
MJX draws of the seed into native models); the native IMU noise and bias have the same distribution as MJX's
but their own draws.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
import typing
from pathlib import Path
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from op3mjx import deploy, gait, preprocess, run_io, scenarios, scene
from op3mjx.env import WINDOW, EnvConfig, OP3Env
from op3mjx.export import env_config_from_dict
from op3mjx.randomize import RandomizationConfig
from op3mjx.native_episode import NONFINITE_ACTION, episodes_result, native_randomization, run_episode
from op3mjx.rollout import EvalResult, evaluate as mjx_evaluate

BACKENDS = ("mujoco", "mjx")
_UNITS = {"m": (1e3, "mm"), "rad": (180.0 / math.pi, "deg")}


# ----- configuration -----
def env_config_for(policy: deploy.Policy, terrain: str | scene.TerrainConfig | None = None,
                   scenario: str | scenarios.ScenarioConfig | None = None) -> EnvConfig:
    """The training EnvConfig from policy.json, nominal (`nominal`), with the policy's own preprocessing/obs
    clip, `terrain` and `scenario` (a scenario's own terrain replaces the training terrain; another
    `terrain` then raises)."""
    stored = dict(policy.spec.get("env") or {})
    if stored:
        try:
            config = env_config_from_dict(stored)
        except (TypeError, ValueError) as err:
            raise ValueError(f"policy.json 'env' is not a valid EnvConfig: {err}") from None
    else:
        config = EnvConfig(step_length=float(policy.default[policy.names.index("x_move")]))
    pre_params = tuple(sorted((k, tuple(v) if isinstance(v, list) else v)
                              for k, v in policy.spec["preprocessing"]["params"].items()))
    chosen = scenarios.get_scenario(config.scenario if scenario is None else scenario)
    if chosen.terrain is not None:
        if terrain is not None and scene.get_terrain(terrain).name != chosen.terrain:
            raise ValueError(f"scenario {chosen.name!r} walks on its own terrain {chosen.terrain!r}; "
                             f"drop --terrain {scene.get_terrain(terrain).name}")
        terrain = chosen.terrain
    return dataclasses.replace(nominal(config), terrain=terrain or config.terrain,
                               preprocess=policy.preprocessing, preprocess_params=pre_params, obs_clip=policy.obs_clip,
                               scenario=config.scenario if scenario is None else scenario)


def nominal(config: EnvConfig) -> EnvConfig:
    """`config` without training-time domain randomisation (the stored IMU noise/bias): evaluation is of
    the nominal robot and sensor, the same on both backends (native MuJoCo adds no IMU noise), on the one
    terrain evaluated (no per-episode course draws)."""
    return dataclasses.replace(config, randomization=None, course=None)


def check_matches_env(policy: deploy.Policy, config: EnvConfig) -> None:
    """Raise ValueError if the policy's observation/action spec differs from what OP3Env(config) does."""
    pre = preprocess.make_preprocessor(config.preprocess, **dict(config.preprocess_params))
    if pre != policy.preprocessor:
        raise ValueError(f"the env's preprocessing {pre} differs from the policy's {policy.preprocessor}")
    names = tuple(gait.POLICY_PARAM_NAMES)
    if names != policy.names:
        raise ValueError(f"policy action names {policy.names} differ from the env's {names}")
    base = gait.GaitParams.default().replace(x_move=jnp.float32(config.step_length))
    for name, value in policy.base_gait.items():
        ours = float(getattr(base, name))
        if abs(ours - value) > 1e-6 * max(1.0, abs(ours)):
            raise ValueError(f"policy.json gait.base.{name} = {value} differs from the env's default {ours}")
    lower, upper = (b.astype(np.float32) for b in gait.policy_param_bounds())
    if not (np.allclose(lower, policy.lower, atol=1e-7) and np.allclose(upper, policy.upper, atol=1e-7)):
        raise ValueError("policy.json action bounds differ from gait.POLICY_PARAM_BOUNDS")
    if abs(config.sim.timestep - policy.dt) > 1e-12 or policy.steps_per_gait_step != WINDOW:
        raise ValueError("policy.json timing differs from the env's physics timestep / window")


def start_offsets(config: EnvConfig, episodes: int, seed: int) -> np.ndarray:
    """(episodes,) start x offsets (m): what `rollout.evaluate(env, ..., seed)`'s env.reset draws."""
    reset_key, _ = jax.random.split(jax.random.PRNGKey(seed))

    def one(key):
        _, start_key = jax.random.split(key)
        return jax.random.uniform(start_key, (), minval=-config.start_x_noise, maxval=config.start_x_noise)

    return np.asarray(jax.vmap(one)(jax.random.split(reset_key, episodes)), np.float64)


# ----- the exported policy as a jnp function (MJX backend) -----
_JAX_ACTIVATIONS = {
    "swish": jax.nn.silu, "silu": jax.nn.silu, "relu": jax.nn.relu, "tanh": jnp.tanh, "elu": jax.nn.elu,
    "softplus": jax.nn.softplus, "gelu": lambda x: jax.nn.gelu(x, approximate=True), "identity": lambda x: x,
}


def jax_policy_apply(policy: deploy.Policy, stochastic: bool = False) -> tuple[Callable, tuple]:
    """(`apply(params, obs, key) -> action`, params): the exported normaliser + MLP + tanh(loc) in jax.numpy
    (float32) with its weights as an argument; params = (mean, std, [(kernel, bias), ...]). `stochastic`:
    a sample tanh(loc + scale * N(0, 1)), scale = softplus(raw) + algos.base.MIN_STD, as training explores."""
    from op3mjx.algos.base import MIN_STD
    act, size = _JAX_ACTIVATIONS[policy.activation], policy.action_size

    def apply(params, obs, key):
        mean, std, layers = params
        h = (obs - mean) / std
        for i, (kernel, bias) in enumerate(layers):
            h = h @ kernel + bias
            if i < len(layers) - 1:
                h = act(h)
        loc = h[..., :size]
        if stochastic:
            scale = jax.nn.softplus(h[..., size:]) + MIN_STD
            loc = loc + scale * jax.random.normal(key, loc.shape, loc.dtype)
        return jnp.tanh(loc)

    layers = [(jnp.asarray(k, jnp.float32), jnp.asarray(b, jnp.float32)) for k, b in policy.layers]
    return apply, (jnp.asarray(policy.mean, jnp.float32), jnp.asarray(policy.std, jnp.float32), layers)


def jax_policy_fn(policy: deploy.Policy, stochastic: bool = False) -> Callable:
    """`fn(obs, key) -> action`: `jax_policy_apply` with the policy's weights bound."""
    apply, params = jax_policy_apply(policy, stochastic)
    return lambda obs, key: apply(params, obs, key)


# ----- native MuJoCo -----
def evaluate_mujoco(policy: deploy.Policy, terrain: str, episodes: int = 1, seed: int = 0,
                    num_steps: int | None = None, recorder=None, config: EnvConfig | None = None,
                    offsets: np.ndarray | None = None,
                    randomization: RandomizationConfig | None = None) -> EvalResult:
    """`episodes` episodes in native MuJoCo; `recorder` (op3mjx.video.Recorder) films the first one.
    `offsets` (m) replaces the seed's start offsets (e.g. to replay one episode of a larger batch).
    `randomization`: episode i in the robot and platforms MJX draws for it (`native_randomization`), with
    IMU noise and bias of that config added to what the policy observes."""
    if episodes < 1:
        raise ValueError("episodes must be >= 1")
    config = config or env_config_for(policy, terrain)
    scenario = scenarios.get_scenario(config.scenario)
    if scenario.vibration is not None or scenario.impacts is not None:
        raise ValueError(f"scenario {scenario.name!r} (vibrating floor / balls) runs in MJX only: use --backend mjx")
    offsets = start_offsets(config, episodes, seed) if offsets is None else np.asarray(offsets, np.float64)
    if randomization is None:
        setups = [(config, scene.build_model(scene.get_terrain(config.terrain), config.sim), None)] * len(offsets)
    else:
        setups = native_randomization(config, randomization, len(offsets), seed)
    results = []
    for i, (start_x, (episode_config, model, sense)) in enumerate(zip(offsets, setups)):
        callback, on_step = None, None
        if i == 0 and recorder is not None:
            callback, on_step = recorder.callback, _overlay_updater(recorder, policy, config, num_steps)
        results.append(run_episode(policy, model, episode_config, float(start_x), num_steps, callback, on_step, sense))
    return episodes_result(results)


def _overlay_updater(recorder, policy: deploy.Policy, config: EnvConfig, num_steps: int | None):
    """Sets recorder.overlay to show the gait parameters in force; returns the on_step hook."""
    state = {"text": "stance / march in place (default gait)"}
    total = num_steps or config.episode_steps
    recorder.overlay = lambda step: state["text"] + f"\nt = {step * policy.dt:5.2f} s"

    def on_step(gait_step, command, data):
        lines = [f"{policy.algo} / {policy.preprocessing} on {config.terrain}: gait step {gait_step + 1}/{total} "
                 f"({'P1' if gait_step % 2 == 0 else 'P3'})"]
        units = policy.spec["action"]["units"]
        for name, value, unit, a in zip(policy.names, command.values, units, command.action):
            scale, label = _UNITS.get(unit, (1.0, unit))
            lines.append(f"{name:17s} {value * scale:6.1f} {label} (a={a:+.2f})")
        lines.append(f"trunk x {float(data.qpos[0]):5.2f} m")
        state["text"] = "\n".join(lines)

    return on_step


# ----- MJX -----
def trained_randomization(policy: deploy.Policy) -> RandomizationConfig | None:
    """The randomisation ranges the policy trained with (policy.json env.randomization), None if none."""
    return env_config_from_dict(dict(policy.spec["env"])).randomization if policy.spec.get("env") else None


def training_randomization(policy: deploy.Policy, overrides: Sequence[str] = ()) -> RandomizationConfig:
    """`trained_randomization` (`op3mjx.randomize`'s defaults if it trained without), with `overrides`
    applied (`randomization_with`)."""
    return randomization_with(trained_randomization(policy), overrides)


def randomization_with(stored: RandomizationConfig | None, overrides: Sequence[str] = ()) -> RandomizationConfig:
    """`stored` (None: `op3mjx.randomize`'s defaults) with `overrides` ("field=value", as train's
    `--set env.randomization.<field>=value`) applied. ValueError on an unknown field or bad value."""
    from op3mjx import typed_config  # its `convert` parses command-line values by type
    base, hints = stored or RandomizationConfig(), typing.get_type_hints(RandomizationConfig)
    changes = {}
    for item in overrides:
        name, sep, value = item.partition("=")
        if not sep or name not in hints:
            raise ValueError(f"--randomize takes FIELD=VALUE with FIELD one of {', '.join(hints)}; got {item!r}")
        changes[name] = typed_config.convert(value, hints[name], f"randomization.{name}")  # a ValueError if bad
    return dataclasses.replace(base, **changes)


class ActionCheckedEnv(OP3Env):
    """`OP3Env` that ends an episode at a NaN or infinite action, as a failure (not a success), counted in
    the metric NONFINITE_ACTION; `OP3Env` itself walks on with such an action zeroed: the default gait."""

    @property
    def metric_names(self) -> tuple[str, ...]:
        return super().metric_names + (NONFINITE_ACTION,)

    def step(self, state, action):
        bad = ~jnp.all(jnp.isfinite(action))
        nxt = super().step(state, action)
        return nxt.replace(done=jnp.where(bad, 1.0, nxt.done), metrics={
            **nxt.metrics, "success": jnp.where(bad, 0.0, nxt.metrics["success"]),
            NONFINITE_ACTION: bad.astype(jnp.float32)})


def evaluate_mjx(policy: deploy.Policy, terrain: str, episodes: int = 1, seed: int = 0,
                 num_steps: int | None = None, config: EnvConfig | None = None,
                 record_episodes: int = 0, stochastic: bool = False,
                 randomization: RandomizationConfig | None = None) -> EvalResult:
    """`episodes` parallel episodes in MJX through `op3mjx.rollout.evaluate`. `stochastic`: sampled actions
    (`jax_policy_apply`); `randomization`: each episode in its own randomised robot/terrain and IMU (the
    training-time domain randomisation), drawn from the seed."""
    config = config or env_config_for(policy, terrain)
    if randomization is not None:
        config = dataclasses.replace(config, randomization=randomization)
    check_matches_env(policy, config)
    env = ActionCheckedEnv(config)
    if env.observation_size != policy.obs_size:
        raise ValueError(f"env observation size {env.observation_size} != policy's {policy.obs_size}")
    from op3mjx import brax_env  # the model randomiser of the env's config, as training builds it
    return mjx_evaluate(env, jax_policy_fn(policy, stochastic), num_episodes=episodes, seed=seed,
                        record_episodes=record_episodes, num_steps=num_steps,
                        randomization_fn=brax_env.randomization_fn(env))


# ----- CLI -----
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("policy_dir", help="exported policy folder (python -m op3mjx.export)")
    parser.add_argument("--backend", choices=BACKENDS, default="mujoco")
    parser.add_argument("--terrain", default=None, help=f"one of {', '.join(scene.TERRAIN_PRESETS)} "
                                                         "(default: the training terrain)")
    parser.add_argument("--scenario", default=None, help=f"one of {', '.join(scenarios.SCENARIOS)} "
                                                          "(default: the training env's)")
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=None,
                        help="gait steps per episode (default: the env's time limit)")
    parser.add_argument("--stochastic", action="store_true",
                        help="mjx: sample actions from the policy's distribution, as training explores")
    parser.add_argument("--randomize", nargs="*", default=None, metavar="FIELD=VALUE",
                        help="each episode in its own randomised robot (the policy's training ranges, or "
                             "op3mjx.randomize's defaults; FIELD=VALUE changes one, e.g. platform_height_scale=0.5,1.5)")
    parser.add_argument("--video", default=None, help="render the first episode to this .mp4 / .gif (after the "
                                                       "results are printed)")
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    args = parser.parse_args(argv)
    started = time.time()
    try:
        if args.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        if args.steps is not None and args.steps < 1:
            raise ValueError("--steps must be >= 1")
        if args.backend == "mujoco" and args.stochastic:
            raise ValueError("--stochastic needs --backend mjx")
        if args.video and args.backend == "mjx" and args.randomize is not None:
            raise ValueError("--video films a native replay: with --randomize use --backend mujoco to film its episode 0")
        if args.video and Path(args.video).suffix.lower() not in (".mp4", ".gif"):
            raise ValueError(f"--video {args.video}: the file name must end in .mp4 or .gif")
        if args.video:
            run_io.check_writable_file(args.video, "--video")
        policy = deploy.Policy.load(args.policy_dir)
        config = env_config_for(policy, args.terrain, args.scenario)
        randomization = None if args.randomize is None else training_randomization(policy, args.randomize)
        recorder = None
        if args.video:
            from op3mjx import video
            recorder = video.Recorder(fps=30)
        if args.backend == "mujoco":
            result = evaluate_mujoco(policy, config.terrain, args.episodes, args.seed, args.steps, recorder, config,
                                     randomization=randomization)
        else:
            result = evaluate_mjx(policy, config.terrain, args.episodes, args.seed, args.steps, config,
                                  stochastic=args.stochastic, randomization=randomization)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = {"backend": args.backend, "terrain": config.terrain, "scenario": scenarios.get_scenario(config.scenario).name,
           "policy_dir": str(args.policy_dir), "stochastic": args.stochastic,
           "randomization": None if randomization is None else dataclasses.asdict(randomization),
           "seed": args.seed, **result.summary(),
           "per_episode": {
               "start_x_m": [float(x) for x in start_offsets(config, args.episodes, args.seed)],
               "success": [bool(v) for v in result.success], "fell": [bool(v) for v in result.fell],
               "nonfinite": [bool(v) for v in result.nonfinite],
               NONFINITE_ACTION: [bool(v) for v in result.extra[NONFINITE_ACTION]],
               "distance_m": [float(v) for v in result.distance],
               "length_steps": [int(v) for v in result.length],
               "return": [float(v) for v in result.returns]},
           "video": args.video, "video_backend": "mujoco" if args.video else None,
           "wall_s": round(time.time() - started, 2)}
    bad = sum(out["per_episode"][NONFINITE_ACTION])
    if bad:
        print(f"warning: the policy's actions were NaN or infinite in {bad} of {args.episodes} episodes: each "
              "ended there as a failure (not a walk)", file=sys.stderr)
    if args.json:
        print(json.dumps(out))
    else:
        for key, value in out.items():
            print(f"{key:22s} {value}")
    if recorder is None:
        return 0
    try:  # after the results: a failed render or write loses only the video
        if args.backend == "mjx":  # native replay of episode 0 (same start offset)
            evaluate_mujoco(policy, config.terrain, 1, args.seed, args.steps, recorder, config,
                            offsets=start_offsets(config, args.episodes, args.seed)[:1])
        recorder.save(args.video)
    except (OSError, RuntimeError, ValueError) as err:
        print(f"error: the video {args.video} was not written: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
