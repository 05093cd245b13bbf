"""End to end on the PointMass probe: learning, determinism, SIGKILL + exact
resume, and checkpoint error handling, for ppo / a2c / trpo.

Runs are subprocesses (``python -m op3mjx.algos.probe``) sharing a persistent
jax compilation cache in a temp dir, so only the first run of each algorithm
compiles.  Per algorithm:

* A: straight run of the whole schedule, checkpointing every ``every``
  updates (all checkpoints kept);
* B: same command from scratch, SIGKILLs itself at update ``kill`` (between
  two checkpoints: the updates after the last checkpoint are lost);
* C: ``--resume`` on B's directory, runs to the end.

Determinism: A and B are independent runs with one seed; their checkpoints
(params, optimiser state, normaliser, step, RNG key, env state) must be
bitwise equal.  Exact resume: C's final params, full final checkpoint and
env-step count must equal A's.
"""

import dataclasses
import json
import math
import os
import shutil
import signal
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest

from op3mjx.algos import ALGORITHMS, CheckpointError, CheckpointMismatchError
from op3mjx.algos import LoopConfig, loop, probe

ALGOS = ("ppo", "a2c", "trpo")
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _plan(algo):
    cfg = ALGORITHMS[algo].config_cls(**probe.PROBE_HPARAMS[algo])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    total = math.ceil(probe.PROBE_TIMESTEPS / per_update)
    every = total // 5
    kill = round(total / 2)  # the mid eval point of --num-evals 3
    assert kill % every and kill > 2 * every
    return dict(per_update=per_update, total=total, every=every, kill=kill,
                last_ckpt=(kill // every) * every)


def _cmd(algo, out, ckpt, every, *extra):
    return [sys.executable, "-m", "op3mjx.algos.probe", "--algo", algo,
            "--out", str(out), "--checkpoint-dir", str(ckpt),
            "--checkpoint-every", str(every), "--num-evals", "3", "--keep-all",
            *extra]


def _run_all(cmds, env):
    procs = {k: subprocess.Popen(c, cwd=REPO, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.STDOUT, text=True)
             for k, c in cmds.items()}
    out = {}
    for k, p in procs.items():
        log, _ = p.communicate(timeout=600)
        out[k] = (p.returncode, log)
    return out


def _ckpt(directory, step):
    return ocp.StandardCheckpointer().restore(os.path.join(directory, str(step), "state"))


def _assert_same_state(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=k)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("algos_runs")
    # Share the suite's persistent compile cache (tests/conftest.py) if set.
    cache = jax.config.jax_compilation_cache_dir or str(root / "jax_cache")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=cache,
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.5",
               JAX_PLATFORMS="cpu")
    flags = env.get("XLA_FLAGS", "").split()
    env["XLA_FLAGS"] = " ".join(f for f in flags if "device_count" not in f)
    plans = {a: _plan(a) for a in ALGOS}
    res = {}
    for phase, extra in (("A", lambda p: ()),
                         ("B", lambda p: ("--kill-at", str(p["kill"]))),
                         ("C", lambda p: ("--resume",))):
        cmds = {}
        for a in ALGOS:
            ckpt = root / f"{a}_{'B' if phase == 'C' else phase}"
            cmds[a] = _cmd(a, root / f"{a}_{phase}", ckpt, plans[a]["every"],
                           *extra(plans[a]))
        for a, (rc, log) in _run_all(cmds, env).items():
            res[(a, phase)] = (rc, log)
            want = -signal.SIGKILL if phase == "B" else 0
            assert rc == want, f"{a} run {phase}: rc={rc}\n{log[-3000:]}"
    return root, plans, res


def _history(root, name):
    with open(root / f"{name}.json") as f:
        return json.load(f)


@pytest.mark.parametrize("algo", ALGOS)
def test_learns_probe_task(runs, algo):
    root, plans, _ = runs
    hist = _history(root, f"{algo}_A")
    random_return = probe.random_policy_return(episode_length=20)
    assert random_return < -18.0  # the task is not trivial
    final = hist[-1][2]
    assert final > -12.0, (algo, hist)
    assert final > random_return + 10.0, (algo, random_return, hist)


@pytest.mark.parametrize("algo", ALGOS)
def test_deterministic_and_exact_resume_after_sigkill(runs, algo):
    root, plans, _ = runs
    p = plans[algo]
    a_dir, b_dir = str(root / f"{algo}_A"), str(root / f"{algo}_B")
    steps = lambda d: sorted(int(x) for x in os.listdir(d) if x.isdigit())  # noqa: E731
    full = list(range(p["every"], p["total"] + 1, p["every"]))
    if full[-1] != p["total"]:
        full.append(p["total"])
    assert steps(a_dir) == full
    # B was killed after update `kill`: only checkpoints up to last_ckpt exist
    # and orbax left no half-written step behind.
    b_before = [s for s in full if s <= p["last_ckpt"]]
    assert not os.path.exists(root / f"{algo}_B.json")  # B never finished
    # Determinism: two independent runs have bitwise-identical full states.
    for s in b_before:
        _assert_same_state(_ckpt(a_dir, s), _ckpt(b_dir, s))
    # C resumed from last_ckpt: its first report is the first boundary after
    # it (nothing re-reported, nothing skipped) and it ends on A's count.
    hist_a, hist_c = _history(root, f"{algo}_A"), _history(root, f"{algo}_C")
    assert hist_c[0][1] == min(b for b in [p["kill"]] + full if b > p["last_ckpt"])
    assert hist_c == [h for h in hist_a if h[1] > p["last_ckpt"]]
    assert hist_c[-1][0] == hist_a[-1][0] == p["total"] * p["per_update"]
    assert hist_c[-1][1] == p["total"]
    assert steps(b_dir) == full  # C wrote the rest into B's directory
    # Final params and the full final state equal the straight run's.
    pa, pc = np.load(root / f"{algo}_A.npz"), np.load(root / f"{algo}_C.npz")
    assert len(pa.files) == len(pc.files) > 0
    for k in pa.files:
        np.testing.assert_array_equal(pa[k], pc[k])
    _assert_same_state(_ckpt(a_dir, p["total"]), _ckpt(b_dir, p["total"]))
    for d in (a_dir, b_dir):
        assert not [x for x in os.listdir(d) if "tmp" in x]


def _copy_latest(runs, algo, dest):
    root, plans, _ = runs
    src = root / f"{algo}_A"
    last = plans[algo]["total"]
    dest.mkdir()
    shutil.copytree(src / str(last), dest / str(last))
    return dest, last


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoint_raises(runs, tmp_path):
    d, last = _copy_latest(runs, "ppo", tmp_path / "ck")
    for dirpath, _, files in os.walk(d / str(last) / "state"):
        for f in files:
            if f not in ("_METADATA", "commit_success.txt"):
                with open(os.path.join(dirpath, f), "r+b") as fh:
                    fh.truncate(3)
    with pytest.raises(CheckpointError, match="corrupt or unreadable"):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=True)
    # Missing metadata is also an error, never a fresh start.
    shutil.rmtree(d / str(last) / "meta")
    with pytest.raises(CheckpointError):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=True)


