"""A tiny pure-jnp probe environment (a brax ``Env`` subclass) for the RL code.

It stands in for the OP3 env while building/testing the algorithms: same
interface (un-batched ``reset(rng)`` / ``step(state, action)``, actions in
[-1, 1]^A, ``state.metrics`` with per-step reward terms, ``state.info['rng']``),
so ``brax.envs.training.wrap`` applies unchanged.  The dynamic state lives in
``pipeline_state`` (a dict of arrays) because brax's ``AutoResetWrapper``
resets only ``pipeline_state`` and ``obs`` (not ``info``).

* ``PointMass`` (obs 2*dim, act dim): a point at ``p`` must reach a target
  ``g`` drawn uniformly in [-1, 1]^dim.  ``p' = clip(p + step_size * a, -1.5,
  1.5)`` (``step_size`` lives in ``env.sys`` so ``randomize_step_size`` can
  serve as a brax ``randomization_fn``); reward ``-|p' - g|`` per step (units: distance); the episode
  *terminates* (done=1, no bootstrap) when ``|p' - g| < goal_radius`` with a
  ``goal_bonus``; the training wrapper *truncates* at ``episode_length``.
  Obs = ``[g - p, p]``.  Random policy over 20 steps: return ~ -20;
  good policy: ~ -2.
"""

from __future__ import annotations

from brax.envs.base import Env, State
import jax
import jax.numpy as jnp


