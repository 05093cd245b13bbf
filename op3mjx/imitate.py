"""Behaviour cloning into the training networks: a warm start for `op3mjx.train --init-from`.

A teacher `teacher(obs, key) -> (6,) action` (any jnp function of the observation, e.g. a gait schedule timed
by the episode clock) is rolled out in the MJX env, with Gaussian noise on its actions in part of the envs so
the data also covers states off the teacher's own path (the teacher is still asked what it would do there).
Then the brax PPO networks of `op3mjx.train` are fitted to that data: the observation normaliser to the
observations' mean/std, the policy's tanh-Gaussian to the teacher's action (pre-tanh mean = atanh(action),
std = `init_std`), the value network to the discounted returns. `write_warm_start` saves the result as a run
dir that `--init-from` (and `networks.load_run`, `op3mjx.export`) accept.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from op3mjx import env as env_lib
from op3mjx import networks, run_io
from op3mjx.algos.base import raw_scale

ACTION_LIMIT = 0.99  # targets are clipped to |a| <= this before atanh (the policy's tanh never reaches 1)


@dataclasses.dataclass(frozen=True)
class Demonstrations:
    """Teacher rollouts, flattened over the valid (env, step) pairs; n samples.

    obs: (n, obs_size); action: (n, 6) the teacher's action at obs (in [-1, 1]); ret: (n,) discounted
    return from that step to the episode's end; episodes / successes: rollouts and how many crossed
    (noisy envs included)."""

    obs: np.ndarray
    action: np.ndarray
    ret: np.ndarray
    episodes: int
    successes: int

    def __add__(self, other: "Demonstrations") -> "Demonstrations":
        """Both data sets in one (DAgger's aggregation)."""
        return Demonstrations(np.concatenate([self.obs, other.obs]), np.concatenate([self.action, other.action]),
                              np.concatenate([self.ret, other.ret]), self.episodes + other.episodes,
                              self.successes + other.successes)


def collect_demonstrations(env: env_lib.OP3Env, teacher: Callable, num_envs: int, noise_std: float,
                           noisy_fraction: float, discount: float, seed: int,
                           behaviour: Callable | None = None) -> Demonstrations:
    """Runs `num_envs` episodes (to `env.config.episode_steps`) in `env`, labelled with `teacher`'s actions.

    The executed action a is `behaviour(obs, key)`'s (default: the teacher's; a clone's for DAgger), and in
    the first round(noisy_fraction * num_envs) envs tanh(atanh(a) + noise_std * N(0, 1)) instead."""
    if num_envs < 1 or noise_std < 0 or not 0 <= noisy_fraction <= 1 or not 0 < discount <= 1:
        raise ValueError(f"collect_demonstrations: bad sizes (num_envs={num_envs}, noise_std={noise_std}, "
                         f"noisy_fraction={noisy_fraction}, discount={discount})")
    steps = env.config.episode_steps
    noisy = jnp.arange(num_envs) < round(noisy_fraction * num_envs)
    behaviour = teacher if behaviour is None else behaviour

    @jax.jit
    def rollout(key):
        key_reset, key_run = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(key_reset, num_envs))

        def one_step(carry, key):
            state, alive = carry
            k_teacher, k_act, k_noise = jax.random.split(key, 3)
            target = jax.vmap(teacher)(state.obs, jax.random.split(k_teacher, num_envs))
            act = jax.vmap(behaviour)(state.obs, jax.random.split(k_act, num_envs))
            pre = jnp.arctanh(jnp.clip(act, -ACTION_LIMIT, ACTION_LIMIT))
            explore = jnp.tanh(pre + noise_std * jax.random.normal(k_noise, pre.shape))
            executed = jnp.where(noisy[:, None], explore, act)
            nxt = jax.vmap(env.step)(state, executed)
            record = (state.obs, target, nxt.reward, alive, nxt.metrics["success"])
            return (nxt, alive & (nxt.done < 0.5)), record

        alive = jnp.ones(num_envs, bool)
        _, records = jax.lax.scan(one_step, (state, alive), jax.random.split(key_run, steps))
        return records

    obs, target, reward, alive, success = jax.device_get(rollout(jax.random.PRNGKey(seed)))
    ret = reward_to_go(reward, alive, discount)
    valid = alive.astype(bool)
    return Demonstrations(obs=obs[valid], action=target[valid], ret=ret[valid], episodes=num_envs,
                          successes=int((success * alive).sum()))


