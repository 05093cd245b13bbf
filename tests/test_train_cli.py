"""The training CLI / API (op3mjx.train): one tiny OP3 run end to end, reload, bad input, out-dir conflicts,
checkpoint errors, and a SIGKILL + --resume round trip through the CLI.

One tiny OP3 run (ppo, raw, flat, 4 envs, unroll 2, 8 updates of 8 env steps, 5-step episodes, 2 eval
episodes) is trained once, in a subprocess of the real CLI (`tiny_run`); the kill/resume run repeats it with
a checkpoint after every update and shares the suite's persistent compile cache (tests/conftest.py), so it
mostly loads compiled programs. Every bad-input test runs `main()` in-process with the env constructor and
the training loop replaced by functions that fail the test: the errors must come before anything is built.
"""

import dataclasses
import math
import os
import re
import shlex
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import env as env_lib
from op3mjx import brax_env, export, networks, run_config, run_dir, run_io, train, typed_config
from op3mjx.algos import checkpoint
from op3mjx.algos.base import with_exploration_std

REPO = Path(__file__).resolve().parent.parent
NUM_ENVS, UNROLL, UPDATES = 4, 2, 8
PER_UPDATE = NUM_ENVS * UNROLL
TIMESTEPS = UPDATES * PER_UPDATE
EPISODE_STEPS = 5
TINY = ["--algo", "ppo", "--preprocess", "raw", "--terrain", "flat", "--num-envs", str(NUM_ENVS),
        "--timesteps", str(TIMESTEPS), "--seed", "0", "--episode-steps", str(EPISODE_STEPS), "--eval-episodes", "2",
        "--set", f"unroll_length={UNROLL}", "--set", "net.value_hidden_layer_sizes=32,32"]
RUN_FILES = ("config.json", "metrics.csv", "summary.json", "params.msgpack", "policy.json", "policy_check.npz",
             "eval_record.npz")
SUMMARY_KEYS = {"env_steps", "physics_steps", "requested_timesteps", "updates", "training_time_s",
                "training_time_total_s", "env_steps_per_s",
                "physics_steps_per_s", "env_steps_per_s_steady", "physics_steps_per_s_steady", "compile_time_s",
                "time_to_first_progress_s", "eval", "eval_episodes", "eval_seed", "device", "sessions",
                "resumed_from_env_steps", "final_train_metrics", "eval_time_s"}


def _subprocess_env():
    cache = jax.config.jax_compilation_cache_dir or os.path.join(os.path.dirname(__file__), ".jax_cache")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="1",
               JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    return env


def _cli(args, timeout=900):
    return subprocess.run([sys.executable, "-m", "op3mjx.train", *map(str, args)], cwd=REPO, env=_subprocess_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=timeout)


def _tb_scalars(tb_dir: Path) -> dict:
    """{tag: [(step, value)]} from tensorboardX event files (TFRecord framing, Event protos)."""
    from tensorboardX.proto import event_pb2
    out = {}
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos + 12 <= len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            pos += 12 + length + 4
            for v in event.summary.value:
                out.setdefault(v.tag, []).append((event.step, v.simple_value))
    return out


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("train_cli") / "A"
    t0 = time.time()
    proc = _cli(TINY + ["--out", out])
    assert proc.returncode == 0, proc.stdout[-5000:]
    print(f"tiny run: {time.time() - t0:.1f} s")
    return out


# ------------------------------------------------------------------------------------ end to end ---