class PointMass(Env):
    """Move-to-target point mass (see module docstring)."""

    def __init__(self, dim: int = 2, step_size: float = 0.25,
                 goal_radius: float = 0.1, goal_bonus: float = 1.0):
        self._dim = int(dim)
        # ``sys`` mimics a PipelineEnv's system so brax's
        # DomainRandomizationVmapWrapper can randomise it (step size, per env).
        self.sys = {"step_size": jnp.asarray(step_size, jnp.float32)}
        self._goal_radius = float(goal_radius)
        self._goal_bonus = float(goal_bonus)

    def _obs(self, pos, goal):
        return jnp.concatenate([goal - pos, pos])

    def reset(self, rng: jax.Array) -> State:
        rng, k1, k2 = jax.random.split(rng, 3)
        pos = jax.random.uniform(k1, (self._dim,), minval=-1.0, maxval=1.0)
        goal = jax.random.uniform(k2, (self._dim,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros(())
        return State(
            pipeline_state={"pos": pos, "goal": goal},
            obs=self._obs(pos, goal),
            reward=zero,
            done=zero,
            metrics={"distance": zero, "reached": zero},
            info={"rng": rng},
        )

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        pos = jnp.clip(state.pipeline_state["pos"] + self.sys["step_size"] * action,
                       -1.5, 1.5)
        goal = state.pipeline_state["goal"]
        dist = jnp.linalg.norm(pos - goal)
        reached = (dist < self._goal_radius).astype(jnp.float32)
        reward = -dist + self._goal_bonus * reached
        metrics = dict(state.metrics)  # keep keys wrappers may have added
        metrics.update(distance=dist, reached=reached)
        return state.replace(pipeline_state={"pos": pos, "goal": goal},
                             obs=self._obs(pos, goal), reward=reward,
                             done=reached, metrics=metrics)

    @property
    def observation_size(self) -> int:
        return 2 * self._dim

    @property
    def action_size(self) -> int:
        return self._dim

    @property
    def backend(self) -> str:
        return "jax"


def randomize_step_size(sys, rng):
    """``randomization_fn`` for ``PointMass``: step size x U(0.5, 1.5) per env."""
    scale = jax.vmap(lambda k: jax.random.uniform(k, (), minval=0.5, maxval=1.5))(rng)
    sys_v = {"step_size": sys["step_size"] * scale}
    return sys_v, {"step_size": 0}


def random_batch(networks, params, normalizer_params, key: jax.Array,
                 batch: int, unroll: int, obs_size: int,
                 p_term: float = 0.1, p_trunc: float = 0.1):
    """A synthetic ``[batch, unroll]`` on-policy ``Transition`` for tests.

    Observations are N(0, 1); actions are sampled from ``params.policy``
    exactly as brax's inference fn does (``raw_action``, ``log_prob``,
    ``distribution_params`` in ``policy_extras``); rewards N(0, 1); random
    terminations / truncations (never both on one step).
    """
    from brax.training import types

    k_obs, k_next, k_act, k_r, k_term, k_trunc = jax.random.split(key, 6)
    obs = jax.random.normal(k_obs, (batch, unroll, obs_size))
    next_obs = jax.random.normal(k_next, (batch, unroll, obs_size))
    dist = networks.parametric_action_distribution
    logits = networks.policy_network.apply(normalizer_params, params.policy, obs)
    raw = dist.sample_no_postprocessing(logits, k_act)
    log_prob = dist.log_prob(logits, raw)
    term = (jax.random.uniform(k_term, (batch, unroll)) < p_term).astype(jnp.float32)
    trunc = (jax.random.uniform(k_trunc, (batch, unroll)) < p_trunc).astype(jnp.float32)
    trunc = trunc * (1.0 - term)
    return types.Transition(
        observation=obs, action=dist.postprocess(raw),
        reward=jax.random.normal(k_r, (batch, unroll)),
        discount=1.0 - jnp.maximum(term, trunc), next_observation=next_obs,
        extras={"policy_extras": {"raw_action": raw, "log_prob": log_prob,
                                  "distribution_params": logits},
                "state_extras": {"truncation": trunc}})


# ------------------------------------------------ probe training recipes ---
# Shared by tests (in-process and the kill/resume worker subprocesses) so
# every run of an algorithm uses exactly the same setup.

PROBE_COMMON = dict(num_envs=32, episode_length=20, run_evals=False)
# PPO / TRPO unroll a whole probe episode per update, so every update's history has finished episodes
# (independent of the OP3 recipe's default unroll)
PROBE_HPARAMS = {
    "ppo": dict(unroll_length=PROBE_COMMON["episode_length"]),
    "a2c": dict(learning_rate=1.5e-3),
    "trpo": dict(unroll_length=PROBE_COMMON["episode_length"]),
}
PROBE_TIMESTEPS = 60_000


def probe_network_factory(obs_size, action_size, preprocess_observations_fn):
    from brax.training.agents.ppo import networks as ppo_networks
    return ppo_networks.make_ppo_networks(
        obs_size, action_size,
        preprocess_observations_fn=preprocess_observations_fn,
        policy_hidden_layer_sizes=(16, 16), value_hidden_layer_sizes=(16, 16))


def train_probe(algo: str, num_timesteps: int = PROBE_TIMESTEPS, seed: int = 0,
                kill_at_update=None, **kwargs):
    """Train ``algo`` on ``PointMass``; returns (make_policy, params, history).

    ``history`` = list of (env_steps, update_step, episode_sum_reward) per
    progress call.  ``kill_at_update``: SIGKILL this process at the first
    progress call whose update_step equals it (kill/resume tests).
    """
    import os
    import signal
    from op3mjx.algos import ALGORITHMS

    history = []

    def progress(env_steps, metrics):
        history.append((int(env_steps), int(metrics["update_step"]),
                        float(metrics.get("training/episode_sum_reward", float("nan")))))
        if kill_at_update is not None and metrics["update_step"] == kill_at_update:
            os.kill(os.getpid(), signal.SIGKILL)

    opts = dict(PROBE_COMMON, network_factory=probe_network_factory,
                **PROBE_HPARAMS[algo])
    opts.update(kwargs)
    make_policy, params, _ = ALGORITHMS[algo].train(
        PointMass(), num_timesteps, seed=seed, progress_fn=progress, **opts)
    return make_policy, params, history


def main(argv=None):
    """CLI used by the kill/resume tests: train, then save params + history."""
    import argparse
    import json
    import numpy as np

    ap = argparse.ArgumentParser()
    ap.add_argument("--algo", required=True)
    ap.add_argument("--timesteps", type=int, default=PROBE_TIMESTEPS)
    ap.add_argument("--checkpoint-dir")
    ap.add_argument("--checkpoint-every", type=int)
    ap.add_argument("--num-evals", type=int, default=3)
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--kill-at", type=int)
    ap.add_argument("--keep-all", action="store_true")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    _, params, history = train_probe(
        a.algo, a.timesteps, kill_at_update=a.kill_at,
        checkpoint_dir=a.checkpoint_dir, checkpoint_every=a.checkpoint_every,
        num_evals=a.num_evals, resume=a.resume,
        max_to_keep=None if a.keep_all else 3)
    leaves = jax.tree_util.tree_leaves(params)
    np.savez(a.out + ".npz", *[np.asarray(x) for x in leaves])
    with open(a.out + ".json", "w") as f:
        json.dump(history, f)


if __name__ == "__main__":
    main()


def random_policy_return(num_envs: int = 256, episode_length: int = 20,
                         seed: int = 0) -> float:
    """Mean undiscounted first-episode return of uniform random actions."""
    from brax import envs as brax_envs

    env = brax_envs.training.wrap(PointMass(), episode_length=episode_length)

    @jax.jit
    def run(key):
        state = env.reset(jax.random.split(key, num_envs))

        def step(carry, k):
            state, ret, alive = carry
            a = jax.random.uniform(k, (num_envs, env.action_size), minval=-1.0,
                                   maxval=1.0)
            state = env.step(state, a)
            ret = ret + alive * state.reward
            return (state, ret, alive * (1.0 - state.done)), None

        init = (state, jnp.zeros(num_envs), jnp.ones(num_envs))
        (_, ret, _), _ = jax.lax.scan(step, init,
                                      jax.random.split(key, episode_length))
        return jnp.mean(ret)

    return float(run(jax.random.PRNGKey(seed)))
