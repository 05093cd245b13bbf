"""Deployment: export folder round trip, NumPy runtime == JAX policy, no-jax import, bad folders,
closed-loop evaluation in native MuJoCo (and one tiny MJX run), evaluate CLI, video."""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import networks as ppo_networks

from op3mjx import deploy, evaluate, export, gait, native_episode, policy_format, preprocess, scene, walking_param
from op3mjx.env import EnvConfig, OP3Env
from op3mjx.randomize import RandomizationConfig

REPO = Path(__file__).resolve().parent.parent
ACTION_SIZE = len(gait.POLICY_PARAM_NAMES)


def _subprocess_env() -> dict:
    return dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))


def make_params(obs_size: int, seed: int = 0, zero_output: bool = False):
    """A randomly initialised brax PPO network (brax's default sizes) and a normaliser with non-trivial
    statistics: (networks, (normalizer_params, policy_params, value_params))."""
    nets = ppo_networks.make_ppo_networks(obs_size, ACTION_SIZE,
                                          preprocess_observations_fn=running_statistics.normalize)
    key_p, key_v = jax.random.split(jax.random.PRNGKey(seed))
    policy = nets.policy_network.init(key_p)
    # Larger output weights so that the actions span much of [-1, 1] (tanh not stuck near 0).
    policy["params"]["hidden_4"]["kernel"] = policy["params"]["hidden_4"]["kernel"] * 4.0
    if zero_output:
        policy["params"]["hidden_4"] = {k: jnp.zeros_like(v) for k, v in policy["params"]["hidden_4"].items()}
    rng = np.random.default_rng(seed)
    batch = rng.normal(size=(512, obs_size)) * rng.uniform(0.05, 2.0, obs_size) + rng.normal(0.0, 0.5, obs_size)
    norm = running_statistics.update(running_statistics.init_state(specs.Array((obs_size,), jnp.float32)),
                                     jnp.asarray(batch, jnp.float32))
    return nets, (norm, policy, nets.value_network.init(key_v))


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """{preprocessing: (env, nets, params, policy_dir)} for the four preprocessings."""
    out = {}
    for i, name in enumerate(preprocess.PREPROCESSINGS):
        env = OP3Env(EnvConfig(terrain="paper", preprocess=name))
        nets, params = make_params(env.observation_size, seed=i)
        path = export.export_policy(params, env.config, tmp_path_factory.mktemp(f"policy_{name}"), algo="ppo")
        out[name] = (env, nets, params, path)
    return out


@pytest.fixture(scope="module")
def zero_policy_dir(tmp_path_factory):
    """A policy whose network outputs 0: the action is 0, i.e. the default gait."""
    env = OP3Env(EnvConfig(terrain="paper", preprocess="wavelet"))
    _, params = make_params(env.observation_size, seed=7, zero_output=True)
    return export.export_policy(params, env.config, tmp_path_factory.mktemp("zero_policy"), algo="ppo")


