"""The shared loop's envs: training wrappers, rollouts, batched resets and the evaluator.

Env wrapping: brax's Vmap (or DomainRandomizationVmap) + EpisodeWrapper, then ``FinalObsWrapper``
(records the pre-reset observation in ``state.info['final_obs']``) and brax's AutoResetWrapper.  The
recorded final obs becomes ``Transition.next_observation`` so time-limit truncation can bootstrap from
V(final obs) (see ``op3mjx.algos.returns``).
"""

from __future__ import annotations

import functools
from typing import Callable, Optional

from brax import envs
from brax.envs.base import State, Wrapper
from brax.envs.wrappers import training as brax_wrappers
from brax.training import acting
from brax.training import types
import jax
import jax.numpy as jnp

from op3mjx.algos import devices as devices_lib


class FinalObsWrapper(Wrapper):
    """Stores the observation before auto-reset in ``info['final_obs']``.

    Must sit between ``EpisodeWrapper`` and ``AutoResetWrapper``.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        state.info["final_obs"] = state.obs
        return state


def wrap_for_training(env: envs.Env, episode_length: int,
                      action_repeat: int = 1,
                      randomization_fn: Optional[Callable] = None) -> Wrapper:
    """brax's ``envs.training.wrap`` plus ``FinalObsWrapper``."""
    if randomization_fn is None:
        env = brax_wrappers.VmapWrapper(env)
    else:
        env = brax_wrappers.DomainRandomizationVmapWrapper(env, randomization_fn)
    env = brax_wrappers.EpisodeWrapper(env, episode_length, action_repeat)
    env = FinalObsWrapper(env)
    return brax_wrappers.AutoResetWrapper(env)


_STATE_EXTRAS = ("truncation", "final_obs", "episode_metrics", "episode_done")


def rollout(env, env_state, policy, key, unroll_length: int):
    """Unroll ``unroll_length`` steps; returns (env_state, data[B,T], stats).

    ``data.next_observation`` is the true successor (``final_obs``); stats
    are sums over completed episodes of brax's episode metrics + a count.
    """
    env_state, data = acting.generate_unroll(
        env, env_state, policy, key, unroll_length, extra_fields=_STATE_EXTRAS)
    se = data.extras["state_extras"]
    done = se["episode_done"]
    stats = {k: jnp.sum(v * done) for k, v in se["episode_metrics"].items()}
    stats["episodes"] = jnp.sum(done)
    data = types.Transition(
        observation=data.observation, action=data.action, reward=data.reward,
        discount=data.discount, next_observation=se["final_obs"],
        extras={"policy_extras": data.extras["policy_extras"],
                "state_extras": {"truncation": se["truncation"]}})
    data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), data)
    return env_state, data, stats


def reset_envs(pmapped_reset, key, num_envs: int, devices) -> State:
    """This process's share of ``num_envs`` envs reset from ``key`` by the pmapped batch reset: leaves
    [local devices, num_envs / len(devices), ...] (all of them in a single process)."""
    keys = jnp.reshape(jax.random.split(key, num_envs), (len(devices), num_envs // len(devices), -1))
    return pmapped_reset(devices_lib.local_rows(keys, devices))


def make_evaluator(eval_env, make_policy, episode_length, action_repeat,
                   randomization_fn, num_eval_envs, deterministic_eval, key):
    """brax's ``acting.Evaluator`` of ``num_eval_envs`` envs on its own key stream ``key``."""
    v_randomization_fn = None
    if randomization_fn is not None:
        v_randomization_fn = functools.partial(
            randomization_fn, rng=jax.random.split(key, num_eval_envs))
    wrapped = envs.training.wrap(eval_env, episode_length=episode_length,
                                 action_repeat=action_repeat,
                                 randomization_fn=v_randomization_fn)
    return acting.Evaluator(
        wrapped, functools.partial(make_policy, deterministic=deterministic_eval),
        num_eval_envs=num_eval_envs, episode_length=episode_length,
        action_repeat=action_repeat, key=key)
