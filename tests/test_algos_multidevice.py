"""All three algorithms on 2 (forced host) CPU devices, in subprocesses."""

import json
import os
import subprocess
import sys

import jax

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = r"""
import json, sys
import jax, numpy as np
from op3mjx.algos import ALGORITHMS, devices, probe
assert jax.local_device_count() == 2, jax.devices()
algo, ckpt = sys.argv[1], sys.argv[2]
out = {}
if algo == "ppo":  # checks that compile nothing: the env-count check and the host <-> device moves
    try:
        probe.train_probe("ppo", 1000, num_envs=7)
        out["odd"] = "no error"
    except ValueError as e:
        out["odd"] = str(e)
    # the pmap's device list (one process: the local devices) and the rows each process feeds it
    out["pmap_devices"] = [str(d) for d in devices.pmap_devices()] == [str(d) for d in jax.local_devices()]
    out["first_per_process"] = [str(d) for d in devices.pmap_devices(1)] == [str(jax.local_devices()[0])]
    out["local_rows"] = devices.local_rows(np.arange(4).reshape(2, 2), devices.pmap_devices()).tolist()
    same = devices.to_devices(devices.replicate({"w": np.arange(3.0)}, 2), jax.local_devices())
    devices.assert_replicated(same)
    out["unreplicated"] = devices.unreplicate(same)["w"].tolist()
    try:
        devices.assert_replicated({"w": devices.to_devices(np.array([[0.0], [1.0]]), jax.local_devices())})
        out["diverged"] = "no error"
    except RuntimeError as e:
        out["diverged"] = str(e)
if algo == "a2c":  # domain randomisation (brax's randomization_fn) on 2 devices
    _, p_dr, h_dr = probe.train_probe("a2c", 2 * 8 * 5, num_envs=8, num_evals=1,
                                      randomization_fn=probe.randomize_step_size)
    out["dr"] = dict(hist=h_dr, finite=all(bool(np.isfinite(np.asarray(x)).all())
                                           for x in jax.tree_util.tree_leaves(p_dr)))
unroll = ALGORITHMS[algo].config_cls(**probe.PROBE_HPARAMS[algo]).unroll_length
per_update = 8 * unroll
_, params, hist = probe.train_probe(algo, 2 * per_update, num_envs=8, num_evals=1,
                                    checkpoint_dir=ckpt, checkpoint_every=1)
leaves = jax.tree_util.tree_leaves(params)
out.update(hist=hist, per_update=per_update, count=int(params[0].count.lo),
           finite=all(bool(np.isfinite(np.asarray(x)).all()) for x in leaves))
print("RESULT" + json.dumps(out))
"""


def test_train_each_algorithm_on_two_devices(tmp_path):
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=" ".join(
        flags + ["--xla_force_host_platform_device_count=2"]))
    if jax.config.jax_compilation_cache_dir:  # the suite's cache (conftest.py)
        env["JAX_COMPILATION_CACHE_DIR"] = jax.config.jax_compilation_cache_dir
    procs = {a: subprocess.Popen([sys.executable, "-c", SCRIPT, a, str(tmp_path / a)],
                                 cwd=REPO, env=env, stdout=subprocess.PIPE,
                                 stderr=subprocess.PIPE, text=True)
             for a in ("ppo", "a2c", "trpo")}
    for algo, p in procs.items():
        stdout, stderr = p.communicate(timeout=600)
        assert p.returncode == 0, (algo, stdout[-2000:] + stderr[-4000:])
        line = [l for l in stdout.splitlines() if l.startswith("RESULT")][-1]
        r = json.loads(line[len("RESULT"):])
        assert r["finite"], algo
        # Two updates over 8 envs split 4 + 4: steps and the (psum-ed)
        # normaliser count both cover all envs on both devices.
        assert r["hist"][-1][:2] == [2 * r["per_update"], 2], (algo, r)
        assert r["count"] == 2 * r["per_update"], (algo, r)
        assert sorted(os.listdir(tmp_path / algo)) == ["1", "2"]
        if algo == "ppo":
            assert "not divisible by the number of devices (2)" in r["odd"]
            assert r["unreplicated"] == [0.0, 1.0, 2.0]
            assert r["pmap_devices"] and r["first_per_process"] and r["local_rows"] == [[0, 1], [2, 3]], r
            assert "diverged across devices at ['w']" in r["diverged"], r["diverged"]
        if algo == "a2c":
            assert r["dr"]["finite"] and r["dr"]["hist"][-1][:2] == [80, 2], r["dr"]
