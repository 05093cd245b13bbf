"""Multi-process training (op3mjx.distributed): settings from flags and the environment, and one tiny
`python -m op3mjx.train` run over 2 CPU processes on this host (coordinator on 127.0.0.1)."""

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from op3mjx import distributed
from op3mjx.typed_config import RunConfigError

REPO = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------------- settings ---

def test_no_flags_and_no_variables_is_a_single_process():
    assert distributed.settings(environ={}) is None


def test_flags_win_over_the_environment_value_by_value():
    env = {"JAX_COORDINATOR_ADDRESS": "head:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    assert distributed.settings(environ=env) == distributed.DistributedConfig("head:1234", 4, 3, False)
    got = distributed.settings("10.0.0.1:999", None, 1, environ=env)
    assert got == distributed.DistributedConfig("10.0.0.1:999", 4, 1, False)


def test_auto_leaves_the_missing_values_to_jax():
    assert distributed.settings(mode="auto", environ={}) == distributed.DistributedConfig(None, None, None, True)
    got = distributed.settings(num_processes=2, mode="auto", environ={})
    assert got == distributed.DistributedConfig(None, 2, None, True)


@pytest.mark.parametrize("kwargs, env, message", [
    (dict(coordinator_address="h:1"), {}, r"missing: --num-processes \(or JAX_NUM_PROCESSES\), --process-id"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_PROCESS_ID": "0"}, r"missing: --num-processes"),
    (dict(coordinator_address="h", num_processes=2, process_id=0), {}, r"--coordinator-address must be HOST:PORT"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "h:70000", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"},
     r"JAX_COORDINATOR_ADDRESS must be HOST:PORT with a port in 1..65535, got 'h:70000'"),
    ({}, {"JAX_COORDINATOR_ADDRESS": "h:1", "JAX_NUM_PROCESSES": "two", "JAX_PROCESS_ID": "0"},
     r"JAX_NUM_PROCESSES must be an integer, got 'two'"),
    (dict(coordinator_address="h:1", num_processes=0, process_id=0), {}, r"--num-processes must be >= 1"),
    (dict(coordinator_address="h:1", num_processes=2, process_id=2), {}, r"--process-id=2 must be below .* \(2\)"),
    (dict(coordinator_address="h:1", num_processes=2, process_id=-1), {}, r"--process-id must be >= 0"),
    (dict(mode="slurm"), {}, r"--distributed must be 'auto'"),
])
def test_bad_settings_are_clear_errors(kwargs, env, message):
    with pytest.raises(RunConfigError, match=message):
        distributed.settings(environ=env, **kwargs)


@pytest.mark.parametrize("flags, env, message", [
    (["--process-id", "1"], {"JAX_NUM_PROCESSES": "2"},
     "missing: --coordinator-address (or JAX_COORDINATOR_ADDRESS)"),
    (["--distributed", "auto"], {}, "jax.distributed.initialize: coordinator_address should be defined"),
])
def test_cli_refuses_settings_it_cannot_complete(flags, env, message, tmp_path):
    cluster = ("JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS", "SLURM_", "OMPI_", "KUBERNETES_")
    env = dict({k: v for k, v in os.environ.items() if not k.startswith(cluster)},  # nothing for jax to detect
               JAX_PLATFORMS="cpu", **env)
    proc = subprocess.run([sys.executable, "-m", "op3mjx.train", "--timesteps", "8", "--out", str(tmp_path / "r"),
                           *flags], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert message in proc.stderr, proc.stderr[-3000:]
    assert not (tmp_path / "r").exists()


# ------------------------------------------------------------------------- 2 CPU processes ---

NUM_ENVS, UNROLL, UPDATES, EPISODE_STEPS = 4, 2, 2, 3  # 2 envs per process
TINY = ["--algo", "ppo", "--preprocess", "raw", "--terrain", "flat", "--num-envs", str(NUM_ENVS),
        "--timesteps", str(UPDATES * NUM_ENVS * UNROLL), "--episode-steps", str(EPISODE_STEPS),
        "--eval-episodes", "1", "--num-evals", "2", "--no-progress",
        "--set", f"unroll_length={UNROLL}", "--set", "num_minibatches=2", "--set", "num_updates_per_batch=1",
        "--set", "net.policy_hidden_layer_sizes=8", "--set", "net.value_hidden_layer_sizes=8"]

# Runs op3mjx.train's CLI with the shared loop's train (op3mjx.algos.loop.train) wrapped: writes what this process saw to argv[1].
PROCESS = r"""
import hashlib, json, sys
import jax
import numpy as np
from op3mjx import train
from op3mjx.algos import loop

report, argv = sys.argv[1], sys.argv[2:]
seen = {"losses": []}
loop_train = loop.train

def recording_train(env, config, progress_fn, **kwargs):
    def progress(env_steps, metrics):
        seen["losses"].append(float(metrics["training/total_loss"]))
        progress_fn(env_steps, metrics)
    make_policy, params, metrics = loop_train(env, config, progress_fn=progress, **kwargs)
    leaves = [np.ascontiguousarray(np.asarray(x)) for x in jax.tree_util.tree_leaves(jax.device_get(params))]
    seen["params_sha256"] = hashlib.sha256(b"".join(x.tobytes() for x in leaves)).hexdigest()
    seen["update_step"] = int(metrics["update_step"])
    return make_policy, params, metrics

loop.train = recording_train
rc = train.main(argv)
seen.update(rc=rc, process_index=jax.process_index(), process_count=jax.process_count(),
            global_devices=jax.device_count(), local_devices=jax.local_device_count())
with open(report, "w") as f:
    json.dump(seen, f)
"""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_cpu_processes_train_one_run(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = " ".join(f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f)
    if jax.config.jax_compilation_cache_dir:  # the suite's cache (conftest.py)
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    for variable in ("JAX_COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"):
        env.pop(variable, None)
    address = f"127.0.0.1:{_free_port()}"
    procs = []
    for i in range(2):
        flags = ["--coordinator-address", address, "--num-processes", "2", "--process-id", str(i)]
        if i == 1:  # the same through the environment variables
            flags = []
            env = dict(env, JAX_COORDINATOR_ADDRESS=address, JAX_NUM_PROCESSES="2", JAX_PROCESS_ID="1")
        procs.append(subprocess.Popen(
            [sys.executable, "-c", PROCESS, str(tmp_path / f"report{i}.json"), *TINY,
             "--out", str(tmp_path / f"run{i}"), *flags],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=600)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for p, log in zip(procs, logs):
        assert p.returncode == 0, "\n=====\n".join(l[-4000:] for l in logs)
    reports = [json.loads((tmp_path / f"report{i}.json").read_text()) for i in range(2)]
    for i, r in enumerate(reports):
        assert (r["rc"], r["process_index"], r["process_count"]) == (0, i, 2), r
        assert (r["global_devices"], r["local_devices"]) == (2, 1), r
        assert r["update_step"] == UPDATES, r
    for i, log in enumerate(logs):
        assert f"process {i} of 2: devices " in log, log[-3000:]
    # each process stepped its own envs: their local losses differ, yet the globally averaged
    # gradients left the same parameters in both
    assert reports[0]["losses"] != reports[1]["losses"], reports
    assert reports[0]["params_sha256"] == reports[1]["params_sha256"], reports
    # process 0 alone wrote its run dir; process 1's --out was never touched
    summary = json.loads((tmp_path / "run0" / "summary.json").read_text())
    assert summary["updates"] == UPDATES and summary["env_steps"] == UPDATES * NUM_ENVS * UNROLL, summary
    assert (tmp_path / "run0" / "checkpoints" / str(UPDATES)).is_dir()
    assert not (tmp_path / "run1").exists()