# ----- export / load -----
def test_export_round_trip(exported, tmp_path):
    env, _, params, path = exported["wavelet"]
    assert sorted(p.name for p in path.iterdir() if not p.name.startswith(".")) in (
        ["policy.json", "weights.npz"], ["policy.json", "policy.onnx", "weights.npz"])
    policy = deploy.Policy.load(path)
    spec = policy.spec
    assert spec["format"] == deploy.FORMAT and spec["schema_version"] == deploy.SCHEMA_VERSION
    assert spec["algo"] == "ppo"
    assert spec["network"]["hidden_sizes"] == [32, 32, 32, 32] and spec["network"]["activation"] == "swish"
    assert policy.obs_size == env.observation_size == spec["network"]["input_size"]
    assert [s["name"] for s in spec["observation"]["segments"]] == ["features", "previous_action", "swing_flag"]
    assert spec["preprocessing"] == {"name": "wavelet", "params": {"window_length": 128, "level": 4, "clip_g": 4.0},
                                     "output_size": 384}
    # Weights are the params, exactly.
    for i, (kernel, bias) in enumerate(policy.layers):
        layer = params[1]["params"][f"hidden_{i}"]
        np.testing.assert_array_equal(kernel, np.asarray(layer["kernel"], np.float32))
        np.testing.assert_array_equal(bias, np.asarray(layer["bias"], np.float32))
    np.testing.assert_array_equal(policy.mean, np.asarray(params[0].mean, np.float32))
    np.testing.assert_array_equal(policy.std, np.asarray(params[0].std, np.float32))
    assert spec["normalizer"]["count"] == 512.0
    # The action mapping and timing are the env's.
    assert policy.names == gait.POLICY_PARAM_NAMES
    np.testing.assert_allclose(policy.default, env._default, atol=1e-7)
    np.testing.assert_allclose(policy.lower, env._lower, atol=1e-7)
    np.testing.assert_allclose(policy.upper, env._upper, atol=1e-7)
    for a in (-1.0, -0.3, 0.0, 0.6, 1.0):
        ours = policy.action_to_values(np.full(6, a))
        theirs = np.asarray(gait.policy_params(env.action_to_params(jnp.full(6, a))))
        np.testing.assert_allclose(ours, theirs, atol=1e-6)
        np.testing.assert_allclose(policy.values_to_action(ours), np.full(6, a), atol=1e-9)
    assert policy.base_gait["x_move"] == env.config.step_length
    assert spec["timing"]["physics_steps_per_gait_step"] == 128
    assert spec["timing"]["step_start_phases_s"] == [0.15, 0.45]
    assert abs(spec["timing"]["physics_dt_s"] * 128 - spec["timing"]["gait_step_s"]) < 1e-12
    assert export.env_config_from_dict(spec["env"]) == env.config
    assert spec["provenance"]["versions"]["numpy"] == np.__version__
    # Sizes are checked against the params; a re-export overwrites.
    with pytest.raises(ValueError, match="hidden_sizes"):
        export.export_policy(params, env.config, tmp_path / "p", hidden_sizes=(64, 64))
    with pytest.raises(ValueError, match="input size"):
        export.export_policy(params, EnvConfig(preprocess="fuzzy_a"), tmp_path / "p")
    again = export.export_policy(params, env.config, tmp_path / "p", hidden_sizes=(32, 32, 32, 32), onnx=False)
    assert deploy.Policy.load(again).spec["onnx"] is None


@pytest.mark.parametrize("name", preprocess.PREPROCESSINGS)
def test_numpy_actions_equal_jax(exported, name):
    env, nets, params, path = exported[name]
    policy = deploy.Policy.load(path)
    jax_policy = jax.jit(ppo_networks.make_inference_fn(nets)(params, deterministic=True))
    observe = jax.jit(lambda w, a, p: env._observe(w, a, p, jnp.int32(0)))
    rng = np.random.default_rng(123)
    key = jax.random.PRNGKey(0)
    worst_obs, worst_action, spread = 0.0, 0.0, []
    for k in range(24):
        window = rng.normal(0.0, rng.uniform(0.2, 6.0), (128, 3)) + [0.0, 0.0, 9.81]
        if k % 6 == 5:  # spikes beyond the clip level, and a dropped sample
            window[rng.integers(128)] = [60.0, -80.0, np.nan]
        prev = rng.uniform(-1.3, 1.3, 6)
        phase = 0.15 if k % 2 == 0 else 0.45
        obs = observe(jnp.asarray(window, jnp.float32), jnp.asarray(prev, jnp.float32), jnp.float32(phase))
        expected = np.asarray(jax_policy(obs, key)[0])
        cmd = policy.act(window, previous_action=prev, swing_flag=+1 if phase < 0.3 else -1)
        worst_obs = max(worst_obs, float(np.abs(cmd.observation - np.asarray(obs)).max()))
        worst_action = max(worst_action, float(np.abs(cmd.action - expected).max()))
        spread.append(expected)
        # The same through current_gait (values in our units, as the robot knows them).
        values = np.asarray(gait.policy_params(env.action_to_params(jnp.asarray(prev, jnp.float32))))
        via_gait = policy.act(window, current_gait=values, swing_flag=phase < 0.3)
        assert np.abs(via_gait.action - expected).max() < 1e-5
        np.testing.assert_allclose(cmd.values, np.asarray(gait.policy_params(env.action_to_params(expected))),
                                   atol=2e-6)
    assert worst_obs < 1e-5, worst_obs
    assert worst_action < 1e-5, worst_action
    assert np.ptp(np.stack(spread), axis=0).max() > 0.2  # the test is not trivially comparing constants


