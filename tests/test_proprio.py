"""The proprioception option (`EnvConfig.proprio`): the feature maths, the MJX env's observation, the same vector
from native MuJoCo and from the NumPy runtime, and the runtime's errors. Combined with memory (K = 2)."""

import dataclasses
import json
import math
import types

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from op3mjx import deploy, evaluate, export, native_episode, proprio, scene
from op3mjx.env import EnvConfig, OP3Env, observation_size
from test_deploy import make_params
from test_memory_obs import reset_and_two_steps

K = 2
P = proprio.PROPRIO_SIZE


@pytest.fixture(scope="module")
def proprio_env():
    return OP3Env(EnvConfig(terrain="flat", preprocess="fuzzy_a", memory_windows=K, proprio=True, episode_steps=6))


@pytest.fixture(scope="module")
def two_steps(proprio_env):
    return reset_and_two_steps(proprio_env, seed=1)


@pytest.fixture(scope="module")
def policy_dir(proprio_env, tmp_path_factory):
    _, params = make_params(proprio_env.observation_size, seed=8)
    return export.export_policy(params, proprio_env.config, tmp_path_factory.mktemp("proprio_policy"), algo="ppo",
                                onnx=False)


def _axis_quat(axis, angle):
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * np.asarray(axis, float)])


def test_feature_maths_in_numpy_and_jax():
    assert P == 20 and len(proprio.PROPRIO_NAMES) == P and proprio.LEG_JOINT_NAMES[0] == "l_hip_yaw"
    for xp in (np, jnp):
        np.testing.assert_allclose(proprio.gravity_in_trunk(xp, xp.asarray([1.0, 0.0, 0.0, 0.0])), [0, 0, -1])
        # pitched forward (about +y) by 30 deg: gravity leans toward the trunk's +x; scale does not matter
        pitched = proprio.gravity_in_trunk(xp, xp.asarray(3.0 * _axis_quat([0, 1, 0], math.radians(30))))
        np.testing.assert_allclose(pitched, [0.5, 0.0, -math.sqrt(3) / 2], atol=1e-6)
        rolled = proprio.gravity_in_trunk(xp, xp.asarray(_axis_quat([1, 0, 0], math.radians(90))))
        np.testing.assert_allclose(rolled, [0.0, -1.0, 0.0], atol=1e-6)
        np.testing.assert_array_equal(proprio.foot_contact(xp, xp.asarray([0.009, 0.011])), [1.0, 0.0])
        np.testing.assert_array_equal(proprio.foot_contact(xp, xp.asarray([-0.002, 0.2])), [1.0, 0.0])
        vector = proprio.proprio_features(xp, xp.asarray([1.0, 0, 0, 0]), xp.asarray([0.1, 0.2, 0.3]),
                                          xp.arange(12.0), xp.asarray([0.0, 0.05]))
        np.testing.assert_allclose(vector, [0, 0, -1, 0.1, 0.2, 0.3, *range(12), 1, 0], atol=1e-6)


def test_observation_size_grows_by_twenty():
    for base in (EnvConfig(), EnvConfig(memory_windows=3, observe_gait_step=True)):
        assert observation_size(dataclasses.replace(base, proprio=True)) == observation_size(base) + 20
    with pytest.raises(ValueError):
        EnvConfig(proprio=1)


def _stand_pair(env):
    """(native MjData, mjx Data) of the stand keyframe after forward."""
    native = mujoco.MjData(env.mj_model)
    mujoco.mj_resetDataKeyframe(env.mj_model, native, env.mj_model.key("stand").id)
    return native, mjx.make_data(env.sys).replace(qpos=jnp.asarray(native.qpos, jnp.float32))


def test_mjx_and_native_proprio_agree(proprio_env, two_steps):
    env = proprio_env
    forward = jax.jit(mjx.forward)
    mjx_proprio = jax.jit(env.proprioception)
    adr = proprio.StateAddresses.of(env.mj_model)
    height = scene.get_terrain("flat").height_at
    native, data = _stand_pair(env)
    walking = two_steps[-1].pipeline_state
    states = [(native.qpos.copy(), native.qvel.copy()),
              (np.asarray(walking.qpos[0], np.float64), np.asarray(walking.qvel[0], np.float64))]
    vectors = []
    for qpos, qvel in states:
        native.qpos[:], native.qvel[:] = qpos, qvel
        mujoco.mj_forward(env.mj_model, native)
        ours = proprio.observe(np, adr, native, height)
        theirs = mjx_proprio(forward(env.sys, data.replace(qpos=jnp.asarray(qpos, jnp.float32),
                                                          qvel=jnp.asarray(qvel, jnp.float32))), env.sys)
        np.testing.assert_allclose(np.asarray(theirs), ours, atol=1e-4)
        vectors.append(ours)
    stand, walk = vectors
    # at rest in the stance (trunk pitched 7 deg forward): gravity about straight down, both feet down, no spin
    np.testing.assert_allclose(stand[:3], [0.0, 0.0, -1.0], atol=0.15)
    assert stand[2] < -0.99 and np.linalg.norm(stand[:3]) == pytest.approx(1.0)
    np.testing.assert_allclose(stand[3:6], 0.0, atol=1e-9)
    np.testing.assert_allclose(stand[6:18], env.mj_model.key("stand").qpos[adr.legs])
    np.testing.assert_array_equal(stand[18:], [1.0, 1.0])
    assert np.linalg.norm(walk[3:6]) > 1e-2  # a walking state spins the trunk: the gyro comparison is not 0 == 0