def test_tiny_run_writes_the_run_dir(tiny_run):
    out = tiny_run
    for name in RUN_FILES:
        assert (out / name).is_file(), name
    assert not [p for p in out.rglob("*") if ".tmp." in p.name]  # atomic writes leave no tmp files
    assert run_dir.checkpoint_steps(out / "checkpoints")[-1] == UPDATES

    summary = run_io.read_json(out / "summary.json")
    assert SUMMARY_KEYS <= set(summary), SUMMARY_KEYS - set(summary)
    assert summary["env_steps"] == TIMESTEPS >= summary["requested_timesteps"] == TIMESTEPS
    assert summary["physics_steps"] == TIMESTEPS * 128 and summary["updates"] == UPDATES
    assert summary["sessions"] == 1 and summary["resumed_from_env_steps"] == 0
    assert summary["training_time_total_s"] == summary["training_time_s"]
    for key in ("training_time_s", "env_steps_per_s", "physics_steps_per_s", "env_steps_per_s_steady",
                "compile_time_s", "time_to_first_progress_s", "eval_time_s"):
        assert isinstance(summary[key], float) and math.isfinite(summary[key]) and summary[key] >= 0, key
    assert summary["physics_steps_per_s"] == pytest.approx(128 * summary["env_steps_per_s"])
    assert 0 < summary["compile_time_s"] <= summary["time_to_first_progress_s"] <= summary["training_time_s"]
    ev = summary["eval"]
    assert ev["episodes"] == 2 and summary["eval_seed"] == run_config.EVAL_SEED
    assert all(math.isfinite(ev[k]) for k in ("mean_return", "mean_distance_m", "acc_std_avg"))
    assert 0 <= ev["success_rate"] <= 1 and 1 <= ev["mean_length_steps"] <= EPISODE_STEPS
    assert summary["device"]["platform"] == "cpu"
    with np.load(out / train.EVAL_RECORD_FILE) as rec:  # the final evaluation's episode 0, step by step
        length = int(rec["length"])
        assert rec["acc"].shape == (EPISODE_STEPS, 128, 3) and rec["gait"].shape == (EPISODE_STEPS, 6)
        assert rec["active"][:length].all() and not rec["active"][length:].any()
        assert 1 <= length <= EPISODE_STEPS and rec["acc_std"].shape == (3,)
        assert np.isfinite(rec["acc"]).all() and np.abs(rec["acc"][:length]).max() > 1.0  # gravity at least

    rows = run_io.read_csv(out / "metrics.csv")
    assert list(rows[0]) == list(train.METRIC_COLUMNS)
    assert [int(r["env_steps"]) for r in rows] == list(range(PER_UPDATE, TIMESTEPS + 1, PER_UPDATE))
    assert all(float(r["steps_per_s"]) > 0 for r in rows)
    # the update's diagnostics: PPO reports its KL estimate and value loss, not per-network gradient norms
    assert all(math.isfinite(float(r["policy_kl"])) and float(r["v_loss"]) > 0 for r in rows)
    assert all(r["policy_grad_norm"] == r["value_grad_norm"] == "" for r in rows)
    ended = [r for r in rows if r["episodes"] and float(r["episodes"]) > 0]
    assert ended and all(math.isfinite(float(r["episode_return"])) for r in ended)
    # Every episode either falls or runs to the time limit (5 steps): an auto-reset that carried the env's
    # episode info over would end later episodes after one step (see brax_env.training_env).
    for r in ended:
        fell, timeout = float(r["fall_rate"]), float(r["timeout_rate"])
        assert fell + timeout == pytest.approx(1.0)
        if fell == 0:
            assert float(r["episode_length"]) == pytest.approx(EPISODE_STEPS), r

    config = run_io.read_json(out / "config.json")
    assert config["format"] == networks.FORMAT and config["run_config"]["algo"] == "ppo"
    assert {"jax", "mujoco", "brax"} <= set(config["versions"]) and config["device"]["count"] >= 1
    assert config["resolved"]["algo_config"]["unroll_length"] == UNROLL
    assert config["resolved"]["network"]["value_hidden_layer_sizes"] == [32, 32]
    assert config["derived"]["steps_per_update"] == PER_UPDATE and len(config["sessions"]) == 1
    # config.json's command line rebuilds the same RunConfig
    argv = shlex.split(config["cli"])[3:]
    again = run_config.validate(train.config_from_args(train.build_parser().parse_args(argv)))
    assert run_dir.run_identity(again) == config["identity"]

    tags = _tb_scalars(out / "tb")
    assert [s for s, _ in tags["training/episode_sum_reward"]] == list(range(PER_UPDATE, TIMESTEPS + 1, PER_UPDATE))
    assert "final_eval/mean_return" in tags and "run/physics_steps_per_s" in tags


def test_load_policy_reproduces_the_trained_policy(tiny_run):
    policy, env_config = networks.load_policy(tiny_run)
    assert env_config == env_lib.EnvConfig(terrain="flat", preprocess="raw", episode_steps=EPISODE_STEPS)
    check = np.load(tiny_run / "policy_check.npz")
    actions = networks.policy_actions(policy, check["obs"])
    assert actions.shape == (8, 6) and np.abs(actions).max() <= 1
    np.testing.assert_allclose(actions, check["actions"], rtol=1e-6, atol=1e-6)
    assert np.ptp(actions, axis=0).max() > 1e-3  # not a constant function
    # the check can fail: an untrained network of the same shape acts differently
    loaded = networks.load_run(tiny_run)
    nets = networks.build_networks(loaded.network, loaded.observation_size, loaded.action_size)
    fresh = loaded.make_policy(networks.params_template(nets, loaded.observation_size), deterministic=True)
    assert np.abs(networks.policy_actions(fresh, check["obs"]) - check["actions"]).max() > 1e-3


def test_robustness_subject_of_a_run_dir_is_the_trained_policy_and_its_default_gait(tiny_run):
    from op3mjx import robustness
    subject = robustness.load_subject(tiny_run)
    assert subject.kind == "run_dir"
    assert subject.env_config == env_lib.EnvConfig(terrain="flat", preprocess="raw", episode_steps=EPISODE_STEPS)
    check = np.load(tiny_run / "policy_check.npz")
    key = jax.random.PRNGKey(0)
    actions = np.asarray(subject.act(subject.params, jnp.asarray(check["obs"]), key)[0])
    np.testing.assert_allclose(actions, check["actions"], rtol=1e-6, atol=1e-6)
    default = np.asarray(subject.act(subject.default_params, jnp.asarray(check["obs"]), key)[0])
    np.testing.assert_array_equal(default, np.zeros_like(default))  # the untrained default gait: action 0


