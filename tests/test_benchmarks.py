"""CPU smoke tests of the benchmark scripts: each runs at tiny sizes into a temporary folder and
writes valid JSON with the expected keys. No timing is asserted.

The scripts run as subprocesses (`python -m benchmarks.<name>`) sharing one persistent jax
compilation cache, so the scaling run reuses env_throughput's compiled reset and env step.
"""

import json
import os
import subprocess
import sys

import pytest

from benchmarks import common, env_throughput, profile_env_step, scaling, train_throughput

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--env-steps", "1", "--repeats", "1", "--preprocess", "raw"]


@pytest.fixture(scope="module")
def compile_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("jax_cache")


def run_script(name, args, out, compile_cache, extra_env=None):
    """Runs `python -m benchmarks.<name> ... --out out`; returns the one JSON result it wrote."""
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(compile_cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0", **(extra_env or {}))
    proc = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", *args, "--out", str(out)], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (path,) = out.glob(f"*_{name}.json")
    assert path.with_suffix(".md").is_file()
    result = json.loads(path.read_text())
    assert result["benchmark"] == name
    assert {"device", "platform", "jax", "mujoco", "date"} <= set(result["info"])
    return result


def test_env_throughput(tmp_path, compile_cache):
    result = run_script("env_throughput", ["--num-envs", "2", "--native-batch", "2", "--no-reference", *TINY],
                        tmp_path, compile_cache)
    rows = {r["measure"]: r for r in result["rows"]}
    assert set(rows) == {"env_raw", "mjx_ours", "native_ours"}
    assert all(r["status"] == "ok" and r["physics_steps_per_s"] > 0 for r in rows.values())
    env_row = rows["env_raw"]
    assert env_row["num_envs"] == 2 and env_row["physics_steps"] == 128 == rows["mjx_ours"]["physics_steps"]
    assert env_row["physics_steps_per_s"] == pytest.approx(128 * env_row["env_steps_per_s"])
    assert {"compile_s", "seconds", "compiled_bytes", "peak_mem_bytes"} <= set(env_row)
    assert set(result["ratios"]) == {"env_raw/mjx_ours@2", "env_raw/native_ours@2", "mjx_ours/native_ours@2"}
    assert result["targets"] == []  # none measured at 2 envs
    assert result["config"]["env_steps"] == 1
    assert result["complete"] is True and "PARTIAL" not in (tmp_path / f"{path_stem(result)}.md").read_text()


def test_one_reset_serves_every_preprocessing():
    """env_throughput resets once (first preprocessing) and re-observes for the others: the observation must
    be what that preprocessing's own reset gives."""
    import jax
    import numpy as np
    from op3mjx import env as env_lib
    raw, fuzzy = env_lib.make_env("flat", "raw"), env_lib.make_env("flat", "fuzzy_b")
    states = env_throughput.batched_reset(raw, jax.devices()[:1])(2)
    own = jax.jit(jax.vmap(fuzzy.reset))(jax.random.split(jax.random.PRNGKey(0), 2))
    mixed = env_throughput.observed_by(fuzzy, states)
    assert mixed.obs.shape == own.obs.shape != states.obs.shape
    np.testing.assert_allclose(np.asarray(mixed.obs), np.asarray(own.obs), atol=1e-5)


def path_stem(result):
    return f"{result['info']['date'][:10]}_{common.card_slug(result['info'])}_{result['benchmark']}"


def test_profile_env_step(tmp_path, compile_cache):
    # The cheap parts only (the physics parts compile like env_throughput's rows, minutes on 2 cores).
    result = run_script("profile_env_step", ["--num-envs", "2", "--env-steps", "1", "--repeats", "1",
                                             "--parts", "gait", "preprocess"], tmp_path, compile_cache)
    rows = {r["part"]: r for r in result["rows"]}
    assert set(rows) == {"gait", "preprocess"}
    assert all(r["status"] == "ok" and r["seconds_per_env_step"] > 0 and r["num_envs"] == 2 for r in rows.values())
    assert all("share_of_env_step" not in r for r in rows.values())  # env_step was not run
    assert result["preprocess"] == "wavelet" and result["terrain"] == "paper"


def test_scaling(tmp_path, compile_cache):
    # 1 device here (the num_envs row's programs), 2 simulated host devices in a subprocess
    result = run_script("scaling", ["--num-envs", "2", "--devices", "1", "2", "--envs-per-device", "2",
                                    "--simulate-host-devices", *TINY], tmp_path, compile_cache)
    rows = {(r["sweep"], r["num_devices"]): r for r in result["rows"]}
    assert set(rows) == {("num_envs", 1), ("devices", 1), ("devices", 2)}
    assert all(r["status"] == "ok" for r in rows.values())
    for row in (rows["num_envs", 1], rows["devices", 1]):
        assert row["num_envs"] == 2 and row["physics_steps_per_s_per_device"] == row["physics_steps_per_s"] > 0
        assert row["speedup"] == 1.0
    two = rows["devices", 2]
    assert two["num_envs"] == 4 and two["info"]["device_count"] == 2 and "info" not in rows["devices", 1]
    assert two["physics_steps_per_s_per_device"] == pytest.approx(two["physics_steps_per_s"] / 2)
    assert rows["devices", 1]["efficiency"] == 1.0
    assert two["speedup"] == pytest.approx(two["physics_steps_per_s"] / rows["devices", 1]["physics_steps_per_s"])
    assert two["efficiency"] == pytest.approx(two["speedup"] / 2)


def test_scaling_keeps_the_rows_of_a_run_cut_short(tmp_path, monkeypatch):
    """A run killed at its second row (a device call's time limit) still leaves the first row on disk."""
    calls = []

    def fake_measure(env, sweep, devices, num_envs, env_steps, repeats):
        calls.append(num_envs)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what `timeout --signal=INT` delivers
        return {"sweep": sweep, "num_devices": 1, "num_envs": num_envs, "status": "ok", "physics_steps_per_s": 5.0}

    monkeypatch.setattr(scaling, "measure", fake_measure)
    with pytest.raises(KeyboardInterrupt):
        scaling.main(["--num-envs", "2", "4", "--devices", "--out", str(tmp_path)])
    (path,) = tmp_path.glob("*_scaling.json")
    result = json.loads(path.read_text())
    assert calls == [2, 4] and [r["num_envs"] for r in result["rows"]] == [2]
    assert result["complete"] is False and "PARTIAL" in path.with_suffix(".md").read_text()


def test_train_throughput(tmp_path, compile_cache):
    result = run_script("train_throughput", ["--algos", "a2c", "--num-envs", "2", "--chunks", "3",
                                             "--preprocess", "raw", "--sim", "iterations=1,eulerdamp=0"],
                        tmp_path, compile_cache)
    assert (result["config"]["sim"]["iterations"], result["config"]["sim"]["eulerdamp"]) == (1, False)
    (row,) = result["rows"]
    assert row["algo"] == "a2c" and row["status"] == "ok"
    assert row["env_steps"] == 4 * 2 * 5 and len(row["chunks"]) == 4  # 4 chunks of one update: 2 envs x unroll 5
    assert row["physics_steps_per_s"] == pytest.approx(128 * row["env_steps_per_s"]) and row["env_steps_per_s"] > 0
    assert {"compile_s", "first_chunk_s", "slow_chunks", "wall_s", "updates", "peak_mem_bytes"} <= set(row)
    assert result["ratios"] == {} and result["targets"] == []  # no ppo row to compare with


@pytest.mark.parametrize("module, args, message", [
    (env_throughput, ["--num-envs", "0"], "--num-envs must be positive"),
    (env_throughput, ["--env-steps", "0"], "--env-steps and --repeats must be positive"),
    (scaling, ["--envs-per-device", "0"], "must be positive"),
    (scaling, ["--num-envs", "--devices"], "nothing to measure"),
    (profile_env_step, ["--num-envs", "0"], "--num-envs must be positive"),
    (train_throughput, ["--algos", "a2c", "--num-envs", "2", "--timesteps", "10"], "--timesteps 10 is too few"),
    (train_throughput, ["--chunks", "2"], "--chunks >= 3"),
    (train_throughput, ["--sim", "iteration=1"], "unknown SimConfig field 'iteration'"),
])
def test_bad_sizes_are_clear_errors(module, args, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        module.main(args)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err


def test_out_of_memory_is_recorded_and_other_errors_propagate():
    def oom():
        raise RuntimeError("RESOURCE_EXHAUSTED: Out of memory while trying to allocate 123 bytes.")

    def bug():
        raise ValueError("not a memory problem")

    assert common.unless_out_of_memory(oom) == {
        "status": "oom", "error": "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 123 bytes."}
    assert common.unless_out_of_memory(lambda: {"x": 1}) == {"status": "ok", "x": 1}
    with pytest.raises(ValueError):
        common.unless_out_of_memory(bug)


def test_env_ratios_and_targets():
    def row(measure, n, sps, status="ok"):
        return {"measure": measure, "num_envs": n, "status": status, "physics_steps_per_s": sps}

    rows = [row("env_raw", 8192, 0.95e6), row("env_wavelet", 8192, 0.8e6), row("mjx_ours", 8192, 1e6),
            row("mjx_reference", 8192, 0.9e6), row("env_raw", 32768, 1e6), row("env_wavelet", 32768, None, "oom"),
            row("native_ours", 256, 2e5)]
    ratios = env_throughput.compute_ratios(rows)
    assert ratios["env_raw/mjx_ours@8192"] == pytest.approx(0.95)
    assert ratios["mjx_ours/mjx_reference@8192"] == pytest.approx(1e6 / 0.9e6)
    assert ratios["mjx_ours/native_ours@8192"] == pytest.approx(5.0)
    assert "env_wavelet/native_ours@32768" not in ratios
    met = {t["target"]: t["met"] for t in env_throughput.check_targets(rows, ratios, "paper")}
    assert met == {"env_raw/mjx_ours at 8192 envs": True, "env_wavelet/mjx_ours at 8192 envs": False,
                   "mjx_ours (paper staircase)/mjx_reference at 8192 envs": True,
                   "32768 envs fit (every env row ok, 1 = yes)": False}


def test_train_ratios_and_targets():
    rows = [{"algo": "ppo", "status": "ok", "physics_steps_per_s": 2.5e6},
            {"algo": "a2c", "status": "ok", "physics_steps_per_s": 1.5e6},
            {"algo": "trpo", "status": "oom"}]
    ratios, targets = train_throughput.check_targets(rows)
    assert ratios == {"a2c/ppo": pytest.approx(0.6)}
    assert [(t["target"], t["met"]) for t in targets] == [("ppo physics steps/s (H200)", True),
                                                          ("a2c/ppo physics steps/s", False)]


def test_partial_results_are_marked(tmp_path):
    info = {"date": "2026-12-15T00:00:00", "device": "cpu", "jax": "x", "mujoco": "y"}
    rows = [{"measure": "env_raw", "num_envs": 2}]
    path = common.write_results("demo", info, rows, ["measure", "num_envs"], out_dir=tmp_path, notes=["n"],
                                complete=False)
    assert json.loads(path.read_text())["complete"] is False
    assert path.with_suffix(".md").read_text().splitlines()[-2:] == ["- n", "- PARTIAL: the run stopped early"]
    common.write_results("demo", info, rows, ["measure", "num_envs"], out_dir=tmp_path)
    assert json.loads(path.read_text())["complete"] is True and "PARTIAL" not in path.with_suffix(".md").read_text()
