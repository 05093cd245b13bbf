"""Raw physics throughput: vmapped `mjx.step` on our scenes and on the public OP3 feet-only model,
plus native MuJoCo on all CPU cores (`mujoco.rollout`, one thread per core), side by side.

Every model starts from its standing keyframe with the controls holding the stance; one timed call
is a jitted `lax.scan` of `--steps` physics steps over `num_envs` robots.

    python -m benchmarks.physics_throughput --num-envs 1024 4096 8192 --steps 100
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx, rollout

from benchmarks import common
from op3mjx import scene


def load_models(names: list[str]) -> dict[str, tuple[mujoco.MjModel, str]]:
    """name -> (model, keyframe name). `reference` is skipped when no copy of it is present."""
    models = {}
    for name in names:
        if name == "reference":
            path = common.reference_scene()
            if path is None:
                print("reference model not found (cp -r ../shared/reference/playground_op3_feetonly .ref/playground_op3_feetonly); skipped")
                continue
            models[name] = (mujoco.MjModel.from_xml_path(str(path)), "stand_bent_knees")
        elif name.startswith("ours_"):
            terrain, _, overrides = name.removeprefix("ours_").partition(":")
            models[name] = (scene.build_model(terrain, scene.sim_config_from_overrides(overrides)), "stand")
        else:
            raise ValueError(f"unknown model {name!r}; use ours_<terrain> ({', '.join(scene.TERRAIN_PRESETS)}) or reference")
    return models


def standing_data(model: mujoco.MjModel, key: str) -> mujoco.MjData:
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key(key).id)
    if not model.key(key).ctrl.any():
        data.ctrl[:] = data.qpos[7:]
    mujoco.mj_forward(model, data)
    return data


def scan_mjx_step(mx: mjx.Model, batch: mjx.Data, steps: int, repeats: int,
                  sharding: jax.sharding.Sharding) -> tuple[dict, mjx.Data]:
    """Times a jitted lax.scan of `steps` vmapped mjx.step calls on `batch` (leading axis: envs).

    Returns (physics_steps_per_s and common.time_scan's timing, the final batch).
    """
    timing, final = common.time_scan(lambda d: jax.vmap(mjx.step, in_axes=(None, 0))(mx, d),
                                     batch, steps, repeats, sharding)
    return {"physics_steps_per_s": batch.qpos.shape[0] * steps / timing["seconds"], **timing}, final


def mjx_steps_per_second(model: mujoco.MjModel, key: str, num_envs: int, steps: int, repeats: int) -> dict:
    """Physics steps/s of a vmapped mjx.step scan over num_envs robots on the default device."""
    mx = mjx.put_model(model)
    host = standing_data(model, key)
    d0 = mjx.put_data(model, host)
    rng = jax.random.split(jax.random.PRNGKey(0), num_envs)
    # Tiny per-env perturbation of the joint angles so the envs are not identical copies.
    batch = jax.vmap(lambda k: d0.replace(qpos=d0.qpos.at[7:].add(1e-3 * jax.random.normal(k, (model.nq - 7,)))))(rng)
    sharding = common.batch_sharding(jax.devices()[:1])
    row, final = scan_mjx_step(mx, jax.device_put(batch, sharding), steps, repeats, sharding)
    return {
        **row,
        "finite": bool(jnp.isfinite(final.qpos).all()),
        "mean_trunk_z": float(final.qpos[:, 2].mean()),
        "ncon": int(final._impl.contact.dist.shape[-1]) if hasattr(final, "_impl") else None,
        "peak_mem_bytes": common.peak_memory_bytes(),
    }


def native_steps_per_second(model: mujoco.MjModel, key: str, nbatch: int, steps: int, repeats: int = 1) -> dict:
    """Physics steps/s of native MuJoCo with one thread per CPU core (median of `repeats` rollouts)."""
    nthread = os.cpu_count() or 1
    host = standing_data(model, key)
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, host, state, spec)
    states = np.tile(state, (nbatch, 1))
    ctrl = np.tile(host.ctrl, (nbatch, steps, 1))
    datas = [mujoco.MjData(model) for _ in range(nthread)]
    rollout.rollout(model, datas, states, ctrl[:, :2], nstep=2)  # warm-up: thread pool and allocation
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        rollout.rollout(model, datas, states, ctrl, nstep=steps)
        times.append(time.perf_counter() - t0)
    return {"physics_steps_per_s": nbatch * steps / statistics.median(times), "threads": nthread}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--models", nargs="+", default=["ours_flat", "ours_paper", "reference"],
                        help="ours_<terrain>[:field=value,...] (SimConfig overrides) or reference")
    parser.add_argument("--num-envs", nargs="+", type=int, default=None,
                        help="default: 1024..32768 on GPU, 16 64 on CPU")
    parser.add_argument("--steps", type=int, default=100, help="physics steps per timed call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--native-batch", type=int, default=256, help="rollouts for native MuJoCo (0: skip)")
    parser.add_argument("--out", default=str(common.RESULTS_DIR))
    args = parser.parse_args(argv)
    if any(n <= 0 for n in (args.steps, args.repeats)) or args.native_batch < 0:
        parser.error("--steps and --repeats must be positive, --native-batch >= 0")
    info = common.device_info()
    gpu = info["platform"] == "gpu"
    env_counts = args.num_envs or ([1024, 4096, 8192, 16384, 32768] if gpu else [16, 64])
    if any(n <= 0 for n in env_counts):
        parser.error("--num-envs must be positive")
    rows = []
    for name, (model, key) in load_models(args.models).items():
        for n in env_counts:
            row = {"model": name, "backend": "mjx", "num_envs": n, **mjx_steps_per_second(model, key, n, args.steps, args.repeats)}
            rows.append(row)
            print(f"{name:12s} mjx    {n:6d} envs: {row['physics_steps_per_s']:>12,.0f} physics steps/s "
                  f"(compile {row['compile_s']:.1f} s, ncon {row['ncon']})", flush=True)
        if args.native_batch:
            row = {"model": name, "backend": "native", "num_envs": args.native_batch,
                   **native_steps_per_second(model, key, args.native_batch, args.steps, args.repeats)}
            rows.append(row)
            print(f"{name:12s} native {args.native_batch:6d} rollouts: {row['physics_steps_per_s']:>12,.0f} physics steps/s "
                  f"({row['threads']} threads)", flush=True)
    ratios = {}
    by_key = {(r["model"], r["backend"], r["num_envs"]): r["physics_steps_per_s"] for r in rows}
    for (model, backend, n), sps in by_key.items():
        ref = by_key.get(("reference", "mjx", n))
        if backend == "mjx" and ref and model != "reference":
            ratios[f"{model}/reference@{n}"] = sps / ref
    for k, v in ratios.items():
        print(f"ratio {k}: {v:.2f}")
    path = common.write_results("physics_throughput", info, rows,
                                ["model", "backend", "num_envs", "physics_steps_per_s", "compile_s", "ncon"],
                                out_dir=__import__("pathlib").Path(args.out), extra={"ratios": ratios})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