# ------------------------------------------------------------------------------------ bad input ---

@pytest.fixture
def nothing_built(monkeypatch):
    """The env constructor and every trainer fail the test if called."""
    def forbidden(*a, **k):
        raise AssertionError("an env was built or training started before the input was rejected")
    monkeypatch.setattr(env_lib.OP3Env, "__init__", forbidden)
    for name, entry in list(train.ALGORITHMS.items()):
        monkeypatch.setitem(train.ALGORITHMS, name, entry._replace(train=forbidden))


def _main(args, capsys):
    t0 = time.time()
    try:
        rc = train.main([str(a) for a in args])
    except SystemExit as e:  # argparse
        rc = e.code
    err = capsys.readouterr().err
    assert time.time() - t0 < 30, "rejecting bad input took too long"
    return rc, err


def _args(tmp_path, *extra, base=TINY):
    return [*base, "--out", tmp_path / "run", *extra]


BAD_INPUT = [
    (["--algo", "sac"], r"ppo.*a2c.*trpo.*ppo_brax"),
    (["--preprocess", "fft"], r"raw.*wavelet.*fuzzy_a.*fuzzy_b"),
    (["--terrain", "moon"], r"flat.*paper.*paper_x4.*paper_x6"),
    (["--num-envs", "0"], r"num_envs \(--num-envs\) must be a positive integer"),
    (["--timesteps", "-5"], r"timesteps \(--timesteps\) must be a positive integer"),
    (["--episode-steps", "0"], r"episode_steps"),
    (["--eval-episodes", "0"], r"eval_episodes"),
    (["--checkpoint-every", "0"], r"checkpoint_every"),
    (["--num-envs", "6"], r"divisible by num_minibatches=4"),
    (["--set", "num_minibatches=3"], r"num_minibatches=3"),
    (["--set", "learnin_rate=1e-3"], r"unknown ppo hyperparameter 'learnin_rate'.*learning_rate"),
    (["--set", "step_length=0.02"], r"did you mean env.step_length"),
    (["--set", "learning_rate=fast"], r"learning_rate: cannot use 'fast' as float"),
    (["--set", "learning_rate=-1"], r"learning_rate must be positive"),
    (["--set", "unroll_length=2.5"], r"unroll_length: cannot use '2.5' as int"),
    (["--set", "env.nope=1"], r"unknown key env.nope; valid keys: .*env.step_length"),
    (["--set", "env.reward.nope=1"], r"unknown key env.reward.nope; valid keys: .*env.reward.forward"),
    (["--set", "env.step_length=0.5"], r"step_length 0.5 outside the x_move limits"),
    (["--set", "env.terrain=paper"], r"env.terrain is set by --terrain"),
    (["--set", "env.preprocess_params.level=2"], r"env.preprocess_params.window_length"),
    (["--set", "net.activation=sigmoid"], r"swish.*relu"),
    (["--set", "net.policy_hidden_layer_sizes=0"], r"positive ints"),
    (["--set", "oops"], r"KEY=VALUE"),
    (["--algo", "trpo", "--set", "vf_minibatches=3"], r"vf_minibatches=3"),
    (["--algo", "a2c", "--set", "rms_decay=2"], r"rms_decay must be in \[0, 1\]"),
    (["--time-budget", "0"], r"--time-budget.*positive"),
    (["--time-budget", "nan"], r"--time-budget: expected a finite number"),
    (["--algo", "ppo_brax", "--time-budget", "60"], r"--time-budget needs one of our training loops"),
    (["--algo", "ppo_brax", "--num-envs", "6"], r"num_envs=6 must be divisible by num_minibatches=4"),
    (["--algo", "ppo_brax", "--set", "batch_size=1", "--set", "num_minibatches=2"], r"batch_size x num_minibatches"),
]


@pytest.mark.parametrize("extra,message", BAD_INPUT, ids=[" ".join(e) for e, _ in BAD_INPUT])
def test_bad_input_is_rejected_before_anything_is_built(extra, message, tmp_path, capsys, nothing_built):
    rc, err = _main(_args(tmp_path, *extra), capsys)
    assert rc == 2, err
    assert re.search(message, err), err
    assert not (tmp_path / "run").exists()  # nothing written either


def test_missing_required_flags(tmp_path, capsys, nothing_built):
    rc, err = _main(["--algo", "ppo"], capsys)
    assert rc == 2 and "--timesteps" in err and "--out" in err


def test_num_envs_must_split_over_the_devices(tmp_path, capsys, nothing_built, monkeypatch):
    monkeypatch.setattr(jax, "local_device_count", lambda *a: 3)
    rc, err = _main(_args(tmp_path), capsys)
    assert rc == 2 and "not divisible by the number of devices (3)" in err, err


