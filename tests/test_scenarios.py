"""Robustness scenarios: registry and validation, the vibrating floor, thrown balls, fixed-angle turning."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from op3mjx import gait, scenarios, scene
from op3mjx.env import IMPACT_METRIC, EnvConfig, OP3Env


def test_bad_names_and_ranges_give_clear_errors():
    with pytest.raises(ValueError, match="valid scenarios: staircase, flat, vibrating"):
        scenarios.get_scenario("earthquake")
    with pytest.raises(ValueError, match="valid scenarios"):
        EnvConfig(scenario="earthquake")
    with pytest.raises(ValueError, match="amplitudes must be >= 0"):
        scenarios.VibrationConfig(amplitude_z=-0.001)
    with pytest.raises(ValueError, match="band_hz"):
        scenarios.VibrationConfig(band_hz=(5.0, 1.0))
    with pytest.raises(ValueError, match="mass must be > 0"):
        scenarios.ImpactConfig(mass=0.0)
    with pytest.raises(ValueError, match="speed range"):
        scenarios.ImpactConfig(speed=(3.0, 1.0))
    with pytest.raises(ValueError, match="turn_angle_deg"):
        scenarios.ScenarioConfig("spin", turn_angle_deg=45.0)
    with pytest.raises(ValueError, match="valid choices"):
        scenarios.ScenarioConfig("moon_walk", terrain="moon")


def test_every_scenario_builds_its_model_and_staircase_is_unchanged():
    plain = scene.build_model("paper")
    assert scenarios.SCENARIOS["staircase"].terrain is None  # the env's own terrain, nothing added
    for sc in scenarios.SCENARIOS.values():
        m = scene.build_model(sc.terrain or "paper", vibration=sc.vibration, impacts=sc.impacts)
        shaker = len(sc.vibration.axes) if sc.vibration else 0
        balls = sc.impacts.count if sc.impacts else 0
        assert m.nq == plain.nq + shaker + 7 * balls
        assert m.key("stand").qpos[:plain.nq].tolist() == plain.key("stand").qpos.tolist()
        if balls:  # 4 robot body geoms + the terrain geoms per ball
            terrain_geoms = 1 + len(scene.get_terrain(sc.terrain or "paper").heights)
            soles = len(scene.SOLE_GEOMS) * terrain_geoms
            assert m.npair == soles + balls * (len(scene.BODY_GEOMS) + terrain_geoms)
    np.testing.assert_array_equal(scene.build_model("paper").geom_size, plain.geom_size)


def test_vibration_signal_has_the_configured_rms_and_fades_in():
    cfg = scenarios.VibrationConfig(amplitude_z=0.004, band_hz=(2.0, 6.0), fade_in=0.3)
    freq, phase = jax.vmap(lambda k: scenarios.draw_vibration(cfg, k))(jax.random.split(jax.random.PRNGKey(0), 64))
    assert float(jnp.std(freq[:, 0, 0])) > 0.5 and float(freq.min()) >= 2.0 and float(freq.max()) <= 6.0
    t = jnp.arange(0.3, 60.0, 0.002)
    pos, vel = jax.vmap(lambda f, p: jax.vmap(lambda ti: scenarios.vibration_state(cfg, f, p, ti))(t))(freq, phase)
    rms = float(jnp.sqrt(jnp.mean(pos ** 2)))
    assert rms == pytest.approx(0.004, rel=0.1)
    np.testing.assert_allclose(np.gradient(np.asarray(pos[0, :5000, 0]), 0.002)[1:-1], np.asarray(vel[0, 1:4999, 0]),
                               atol=1e-3)  # the velocity is the displacement's derivative
    start, _ = scenarios.vibration_state(cfg, freq[0], phase[0], jnp.float32(0.0))
    assert float(start[0]) == 0.0


def _standing_acc(amplitude: float | None, key) -> tuple[np.ndarray, float]:
    """(acc std x/y/z over the second 0.3 s, max |platform z|) of the robot standing on the flat floor."""
    vib = None if amplitude is None else scenarios.VibrationConfig(amplitude_z=amplitude)
    sc = scenarios.ScenarioConfig(f"vib_{amplitude}", terrain="flat", vibration=vib)
    env = OP3Env(EnvConfig(terrain="flat", preprocess="raw", scenario=sc))
    ctrl = jnp.broadcast_to(gait.standing_targets(env.default_gait), (2 * 128, 20))

    @jax.jit
    def run(key):
        data = jax.jit(mjx.forward)(env.sys, mjx.make_data(env.sys).replace(qpos=env._stand_qpos))
        signal = scenarios.draw_vibration(vib, key) if vib else None
        data, window, _ = env._simulate(env.sys, data, ctrl, signal)
        return window, data.qpos

    window, qpos = run(key)
    moved = abs(float(qpos[env.shaker.joints["z"][0]])) if vib else 0.0
    return np.asarray(window[128:]).std(axis=0), moved


def test_vibrating_floor_moves_and_shakes_a_standing_robot():
    key = jax.random.PRNGKey(3)
    still, _ = _standing_acc(None, key)
    small, moved_small = _standing_acc(0.001, key)
    large, moved_large = _standing_acc(0.004, key)
    assert moved_small > 1e-4 and moved_large > moved_small  # the platform moves, by its amplitude
    assert still[2] < 0.1 < small[2] < large[2]  # vertical trunk acceleration rises with the amplitude
    assert large[2] > 2 * small[2]


@pytest.fixture(scope="module")
def ball_env():
    sc = scenarios.ScenarioConfig("one_ball", terrain="flat",
                                  impacts=scenarios.ImpactConfig(count=1, launch_prob=0.0, speed=(2.0, 2.0)))
    return OP3Env(EnvConfig(terrain="flat", preprocess="raw", scenario=sc))


def test_ball_aimed_at_the_robot_hits_it_and_one_aimed_away_does_not(ball_env):
    env = ball_env

    def launched(state, sign):
        data = state.pipeline_state
        pos, vel = scenarios.aim_ball(data.geom_xpos[env.balls.trunk_geom], jnp.float32(0.5), jnp.float32(2.0), 0.6)
        adr, dof = env.balls.qpos_adr, env.balls.dof_adr
        data = data.replace(qpos=data.qpos.at[adr:adr + 3].set(pos), qvel=data.qvel.at[dof:dof + 3].set(sign * vel))
        info = {**state.info, "ball_age": jnp.zeros(1, jnp.int32)}  # in flight: not re-parked
        return state.replace(pipeline_state=data, info=info)

    @jax.jit
    def run(key):
        state = env.reset(key)
        hit = env.step(launched(state, 1.0), jnp.zeros(6))
        miss = env.step(launched(state, -1.0), jnp.zeros(6))
        return hit.metrics[IMPACT_METRIC], miss.metrics[IMPACT_METRIC], hit.pipeline_state.qpos, miss.done

    hit, miss, qpos, done = run(jax.random.PRNGKey(0))
    assert float(hit) > 0.02  # N s: a 0.1 kg ball at 2 m/s carries 0.2 N s
    assert float(miss) == 0.0
    assert np.isfinite(np.asarray(qpos)).all() and float(done) == 0.0


def test_env_launches_balls_per_env_and_reparks_them():
    cfg = scenarios.ImpactConfig(count=2, launch_prob=1.0, flight_steps=1)
    env = OP3Env(EnvConfig(terrain="flat", preprocess="raw",
                           scenario=scenarios.ScenarioConfig("balls", terrain="flat", impacts=cfg)))
    data = jax.jit(mjx.forward)(env.sys, mjx.make_data(env.sys).replace(qpos=env._stand_qpos))
    info = {"ball_age": jnp.array([1, 0], jnp.int32), "ball_next": jnp.int32(1)}
    data = data.replace(qpos=data.qpos.at[env.balls.qpos_adr + 7].set(1.0))  # ball 1 in flight at x = 1
    plan = jax.jit(jax.vmap(env.balls.plan_launch, in_axes=(None, None, 0)))
    out, balls, (go, sub, qpos, qvel, index) = plan(data, info, jax.random.split(jax.random.PRNGKey(1), 4))
    assert bool(go.all()) and (np.asarray(index) == 1).all()
    np.testing.assert_array_equal(balls["ball_next"], 0)
    np.testing.assert_array_equal(balls["ball_age"], [[1, 1]] * 4)  # capped at flight_steps
    park0 = np.asarray(scene.park_position(0))
    np.testing.assert_allclose(out.qpos[:, env.balls.qpos_adr:env.balls.qpos_adr + 3], np.tile(park0, (4, 1)))  # parked
    assert float(out.qpos[0, env.balls.qpos_adr + 7]) == 1.0  # ball 1 flies on until the launch re-places it
    trunk = np.asarray(data.geom_xpos[env.balls.trunk_geom])
    horizontal = np.linalg.norm(np.asarray(qpos[:, :2]) - trunk[:2], axis=1)
    np.testing.assert_allclose(horizontal, cfg.launch_distance, rtol=1e-5)
    assert len(set(np.round(np.asarray(qpos[:, 0]), 6))) == 4  # a different direction in every env
    assert len(set(np.asarray(sub).tolist())) > 1  # and a different launch time
    speeds = np.linalg.norm(np.asarray(qvel[:, :2]), axis=1)
    assert ((speeds >= cfg.speed[0] - 1e-5) & (speeds <= cfg.speed[1] + 1e-5)).all()


def test_turn_scenarios_hold_the_angle_while_the_policy_sets_the_rest():
    actions = jax.random.uniform(jax.random.PRNGKey(0), (5, 6), minval=-1, maxval=1)
    for name, sign in (("turn_left", 1), ("turn_right", -1), ("turn_left_impacts", 1), ("turn_right_vibrating", -1)):
        env = OP3Env(EnvConfig(terrain="flat", preprocess="raw", scenario=name))
        params = jax.vmap(env.action_to_params)(actions)
        np.testing.assert_allclose(params.angle_move, sign * math.radians(5.0), rtol=1e-6)
        values = np.asarray(gait.policy_params(params))
        assert (values.std(axis=0) > 0).all()  # all six policy parameters still follow the actions
    plain = OP3Env(EnvConfig(terrain="flat", preprocess="raw"))
    assert float(plain.action_to_params(jnp.zeros(6)).angle_move) == 0.0


def test_turn_left_turns_the_robot_left():
    env = OP3Env(EnvConfig(terrain="flat", preprocess="raw", scenario="turn_left"))

    @jax.jit
    def run(key):
        state = env.reset(key)
        yaw0 = state.pipeline_state.qpos[3:7]
        state = jax.lax.fori_loop(0, 4, lambda i, s: env.step(s, jnp.zeros(6)), state)
        return yaw0, state.pipeline_state.qpos[3:7], state.done

    q0, q1, done = run(jax.random.PRNGKey(0))
    yaw = lambda q: math.atan2(2 * (q[0] * q[3] + q[1] * q[2]), 1 - 2 * (q[2] ** 2 + q[3] ** 2))  # noqa: E731
    assert float(done) == 0.0
    assert math.degrees(yaw(np.asarray(q1)) - yaw(np.asarray(q0))) > 5.0  # 4 gait steps at 5 deg amplitude
