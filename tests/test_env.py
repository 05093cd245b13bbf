"""The RL environment: shapes for every preprocessing and terrain, and behaviour of the episode."""

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training

from op3mjx import gait, preprocess, rollout, scene
from op3mjx.env import WINDOW, EnvConfig, make_env

N = 3  # envs in the batched tests


@pytest.mark.parametrize("terrain, prep", [(t, "raw") for t in scene.TERRAIN_PRESETS]
                         + [("paper_x4", p) for p in preprocess.PREPROCESSINGS if p != "raw"])
def test_shapes_for_every_preprocessing_and_terrain(terrain, prep):
    """Shapes of one env's reset and step, every terrain (the model) and every preprocessing (the observation;
    the two are independent). Traced, not compiled, and un-batched: vmap triples the trace time, and the
    batched tests below run vmapped envs."""
    env = make_env(terrain, prep)
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    nxt = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((env.action_size,), jnp.float32))
    assert env.observation_size == preprocess.make_preprocessor(prep).output_size + 7
    assert state.obs.shape == nxt.obs.shape == (env.observation_size,)
    assert nxt.reward.shape == nxt.done.shape == ()
    assert nxt.info["acc_window"].shape == (WINDOW, 3)


def test_bad_config_names_the_choices():
    with pytest.raises(ValueError, match="raw, wavelet, fuzzy_a, fuzzy_b"):
        EnvConfig(preprocess="fft")
    with pytest.raises(ValueError, match="valid choices"):
        EnvConfig(terrain="moon")
    with pytest.raises(ValueError, match="x_move"):
        EnvConfig(step_length=1.0)


def test_action_mapping_is_absolute_around_the_defaults():
    env = make_env("flat", "raw")
    names = gait.POLICY_PARAM_NAMES
    zero = np.asarray(gait.policy_params(env.action_to_params(jnp.zeros(6))))
    assert zero[names.index("x_move")] == pytest.approx(env.config.step_length)
    assert zero[names.index("foot_height")] == pytest.approx(float(gait.GaitParams.default().foot_height))
    lo = np.asarray(gait.policy_params(env.action_to_params(-jnp.ones(6))))
    hi = np.asarray(gait.policy_params(env.action_to_params(jnp.full(6, 7.0))))  # clipped to +1
    bounds = np.array([gait.POLICY_PARAM_BOUNDS[n] for n in names])
    np.testing.assert_allclose(lo, bounds[:, 0], rtol=1e-6)
    np.testing.assert_allclose(hi, bounds[:, 1], rtol=1e-6)


@pytest.fixture(scope="module")
def flat_env():
    return make_env("flat", "raw", episode_steps=12)


@pytest.fixture(scope="module")
def batched(flat_env):
    return jax.jit(jax.vmap(flat_env.reset)), jax.jit(jax.vmap(flat_env.step))


def test_standing_window_reads_gravity(flat_env, batched):
    reset, _ = batched
    state = reset(jax.random.split(jax.random.PRNGKey(1), N))
    standing = np.asarray(state.info["acc_window"][:, 8:WINDOW // 2])  # the settle half of reset
    norm = np.linalg.norm(standing, axis=-1)
    np.testing.assert_allclose(norm.mean(), 9.81, atol=0.3)
    # Trunk leans 7 deg forward in the stance: z carries g cos 7 deg, x about g sin 7 deg.
    assert standing[..., 2].mean() == pytest.approx(9.81 * np.cos(np.radians(7)), abs=0.3)
    assert abs(standing[..., 1].mean()) < 0.3


def test_deterministic_for_a_key(batched):
    reset, step = batched
    keys = jax.random.split(jax.random.PRNGKey(2), N)
    a = step(reset(keys), jnp.full((N, 6), 0.3))
    b = step(reset(keys), jnp.full((N, 6), 0.3))
    np.testing.assert_array_equal(np.asarray(a.obs), np.asarray(b.obs))
    assert np.isfinite(np.asarray(a.obs)).all() and np.isfinite(np.asarray(a.reward)).all()


def test_pushed_over_terminates_with_negative_return(batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(3), N))
    qvel = state.pipeline_state.qvel.at[:, 1].set(1.2)  # shove the whole robot sideways at 1.2 m/s
    state = state.replace(pipeline_state=state.pipeline_state.replace(qvel=qvel))
    total, done, fell = np.zeros(N), np.zeros(N, bool), np.zeros(N, bool)
    for _ in range(3):
        state = step(state, jnp.zeros((N, 6)))
        live = ~done
        total += np.where(live, np.asarray(state.reward), 0.0)
        fell |= live & (np.asarray(state.metrics["fell"]) > 0)
        done |= np.asarray(state.done) > 0
    assert done.all() and fell.all()
    assert (total < -20).all()


def test_trunk_past_the_finish_line_reports_success(flat_env, batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(4), N))
    qpos = state.pipeline_state.qpos.at[:, 0].set(flat_env.terrain.finish_x + 0.05)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos))
    nxt = step(state, jnp.zeros((N, 6)))
    assert (np.asarray(nxt.metrics["success"]) == 1).all() and (np.asarray(nxt.done) == 1).all()
    assert (np.asarray(nxt.metrics["success_bonus"]) > 0).all()