def test_api_validation_and_typed_overrides(tmp_path, nothing_built):
    cfg = run_config.RunConfig(
        algo="trpo", preprocess="fuzzy_a", terrain="paper_x4", num_envs=8, timesteps=1000, seed=3,
        out_dir=str(tmp_path / "x"),
        algo_overrides=(("max_kl", "0.02"), ("vf_max_grad_norm", "none"), ("normalize_advantage", "false")),
        env_overrides=(("step_length", 0.02), ("reward.forward", "30"), ("sim.iterations", 3),
                       ("preprocess_params.num_subwindows", "4"), ("preprocess_params.centers", "0,1,2"),
                       ("observe_gait_step", "true")),
        net_overrides=(("policy_hidden_layer_sizes", (64, 64)), ("activation", "relu")))
    plan = run_config.validate(cfg)
    a, e, n = plan.algo_config, plan.env_config, plan.network
    assert (a.max_kl, a.vf_max_grad_norm, a.normalize_advantage) == (0.02, None, False)
    assert (e.step_length, e.reward.forward, e.sim.iterations) == (0.02, 30.0, 3)
    assert dict(e.preprocess_params) == {"num_subwindows": 4, "centers": (0.0, 1.0, 2.0)}
    assert e.observe_gait_step is True
    assert (n.policy_hidden_layer_sizes, n.activation) == ((64, 64), "relu")
    assert plan.steps_per_update == 8 * a.unroll_length and plan.planned_env_steps >= 1000
    # the same through the CLI's --set
    args = train.build_parser().parse_args(run_config.to_argv(cfg))
    assert run_dir.run_identity(run_config.validate(train.config_from_args(args))) == run_dir.run_identity(plan)
    with pytest.raises(typed_config.RunConfigError, match="vf_minibatches"):
        run_config.validate(dataclasses.replace(cfg, num_envs=3, algo_overrides=(("unroll_length", 3),)))


def test_configs_stored_before_eulerdamp_existed_keep_it_on(tmp_path, nothing_built):
    """Runs and policies written before SimConfig.eulerdamp ran with MuJoCo's implicit damping: a reader of
    their files gets it on, and a --resume of such a run with it off is refused."""
    plan = run_config.validate(run_config.RunConfig(algo="ppo", preprocess="raw", terrain="flat", num_envs=4, timesteps=100,
                                          seed=0, out_dir=str(tmp_path / "run"), resume=True,
                                          env_overrides=(("sim.eulerdamp", "false"),)))
    assert plan.env_config.sim.eulerdamp is False
    identity = run_dir.run_identity(plan)
    del identity["env_config"]["sim"]["eulerdamp"]
    (tmp_path / "run").mkdir()
    run_io.write_json(tmp_path / "run" / "config.json", {"format": networks.FORMAT, "identity": identity})
    with pytest.raises(typed_config.RunConfigError, match="eulerdamp: True in the run dir, False now"):
        run_dir.inspect_out_dir(plan)
    stored = export.env_config_to_dict(plan.env_config)
    del stored["sim"]["eulerdamp"]
    assert export.env_config_from_dict(stored).sim.eulerdamp is True
    assert typed_config.from_dict(env_lib.EnvConfig, identity["env_config"], "env").sim.eulerdamp is True
    assert typed_config.from_dict(env_lib.EnvConfig, run_dir.run_identity(plan)["env_config"], "env") == plan.env_config


def test_a2c_runs_stored_before_clip_per_network_existed_clipped_jointly(tmp_path, nothing_built):
    """A2C runs written before A2CConfig.clip_per_network clipped the policy's and value's gradients jointly:
    a --resume of one with today's default (per network) is refused, with the old setting it is accepted."""
    def plan(*overrides):
        return run_config.validate(run_config.RunConfig(algo="a2c", preprocess="raw", terrain="flat", num_envs=4,
                                                        timesteps=100, seed=0, out_dir=str(tmp_path / "run"),
                                                        resume=True, algo_overrides=overrides))
    old = plan(("clip_per_network", "false"))
    identity = run_dir.run_identity(old)
    del identity["algo_config"]["clip_per_network"]
    (tmp_path / "run").mkdir()
    run_io.write_json(tmp_path / "run" / "config.json", {"format": networks.FORMAT, "identity": identity})
    with pytest.raises(typed_config.RunConfigError, match="clip_per_network: False in the run dir, True now"):
        run_dir.inspect_out_dir(plan())
    assert run_dir.inspect_out_dir(old).start_update == 0


def test_bad_input_exit_code_through_the_real_cli(tmp_path):
    proc = _cli(_args(tmp_path, "--set", "learnin_rate=1"))
    assert proc.returncode == 2 and "unknown ppo hyperparameter 'learnin_rate'" in proc.stdout, proc.stdout[-3000:]
    assert "Traceback" not in proc.stdout


# ------------------------------------------------------------------------------------ env adapter ---