def test_gait_step_segment_round_trip(exported, tmp_path):
    """A policy trained with observe_gait_step: the spec states the segment, the runtime builds the
    env's observation from the step index, demands it, and the native closed loop passes it."""
    env = OP3Env(EnvConfig(terrain="flat", preprocess="fuzzy_a", episode_steps=40, observe_gait_step=True))
    _, params = make_params(env.observation_size, seed=3)
    path = export.export_policy(params, env.config, tmp_path / "clock", algo="ppo", onnx=False)
    policy = deploy.Policy.load(path)
    assert policy.observes_gait_step and policy.episode_steps == 40 and policy.obs_size == env.observation_size
    assert policy.spec["observation"]["segments"][3]["name"] == "gait_step"
    observe = jax.jit(env._observe)
    window = np.random.default_rng(5).normal(0.0, 2.0, (128, 3)) + [0.0, 0.0, 9.81]
    prev = np.linspace(-0.8, 0.8, 6)
    for k in (0, 7, 39):
        obs = policy.observation(window, prev, -1, gait_step=k)
        assert obs[-1] == pytest.approx(2 * k / 40 - 1)
        expected = observe(jnp.asarray(window, jnp.float32), jnp.asarray(prev, jnp.float32), jnp.float32(0.45),
                           jnp.int32(k))
        np.testing.assert_allclose(obs, np.asarray(expected), atol=1e-5)
    assert np.abs(policy.act(window, gait_step=0).action - policy.act(window, gait_step=30).action).max() > 1e-3
    with pytest.raises(ValueError, match="pass gait_step"):
        policy.act(window)
    with pytest.raises(ValueError, match="pass gait_step"):
        policy.act(window, gait_step=-1)
    result = evaluate.evaluate_mujoco(policy, "flat", episodes=1, seed=0, num_steps=2)
    assert result.length[0] == 2 and not result.nonfinite.any()
    # A policy without the segment refuses a step index; a segment without episode_steps is refused on load.
    with pytest.raises(ValueError, match="does not observe the gait step"):
        deploy.Policy.load(exported["fuzzy_a"][3]).act(window, gait_step=3)
    spec = json.loads((path / "policy.json").read_text())
    del spec["observation"]["segments"][3]["episode_steps"]
    (path / "policy.json").write_text(json.dumps(spec))
    with pytest.raises(deploy.PolicyFormatError, match="episode_steps"):
        deploy.Policy.load(path)


def test_command_and_walking_param(exported):
    policy = deploy.Policy.load(exported["fuzzy_b"][3])
    cmd = policy.default_command()
    np.testing.assert_array_equal(cmd.action, np.zeros(6))
    msg = cmd.walking_param
    assert tuple(msg) == walking_param.FIELD_NAMES
    assert msg["z_move_amplitude"] == pytest.approx(0.06) and msg["y_swap_amplitude"] == pytest.approx(0.028)
    assert msg["init_z_offset"] == pytest.approx(0.035) and msg["init_y_offset"] == pytest.approx(0.015)
    assert msg["x_move_amplitude"] == pytest.approx(0.03) and msg["init_x_offset"] == pytest.approx(-0.02)
    assert msg["hip_pitch_offset"] == pytest.approx(np.radians(7.0)) and msg["period_time"] == pytest.approx(0.6)
    assert msg["pelvis_offset"] == pytest.approx(np.radians(0.5)) and msg["arm_swing_gain"] == pytest.approx(0.2)
    assert msg["y_move_amplitude"] == 0.0 and msg["angle_move_amplitude"] == 0.0
    assert msg["balance_enable"] is False and isinstance(msg["p_gain"], int)
    json.dumps(cmd.to_dict())
    back = walking_param.to_gait(msg)
    for k, v in back.items():
        assert v == pytest.approx(cmd.gait[k], abs=1e-9)
    # Full actions hit the bounds; the six values land in the message.
    top = policy.command(np.ones(6))
    assert top.walking_param["z_move_amplitude"] == pytest.approx(0.09)
    assert top.walking_param["hip_pitch_offset"] == pytest.approx(np.radians(15.0), abs=1e-6)
    assert policy.command(-np.ones(6)).walking_param["x_move_amplitude"] == pytest.approx(-0.02)
    # Bad runtime inputs are rejected with clear messages.
    with pytest.raises(ValueError, match=r"window must have shape \(128, 3\)"):
        policy.act(np.zeros((64, 3)))
    with pytest.raises(ValueError, match="swing_flag"):
        policy.act(np.zeros((128, 3)), swing_flag=0.5)
    with pytest.raises(ValueError, match="current_gait"):
        policy.act(np.zeros((128, 3)), current_gait=np.zeros(5))
    # swing flags by phase
    assert policy.swing_flag_for_phase(0.15) == 1.0 and policy.swing_flag_for_phase(0.45) == -1.0