def test_acc_std_per_metre_scales_the_penalty_with_forward_progress(flat_env, batched):
    """acc_std_per_m adds w * max(progress, 0) * (window std) to the acc_std penalty; the motion is unchanged."""
    reset, step = batched
    per_m = make_env("flat", "raw", episode_steps=12,
                     reward=dataclasses.replace(flat_env.config.reward, acc_std_per_m=10.0))
    keys = jax.random.split(jax.random.PRNGKey(9), N)
    base = step(reset(keys), jnp.zeros((N, 6)))
    other = jax.jit(jax.vmap(per_m.step))(jax.jit(jax.vmap(per_m.reset))(keys), jnp.zeros((N, 6)))
    np.testing.assert_allclose(np.asarray(other.pipeline_state.qpos), np.asarray(base.pipeline_state.qpos))
    progress = np.asarray(base.metrics["distance"])
    assert (progress > 0.01).all()
    w = flat_env.config.reward.acc_std
    np.testing.assert_allclose(np.asarray(other.metrics["acc_std"]),
                               np.asarray(base.metrics["acc_std"]) * (w + 10.0 * progress) / w, rtol=1e-4)
    np.testing.assert_allclose(np.asarray(other.reward - base.reward),
                               np.asarray(other.metrics["acc_std"] - base.metrics["acc_std"]), rtol=1e-4, atol=1e-5)


def test_nonfinite_physics_ends_only_that_env(batched):
    reset, step = batched
    state = reset(jax.random.split(jax.random.PRNGKey(5), N))
    qvel = state.pipeline_state.qvel.at[0, 7].set(jnp.nan)
    state = state.replace(pipeline_state=state.pipeline_state.replace(qvel=qvel))
    nxt = step(state, jnp.zeros((N, 6)))
    assert float(nxt.metrics["nonfinite"][0]) == 1 and float(nxt.done[0]) == 1
    assert (np.asarray(nxt.metrics["nonfinite"][1:]) == 0).all() and (np.asarray(nxt.done[1:]) == 0).all()
    assert np.isfinite(np.asarray(nxt.obs)).all() and np.isfinite(np.asarray(nxt.reward)).all()
    assert np.isfinite(np.asarray(nxt.pipeline_state.qpos)).all()
    # the discarded window adds no samples to the episode's acc std; the others add their 128
    counts = np.asarray(nxt.metrics["acc_count"])
    assert counts[0] == 0 and (counts[1:] == 128).all()
    assert all(float(nxt.metrics[f"acc_{s}_{a}"][0]) == 0 for s in ("sum", "sq_sum") for a in "xyz")


def test_brax_training_wrappers_auto_reset(flat_env):
    env = brax_training.wrap(flat_env, episode_length=2)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(6), N))
    step = jax.jit(env.step)
    first_obs = np.asarray(state.obs)
    state = step(state, jnp.zeros((N, 6)))
    assert (np.asarray(state.done) == 0).all()
    state = step(state, jnp.zeros((N, 6)))
    assert (np.asarray(state.done) == 1).all()
    np.testing.assert_allclose(np.asarray(state.obs), first_obs)  # reset to the episode's first state
    assert np.asarray(state.info["episode_metrics"]["distance"]).min() > 0.02
    # The next episode starts afresh: its clock, phase and progress do not carry over.
    state = step(state, jnp.zeros((N, 6)))
    assert (np.asarray(state.done) == 0).all()
    assert (np.asarray(state.metrics["distance"]) > 0).all() and (np.asarray(state.metrics["timeout"]) == 0).all()
    assert (np.asarray(state.info["gait_step"]) == 1).all()


def test_gait_step_observation_is_the_episode_clock(flat_env, batched):
    """observe_gait_step appends 2 k / episode_steps - 1 for the k-th step about to start; the rest of the
    observation is the study's, unchanged."""
    clocked = make_env("flat", "raw", episode_steps=4, observe_gait_step=True)
    assert clocked.observation_size == flat_env.observation_size + 1
    reset, step = jax.jit(jax.vmap(clocked.reset)), jax.jit(jax.vmap(clocked.step))
    plain_reset, plain_step = batched
    keys = jax.random.split(jax.random.PRNGKey(11), N)  # N: the plain programs are the fixture's, compiled
    state, plain = reset(keys), plain_reset(keys)
    action = jnp.full((N, 6), 0.3)
    clock = [np.asarray(state.obs[:, -1])]
    for _ in range(4):
        # two programs (with and without the clock) round differently; contacts amplify it to ~1e-5 in 4 steps
        np.testing.assert_allclose(np.asarray(state.obs[:, :-1]), np.asarray(plain.obs), atol=1e-4)
        state, plain = step(state, action), plain_step(plain, action)
        clock.append(np.asarray(state.obs[:, -1]))
    np.testing.assert_allclose(np.stack(clock), np.repeat([[-1.0], [-0.5], [0.0], [0.5], [1.0]], N, axis=1))
    assert (np.asarray(state.done) == 1).all() and (np.asarray(state.metrics["timeout"]) == 1).all()
    with pytest.raises(ValueError, match="invalid EnvConfig"):
        EnvConfig(observe_gait_step="yes")


def test_default_gait_on_flat_walks_the_whole_episode(flat_env):
    result = rollout.evaluate(flat_env, rollout.zero_policy, num_episodes=2, record_episodes=1)
    assert not result.fell.any() and not result.success.any()
    assert (result.length == flat_env.config.episode_steps).all()
    x = result.records["x"][:, 0]
    assert result.distance.min() > 0.5 and (np.diff(x) > 0).mean() > 0.9  # forward, step after step


def test_default_gait_crosses_paper_with_a_return_over_50():
    env = make_env("paper", "wavelet", episode_steps=25)
    result = rollout.evaluate(env, rollout.zero_policy, num_episodes=2)
    assert result.success.all()
    assert (result.returns > 50).all()
    assert np.all((result.acc_std > 0.1) & (result.acc_std < 5.0))