class _CounterEnv:
    """A tiny brax env with episode state in info (like OP3Env) and a zero-size array in its pipeline state."""

    observation_size, action_size, backend = 1, 1, "toy"

    def reset(self, rng):
        from brax.envs.base import State
        data = {"x": jnp.zeros(2), "empty": jnp.zeros((0, 3))}
        return State(data, jnp.zeros(1), jnp.zeros(()), jnp.zeros(()), {"t": jnp.zeros(())},
                     {"t": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        t = state.info["t"] + 1
        data = dict(state.pipeline_state, x=state.pipeline_state["x"] + 1)
        return state.replace(pipeline_state=data, obs=t[None].astype(jnp.float32), done=(t >= 3).astype(jnp.float32),
                             reward=jnp.ones(()), metrics={"t": t.astype(jnp.float32)}, info={**state.info, "t": t})


def test_training_env_resets_episode_info_and_drops_zero_size_arrays():
    from brax.envs.base import Env
    from op3mjx.algos import loop

    toy = type("Toy", (_CounterEnv, Env), {})()
    env = loop.wrap_for_training(brax_env.training_env(toy), episode_length=10)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 2))
    assert all(x.size > 0 for x in jax.tree_util.tree_leaves(state))
    step = jax.jit(env.step)
    ts = []
    for _ in range(8):
        state = step(state, jnp.zeros((2, 1)))
        ts.append(int(state.info["t"][0]))
    assert ts == [1, 2, 3, 1, 2, 3, 1, 2]  # the info counter restarts with every episode
    # the pipeline state was packed and unpacked at every step (and reset with the episode: x counts steps)
    assert isinstance(state.pipeline_state, brax_env.PackedState)
    np.testing.assert_array_equal(np.asarray(state.pipeline_state.unpack()["x"]), np.full((2, 2), 2.0))
    # brax's Evaluator (EvalWrapper adds metrics['reward'], which the env's step would drop) runs on it
    from brax import envs as brax_envs
    from brax.training import acting
    evaluator = acting.Evaluator(brax_envs.training.wrap(brax_env.training_env(toy), episode_length=4),
                                 lambda params: (lambda obs, key: (jnp.zeros((obs.shape[0], 1)), {})),
                                 num_eval_envs=2, episode_length=4, action_repeat=1, key=jax.random.PRNGKey(0))
    metrics = evaluator.run_evaluation(None, {})
    assert metrics["eval/avg_episode_length"] == 3 and metrics["eval/episode_t"] == 6  # 1 + 2 + 3


# ------------------------------------------------------------------------------------ run-dir conflicts ---

def test_out_dir_conflicts_are_refused_before_anything_is_built(tiny_run, capsys, nothing_built):
    summary_before = (tiny_run / "summary.json").read_bytes()
    base = TINY + ["--out", tiny_run]
    rc, err = _main(base, capsys)  # no --resume on a dir with checkpoints
    assert rc == 2 and "already holds checkpoints" in err and "--resume" in err, err
    rc, err = _main(base + ["--resume", "--seed", "1"], capsys)
    assert rc == 2 and "seed: 0 in the run dir, 1 now" in err, err
    rc, err = _main(base + ["--resume", "--set", "learning_rate=1e-3"], capsys)
    assert rc == 2 and "algo_config.learning_rate" in err, err
    rc, err = _main(base + ["--resume", "--num-envs", "8"], capsys)
    assert rc == 2 and "num_envs: 4 in the run dir, 8 now" in err, err
    rc, err = _main(base + ["--resume", "--timesteps", "32"], capsys)
    assert rc == 2 and "beyond the requested --timesteps 32" in err, err
    rc, err = _main(base + ["--resume", "--no-progress"], capsys)  # complete and identical: nothing to do
    assert rc == 0 and "nothing to do" in err, err
    assert (tiny_run / "summary.json").read_bytes() == summary_before


def test_ppo_brax_cannot_resume_an_unfinished_run(tmp_path, capsys, nothing_built):
    out = tmp_path / "run"
    out.mkdir()
    run_io.write_json(out / "config.json", {"format": networks.FORMAT, "identity": {}})
    rc, err = _main(["--algo", "ppo_brax", *TINY[2:], "--out", out, "--resume"], capsys)
    assert rc == 2 and "cannot resume" in err, err


def test_corrupt_or_foreign_checkpoint_metadata(tiny_run, tmp_path, capsys, nothing_built):
    bad = tmp_path / "bad"
    shutil.copytree(tiny_run, bad)
    for f in bad.glob("checkpoints*/*/meta/*"):  # every checkpoint: a resume falls back past one unreadable
        if f.is_file():
            f.write_bytes(b"\x00garbage")
    rc, err = _main(TINY + ["--out", bad, "--resume", "--timesteps", TIMESTEPS + PER_UPDATE], capsys)
    assert rc == 2 and "no readable checkpoint" in err and "unreadable" in err and str(UPDATES) in err, err
    # checkpoints of a ppo run (no config.json) resumed as a2c
    foreign = tmp_path / "foreign"
    shutil.copytree(tiny_run / "checkpoints", foreign / "checkpoints")
    rc, err = _main(["--algo", "a2c", *TINY[2:], "--out", foreign, "--resume"], capsys)
    assert rc == 2 and "'ppo'" in err and "'a2c'" in err, err