def test_onnx_export_matches(exported, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    env, _, params, _ = exported["raw"]
    path = export.export_policy(params, env.config, tmp_path / "onnx_policy")
    policy = deploy.Policy.load(path)
    assert policy.spec["onnx"]["file"] == "policy.onnx"
    obs = np.random.default_rng(0).normal(size=(16, policy.obs_size)).astype(np.float32)
    session = ort.InferenceSession(str(path / "policy.onnx"))
    np.testing.assert_allclose(session.run(["action"], {"observation": obs})[0], policy.action(obs), atol=1e-5)


def test_export_cli_from_run_dir(exported, tmp_path, capsys):
    """The documented RUN_DIR layout (config.json + brax params.pkl + optional policy_check.npz)."""
    from brax.io import model as brax_model

    env, nets, params, reference = exported["fuzzy_a"]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({
        "algo": "trpo", "env": export.env_config_to_dict(env.config),
        "network": {"policy_hidden_layer_sizes": [32, 32, 32, 32], "activation": "swish"}}))
    brax_model.save_params(str(run / "params.pkl"), params)
    (run / "policy.json").write_text(json.dumps({"format": "op3mjx.train/1"}))  # a trainer's own file
    obs = np.clip(np.random.default_rng(1).normal(size=(8, env.observation_size)), -5, 5).astype(np.float32)
    actions = np.asarray(ppo_networks.make_inference_fn(nets)(params, deterministic=True)(
        jnp.asarray(obs), jax.random.PRNGKey(0))[0])
    np.savez(run / "policy_check.npz", obs=obs, actions=actions)
    assert export.main([str(run), "--out", str(tmp_path / "out"), "--no-onnx"]) == 0
    assert "wrote" in capsys.readouterr().out
    policy = deploy.Policy.load(tmp_path / "out")
    assert policy.algo == "trpo" and policy.spec["provenance"]["source"] == "run_dir"
    assert policy.spec["provenance"]["reload_check"]["max_abs_action_diff"] < 1e-5
    np.testing.assert_array_equal(policy.action(obs), deploy.Policy.load(reference).action(obs))
    # A run whose check actions the export cannot reproduce, or without params, is refused.
    np.savez(run / "policy_check.npz", obs=obs, actions=actions + 0.1)
    assert export.main([str(run), "--out", str(tmp_path / "out2")]) == 2
    assert "does not reproduce" in capsys.readouterr().err
    assert export.main([str(run), "--out", str(run)]) == 2  # never over the run's own files
    assert "not an op3mjx policy export" in capsys.readouterr().err
    (run / "params.pkl").unlink()
    assert export.main([str(run), "--out", str(tmp_path / "out3")]) == 2
    assert "params" in capsys.readouterr().err


# ----- NumPy only -----
_NO_JAX = r"""
import importlib.abc, json, sys
BLOCKED = {"jax", "jaxlib", "flax", "brax", "mujoco", "mujoco_mjx", "optax", "orbax", "scipy", "onnx"}
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"blocked import of {name}")
        return None
sys.meta_path.insert(0, Blocker())
import numpy as np
from op3mjx.deploy import Policy
policy = Policy.load(sys.argv[1])
window = np.tile([0.0, 0.0, 9.81], (128, 1)) + np.sin(np.arange(384.0)).reshape(128, 3)
cmd = policy.act(window, None, 1)
cmd2 = policy.act(window, cmd, -1)
mods = sorted({m.split(".")[0] for m in sys.modules})
print(json.dumps({"a": cmd.action.tolist(), "a2": cmd2.action.tolist(), "msg": cmd.walking_param, "mods": mods}))
"""