def test_mismatched_checkpoint_raises(runs, tmp_path):
    d, _ = _copy_latest(runs, "ppo", tmp_path / "ck")
    with pytest.raises(CheckpointMismatchError, match="algorithm"):
        probe.train_probe("trpo", checkpoint_dir=str(d), resume=True)
    with pytest.raises(CheckpointMismatchError, match="num_envs"):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=True, num_envs=16)
    with pytest.raises(CheckpointMismatchError, match="seed"):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=True, seed=1)

    def other_net(obs_size, action_size, preprocess_observations_fn):
        from brax.training.agents.ppo import networks as ppo_networks
        return ppo_networks.make_ppo_networks(
            obs_size, action_size, preprocess_observations_fn=preprocess_observations_fn,
            policy_hidden_layer_sizes=(8,), value_hidden_layer_sizes=(16, 16))

    with pytest.raises(CheckpointMismatchError, match="leaf|arrays"):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=True,
                          network_factory=other_net)
    # Existing checkpoints are never overwritten by a fresh run.
    with pytest.raises(ValueError, match="resume=True"):
        probe.train_probe("ppo", checkpoint_dir=str(d), resume=False)


class _MustNotRun(probe.PointMass):
    def reset(self, rng):
        raise AssertionError("env touched before argument validation")


@pytest.mark.parametrize("algo,kwargs,match", [
    ("ppo", dict(num_envs=0), "num_envs"),
    ("ppo", dict(num_envs=6), "num_minibatches"),  # 6 segments / 4 minibatches
    ("ppo", dict(episode_length=-1), "episode_length"),
    ("ppo", dict(num_timesteps=-5), "num_timesteps"),
    ("a2c", dict(checkpoint_every=0), "checkpoint_every"),
    ("trpo", dict(vf_minibatches=7), "vf_minibatches"),
    ("trpo", dict(max_kl=0.0), "max_kl"),
    ("a2c", dict(resume=True), "checkpoint_dir"),
])
def test_bad_sizes_raise_before_touching_the_env(algo, kwargs, match):
    kwargs = dict(kwargs)
    steps = kwargs.pop("num_timesteps", 1000)
    opts = dict(probe.PROBE_COMMON, **kwargs)
    with pytest.raises(ValueError, match=match):
        ALGORITHMS[algo].train(_MustNotRun(), steps, **opts)


