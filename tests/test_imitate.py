"""Behaviour cloning into the training networks (op3mjx.imitate) and the warm-start run dir it writes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import env as env_lib
from op3mjx import imitate, networks


def _clock_demos(n: int = 512, obs_size: int = 12, seed: int = 0) -> imitate.Demonstrations:
    """Synthetic demonstrations: noise features, the clock last; the action switches on the clock."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, obs_size)).astype(np.float32)
    obs[:, -1] = rng.integers(0, 20, n) / 10.0 - 1.0
    action = np.where(obs[:, -1:] < -0.75, [0.8, -0.5, 0.0, 0.9, 0.2, 0.5], [0.1, 0.0, 0.0, 0.2, 0.0, 0.0])
    ret = (10.0 * (1.0 - obs[:, -1])).astype(np.float32)
    return imitate.Demonstrations(obs=obs, action=action.astype(np.float32), ret=ret, episodes=n, successes=0)


def test_clone_reproduces_the_teacher_and_loads_as_a_warm_start(tmp_path):
    config = env_lib.EnvConfig(terrain="paper_x4", observe_gait_step=True)
    demos = _clock_demos(obs_size=env_lib.observation_size(config))  # the env's observation size
    network = networks.NetworkConfig()
    params, fit = imitate.fit_warm_start(demos, network, init_std=0.3, epochs=1500, learning_rate=1e-3, seed=0)
    assert fit["mean_action_error"] < 0.02 and fit["max_action_error"] < 0.25, fit
    assert fit["value_loss"] < 0.05 * fit["return_var"], fit
    np.testing.assert_allclose(np.asarray(params[0].mean), demos.obs.mean(0), atol=1e-4)  # normaliser fitted

    out = imitate.write_warm_start(tmp_path / "ws", params, network, config, {"fit": fit})
    networks.check_init_from(out, network, env_lib.observation_size(config))  # accepted by --init-from
    loaded = networks.load_run(out)
    policy = loaded.make_policy(loaded.params, deterministic=True)
    act = np.asarray(jax.jit(lambda o: policy(o, jax.random.PRNGKey(0))[0])(demos.obs[:64]))
    np.testing.assert_allclose(act, demos.action[:64], atol=0.1)
    # the stochastic policy's std is the requested one (brax tanh-normal: softplus(raw) + 0.001)
    out_net = networks.build_networks(network, demos.obs.shape[1], 6).policy_network.apply(
        loaded.params[0], loaded.params[1], demos.obs[:64])
    std = jax.nn.softplus(jnp.split(out_net, 2, axis=-1)[1]) + 1e-3
    np.testing.assert_allclose(np.asarray(std), 0.3, atol=0.03)


def test_fit_refuses_empty_data_and_bad_settings():
    demos = _clock_demos(n=8)
    both = demos + _clock_demos(n=4, seed=1)  # DAgger's aggregation
    assert len(both.obs) == len(both.action) == len(both.ret) == 12 and both.episodes == 12
    np.testing.assert_array_equal(both.obs[:8], demos.obs)
    empty = imitate.Demonstrations(obs=demos.obs[:0], action=demos.action[:0], ret=demos.ret[:0],
                                   episodes=0, successes=0)
    with pytest.raises(ValueError, match="no demonstration"):
        imitate.fit_warm_start(empty, networks.NetworkConfig(), 0.3, 10, 1e-3, 0)
    with pytest.raises(ValueError, match="init_std"):
        imitate.fit_warm_start(demos, networks.NetworkConfig(), 0.0, 10, 1e-3, 0)


def test_demonstrations_follow_the_teacher_and_hold_the_reward_to_go():
    config = env_lib.EnvConfig(terrain="paper", observe_gait_step=True, episode_steps=3)
    env = env_lib.OP3Env(config)
    constant = jnp.array([0.5, 0.0, 0.0, -0.5, 0.0, 0.0], jnp.float32)
    teacher = lambda obs, key: constant + 0.0 * obs[-1]  # noqa: E731
    demos = imitate.collect_demonstrations(env, teacher, num_envs=2, noise_std=0.5, noisy_fraction=0.5,
                                           discount=0.9, seed=0)
    assert demos.episodes == 2 and 2 <= len(demos.obs) <= 6
    np.testing.assert_allclose(demos.action, np.broadcast_to(constant, demos.action.shape))  # labels: clean teacher
    # the clock of the recorded observations starts at -1 (reset) for both envs
    assert np.sum(np.isclose(demos.obs[:, -1], -1.0)) == 2
    with pytest.raises(ValueError, match="bad sizes"):
        imitate.collect_demonstrations(env, teacher, num_envs=0, noise_std=0.5, noisy_fraction=0.5,
                                       discount=0.9, seed=0)


def test_reward_to_go_stops_at_the_episode_end():
    reward = np.array([[1.0, 5.0], [2.0, 6.0], [3.0, 7.0]], np.float32)
    alive = np.array([[True, True], [True, False], [False, False]])
    ret = imitate.reward_to_go(reward, alive, 0.9)
    np.testing.assert_allclose(ret, [[1.0 + 0.9 * 2.0, 5.0], [2.0, 0.0], [0.0, 0.0]], rtol=1e-6)


def test_warm_start_cli_refuses_a_missing_or_position_timed_schedule_and_bad_physics(tmp_path):
    from experiments import warm_start
    with pytest.raises(SystemExit, match="--schedule"):
        warm_start.main(["--schedule", str(tmp_path / "missing.json"), "--out", str(tmp_path / "ws")])
    position = tmp_path / "position.json"  # a result row without climb_at: timed by position, not the clock
    position.write_text('{"results": [{"climb": {}, "cruise": {}, "near_m": 0.05, "far_m": 0.15}]}')
    with pytest.raises(SystemExit, match="step-timed"):
        warm_start.main(["--schedule", str(position), "--out", str(tmp_path / "ws")])
    with pytest.raises(SystemExit):
        warm_start.main(["--sim", "iteration=1", "--out", str(tmp_path / "ws")])
    assert not (tmp_path / "ws").exists()