def reward_to_go(reward: np.ndarray, alive: np.ndarray, discount: float) -> np.ndarray:
    """(T, N) discounted return from each step to its episode's end; steps where `alive` is false (after
    the episode ended) count nothing and get 0."""
    ret, acc = np.zeros_like(reward), np.zeros(reward.shape[1:], reward.dtype)
    for t in range(len(reward) - 1, -1, -1):
        acc = np.where(alive[t], reward[t] + discount * acc, 0.0)
        ret[t] = acc
    return ret


def fit_warm_start(demos: Demonstrations, network: networks.NetworkConfig, init_std: float, epochs: int,
                   learning_rate: float, seed: int) -> tuple[Any, dict]:
    """(normalizer, policy, value) params of `network` fitted to `demos` (full-batch Adam, `epochs` steps
    each), and the fit's diagnostics: final losses and the max |deterministic action - teacher action|."""
    from brax.training.acme import running_statistics
    if init_std <= 0 or epochs < 1 or learning_rate <= 0:
        raise ValueError(f"fit_warm_start: init_std, epochs and learning_rate must be > 0 "
                         f"(got {init_std}, {epochs}, {learning_rate})")
    if len(demos.obs) == 0:
        raise ValueError("fit_warm_start: no demonstration samples")
    obs_size, action_size = demos.obs.shape[1], demos.action.shape[1]
    nets = networks.build_networks(network, obs_size, action_size)
    template = networks.params_template(nets, obs_size)
    normalizer = running_statistics.update(template[0], jnp.asarray(demos.obs))
    obs = jnp.asarray(demos.obs)
    pre_mean = jnp.arctanh(jnp.clip(jnp.asarray(demos.action), -ACTION_LIMIT, ACTION_LIMIT))
    raw_std = jnp.full_like(pre_mean, raw_scale(init_std))
    ret = jnp.asarray(demos.ret)

    def policy_loss(p):
        out = nets.policy_network.apply(normalizer, p, obs)
        loc, raw = jnp.split(out, 2, axis=-1)
        return jnp.mean((loc - pre_mean) ** 2) + jnp.mean((raw - raw_std) ** 2)

    def value_loss(p):
        return jnp.mean((nets.value_network.apply(normalizer, p, obs) - ret) ** 2)

    key_p, key_v = jax.random.split(jax.random.PRNGKey(seed))
    policy = _fit(policy_loss, nets.policy_network.init(key_p), epochs, learning_rate)
    value = _fit(value_loss, nets.value_network.init(key_v), epochs, learning_rate)
    loc = jnp.split(nets.policy_network.apply(normalizer, policy, obs), 2, axis=-1)[0]
    action_err = jnp.abs(jnp.tanh(loc) - jnp.clip(jnp.asarray(demos.action), -ACTION_LIMIT, ACTION_LIMIT))
    diagnostics = {"policy_loss": float(policy_loss(policy)), "value_loss": float(value_loss(value)),
                   "return_var": float(jnp.var(ret)), "max_action_error": float(action_err.max()),
                   "mean_action_error": float(action_err.mean()), "samples": int(len(demos.obs))}
    return jax.device_get((normalizer, policy, value)), diagnostics


def _fit(loss_fn: Callable, params: Any, steps: int, learning_rate: float) -> Any:
    opt = optax.adam(learning_rate)

    @jax.jit
    def run(params):
        def one(carry, _):
            params, state = carry
            grads = jax.grad(loss_fn)(params)
            updates, state = opt.update(grads, state, params)
            return (optax.apply_updates(params, updates), state), None
        (params, _), _ = jax.lax.scan(one, (params, opt.init(params)), None, length=steps)
        return params

    return run(params)


def write_warm_start(out_dir: str | Path, params: Any, network: networks.NetworkConfig,
                     env_config: env_lib.EnvConfig, info: dict) -> Path:
    """Writes `params` as a run dir for `--init-from` / `networks.load_run` (policy.json + params.msgpack) and
    `info` as warm_start.json; returns the dir."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    networks.write_params(out, params, "imitation", 0, network, env_config, int(np.shape(params[0].mean)[0]),
                          len(env_lib.gait.POLICY_PARAM_NAMES))
    run_io.write_json(out / "warm_start.json", {"written_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), **info})
    return out