def test_unknown_hyperparameter_is_a_type_error():
    with pytest.raises(TypeError, match="learnin_rate"):
        ALGORITHMS["ppo"].train(_MustNotRun(), 1000, num_envs=4,
                                episode_length=5, learnin_rate=1.0)


def test_loop_config_checks_its_fields_when_made_and_holds_the_resolved_algo_config():
    sizes = dict(num_timesteps=1000, num_envs=4, episode_length=5)
    cfg = LoopConfig(**sizes, algorithm="trpo")
    assert cfg.algo_config == ALGORITHMS["trpo"].config_cls()  # None: the defaults, resolved once
    assert cfg.steps_per_update == 4 * cfg.algo_config.unroll_length
    assert cfg.total_updates == math.ceil(1000 / cfg.steps_per_update)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.num_envs = 8
    for bad, match in ((dict(num_envs=0), "num_envs"), (dict(num_timesteps=1.5), "num_timesteps"),
                       (dict(algorithm="sac"), "unknown algorithm"), (dict(resume=True), "needs a checkpoint_dir"),
                       (dict(portable_checkpoint_dir="p"), "needs a checkpoint_dir"),
                       (dict(time_budget_s=0.0), "time_budget_s"), (dict(init_std=1e-6), "init_std")):
        with pytest.raises(ValueError, match=match):
            LoopConfig(**dict(sizes, **bad))
    with pytest.raises(TypeError, match="config must be a PPOConfig"):
        LoopConfig(**sizes, algo_config=ALGORITHMS["a2c"].config_cls())
    keywords = LoopConfig.from_keywords("a2c", 1000, num_envs=4, episode_length=5, learning_rate=0.5)
    assert keywords.algo_config.learning_rate == 0.5 and keywords.num_envs == 4 and keywords.algorithm == "a2c"
    with pytest.raises(TypeError, match="LoopConfig"):
        loop.train(_MustNotRun(), sizes)


