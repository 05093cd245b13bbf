"""Evaluation rollouts in MJX: a batch of episodes of one policy, with per-episode outcomes and,
optionally, per-step records (accelerometer windows, gait parameters, trunk x) for figures.

`policy(obs, key) -> action` is any function of a (obs_size,) observation; brax's inference
functions (which return `(action, extras)`) are accepted as they are. With `params`, the policy is
`policy(params, obs, key)` and the weights are an argument of the compiled program, not constants, and
with `sys` the episodes run in that model (same structure as `env.sys`, e.g. other platform heights)
instead of the env's: one compile then serves every weight set and every such model (the robustness
report evaluates the trained policy and the default gait, as zeroed weights, on several terrains so).
With `randomization_fn` (`op3mjx.randomize.make_randomization_fn`), episode i runs in its own randomised
copy of that model, drawn from the seed, as in training with domain randomisation.
"""

from __future__ import annotations

import dataclasses
import functools
import io
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from op3mjx.env import METRIC_NAMES, REWARD_TERMS, OP3Env, episode_acc_std


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Per-episode outcomes (arrays of length num_episodes) and optional per-step records.

    acc_std: (N, 3) std of trunk acceleration over each episode (m/s^2), the study's measure.
    records: None, or dict of (steps, k, ...) arrays for the first k episodes: 'acc' (128, 3)
      windows in m/s^2, 'gait' the six policy parameters (SI units), 'x' trunk x (m), 'active'.
    """

    returns: np.ndarray
    success: np.ndarray
    fell: np.ndarray
    nonfinite: np.ndarray
    distance: np.ndarray
    length: np.ndarray
    acc_std: np.ndarray
    terms: dict[str, np.ndarray]
    records: dict[str, np.ndarray] | None = None
    extra: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)  # scenario metrics, per-episode sums

    def summary(self) -> dict[str, float | None]:
        """Means over episodes (acc std per axis and their average, as in the study's tables); the
        success_acc_std_* keys: the same over the successful episodes alone (m/s^2), None when none succeeded."""
        acc = self.acc_std.mean(axis=0)
        walked = np.asarray(self.success, bool)
        walked_acc = self.acc_std[walked].mean(axis=0) if walked.any() else np.full(3, np.nan)
        out = {
            "episodes": int(len(self.returns)),
            "success_rate": float(self.success.mean()),
            "fall_rate": float(self.fell.mean()),
            "nonfinite_rate": float(self.nonfinite.mean()),
            "mean_return": float(self.returns.mean()),
            "mean_distance_m": float(self.distance.mean()),
            "mean_length_steps": float(self.length.mean()),
            "acc_std_x": float(acc[0]), "acc_std_y": float(acc[1]), "acc_std_z": float(acc[2]),
            "acc_std_avg": float(acc.mean()),
            **{f"success_acc_std_{axis}": float(v) if walked.any() else None
               for axis, v in zip(("x", "y", "z", "avg"), (*walked_acc, walked_acc.mean()))},
        }
        out.update({f"reward_{k}": float(v.mean()) for k, v in self.terms.items()})
        out.update({f"mean_{k}": float(v.mean()) for k, v in self.extra.items()})
        return out

    def episode_record_npz(self, episode: int = 0) -> bytes:
        """One recorded episode as npz bytes: acc (T, 128, 3) m/s^2, gait (T, 6) SI (the six policy parameters
        in force during each gait step), x (T,) m, active (T,) 1 while the episode runs, and its outcome
        (episode_return, success, fell, length in gait steps, acc_std (3,)). Needs record_episodes > episode."""
        if self.records is None or episode >= self.records["acc"].shape[1]:
            raise ValueError(f"episode {episode} was not recorded (evaluate with record_episodes > {episode})")
        rec = self.records
        buf = io.BytesIO()
        np.savez(buf, acc=rec["acc"][:, episode], gait=rec["gait"][:, episode], x=rec["x"][:, episode],
                 active=rec["active"][:, episode], episode_return=self.returns[episode],
                 success=self.success[episode], fell=self.fell[episode], length=self.length[episode],
                 acc_std=self.acc_std[episode])
        return buf.getvalue()


def _first(out):
    return out[0] if isinstance(out, tuple) else out


@functools.lru_cache(maxsize=None)
def _action_fn(policy: Callable, takes_params: bool) -> Callable:
    """`act(params, obs, key) -> action` of `policy`; cached, so the same policy reuses its compile."""
    if takes_params:
        return lambda params, obs, key: _first(policy(params, obs, key))
    return lambda params, obs, key: _first(policy(obs, key))


def zero_policy(obs: jax.Array, key: jax.Array) -> jax.Array:
    """The default gait: every gait parameter at its default (action 0)."""
    del key
    return jnp.zeros(6, obs.dtype)


def evaluate(env: OP3Env, policy: Callable, num_episodes: int = 16, seed: int = 0,
             record_episodes: int = 0, num_steps: int | None = None, params: Any = None,
             sys: Any = None, randomization_fn: Callable | None = None) -> EvalResult:
    """Runs `num_episodes` episodes in parallel for `num_steps` (default: the env's time limit).

    Episodes that end keep stepping but are masked out, so every outcome is that of the first episode.
    `params` / `sys` / `randomization_fn`: see the module docstring.
    """
    if num_episodes < 1 or record_episodes < 0:
        raise ValueError("num_episodes must be >= 1 and record_episodes >= 0")
    num_steps = num_steps or env.config.episode_steps
    record_episodes = min(record_episodes, num_episodes)
    out = _run(jax.random.PRNGKey(seed), params, env.sys if sys is None else sys, env=env,
               act=_action_fn(policy, params is not None), num_episodes=num_episodes,
               num_steps=num_steps, record_episodes=record_episodes, randomization_fn=randomization_fn)
    returns, length, sums, records = jax.device_get(out)
    terms = {k: sums[k] for k in REWARD_TERMS}
    extra = {k: np.asarray(sums[k]) for k in sums if k not in METRIC_NAMES and k in env.metric_names}
    return EvalResult(
        returns=np.asarray(returns), success=sums["success"] > 0, fell=sums["fell"] > 0,
        nonfinite=sums["nonfinite"] > 0, distance=np.asarray(sums["distance"]), length=np.asarray(length),
        acc_std=np.asarray(episode_acc_std(sums)), terms={k: np.asarray(v) for k, v in terms.items()},
        records={k: np.asarray(v) for k, v in records.items()} if record_episodes else None, extra=extra,
    )


def _in_model(env: OP3Env, fn: Callable) -> Callable:
    """`fn(sys, *args)`: env method `fn` run with `sys` as env.sys while tracing (brax's randomisation wrapper)."""
    def call(sys, *args):
        saved, env.sys = env.sys, sys
        try:
            return fn(*args)
        finally:
            env.sys = saved
    return call


@functools.partial(jax.jit, static_argnames=("env", "act", "num_episodes", "num_steps", "record_episodes",
                                             "randomization_fn"))
def _run(key, params, sys, *, env, act, num_episodes, num_steps, record_episodes, randomization_fn):
    """The batched episodes in model `sys`, or in per-episode models drawn by `randomization_fn`."""
    reset_key, act_key = jax.random.split(key)
    if randomization_fn is None:
        sys_axes = None
    else:
        sys, sys_axes = randomization_fn(sys, jax.random.split(jax.random.fold_in(reset_key, 1), num_episodes))
    reset = jax.vmap(_in_model(env, env.reset), in_axes=(sys_axes, 0))
    step = jax.vmap(_in_model(env, env.step), in_axes=(sys_axes, 0, 0))
    state = reset(sys, jax.random.split(reset_key, num_episodes))
    sums = {k: jnp.zeros(num_episodes) for k in state.metrics}
    carry0 = (state, jnp.ones(num_episodes), jnp.zeros(num_episodes), jnp.zeros(num_episodes), sums)

    def one_step(carry, step_key):
        state, active, returns, length, sums = carry
        actions = jax.vmap(act, in_axes=(None, 0, 0))(params, state.obs, jax.random.split(step_key, num_episodes))
        nxt = step(sys, state, actions)
        returns = returns + active * nxt.reward
        length = length + active
        sums = {k: sums[k] + active * nxt.metrics[k] for k in sums}
        record = {"acc": nxt.info["acc_window"][:record_episodes], "gait": nxt.info["gait"][:record_episodes],
                  "x": nxt.pipeline_state.qpos[:record_episodes, 0], "active": active[:record_episodes]}
        active = active * (1.0 - nxt.done)
        return (nxt, active, returns, length, sums), record

    (_, _, returns, length, sums), records = jax.lax.scan(one_step, carry0, jax.random.split(act_key, num_steps))
    return returns, length, sums, records
