"""Domain randomisation: the intended fields vary per env within range and nothing else changes; the env
follows randomised platform heights and adds IMU noise/bias; train wires it into every algorithm."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_wrappers

from op3mjx import brax_env, randomize, run_config, typed_config
from op3mjx.algos import loop
from op3mjx.env import EnvConfig, OP3Env
from op3mjx.randomize import RandomizationConfig

N = 6
CHANGED = {"pair_friction", "body_mass", "body_inertia", "actuator_gainprm", "actuator_biasprm", "dof_damping",
           "geom_size", "geom_pos"}


@pytest.fixture(scope="module")
def env():
    return OP3Env(EnvConfig(terrain="paper_x4", preprocess="raw"))


@pytest.fixture(scope="module")
def randomized(env):
    fn = randomize.make_randomization_fn(env.mj_model, RandomizationConfig())
    sys_v, in_axes = fn(env.sys, rng=jax.random.split(jax.random.PRNGKey(0), N))
    return fn, sys_v, in_axes


def _ratio(batched, nominal):
    return np.asarray(batched) / np.where(np.asarray(nominal) == 0, 1.0, np.asarray(nominal))[None]


def test_intended_fields_vary_per_env_within_range(env, randomized):
    _, sys_v, _ = randomized
    cfg, where, sys = RandomizationConfig(), randomize.targets(env.mj_model), env.sys
    assert len(where.sole_pairs) == 8 * 5 and len(where.platforms) == 4 and len(where.actuators) == 20
    mu = np.asarray(sys_v.pair_friction)[:, where.sole_pairs, :2]
    assert (mu >= cfg.friction[0]).all() and (mu <= cfg.friction[1]).all() and mu[:, 0, 0].std() > 0
    np.testing.assert_array_equal(mu[..., 0], mu[..., 1])  # both sliding directions alike
    checks = [
        (_ratio(sys_v.body_mass, sys.body_mass)[:, where.robot_bodies], cfg.mass_scale),
        (_ratio(sys_v.body_inertia, sys.body_inertia)[:, where.robot_bodies, 0], cfg.mass_scale),
        (_ratio(sys_v.actuator_gainprm, sys.actuator_gainprm)[:, where.actuators, 0], cfg.kp_scale),
        (_ratio(sys_v.dof_damping, sys.dof_damping)[:, where.servo_dofs], cfg.damping_scale),
        (_ratio(sys_v.geom_size, sys.geom_size)[:, where.platforms, 2], cfg.platform_height_scale),
    ]
    for ratio, (lo, hi) in checks:
        assert (ratio >= lo - 1e-6).all() and (ratio <= hi + 1e-6).all()
        assert (ratio.std(axis=0) > 0).all()  # every element differs between envs
    # kp: gain and bias (-kp) scaled together; inertia scaled with the mass; platforms stay on the floor
    np.testing.assert_allclose(sys_v.actuator_biasprm[:, :, 1], -sys_v.actuator_gainprm[:, :, 0], rtol=1e-6)
    np.testing.assert_allclose(_ratio(sys_v.body_inertia, sys.body_inertia)[:, where.robot_bodies],
                               np.repeat(_ratio(sys_v.body_mass, sys.body_mass)[:, where.robot_bodies, None], 3, 2),
                               rtol=1e-5)
    np.testing.assert_allclose(sys_v.geom_pos[:, where.platforms, 2], sys_v.geom_size[:, where.platforms, 2], rtol=1e-6)


def test_nothing_else_changes(env, randomized):
    _, sys_v, in_axes = randomized
    sys, where = env.sys, randomize.targets(env.mj_model)
    batched = {k for k in CHANGED if getattr(in_axes, k) == 0}
    assert batched == CHANGED
    for field in dataclasses.fields(type(sys)):
        if field.name not in CHANGED and field.name != "_impl":
            a, b = getattr(sys_v, field.name), getattr(sys, field.name)
            assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b))), field.name

    def same_outside(name, index):
        new, old = np.asarray(getattr(sys_v, name)), np.asarray(getattr(sys, name))
        mask = np.ones(old.shape, bool)
        mask[index] = False
        np.testing.assert_array_equal(new[:, mask], np.broadcast_to(old[mask], (N,) + old[mask].shape), err_msg=name)

    same_outside("pair_friction", (where.sole_pairs[:, None], np.arange(2)[None]))
    same_outside("body_mass", where.robot_bodies)
    same_outside("actuator_gainprm", (slice(None), 0))
    same_outside("actuator_biasprm", (slice(None), 1))
    same_outside("dof_damping", where.servo_dofs)
    same_outside("geom_size", (where.platforms, 2))
    same_outside("geom_pos", (where.platforms, 2))
    assert env.mj_model.body_mass[0] == 0 and float(np.asarray(sys_v.dof_damping)[:, :6].max()) == 0.0


def test_ground_height_follows_randomised_platforms(env, randomized):
    _, sys_v, in_axes = randomized
    edges = env.terrain.platform_edges
    x = jnp.float32((edges[1] + edges[2]) / 2)  # middle of the second platform
    one = lambda i: jax.tree_util.tree_map(lambda a, ax: a if ax is None else a[i], sys_v, in_axes)  # noqa: E731
    saved = env.sys
    try:
        heights = []
        for i in range(N):
            env.sys = one(i)
            heights.append(float(env.ground_height(x)))
    finally:
        env.sys = saved
    nominal = env.terrain.heights[1]
    np.testing.assert_allclose(heights, np.asarray(sys_v.geom_size)[:, randomize.targets(env.mj_model).platforms[1], 2] * 2,
                               rtol=1e-6)
    assert np.std(heights) > 0 and float(env.ground_height(x)) == pytest.approx(nominal, rel=1e-6)


def test_model_draws_are_independent_of_the_reset_draws(env, randomized):
    """The training loops hand env i one key for its model and its resets: its mass scales must not be its
    start offset (with jax's partitionable threefry they were the same uniform draws before MODEL_STREAM)."""
    _, sys_v, _ = randomized
    keys = jax.random.split(jax.random.PRNGKey(0), N)  # the keys of the `randomized` fixture
    start_x = np.asarray(jax.jit(jax.vmap(env.reset))(keys).info["start_x"])
    u_start = (start_x + env.config.start_x_noise) / (2 * env.config.start_x_noise)
    cfg, where = RandomizationConfig(), randomize.targets(env.mj_model)
    scales = {"mass": (_ratio(sys_v.body_mass, env.sys.body_mass)[:, where.robot_bodies], cfg.mass_scale),
              "kp": (_ratio(sys_v.actuator_gainprm[..., 0], env.sys.actuator_gainprm[:, 0])[:, where.actuators],
                     cfg.kp_scale),
              "friction": (np.asarray(sys_v.pair_friction)[:, where.sole_pairs, 0], cfg.friction)}
    for name, (s, (lo, hi)) in scales.items():
        u = (s - lo) / (hi - lo)
        assert np.abs(u - u_start[:, None]).max(axis=0).min() > 1e-3, name  # no column tracks it


def test_imu_noise_and_bias_per_env_and_per_step():
    cfg = RandomizationConfig(imu_noise_std=0.3, imu_bias_std=0.5)
    env = OP3Env(EnvConfig(terrain="flat", preprocess="raw", randomization=cfg))
    window = jnp.zeros((128, 3))
    bias = cfg.imu_bias_std * jax.random.normal(jax.random.PRNGKey(0), (4, 3))
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    sensed = np.asarray(jax.vmap(lambda b, k: env._sensed(window, {"imu_bias": b}, k))(bias, keys))
    np.testing.assert_allclose(sensed.mean(axis=1), bias, atol=0.1)
    assert sensed.std(axis=1).mean() == pytest.approx(0.3, rel=0.15)
    assert not np.allclose(sensed[0], sensed[1])
    assert np.asarray(OP3Env(EnvConfig(terrain="flat", preprocess="raw"))._sensed(window, {}, keys[0])).max() == 0.0
    state = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    assert state.info["imu_bias"].shape == (3,)


def test_bad_ranges_raise():
    with pytest.raises(ValueError, match="kp_scale"):
        RandomizationConfig(kp_scale=(1.2, 0.8))
    with pytest.raises(ValueError, match="mass_scale"):
        RandomizationConfig(mass_scale=(0.0, 1.0))
    with pytest.raises(ValueError, match="IMU"):
        RandomizationConfig(imu_noise_std=-1.0)


def test_train_wires_randomisation_for_every_algorithm(tmp_path):
    for algo in ("ppo", "a2c", "trpo", "ppo_brax"):
        cfg = run_config.RunConfig(algo=algo, preprocess="raw", terrain="flat", num_envs=4, timesteps=8, seed=0,
                              out_dir=str(tmp_path / algo), randomize=True,
                              env_overrides=(("randomization.kp_scale", "0.8,1.2"),))
        plan = run_config.validate(cfg)
        assert plan.env_config.randomization.kp_scale == (0.8, 1.2)
        assert "--randomize" in run_config.to_argv(plan.config)
    with pytest.raises(typed_config.RunConfigError, match="kp_scale"):
        run_config.validate(dataclasses.replace(cfg, env_overrides=(("randomization.kp_scale", "2,1"),)))
    assert run_config.validate(dataclasses.replace(cfg, randomize=False, env_overrides=())).env_config.randomization is None
    environment = OP3Env(plan.env_config)
    fn = brax_env.randomization_fn(environment)
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    # our loop's wrapping and brax's (ppo_brax): the domain-randomisation wrapper must keep training_env
    for wrapped in (loop.wrap_for_training(brax_env.training_env(environment), 8, randomization_fn=lambda s: fn(s, rng=keys)),
                    brax_wrappers.wrap(brax_env.training_env(environment), 8, randomization_fn=lambda s: fn(s, rng=keys))):
        state = jax.eval_shape(wrapped.reset, keys)
        assert isinstance(state.pipeline_state, brax_env.PackedState)  # training_env's reset ran
        assert brax_env.FIRST_INFO_KEY in state.info
        stepped = jax.eval_shape(wrapped.step, state, jax.ShapeDtypeStruct((4, 6), jnp.float32))
        assert stepped.obs.shape == (4, environment.observation_size)
    assert environment.sys is not None and not isinstance(environment.sys.body_mass, jax.ShapeDtypeStruct)


def test_evaluation_is_nominal_for_a_randomised_policy(tmp_path):
    """A policy trained with IMU noise/bias is evaluated with the nominal sensor on both backends: the MJX
    env built from its policy.json adds no noise, so it equals the env of the same config without it."""
    from brax.training.acme import running_statistics, specs
    from brax.training.agents.ppo import networks as ppo_networks
    from op3mjx import deploy, evaluate, export, gait
    noisy = EnvConfig(terrain="flat", preprocess="raw",
                      randomization=RandomizationConfig(imu_noise_std=0.3, imu_bias_std=0.5))
    obs_size = OP3Env(noisy).observation_size
    nets = ppo_networks.make_ppo_networks(obs_size, len(gait.POLICY_PARAM_NAMES),
                                          preprocess_observations_fn=running_statistics.normalize)
    params = (running_statistics.init_state(specs.Array((obs_size,), jnp.float32)),
              nets.policy_network.init(jax.random.PRNGKey(0)), nets.value_network.init(jax.random.PRNGKey(1)))
    policy = deploy.Policy.load(export.export_policy(params, noisy, tmp_path / "policy", algo="ppo"))
    assert policy.spec["env"]["randomization"]["imu_noise_std"] == 0.3  # stored as trained
    config = evaluate.env_config_for(policy)
    assert dataclasses.replace(config, preprocess_params=()) == dataclasses.replace(noisy, randomization=None)
    window = jnp.ones((128, 3))
    sensed = OP3Env(config)._sensed(window, {}, jax.random.PRNGKey(0))
    np.testing.assert_array_equal(np.asarray(sensed), np.asarray(window))



def test_native_episodes_carry_the_mjx_draws(env, randomized):
    """randomize.native_episodes: per key, a MuJoCo model with the robot fields MJX draws for that key and a
    terrain whose platforms have the drawn heights (its model's boxes equal MJX's); the source stays nominal."""
    import mujoco
    from op3mjx import scene
    _, sys_v, _ = randomized
    keys = jax.random.split(jax.random.PRNGKey(0), N)  # the keys of the `randomized` fixture
    nominal = scene.build_model(env.config.terrain, env.config.sim)
    episodes = randomize.native_episodes(env.config.terrain, env.config.sim, RandomizationConfig(), keys)
    platforms = randomize.targets(nominal).platforms
    base = scene.get_terrain(env.config.terrain)
    for i, (terrain, model) in enumerate(episodes):
        for field in randomize.NATIVE_FIELDS + ("geom_size", "geom_pos"):
            np.testing.assert_allclose(getattr(model, field), np.asarray(getattr(sys_v, field))[i], rtol=1e-5,
                                       atol=1e-7, err_msg=field)
        ratio = np.asarray(terrain.platform_heights) / np.asarray(base.platform_heights)
        assert ((ratio >= 0.75) & (ratio <= 1.25)).all() and terrain.finish_x == base.finish_x
        np.testing.assert_allclose(model.geom_size[platforms, 2] * 2, terrain.heights, rtol=1e-6)
    assert not np.allclose(episodes[0][1].body_mass, episodes[1][1].body_mass)
    np.testing.assert_array_equal(nominal.body_mass, scene.build_model(env.config.terrain, env.config.sim).body_mass)
    data = mujoco.MjData(episodes[0][1])  # a usable model
    mujoco.mj_step(episodes[0][1], data)
    assert np.isfinite(data.qpos).all()
    flat = randomize.native_episodes("flat", env.config.sim, RandomizationConfig(), keys[:2])
    assert [t.name for t, _ in flat] == ["flat", "flat"]