def test_corrupt_checkpoint_state_is_a_clear_error(tiny_run, tmp_path, capsys):
    """Every checkpoint's arrays truncated (one alone is skipped: tests/test_fail_loud.py)."""
    bad = tmp_path / "bad"
    shutil.copytree(tiny_run, bad)
    for f in bad.glob("checkpoints*/*/state/**/*"):
        if f.is_file() and f.name not in ("_METADATA", "commit_success.txt"):
            with open(f, "r+b") as fh:
                fh.truncate(3)
    t0 = time.time()
    try:
        rc = train.main([str(a) for a in TINY + ["--out", bad, "--resume", "--no-progress", "--timesteps",
                                                 TIMESTEPS + PER_UPDATE]])
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and "no readable checkpoint" in err and "corrupt or unreadable" in err, err
    print(f"corrupt-state error after {time.time() - t0:.1f} s")


# ------------------------------------------------------------------------------------ kill / resume ---

@pytest.mark.slow
def test_sigkill_then_resume_continues_the_run(tiny_run, tmp_path):
    out = tmp_path / "B"
    args = TINY + ["--out", out, "--checkpoint-every", "1", "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "op3mjx.train", *map(str, args)], cwd=REPO,
                            env=_subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 900
    while not run_dir.checkpoint_steps(out / "checkpoints"):
        assert proc.poll() is None, f"run ended before its first checkpoint:\n{proc.stdout.read()[-4000:]}"
        assert time.time() < deadline, "no checkpoint appeared"
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    killed_at = run_dir.checkpoint_steps(out / "checkpoints")[-1]
    assert 1 <= killed_at < UPDATES, "the run finished before it was killed"
    assert not (out / "summary.json").exists()
    rows_before = run_io.read_csv(out / "metrics.csv")
    assert rows_before and all(r["session"] == "0" for r in rows_before)

    proc = _cli(args + ["--resume"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    assert f"resuming {out} from update {killed_at}" in proc.stdout
    summary = run_io.read_json(out / "summary.json")
    assert summary["env_steps"] == TIMESTEPS and summary["sessions"] == 2
    assert summary["resumed_from_env_steps"] == killed_at * PER_UPDATE
    assert summary["env_steps_this_session"] == TIMESTEPS - killed_at * PER_UPDATE
    rows = run_io.read_csv(out / "metrics.csv")  # rows past the checkpoint were dropped, then continued
    assert [int(r["env_steps"]) for r in rows] == list(range(PER_UPDATE, TIMESTEPS + 1, PER_UPDATE))
    assert [r["session"] for r in rows] == ["0"] * killed_at + ["1"] * (UPDATES - killed_at)
    # the run's training time: the killed session's up to its checkpoint (the kept rows) plus the resumed one's
    first = max(float(r["session_time_s"]) for r in rows if r["session"] == "0")
    assert summary["training_time_total_s"] == pytest.approx(first + summary["training_time_s"])
    assert summary["training_time_total_s"] > summary["training_time_s"]
    config = run_io.read_json(out / "config.json")
    assert [s["resumed_from_update"] for s in config["sessions"]] == [0, killed_at]
    # exact resume: the killed + resumed run ends with the straight run's params and eval
    a, b = networks.load_run(tiny_run), networks.load_run(out)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    assert summary["eval"] == run_io.read_json(tiny_run / "summary.json")["eval"]


def test_time_budget_stops_saves_and_resumes_to_the_straight_run(tiny_run, tmp_path):
    out = tmp_path / "budget"
    args = TINY + ["--out", out, "--no-progress"]
    proc = _cli(args + ["--time-budget", "0.001"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    assert "stopped by --time-budget" in proc.stdout
    summary = run_io.read_json(out / "summary.json")
    assert summary["stopped_by_time_budget"] is True and summary["time_budget_s"] == 0.001
    assert summary["env_steps"] == PER_UPDATE  # the first stop: ceil(8 updates / BUDGET_CHUNKS) = 1 update
    assert run_dir.checkpoint_steps(out / "checkpoints") == [1] and (out / "params.msgpack").is_file()
    assert run_dir.checkpoint_steps(out / "checkpoints_portable") == [1]
    # On another machine only the run dir without its full checkpoints came along (what a device call brings
    # back): the resume continues from the portable checkpoint's update with new episodes.
    moved = tmp_path / "moved"
    shutil.copytree(out, moved, ignore=shutil.ignore_patterns("checkpoints"))
    proc = _cli(TINY + ["--out", moved, "--no-progress", "--resume"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    assert f"resuming {moved} from update 1" in proc.stdout
    summary = run_io.read_json(moved / "summary.json")
    assert summary["env_steps"] == TIMESTEPS and summary["resumed_from_env_steps"] == PER_UPDATE
    assert [int(r["env_steps"]) for r in run_io.read_csv(moved / "metrics.csv")] == list(
        range(PER_UPDATE, TIMESTEPS + 1, PER_UPDATE))
    assert run_dir.checkpoint_steps(moved / "checkpoints_portable") == [UPDATES]
    proc = _cli(args + ["--resume"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    summary = run_io.read_json(out / "summary.json")
    assert summary["env_steps"] == TIMESTEPS and summary["stopped_by_time_budget"] is False
    a, b = networks.load_run(tiny_run), networks.load_run(out)
    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_init_from_warm_starts_and_refuses_params_that_do_not_fit(tiny_run, tmp_path, capsys):
    """One update from the tiny run's params stays close to them (a fresh init is far); runs whose networks
    or observations differ, unfinished dirs and ppo_brax are refused before anything is built. Other physics
    is allowed (a transfer) and said."""
    out = tmp_path / "warm"
    proc = _cli(TINY + ["--out", out, "--no-progress", "--init-from", tiny_run, "--time-budget", "0.001",
                        "--set", "env.sim.iterations=2"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    assert "warm start from" in proc.stdout
    assert "trained in other physics (iterations 1 there, 2 here)" in proc.stdout
    summary = run_io.read_json(out / "summary.json")
    assert summary["init_from"] == str(tiny_run) and summary["env_steps"] == PER_UPDATE
    config = run_io.read_json(out / "config.json")
    assert "--init-from" in config["cli"]
    a, b = networks.load_run(tiny_run), networks.load_run(out)
    nets = networks.build_networks(a.network, a.observation_size, a.action_size)
    fresh = networks.params_template(nets, a.observation_size)

    def policy_gap(p, q):
        return max(float(np.abs(np.asarray(x) - np.asarray(y)).max())
                   for x, y in zip(jax.tree_util.tree_leaves(p[1]), jax.tree_util.tree_leaves(q[1])))
    assert policy_gap(b.params, a.params) < 0.25 * policy_gap(fresh, a.params)

    def refused(extra, message):
        t0 = time.time()
        rc = train.main([str(x) for x in TINY + ["--out", tmp_path / "refused", *extra]])
        err = capsys.readouterr().err
        assert rc == 2 and re.search(message, err), err
        assert time.time() - t0 < 30 and not (tmp_path / "refused").exists()
    refused(["--init-from", tiny_run, "--set", "env.observe_gait_step=true"], r"observation size \d+ there, \d+ here")
    refused(["--init-from", tiny_run, "--set", "net.policy_hidden_layer_sizes=8"], r"network .* there")
    refused(["--init-from", tmp_path / "nowhere"], r"policy.json not found")
    exported = tmp_path / "exported"  # an export's policy.json: same name, another schema
    export.export_run(tiny_run, exported, onnx=False)
    (exported / networks.PARAMS_FILE).write_bytes(b"")
    refused(["--init-from", exported], r"an exported policy, read it with op3mjx.deploy.Policy.load")
    refused(["--init-from", tiny_run, "--algo", "ppo_brax"], r"--init-from needs one of our training loops")


def test_anchor_kl_cost_keeps_the_warm_start_in_the_checkpoint_and_logs_its_kl(tiny_run, tmp_path):
    """--set anchor_kl_cost=1 from a warm start: the frozen start policy and its normaliser are checkpointed with
    the optimiser state, and TensorBoard logs a small, positive KL to it after the first update."""
    out = tmp_path / "anchored"
    proc = _cli(TINY + ["--out", out, "--no-progress", "--init-from", tiny_run, "--set", "anchor_kl_cost=1",
                        "--time-budget", "0.001"])
    assert proc.returncode == 0, proc.stdout[-5000:]
    ckpt = checkpoint.Checkpointer(str(out / "checkpoints"))
    try:
        leaves = {path: shape for path, shape, _ in ckpt.read_meta(ckpt.latest_step())["leaves"]}
    finally:
        ckpt.close()
    anchor = {p.split("anchor_policy", 1)[1]: s for p, s in leaves.items() if ".anchor_policy" in p}
    policy = {p.split("params.policy", 1)[1]: s for p, s in leaves.items() if "train_state'].params.policy" in p}
    assert anchor and anchor == policy  # one frozen copy of the policy network
    assert any(".anchor_normalizer.mean" in p for p in leaves)
    kl = [v for _, v in _tb_scalars(out / "tb")["training/anchor_kl"]]
    assert len(kl) == 1 and 0.0 < kl[0] < 0.5, kl


def test_freeze_normalizer_flag_is_checked_and_kept(tmp_path, capsys):
    """--freeze-normalizer: refused with ppo_brax and without a normaliser (before anything is built), kept by
    to_argv and in the run's identity (a resume must keep it)."""
    for extra, message in ((["--freeze-normalizer", "--algo", "ppo_brax"], r"--freeze-normalizer needs one of our"),
                           (["--freeze-normalizer", "--set", "net.normalize_observations=false"],
                            r"needs the observation normaliser")):
        rc = train.main([str(x) for x in TINY + ["--out", tmp_path / "refused", *extra]])
        err = capsys.readouterr().err
        assert rc == 2 and re.search(message, err), err
    assert not (tmp_path / "refused").exists()
    args = train.build_parser().parse_args([str(x) for x in TINY + ["--out", tmp_path / "a", "--freeze-normalizer"]])
    cfg = train.config_from_args(args)
    assert cfg.freeze_normalizer and "--freeze-normalizer" in run_config.to_argv(cfg)
    plain = train.config_from_args(train.build_parser().parse_args([str(x) for x in TINY + ["--out", tmp_path / "a"]]))
    assert "--freeze-normalizer" not in run_config.to_argv(plain)
    assert run_dir.run_identity(run_config.validate(cfg))["freeze_normalizer"] is True
    assert run_dir.run_identity(run_config.validate(plain))["freeze_normalizer"] is False


def test_init_std_sets_the_warm_start_exploration_std(tiny_run, tmp_path, capsys):
    """--init-std: brax's tanh-normal of the warm start has that std in every state, the same means and the
    same value network; out of range, or with ppo_brax, it is refused."""
    run = networks.load_run(tiny_run)
    nets = networks.build_networks(run.network, run.observation_size, run.action_size)
    obs = jnp.asarray(np.random.default_rng(1).normal(size=(7, run.observation_size)) * 3, jnp.float32)
    changed = with_exploration_std(run.params, 0.05)

    def dist(params):
        return nets.parametric_action_distribution.create_dist(nets.policy_network.apply(params[0], params[1], obs))
    before, after = dist(run.params), dist(changed)
    np.testing.assert_allclose(np.asarray(after.loc), np.asarray(before.loc), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(after.scale), 0.05, rtol=1e-5)
    assert not np.allclose(np.asarray(before.scale), 0.05, rtol=0.2)  # it did change
    for x, y in zip(jax.tree_util.tree_leaves(run.params[2]), jax.tree_util.tree_leaves(changed[2])):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    for extra, message in ((["--init-std", "0.1", "--algo", "ppo_brax"], r"--init-std needs one of our training loops"),
                           (["--init-from", tiny_run, "--init-std", "0"], r"must be a number in"),
                           (["--init-from", tiny_run, "--start-at-default-gait"], r"not with --init-from"),
                           (["--start-at-action", "0.3,0,0,0,-0.3"], r"must be 6 numbers in \(-1, 1\)"),
                           (["--start-at-action", "0.3,0,0,0,-0.3,1.0"], r"must be 6 numbers in \(-1, 1\)")):
        rc = train.main([str(x) for x in TINY + ["--out", tmp_path / "refused", *extra]])
        err = capsys.readouterr().err
        assert rc == 2 and re.search(message, err), err
    for extra, message in ((["--start-at-action", "0.3,0,0,0,-0.3,x"], r"comma-separated finite numbers"),
                           (["--start-at-action", "0,0,0,0,0,0", "--start-at-default-gait"], r"not allowed with")):
        with pytest.raises(SystemExit) as exit_info:  # argparse's own errors
            train.main([str(x) for x in TINY + ["--out", tmp_path / "refused", *extra]])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and re.search(message, err), err
    args = train.build_parser().parse_args([str(x) for x in TINY + ["--out", tmp_path / "a", "--init-from", tiny_run,
                                                                    "--init-std", "0.1"]])
    argv = run_config.to_argv(train.config_from_args(args))
    assert argv[argv.index("--init-std") + 1] == "0.1"
    args = train.build_parser().parse_args([str(x) for x in TINY + ["--out", tmp_path / "b", "--start-at-default-gait"]])
    cfg = train.config_from_args(args)
    assert cfg.init_action == (0.0,) * 6 and "--start-at-default-gait" in run_config.to_argv(cfg)
    args = train.build_parser().parse_args([str(x) for x in TINY + ["--out", tmp_path / "c", "--start-at-action",
                                                                    "0.3,0,0,0,-0.3,-0.3"]])
    cfg = train.config_from_args(args)
    assert cfg.init_action == (0.3, 0.0, 0.0, 0.0, -0.3, -0.3)
    assert train.config_from_args(train.build_parser().parse_args(run_config.to_argv(cfg))) == cfg


def test_default_gait_policy_is_the_policy_network_acting_exactly_zero():
    obs_size, action_size = 391, 6
    policy, params = networks.default_gait_policy(networks.NetworkConfig(), obs_size, action_size)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(5, obs_size)) * 3, jnp.float32)
    actions = jax.vmap(lambda o: policy(params, o, jax.random.PRNGKey(0))[0])(obs)
    assert actions.shape == (5, action_size) and np.all(np.asarray(actions) == 0.0)
    trained = jax.tree_util.tree_map(lambda a: np.full_like(a, 0.1), params)  # same structure, other weights
    assert np.all(np.asarray(jax.vmap(lambda o: policy(trained, o, jax.random.PRNGKey(0))[0])(obs)) != 0.0)