def test_env_observation_equals_the_numpy_runtime(proprio_env, two_steps, policy_dir):
    env = proprio_env
    policy = deploy.Policy.load(policy_dir)
    assert policy.observes_proprio and policy.memory_windows == K and policy.obs_size == env.observation_size
    assert [s["name"] for s in policy.spec["observation"]["segments"]] == [
        "features", "feature_history", "previous_action", "swing_flag", "proprio"]
    adr = proprio.StateAddresses.of(env.mj_model)
    height = scene.get_terrain("flat").height_at
    command = None
    tails = []
    for k, state in enumerate(two_steps):
        d = state.pipeline_state
        # the MJX data of env 0 read by the NumPy code path (native evaluation's)
        data0 = types.SimpleNamespace(**{f: np.asarray(getattr(d, f)[0], np.float64)
                                         for f in ("qpos", "sensordata", "site_xpos")})
        vector = proprio.observe(np, adr, data0, height)
        previous = np.zeros(6) if k == 0 else np.full(6, 0.2)
        command = policy.act(np.asarray(state.info["acc_window"])[0], command, 1.0 if k % 2 == 0 else -1.0,
                             previous_action=previous, proprio=vector)
        obs = np.asarray(state.obs)[0]
        np.testing.assert_allclose(command.observation, obs, rtol=1e-5, atol=1e-5)
        assert obs[-P:][18:].sum() >= 1  # a foot is on the ground at each swing apex
        tails.append(obs[-P:])
    assert not np.allclose(tails[1], tails[2])  # the proprio part follows the state


def test_native_evaluation_passes_the_step_end_proprio(policy_dir):
    policy = deploy.Policy.load(policy_dir)
    config = evaluate.env_config_for(policy, "flat")
    assert config.proprio
    model = scene.build_model("flat", config.sim)
    adr = proprio.StateAddresses.of(model)
    seen = []

    def check(step, command, data):
        expected = np.clip(proprio.observe(np, adr, data, scene.get_terrain("flat").height_at), -5, 5)
        np.testing.assert_allclose(command.observation[-P:], expected, atol=1e-6)
        seen.append(step)

    episode = native_episode.run_episode(policy, model, config, 0.0, num_steps=3, on_step=check)
    assert seen == list(range(episode.length)) and episode.length >= 1


def test_runtime_errors(proprio_env, policy_dir, tmp_path):
    policy = deploy.Policy.load(policy_dir)
    window = np.tile([0.0, 0.0, 9.81], (128, 1))
    with pytest.raises(ValueError, match="observes proprioception: pass proprio"):
        policy.act(window)
    with pytest.raises(ValueError, match=r"proprio must have shape \(20,\)"):
        policy.act(window, proprio=np.zeros(19))
    assert policy.act(window, proprio=np.zeros(P)).observation.shape == (policy.obs_size,)
    _, params = make_params(observation_size(dataclasses.replace(proprio_env.config, proprio=False)), seed=9)
    plain = deploy.Policy.load(export.export_policy(params, dataclasses.replace(proprio_env.config, proprio=False),
                                                    tmp_path / "plain", algo="ppo", onnx=False))
    assert not plain.observes_proprio
    with pytest.raises(ValueError, match="does not observe proprioception"):
        plain.act(window, proprio=np.zeros(P))
    # on load: the segment must list the layout's names and have size 20
    for edit, match in ((lambda g: g.update(names=g["names"][::-1]), "must name its entries"),
                        (lambda g: g.update(size=19), "observation.segments")):
        spec = json.loads((policy_dir / "policy.json").read_text())
        edit(spec["observation"]["segments"][-1])
        bad = tmp_path / f"bad_{match[:4]}"
        bad.mkdir()
        (bad / "policy.json").write_text(json.dumps(spec))
        (bad / "weights.npz").write_bytes((policy_dir / "weights.npz").read_bytes())
        with pytest.raises(deploy.PolicyFormatError, match=match):
            deploy.Policy.load(bad)
