"""The memory observation option (`EnvConfig.memory_windows`): shapes, jit and vmap in the MJX env, and the same
observation from the NumPy runtime that native MuJoCo evaluation and the robot use."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import deploy, evaluate, export
from op3mjx.env import MAX_MEMORY_WINDOWS, EnvConfig, OP3Env, observation_size
from test_deploy import make_params

K = 3


@pytest.fixture(scope="module")
def memory_env():
    return OP3Env(EnvConfig(terrain="flat", preprocess="fuzzy_a", memory_windows=K, episode_steps=6))


def reset_and_two_steps(env: OP3Env, seed: int) -> list:
    """Two envs (vmapped): the states after reset and after each of two steps under a constant action."""
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    action = jnp.full((2, 6), 0.2)
    states = [reset(jax.random.split(jax.random.PRNGKey(seed), 2))]
    for _ in range(2):
        states.append(step(states[-1], action))
    return states


@pytest.fixture(scope="module")
def two_steps(memory_env):
    return reset_and_two_steps(memory_env, seed=0)


def test_observation_holds_the_earlier_windows_newest_first(memory_env, two_steps):
    env = memory_env
    f = env.preprocessor.output_size
    obs = [np.asarray(s.obs) for s in two_steps]
    assert env.observation_size == observation_size(env.config) == K * f + 6 + 1
    assert all(o.shape == (2, env.observation_size) for o in obs)
    np.testing.assert_array_equal(obs[0][:, f:K * f], 0.0)  # nothing before the first window
    np.testing.assert_allclose(obs[1][:, f:2 * f], obs[0][:, :f])  # last window's features, one step later
    np.testing.assert_allclose(obs[2][:, f:2 * f], obs[1][:, :f])
    np.testing.assert_allclose(obs[2][:, 2 * f:3 * f], obs[0][:, :f])  # two steps later, one slot further
    assert not np.allclose(obs[1][:, :f], obs[0][:, :f])  # the windows differ: the shift is visible


def test_numpy_runtime_builds_the_same_observation(memory_env, two_steps, tmp_path):
    env = memory_env
    _, params = make_params(env.observation_size, seed=5)
    policy = deploy.Policy.load(export.export_policy(params, env.config, tmp_path / "memory_policy", algo="ppo"))
    assert policy.memory_windows == K and policy.obs_size == env.observation_size
    assert [s["name"] for s in policy.spec["observation"]["segments"]] == [
        "features", "feature_history", "previous_action", "swing_flag"]
    command = None
    for k, state in enumerate(two_steps):
        window = np.asarray(state.info["acc_window"])[0]
        previous = np.zeros(6) if k == 0 else np.full(6, 0.2)
        swing = 1.0 if k % 2 == 0 else -1.0  # the first step starts at P1
        command = policy.act(window, command, swing, previous_action=previous)
        np.testing.assert_allclose(command.observation, np.asarray(state.obs)[0], rtol=1e-5, atol=1e-5)
    assert command.history.shape == (K - 1, policy.feature_size)


def test_native_evaluation_runs_a_memory_policy(memory_env, tmp_path):
    _, params = make_params(memory_env.observation_size, seed=6)
    policy = deploy.Policy.load(export.export_policy(params, memory_env.config, tmp_path / "p", algo="ppo"))
    result = evaluate.evaluate_mujoco(policy, "flat", episodes=1, seed=0, num_steps=3)
    assert result.length[0] == 3 and np.isfinite(result.returns).all()


@pytest.mark.parametrize("bad", [0, MAX_MEMORY_WINDOWS + 1, 2.0])
def test_bad_memory_windows_raise(bad):
    with pytest.raises(ValueError):
        dataclasses.replace(EnvConfig(), memory_windows=bad)
