"""Env (RL) step throughput of our OP3Env, next to the raw physics it is built on.

For each env count (ascending) this measures, each as the median of `--repeats` timed calls of one
jitted `lax.scan` after a warm-up call, compile time excluded:

* `env_<preprocess>`: `jax.vmap(env.step)` for `--env-steps` env steps with random (or zero)
  actions, from a vmapped `env.reset`; one env step = 128 physics steps, so
  physics steps/s = env steps/s x 128.
* `mjx_ours`: raw vmapped `mjx.step` on the SAME model (`env.sys`), from the same reset state, for
  the same number of physics steps (`--env-steps` x 128): what the env costs on top of the physics.
* `mjx_reference`: the public OP3 feet-only model (`common.reference_scene()`), raw, from its
  standing keyframe, same number of physics steps (skipped when no copy is present).
* `native_ours`: native MuJoCo on all CPU cores (`mujoco.rollout`, one thread per core), same scene
  and steps, `--native-batch` rollouts (once per run, not per env count).

A size that runs out of device memory is recorded with status "oom" and the run goes on.
`peak_mem_bytes` is the device's peak since the process started, so with ascending sizes it is the
peak of the largest size so far; `compiled_bytes` is XLA's own figure for that one program.

    python -m benchmarks.env_throughput --num-envs 1024 8192 32768 --preprocess raw wavelet
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State
from mujoco import mjx

from benchmarks import common, physics_throughput
from op3mjx import env as env_lib
from op3mjx import preprocess, scene

PHYSICS_STEPS_PER_ENV_STEP = env_lib.WINDOW
GPU_ENV_COUNTS = [1024, 4096, 8192, 16384, 32768]
CPU_ENV_COUNTS = [4, 16]
COLUMNS = ["measure", "num_envs", "status", "env_steps_per_s", "physics_steps_per_s", "compile_s",
           "compiled_bytes", "peak_mem_bytes"]


def batched_reset(env: env_lib.OP3Env, devices: list[jax.Device]) -> Callable[[int], State]:
    """num_envs -> that many env states from one jitted vmapped `env.reset`, split over `devices`
    (compiled once per env count, so the env and the raw-physics rows share one compile)."""
    sharding = common.batch_sharding(devices)
    reset = jax.jit(jax.vmap(env.reset), out_shardings=sharding)

    def run(num_envs: int) -> State:
        if num_envs % len(devices):
            raise ValueError(f"num_envs={num_envs} must be divisible by the {len(devices)} devices")
        return reset(jax.device_put(jax.random.split(jax.random.PRNGKey(0), num_envs), sharding))
    return run


def observed_by(env: env_lib.OP3Env, states: State) -> State:
    """`states` (batched, from another preprocessing's env on the same scene) with `env`'s observation.

    The preprocessing only changes the observation, so one reset serves every preprocessing: this saves a
    reset compile (~20 s on an H200) per extra preprocessing."""
    last_action = jnp.zeros((states.obs.shape[0], env.action_size))  # reset's: the default gait
    obs = jax.jit(jax.vmap(env._observe), out_shardings=states.obs.sharding)(
        states.info["acc_window"], last_action, states.info["phase"], states.info["gait_step"])
    return states.replace(obs=obs)


def measure_env(env: env_lib.OP3Env, states: State, env_steps: int, repeats: int,
                random_actions: bool = True) -> dict[str, Any]:
    """Env steps/s and physics steps/s of `jax.vmap(env.step)` from the batched `states`, on their devices."""
    sharding = states.obs.sharding
    num_envs = states.obs.shape[0]
    action_keys = jax.device_put(jax.random.split(jax.random.PRNGKey(1), num_envs), sharding)

    def step_one(state: State, key: jax.Array) -> tuple[State, jax.Array]:
        key, action_key = jax.random.split(key)
        action = (jax.random.uniform(action_key, (env.action_size,), minval=-1.0, maxval=1.0)
                  if random_actions else jnp.zeros(env.action_size))
        return env.step(state, action), key

    timing, _ = common.time_scan(lambda carry: jax.vmap(step_one)(*carry), (states, action_keys),
                                 env_steps, repeats, sharding)
    env_steps_per_s = num_envs * env_steps / timing["seconds"]
    return {"num_devices": len(sharding.device_set), "env_steps": env_steps,
            "physics_steps": env_steps * PHYSICS_STEPS_PER_ENV_STEP,
            "env_steps_per_s": env_steps_per_s,
            "physics_steps_per_s": env_steps_per_s * PHYSICS_STEPS_PER_ENV_STEP,
            **timing, "peak_mem_bytes": common.peak_memory_bytes()}


def measure_mjx_same_model(env: env_lib.OP3Env, data: mjx.Data, physics_steps: int, repeats: int) -> dict[str, Any]:
    """Raw vmapped mjx.step on `env.sys` from the batched physics state `data` (e.g. a reset's), on its devices."""
    sharding = data.qpos.sharding
    row, _ = physics_throughput.scan_mjx_step(env.sys, data, physics_steps, repeats, sharding)
    return {"num_devices": len(sharding.device_set), "physics_steps": physics_steps, **row,
            "peak_mem_bytes": common.peak_memory_bytes()}


def compute_ratios(rows: list[dict[str, Any]]) -> dict[str, float]:
    """'<a>/<b>@<num_envs>' -> physics steps/s of a over b, for every pair the brief asks for."""
    sps = {(r["measure"], r["num_envs"]): r["physics_steps_per_s"] for r in rows if r["status"] == "ok"}
    native = next((v for (m, _), v in sps.items() if m == "native_ours"), None)
    ratios = {}
    for (measure, n), value in sps.items():
        if measure.startswith("env_"):
            for base in ("mjx_ours", "mjx_reference"):
                if (base, n) in sps:
                    ratios[f"{measure}/{base}@{n}"] = value / sps[base, n]
        if measure == "mjx_ours" and ("mjx_reference", n) in sps:
            ratios[f"mjx_ours/mjx_reference@{n}"] = value / sps["mjx_reference", n]
        if native and (measure.startswith("env_") or measure == "mjx_ours"):
            ratios[f"{measure}/native_ours@{n}"] = value / native
    return ratios


def check_targets(rows: list[dict[str, Any]], ratios: dict[str, float], terrain: str) -> list[dict[str, Any]]:
    """The README's env targets, for those this run measured."""
    targets = [common.target(f"{name.split('@')[0]} at 8192 envs", value, 0.90)
               for name, value in ratios.items() if name.endswith("/mjx_ours@8192")]
    if terrain != "flat" and "mjx_ours/mjx_reference@8192" in ratios:
        targets.append(common.target(f"mjx_ours ({terrain} staircase)/mjx_reference at 8192 envs",
                                     ratios["mjx_ours/mjx_reference@8192"], 1.0))
    env_rows = [r for r in rows if r["measure"].startswith("env_") and r["num_envs"] == 32768]
    if env_rows:
        fits = float(all(r["status"] == "ok" for r in env_rows))
        targets.append(common.target("32768 envs fit (every env row ok, 1 = yes)", fits, 1.0))
    return targets


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--terrain", default="paper", choices=list(scene.TERRAIN_PRESETS))
    parser.add_argument("--preprocess", nargs="+", default=list(preprocess.PREPROCESSINGS),
                        choices=list(preprocess.PREPROCESSINGS))
    parser.add_argument("--num-envs", nargs="+", type=int, default=None,
                        help=f"default: {' '.join(map(str, GPU_ENV_COUNTS))} on GPU, "
                             f"{' '.join(map(str, CPU_ENV_COUNTS))} on CPU")
    parser.add_argument("--env-steps", type=int, default=2, help="env steps (x 128 physics steps) per timed call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per figure (median)")
    parser.add_argument("--actions", choices=["random", "zero"], default="random")
    parser.add_argument("--native-batch", type=int, default=256, help="rollouts for native MuJoCo (0: skip)")
    parser.add_argument("--reference", action=argparse.BooleanOptionalAction, default=True,
                        help="measure the public feet-only model too (when a copy is present)")
    parser.add_argument("--out", default=str(common.RESULTS_DIR), help="results folder")
    args = parser.parse_args(argv)
    if args.env_steps <= 0 or args.repeats <= 0 or args.native_batch < 0:
        parser.error("--env-steps and --repeats must be positive, --native-batch >= 0")
    if args.num_envs is not None and any(n <= 0 for n in args.num_envs):
        parser.error("--num-envs must be positive")

    info = common.device_info()
    env_counts = sorted(set(args.num_envs or (GPU_ENV_COUNTS if info["platform"] == "gpu" else CPU_ENV_COUNTS)))
    physics_steps = args.env_steps * PHYSICS_STEPS_PER_ENV_STEP
    envs = {name: env_lib.make_env(args.terrain, name) for name in dict.fromkeys(args.preprocess)}
    first = next(iter(envs))
    reset = batched_reset(envs[first], jax.devices()[:1])
    reference = physics_throughput.load_models(["reference"]).get("reference") if args.reference else None
    ours = f"ours_{args.terrain}"
    rows = []

    config = {"terrain": args.terrain, "preprocess": list(envs), "env_steps": args.env_steps,
              "physics_steps_per_env_step": PHYSICS_STEPS_PER_ENV_STEP, "repeats": args.repeats,
              "actions": args.actions, "native_batch": args.native_batch}

    def save(complete: bool) -> tuple[Path, list[str]]:
        ratios = compute_ratios(rows)
        targets = check_targets(rows, ratios, args.terrain)
        notes = common.summary_notes(ratios, targets)
        path = common.write_results("env_throughput", info, rows, COLUMNS, out_dir=Path(args.out), notes=notes,
                                    extra={"config": config, "ratios": ratios, "targets": targets}, complete=complete)
        return path, notes

    def record(measure: str, model: str, n: int, row: dict[str, Any]) -> None:
        rows.append({"measure": measure, "model": model, "num_envs": n, **row})
        rate = f"{row['physics_steps_per_s']:>14,.0f} physics steps/s" if row["status"] == "ok" else row["error"]
        print(f"{measure:16s} {n:6d} envs: {row['status']:3s} {rate}", flush=True)
        save(complete=False)

    for n in env_counts:
        for name, env in envs.items():
            record(f"env_{name}", ours, n, {"preprocess": name, **common.unless_out_of_memory(
                lambda: measure_env(env, observed_by(env, reset(n)), args.env_steps, args.repeats,
                                    args.actions == "random"))})
        record("mjx_ours", ours, n, common.unless_out_of_memory(
            lambda: measure_mjx_same_model(envs[first], reset(n).pipeline_state, physics_steps, args.repeats)))
        if reference is not None:
            model, key = reference
            record("mjx_reference", "reference", n, common.unless_out_of_memory(
                lambda: {"num_devices": 1, "physics_steps": physics_steps,
                         **physics_throughput.mjx_steps_per_second(model, key, n, physics_steps, args.repeats)}))
        common.free_device_memory()
    if args.native_batch:
        record("native_ours", ours, args.native_batch, {"status": "ok", "physics_steps": physics_steps,
               **physics_throughput.native_steps_per_second(envs[first].mj_model, "stand", args.native_batch,
                                                            physics_steps, args.repeats)})

    path, notes = save(complete=True)
    print("\n".join(notes))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