def test_runtime_needs_no_jax(exported):
    path = exported["fuzzy_a"][3]
    proc = subprocess.run([sys.executable, "-c", _NO_JAX, str(path)], capture_output=True, text=True, cwd=REPO,
                          env=_subprocess_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    policy = deploy.Policy.load(path)
    window = np.tile([0.0, 0.0, 9.81], (128, 1)) + np.sin(np.arange(384.0)).reshape(128, 3)
    cmd = policy.act(window, None, 1)
    np.testing.assert_allclose(out["a"], cmd.action, atol=1e-12)
    np.testing.assert_allclose(out["a2"], policy.act(window, cmd, -1).action, atol=1e-12)
    assert out["msg"] == cmd.walking_param
    foreign = set(out["mods"]) - set(sys.stdlib_module_names) - {"numpy", "op3mjx", "__main__"}
    assert all(m.startswith("_") for m in foreign), foreign  # only site hooks (editable-install finders ...)


# ----- malformed folders -----
def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _edit_json(path: Path, fn) -> None:
    spec = json.loads((path / "policy.json").read_text())
    fn(spec)
    (path / "policy.json").write_text(json.dumps(spec))


def _rewrite_weights(path: Path, fn, update_sha: bool = True) -> None:
    with np.load(path / "weights.npz") as npz:
        arrays = {k: npz[k] for k in npz.files}
    fn(arrays)
    np.savez(path / "weights.npz", **arrays)
    if update_sha:
        _edit_json(path, lambda s: s["weights"].__setitem__("sha256", policy_format.sha256(path / "weights.npz")))


def _del(dotted):
    def fn(spec):
        *parents, last = dotted.split(".")
        node = spec
        for p in parents:
            node = node[p]
        del node[last]
    return fn


BAD_CASES = {
    "no_folder": (lambda p: shutil.rmtree(p), "does not exist"),
    "no_policy_json": (lambda p: (p / "policy.json").unlink(), r"policy.json: missing"),
    "truncated_json": (lambda p: (p / "policy.json").write_text((p / "policy.json").read_text()[:500]),
                       "not valid JSON"),
    "not_an_object": (lambda p: (p / "policy.json").write_text("[1, 2]"), "must hold a JSON object"),
    "missing_key": (lambda p: _edit_json(p, _del("network.hidden_sizes")), r"missing key 'network.hidden_sizes'"),
    "missing_section": (lambda p: _edit_json(p, _del("action")), r"missing key 'action"),
    "wrong_version": (lambda p: _edit_json(p, lambda s: s.__setitem__("schema_version", 2)),
                      "schema_version is 2, this runtime reads version 1"),
    "wrong_format": (lambda p: _edit_json(p, lambda s: s.__setitem__("format", "op3mjx.train/1")),
                     "format is 'op3mjx.train/1'"),
    "wrong_type": (lambda p: _edit_json(p, lambda s: s["observation"].__setitem__("clip", "5")),
                   "key 'observation.clip' must be a number"),
    "no_weights": (lambda p: (p / "weights.npz").unlink(), r"weights.npz: missing"),
    "truncated_weights": (lambda p: (p / "weights.npz").write_bytes((p / "weights.npz").read_bytes()[:3000]),
                          "sha256 does not match"),
    "truncated_weights_no_sha": (
        lambda p: (_edit_json(p, _del("weights.sha256")),
                   (p / "weights.npz").write_bytes((p / "weights.npz").read_bytes()[:3000])),
        "cannot be read as .npz"),
    "kernel_shape": (lambda p: _rewrite_weights(p, lambda a: a.__setitem__("hidden_1/kernel", np.zeros((32, 16), np.float32))),
                     r"array 'hidden_1/kernel' has shape \(32, 16\), the architecture in policy.json needs \(32, 32\)"),
    "architecture_vs_weights": (lambda p: _edit_json(p, lambda s: s["network"].__setitem__("hidden_sizes", [64, 32, 32, 32])),
                                r"array 'hidden_0/kernel' has shape \(391, 32\).*needs \(391, 64\)"),
    "missing_array": (lambda p: _rewrite_weights(p, lambda a: a.pop("normalizer/std")), r"missing array 'normalizer/std'"),
    "nonfinite_weights": (lambda p: _rewrite_weights(p, lambda a: a["hidden_0/bias"].__setitem__(0, np.nan)),
                          r"array 'hidden_0/bias' must be finite"),
    "obs_size": (lambda p: _edit_json(p, lambda s: s["observation"].__setitem__("size", 390)), "observation.size 390"),
    "bad_preprocessing": (lambda p: _edit_json(p, lambda s: s["preprocessing"].__setitem__("name", "fft")),
                          "preprocessing 'fft'"),
    "bad_bounds": (lambda p: _edit_json(p, lambda s: s["action"]["lower"].__setitem__(3, 0.05)),
                   "lower <= default <= upper"),
    "bad_activation": (lambda p: _edit_json(p, lambda s: s["network"].__setitem__("activation", "mish")),
                       "network.activation 'mish'"),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_policy_folder(exported, tmp_path, case):
    mutate, message = BAD_CASES[case]
    path = _copy(exported["wavelet"][3], tmp_path / "policy")
    mutate(path)
    with pytest.raises(deploy.PolicyFormatError, match=message):
        deploy.Policy.load(path)


# ----- closed loop -----
def test_zero_policy_walks_the_default_gait(zero_policy_dir):
    policy = deploy.Policy.load(zero_policy_dir)
    result = evaluate.evaluate_mujoco(policy, "flat", episodes=2, seed=0)
    assert result.success.all() and not result.fell.any() and not result.nonfinite.any()
    assert (result.distance > 1.2).all()          # from the start offset across the 1.35 m finish line
    assert (result.length <= 30).all()            # ~0.23 m/s: about 20 gait steps
    assert result.acc_std.shape == (2, 3) and np.all((result.acc_std > 0.1) & (result.acc_std < 10.0))
    gaits = result.records["gait"][:, 0]
    np.testing.assert_allclose(gaits, np.broadcast_to(policy.default, gaits.shape), atol=1e-7)
    xs = result.records["x"][: int(result.length[0]), 0]
    assert np.all(np.diff(xs) > 0.0)              # forward every gait step
    summary = result.summary()
    assert summary["success_rate"] == 1.0 and summary["fall_rate"] == 0.0


def test_start_offsets_follow_the_seed():
    cfg = EnvConfig()
    a, b = evaluate.start_offsets(cfg, 5, 3), evaluate.start_offsets(cfg, 5, 4)
    assert np.all(np.abs(a) <= cfg.start_x_noise) and not np.allclose(a, b)
    np.testing.assert_array_equal(a, evaluate.start_offsets(cfg, 5, 3))


def test_evaluate_cli_json(zero_policy_dir, capsys):
    assert evaluate.main([str(zero_policy_dir), "--backend", "mujoco", "--terrain", "paper", "--episodes", "2",
                          "--steps", "3", "--seed", "5", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for key in ("backend", "terrain", "episodes", "success_rate", "fall_rate", "mean_distance_m",
                "mean_return", "acc_std_x", "acc_std_y", "acc_std_z", "acc_std_avg", "per_episode"):
        assert key in out, key
    assert out["backend"] == "mujoco" and out["terrain"] == "paper" and out["episodes"] == 2
    assert out["per_episode"]["length_steps"] == [3, 3] and out["fall_rate"] == 0.0
    assert out["per_episode"]["start_x_m"] == pytest.approx(list(evaluate.start_offsets(EnvConfig(), 2, 5)))
    assert 0.1 < out["mean_distance_m"] < 0.4
    assert evaluate.main([str(zero_policy_dir) + "_missing", "--json"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_evaluate_cli_stdout_is_only_json(zero_policy_dir):
    # In a fresh process, as a user pipes it: mujoco.mjx's "Failed to import warp" prints must not reach stdout.
    proc = subprocess.run([sys.executable, "-m", "op3mjx.evaluate", str(zero_policy_dir), "--backend", "mujoco",
                           "--terrain", "flat", "--episodes", "1", "--steps", "1", "--json"], capture_output=True,
                          text=True, cwd=REPO, env=_subprocess_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout)
    assert out["episodes"] == 1 and out["per_episode"]["length_steps"] == [1]


_GL_CHECK = """
import op3mjx, mujoco  # op3mjx first: it picks the offscreen GL backend (EGL) before mujoco loads
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
mujoco.Renderer(model, 32, 32).close()
"""


def test_video_is_written(zero_policy_dir, tmp_path):
    # In a fresh process (as a user runs it): the GL backend is fixed when mujoco is first imported.
    if subprocess.run([sys.executable, "-c", _GL_CHECK], capture_output=True, cwd=REPO, env=_subprocess_env(),
                      timeout=120).returncode != 0:
        pytest.skip("no offscreen OpenGL (EGL/OSMesa)")
    target = tmp_path / "episode.gif"
    proc = subprocess.run([sys.executable, "-m", "op3mjx.evaluate", str(zero_policy_dir), "--terrain", "flat",
                           "--steps", "2", "--video", str(target), "--json"], capture_output=True, text=True,
                          cwd=REPO, env=_subprocess_env(), timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert target.is_file() and target.stat().st_size > 2000
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["video"] == str(target) and out["video_backend"] == "mujoco"
    import imageio.v2 as imageio
    frames = imageio.mimread(target)
    assert len(frames) >= 25  # 0.3 s stance + 2 x 0.3 s steps at 30 fps
    assert np.asarray(frames[-1]).std() > 5.0  # a rendered scene, not a blank frame


def test_mjx_backend_matches_native(zero_policy_dir):
    """One tiny MJX evaluation: the same episodes (start offsets) and nearly the same motion as native."""
    policy = deploy.Policy.load(zero_policy_dir)
    mjx = evaluate.evaluate_mjx(policy, "flat", episodes=2, seed=1, num_steps=2, record_episodes=2)
    native = evaluate.evaluate_mujoco(policy, "flat", episodes=2, seed=1, num_steps=2)
    assert set(mjx.summary()) == set(native.summary())
    np.testing.assert_allclose(mjx.records["x"], native.records["x"], atol=5e-3)
    assert not mjx.fell.any()
    np.testing.assert_allclose(mjx.acc_std, native.acc_std, rtol=0.5)


def test_stochastic_actions_follow_the_exported_distribution(exported):
    """--stochastic samples tanh(loc + scale * N(0, 1)) with scale = softplus(raw) + 0.001; default tanh(loc)."""
    env, _, _, path = exported["raw"]
    policy = deploy.Policy.load(path)
    obs = jnp.asarray(np.random.default_rng(3).normal(size=env.observation_size), jnp.float32)
    out = policy.network_output(np.asarray(obs))
    loc, scale = out[:ACTION_SIZE], np.logaddexp(out[ACTION_SIZE:], 0.0) + 0.001
    keys = jax.random.split(jax.random.PRNGKey(0), 20000)
    samples = np.asarray(jax.vmap(evaluate.jax_policy_fn(policy, stochastic=True), in_axes=(None, 0))(obs, keys))
    # quantiles survive the monotone tanh: the -1, 0, +1 sigma points of the pre-tanh normal
    sigma_points = np.tanh(loc + np.array([[-1.0], [0.0], [1.0]]) * scale)
    np.testing.assert_allclose(np.quantile(samples, [0.1587, 0.5, 0.8413], axis=0), sigma_points, atol=0.02)
    np.testing.assert_allclose(evaluate.jax_policy_fn(policy)(obs, keys[0]), np.tanh(loc), atol=1e-5)


def test_randomized_mjx_evaluation_runs_each_episode_in_its_drawn_model(zero_policy_dir):
    """--randomize: with a one-point range (servo kp x 0.5) the episodes move exactly as in that model, which
    differs from the nominal one."""
    from op3mjx import rollout
    policy = deploy.Policy.load(zero_policy_dir)
    weak = RandomizationConfig(friction=None, mass_scale=(1, 1), kp_scale=(0.5, 0.5), damping_scale=(1, 1),
                               platform_height_scale=(1, 1), imu_noise_std=0.0, imu_bias_std=0.0)
    drawn = evaluate.evaluate_mjx(policy, "flat", episodes=2, seed=1, num_steps=2, record_episodes=2,
                                  randomization=weak)
    env = OP3Env(evaluate.env_config_for(policy, "flat"))
    act = np.flatnonzero(env.mj_model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)  # the position servos
    sys_weak = env.sys.tree_replace({"actuator_gainprm": env.sys.actuator_gainprm.at[act, 0].multiply(0.5),
                                     "actuator_biasprm": env.sys.actuator_biasprm.at[act, 1].multiply(0.5)})
    fn = evaluate.jax_policy_fn(policy)
    expected = rollout.evaluate(env, fn, num_episodes=2, seed=1, num_steps=2, record_episodes=2, sys=sys_weak)
    nominal = rollout.evaluate(env, fn, num_episodes=2, seed=1, num_steps=2, record_episodes=2)
    np.testing.assert_allclose(drawn.records["x"], expected.records["x"], atol=1e-6)
    np.testing.assert_allclose(drawn.records["acc"], expected.records["acc"], atol=1e-3)
    assert np.abs(drawn.records["acc"] - nominal.records["acc"]).max() > 0.5  # m/s^2: weaker servos move otherwise


def test_randomized_native_evaluation_runs_each_episode_in_the_mjx_draw(zero_policy_dir):
    """--backend mujoco --randomize: episode i in the robot MJX draws for it (kp x 0.5 one-point: exactly the
    hand-scaled model's episode); IMU noise changes what a policy that reads it does, not the nominal run."""
    policy = deploy.Policy.load(zero_policy_dir)
    weak = RandomizationConfig(friction=None, mass_scale=(1, 1), kp_scale=(0.5, 0.5), damping_scale=(1, 1),
                               platform_height_scale=(1, 1), imu_noise_std=0.0, imu_bias_std=0.0)
    drawn = evaluate.evaluate_mujoco(policy, "flat", episodes=2, seed=1, num_steps=2, randomization=weak)
    config = evaluate.env_config_for(policy, "flat")
    model = scene.build_model("flat", config.sim)
    act = np.flatnonzero(model.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    model.actuator_gainprm[act, 0] *= 0.5
    model.actuator_biasprm[act, 1] *= 0.5
    offsets = evaluate.start_offsets(config, 2, 1)
    for i, x0 in enumerate(offsets):
        ep = native_episode.run_episode(policy, model, config, float(x0), 2)
        assert drawn.distance[i] == pytest.approx(ep.distance, abs=1e-6)  # float32 draws
    nominal = evaluate.evaluate_mujoco(policy, "flat", episodes=2, seed=1, num_steps=2)
    assert np.abs(drawn.distance - nominal.distance).max() > 1e-3

    reader = deploy.Policy.load(REPO / "assets" / "policies" / "ppo_course_gpu")  # trained: acts on the window
    noisy = dataclasses.replace(weak, kp_scale=(1, 1), imu_noise_std=2.0, imu_bias_std=2.0)
    quiet = evaluate.evaluate_mujoco(reader, "flat", episodes=1, seed=0, num_steps=3)
    sensed = evaluate.evaluate_mujoco(reader, "flat", episodes=1, seed=0, num_steps=3, randomization=noisy)
    assert abs(sensed.distance[0] - quiet.distance[0]) > 1e-4


def test_evaluate_cli_rejects_bad_stochastic_or_randomize(zero_policy_dir, capsys):
    assert evaluate.main([str(zero_policy_dir), "--backend", "mujoco", "--stochastic"]) == 2
    assert "needs --backend mjx" in capsys.readouterr().err
    assert evaluate.main([str(zero_policy_dir), "--backend", "mjx", "--randomize", "--video", "x.gif"]) == 2
    assert "--backend mujoco" in capsys.readouterr().err
    assert evaluate.main([str(zero_policy_dir), "--backend", "mjx", "--randomize", "gravity=1,2"]) == 2
    assert "FIELD one of" in capsys.readouterr().err
    assert evaluate.main([str(zero_policy_dir), "--backend", "mjx", "--randomize", "kp_scale=1.2,0.8"]) == 2
    assert "kp_scale" in capsys.readouterr().err
    policy = deploy.Policy.load(zero_policy_dir)
    assert evaluate.training_randomization(policy) == RandomizationConfig()  # trained without: the defaults
    changed = evaluate.training_randomization(policy, ["platform_height_scale=0.05,1.25"])
    assert changed == dataclasses.replace(RandomizationConfig(), platform_height_scale=(0.05, 1.25))


SHIPPED_POLICIES = sorted(p for p in (REPO / "assets" / "policies").iterdir() if p.is_dir())


def test_the_shipped_policies_are_the_learned_generalists():
    assert [p.name for p in SHIPPED_POLICIES] == ["ppo_course_gpu", "ppo_proprio_course_gpu"]
    assert [deploy.Policy.load(p).observes_proprio for p in SHIPPED_POLICIES] == [False, True]


@pytest.mark.parametrize("policy_dir", SHIPPED_POLICIES, ids=lambda p: p.name)
def test_shipped_policy_outwalks_the_default_gait_on_paper_x4(policy_dir, zero_policy_dir):
    """Each shipped PPO policy (from scratch on random courses), closed loop in native MuJoCo: it gets further
    up the x4 staircase than the open-loop default gait (which falls at the first edge)."""
    trained = evaluate.evaluate_mujoco(deploy.Policy.load(policy_dir), "paper_x4", episodes=3, seed=0)
    default = evaluate.evaluate_mujoco(deploy.Policy.load(zero_policy_dir), "paper_x4", episodes=3, seed=0)
    assert not trained.nonfinite.any()
    assert default.distance.max() < 0.3
    assert trained.distance.mean() > default.distance.mean() + 0.2


OLD_PHYSICS = scene.SimConfig(iterations=2, eulerdamp=True)  # the default before 2026-12-20


@pytest.mark.parametrize("name, algo, sim", [
    ("ppo_paper_x4_warm", "ppo", OLD_PHYSICS),
    ("clone_paper_x4", "imitation", scene.SimConfig()),
    ("ppo_paper_x4_dagger3", "ppo", scene.SimConfig()),
    ("ppo_paper_x4_gpu", "ppo", scene.SimConfig()),
    ("clone_flat_and_paper_x4", "imitation", OLD_PHYSICS),
    ("ppo_flat_and_paper_x4", "ppo", OLD_PHYSICS),
])
def test_archived_policy_loads_with_its_algorithm_and_physics(name, algo, sim):
    """Each archived clone-era policy (results/warm_start/policies) loads and is evaluated in the physics it was
    trained in. How often each crosses is a research number, re-measured by `python -m
    experiments.check_results`, not tested here."""
    policy = deploy.Policy.load(REPO / "results" / "warm_start" / "policies" / name)
    assert policy.algo == algo
    assert evaluate.env_config_for(policy).sim == sim