def test_training_chunk_compiles_once_over_many_chunks(monkeypatch):
    """The host loop calls the pmapped chunk once per boundary (here 4): it must trace it once, not
    once for the first (host-array) call and again for the later (device-array) calls."""
    traces = []
    original = loop.training_step

    def counting_step(*args, **kwargs):
        traces.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(loop, "training_step", counting_step)
    cfg = ALGORITHMS["a2c"].config_cls(**probe.PROBE_HPARAMS["a2c"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    _, _, history = probe.train_probe("a2c", 8 * per_update, num_evals=5)
    assert [h[1] for h in history] == [2, 4, 6, 8]  # 4 chunks (num_evals counts the one at step 0)
    # One trace for the metric structure (eval_shape) + one for the chunk's single compile.
    assert len(traces) == 2, len(traces)


def test_time_budget_stops_early_with_a_checkpoint_and_resume_finishes(tmp_path):
    """A budget already spent after the first chunk: the loop stops there (one budget chunk of
    ceil(total / BUDGET_CHUNKS) updates), checkpoints it, and a resume without a budget runs the rest."""
    cfg = ALGORITHMS["a2c"].config_cls(**probe.PROBE_HPARAMS["a2c"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    total = 2 * loop.BUDGET_CHUNKS  # budget chunks of 2 updates
    ckpt = str(tmp_path / "ckpt")
    _, _, history = probe.train_probe("a2c", total * per_update, num_evals=1, checkpoint_dir=ckpt,
                                      time_budget_s=1e-9)
    assert [h[1] for h in history] == [2]
    assert sorted(int(d) for d in os.listdir(ckpt) if d.isdigit()) == [2]
    _, _, rest = probe.train_probe("a2c", total * per_update, num_evals=1, checkpoint_dir=ckpt, resume=True)
    assert [h[1] for h in rest] == [total]
    with pytest.raises(ValueError, match="time_budget_s"):
        probe.train_probe("a2c", total * per_update, time_budget_s=0.0)


def test_portable_checkpoint_carries_the_learner_state_to_another_machine(tmp_path):
    """portable_checkpoint_dir: the learner state alone (latest kept). On a 'new machine' (no full
    checkpoints), a resume starts from exactly that state at its update and runs to the end; where the full
    checkpoint is as far, it wins and the resume is bitwise the straight run."""
    cfg = ALGORITHMS["trpo"].config_cls(**probe.PROBE_HPARAMS["trpo"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    full, port = tmp_path / "full", tmp_path / "portable"
    _, straight, _ = probe.train_probe("trpo", 4 * per_update, num_evals=1)
    probe.train_probe("trpo", 2 * per_update, num_evals=1, checkpoint_dir=str(full), checkpoint_every=1,
                      portable_checkpoint_dir=str(port))
    assert sorted(int(d) for d in os.listdir(full) if d.isdigit()) == [1, 2]
    assert sorted(int(d) for d in os.listdir(port) if d.isdigit()) == [2]  # the latest only
    full_meta = ocp.CheckpointManager(str(full)).restore(2, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    port_meta = ocp.CheckpointManager(str(port)).restore(2, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
    assert port_meta["meta"]["env_state"] == "reset on restore" and port_meta["meta"]["update_step"] == 2
    assert not any("env_state" in leaf[0] for leaf in port_meta["meta"]["leaves"])
    assert len(port_meta["meta"]["leaves"]) < len(full_meta["meta"]["leaves"])

    # Both present: the full checkpoint wins, the resume is exact.
    _, resumed_full, _ = probe.train_probe("trpo", 4 * per_update, num_evals=1, checkpoint_dir=str(full),
                                           portable_checkpoint_dir=str(port), resume=True)
    for got, want in zip(jax.tree_util.tree_leaves(resumed_full), jax.tree_util.tree_leaves(straight)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))

    # Another machine: only the portable checkpoint (update 2) came along.
    shutil.rmtree(port)
    _, half, _ = probe.train_probe("trpo", 2 * per_update, num_evals=1, checkpoint_dir=str(tmp_path / "f2"),
                                   portable_checkpoint_dir=str(port))
    starts = []
    _, moved, history = probe.train_probe(
        "trpo", 4 * per_update, num_evals=1, checkpoint_dir=str(tmp_path / "elsewhere"),
        portable_checkpoint_dir=str(port), resume=True,
        policy_params_fn=lambda steps, _, params: starts.append((steps, params)))
    assert starts[0][0] == 2 * per_update
    for got, want in zip(jax.tree_util.tree_leaves(starts[0][1]), jax.tree_util.tree_leaves(half)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert [h[1] for h in history] == [4]
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree_util.tree_leaves(moved))
    assert sorted(int(d) for d in os.listdir(port) if d.isdigit()) == [4]
    with pytest.raises(CheckpointMismatchError, match="num_envs"):
        probe.train_probe("trpo", 4 * per_update, num_evals=1, checkpoint_dir=str(tmp_path / "f3"),
                          portable_checkpoint_dir=str(port), resume=True, num_envs=16)
    with pytest.raises(ValueError, match="resume=True"):
        probe.train_probe("trpo", 4 * per_update, num_evals=1, checkpoint_dir=str(tmp_path / "f4"),
                          portable_checkpoint_dir=str(port))
    with pytest.raises(ValueError, match="needs a checkpoint_dir"):
        probe.train_probe("trpo", per_update, portable_checkpoint_dir=str(port))


def test_warm_start_continues_from_the_given_params():
    """init_params: the first update's episodes already score like the trained policy (a fresh start
    scores like a random one), the params are the given ones (tiny step size), and params of other
    networks are refused before training."""
    cfg = ALGORITHMS["ppo"].config_cls(**probe.PROBE_HPARAMS["ppo"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    _, trained, history = probe.train_probe("ppo")
    _, warm, warm_history = probe.train_probe("ppo", per_update, num_evals=1, init_params=trained,
                                              learning_rate=1e-12)
    _, _, fresh_history = probe.train_probe("ppo", per_update, num_evals=1)
    random_return = probe.random_policy_return(episode_length=20)
    assert history[-1][2] > random_return + 10.0
    assert warm_history[0][2] > random_return + 10.0 and warm_history[0][2] > fresh_history[0][2] + 8.0
    for got, want in zip(jax.tree_util.tree_leaves(warm[1:]), jax.tree_util.tree_leaves(trained[1:])):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)
    with pytest.raises(ValueError, match="init_params"):
        probe.train_probe("ppo", per_update, init_params=trained[:2])
    with pytest.raises(ValueError, match="init_params"):
        probe.train_probe("ppo", per_update, init_params=(trained[0], trained[2], trained[2]))


def test_freeze_normalizer_keeps_the_warm_starts_statistics():
    """freeze_normalizer: after two updates from trained params the normaliser is the given one, exactly,
    while the policy still learns; without it the same run takes the rollouts' observations in."""
    cfg = ALGORITHMS["ppo"].config_cls(**probe.PROBE_HPARAMS["ppo"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    _, trained, _ = probe.train_probe("ppo", per_update, num_evals=1)
    _, frozen, _ = probe.train_probe("ppo", 2 * per_update, num_evals=1, init_params=trained,
                                     freeze_normalizer=True)
    _, moving, _ = probe.train_probe("ppo", 2 * per_update, num_evals=1, init_params=trained)
    for got, want in zip(jax.tree_util.tree_leaves(frozen[0]), jax.tree_util.tree_leaves(trained[0])):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    assert not np.allclose(np.asarray(moving[0].mean), np.asarray(trained[0].mean))
    moved = [float(np.max(np.abs(np.asarray(a) - np.asarray(b))))
             for a, b in zip(jax.tree_util.tree_leaves(frozen[1]), jax.tree_util.tree_leaves(trained[1]))]
    assert max(moved) > 1e-4  # the policy is trained all the same


def test_init_std_sets_the_starting_exploration_std():
    """init_std: the fresh policy (and a warm start) explores with that pre-tanh std in every state, with the
    fresh init's means; init_mean_action: the fresh policy's mean action (after the tanh) is that constant
    everywhere (the hidden layers are the fresh init's). A std at or below brax's floor, a constant outside
    (-1, 1) or of the wrong size, and init_mean_action with init_params, are refused."""
    from brax.training.acme import running_statistics
    from op3mjx.algos.probe import PointMass, probe_network_factory
    cfg = ALGORITHMS["ppo"].config_cls(**probe.PROBE_HPARAMS["ppo"])
    per_update = probe.PROBE_COMMON["num_envs"] * cfg.unroll_length
    _, fresh, _ = probe.train_probe("ppo", per_update, num_evals=1, learning_rate=1e-12)
    _, narrow, _ = probe.train_probe("ppo", per_update, num_evals=1, learning_rate=1e-12, init_std=0.05)
    _, warm, _ = probe.train_probe("ppo", per_update, num_evals=1, learning_rate=1e-12, init_params=fresh,
                                   init_std=0.2)
    env = PointMass()
    constant = np.linspace(-0.6, 0.45, env.action_size)
    _, zero, _ = probe.train_probe("ppo", per_update, num_evals=1, learning_rate=1e-12,
                                   init_mean_action=(0.0,) * env.action_size, init_std=0.3)
    _, const, _ = probe.train_probe("ppo", per_update, num_evals=1, learning_rate=1e-12,
                                    init_mean_action=constant)
    nets = probe_network_factory(env.observation_size, env.action_size, running_statistics.normalize)
    obs = jnp.asarray(np.random.default_rng(0).normal(size=(9, env.observation_size)) * 2, jnp.float32)

    def dist(params):  # one normaliser for all: the runs saw different observations
        return nets.parametric_action_distribution.create_dist(nets.policy_network.apply(fresh[0], params[1], obs))
    for params, std in ((narrow, 0.05), (warm, 0.2)):
        np.testing.assert_allclose(np.asarray(dist(params).scale), std, rtol=1e-4)
        np.testing.assert_allclose(np.asarray(dist(params).loc), np.asarray(dist(fresh).loc), atol=1e-5)
    assert np.mean(np.asarray(dist(fresh).scale)) > 0.3  # the default is about softplus(0) = 0.69
    np.testing.assert_allclose(np.asarray(dist(zero).loc), 0.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(dist(zero).scale), 0.3, rtol=1e-4)
    mode = np.asarray(nets.parametric_action_distribution.mode(nets.policy_network.apply(fresh[0], const[1], obs)))
    np.testing.assert_allclose(mode, np.broadcast_to(constant, mode.shape), atol=1e-5)
    np.testing.assert_allclose(np.asarray(dist(const).scale), np.asarray(dist(fresh).scale), rtol=1e-5)
    assert np.max(np.abs(np.asarray(dist(fresh).loc))) > 1e-2
    first = sorted(zero[1]["params"])[0]  # hidden layers untouched
    np.testing.assert_allclose(zero[1]["params"][first]["kernel"], fresh[1]["params"][first]["kernel"], atol=1e-6)
    with pytest.raises(ValueError, match="init_mean_action"):
        probe.train_probe("ppo", per_update, init_mean_action=constant, init_params=fresh)
    for bad in (np.full(env.action_size, 1.0), np.zeros(env.action_size + 1)):
        with pytest.raises(ValueError, match="constant mean action"):
            probe.train_probe("ppo", per_update, init_mean_action=bad)
    with pytest.raises(ValueError, match="init_std"):
        probe.train_probe("ppo", per_update, init_std=0.001)
