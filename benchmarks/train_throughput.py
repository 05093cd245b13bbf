"""Training throughput of each algorithm: env steps/s and physics steps/s while training, and the
compile time, on our OP3Env.

Method. Each algorithm trains once for `--timesteps` env steps, split into `--chunks` + 1 equal
chunks: every training loop here (ours and brax's) runs one compiled program per chunk, times it
with the device synchronised, and reports the chunk's end through `progress_fn` together with its
cumulative training wall time (`training/walltime`, which leaves out evals and checkpoints). The
first chunk includes the compile; the figure is the median env steps/s over the other chunks
(robust to one slow chunk), and the compile time is the training time beyond that rate:

    compile_s = sum over chunks of (seconds - env steps / median env steps/s).

`slow_chunks` counts timed chunks under half the median rate: a sign that the loop compiled again
after its first chunk (their excess is in `compile_s` too).

physics steps/s = env steps/s x 128 (one env step is 128 physics steps). `wall_s` is the whole
`train` call, including env resets, evaluator setup and (ppo_brax only: its loop always evaluates)
the evals at the chunk boundaries. Training uses every local device, as the loops do.

    python -m benchmarks.train_throughput --algos ppo a2c trpo --num-envs 8192
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path
from typing import Any

import jax

from benchmarks import common
from op3mjx import env as env_lib
from op3mjx import preprocess, scene
from op3mjx.algos import ALGORITHMS

PHYSICS_STEPS_PER_ENV_STEP = env_lib.WINDOW
COLUMNS = ["algo", "num_envs", "status", "env_steps_per_s", "physics_steps_per_s", "compile_s", "slow_chunks",
           "wall_s", "updates", "peak_mem_bytes"]
TARGET_PPO_PHYSICS_STEPS_PER_S = 2.2e6  # on an H200
TARGET_VS_PPO = 0.8


def unroll_length(algo: str) -> int:
    """Env steps per env per update, from the algorithm's default config."""
    return ALGORITHMS[algo].config_cls().unroll_length


def min_timesteps(algo: str, num_envs: int, chunks: int) -> int:
    """Fewest env steps that give every one of the chunks + 1 chunks at least one update."""
    return (chunks + 1) * num_envs * unroll_length(algo)


def measure_training(algo: str, env: env_lib.OP3Env, num_envs: int, timesteps: int, chunks: int,
                     episode_length: int, seed: int = 0) -> dict[str, Any]:
    """Trains `algo` once (see the module docstring) and returns its throughput row."""
    reports: list[tuple[int, float]] = []  # (env steps so far, training seconds so far), one per chunk

    def progress(env_steps: int, metrics: dict[str, Any]) -> None:
        if "training/walltime" in metrics:  # not brax's step-0 eval
            reports.append((int(env_steps), float(metrics["training/walltime"])))

    loop_only = {} if algo == "ppo_brax" else {"run_evals": False}
    t0 = time.perf_counter()
    ALGORITHMS[algo].train(env, timesteps, num_envs=num_envs, episode_length=episode_length, seed=seed,
                           num_evals=chunks + 2, progress_fn=progress, **loop_only)
    wall_s = time.perf_counter() - t0
    if len(reports) != chunks + 1:
        raise RuntimeError(f"{algo}: expected {chunks + 1} chunk reports, got {len(reports)}")
    steps = [b[0] - a[0] for a, b in zip([(0, 0.0)] + reports, reports)]
    seconds = [b[1] - a[1] for a, b in zip([(0, 0.0)] + reports, reports)]
    rates = [s / t for s, t in zip(steps[1:], seconds[1:])]
    env_steps_per_s = statistics.median(rates)
    return {
        "num_devices": jax.local_device_count(),
        "unroll_length": unroll_length(algo),
        "updates": reports[-1][0] // (num_envs * unroll_length(algo)),
        "env_steps": reports[-1][0],
        "env_steps_per_s": env_steps_per_s,
        "physics_steps_per_s": env_steps_per_s * PHYSICS_STEPS_PER_ENV_STEP,
        "compile_s": sum(seconds) - sum(steps) / env_steps_per_s,
        "first_chunk_s": seconds[0],
        "slow_chunks": sum(rate < 0.5 * env_steps_per_s for rate in rates),
        "chunks": [{"env_steps": s, "seconds": t} for s, t in zip(steps, seconds)],
        "wall_s": wall_s,
        "peak_mem_bytes": common.peak_memory_bytes(),
    }


def check_targets(rows: list[dict[str, Any]]) -> tuple[dict[str, float], list[dict[str, Any]]]:
    """('<algo>/ppo' ratios of physics steps/s, the README's training targets) for what was measured."""
    sps = {r["algo"]: r["physics_steps_per_s"] for r in rows if r["status"] == "ok"}
    if "ppo" not in sps:
        return {}, []
    ratios = {f"{algo}/ppo": value / sps["ppo"] for algo, value in sps.items() if algo != "ppo"}
    targets = [common.target("ppo physics steps/s (H200)", sps["ppo"], TARGET_PPO_PHYSICS_STEPS_PER_S)]
    targets += [common.target(f"{name} physics steps/s", ratios[name], TARGET_VS_PPO)
                for name in ("a2c/ppo", "trpo/ppo") if name in ratios]
    return ratios, targets


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--algos", nargs="+", default=["ppo", "a2c", "trpo"], choices=list(ALGORITHMS))
    parser.add_argument("--num-envs", type=int, default=None, help="default: 8192 on GPU, 8 on CPU")
    parser.add_argument("--timesteps", type=int, default=None,
                        help="env steps per algorithm (default: the fewest that give every chunk one update "
                             "of the longest unroll among --algos)")
    parser.add_argument("--chunks", type=int, default=4, help="timed chunks after the compile chunk (>= 3)")
    parser.add_argument("--episode-length", type=int, default=None, help="env steps (default: the env's time limit)")
    parser.add_argument("--terrain", default="paper", choices=list(scene.TERRAIN_PRESETS))
    parser.add_argument("--preprocess", default="wavelet", choices=list(preprocess.PREPROCESSINGS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sim", default="", help="SimConfig overrides, e.g. iterations=1,eulerdamp=0 (default: none)")
    parser.add_argument("--out", default=str(common.RESULTS_DIR), help="results folder")
    args = parser.parse_args(argv)
    try:
        sim = scene.sim_config_from_overrides(args.sim)
    except ValueError as e:
        parser.error(f"--sim: {e}")
    info = common.device_info()
    num_envs = args.num_envs or (8192 if info["platform"] == "gpu" else 8)
    if num_envs <= 0 or args.chunks < 3:
        parser.error("--num-envs must be positive and --chunks >= 3 (a median robust to one slow chunk)")
    if num_envs % jax.local_device_count():
        parser.error(f"--num-envs {num_envs} must be divisible by the {jax.local_device_count()} local devices")
    algos = list(dict.fromkeys(args.algos))
    needed = max(min_timesteps(a, num_envs, args.chunks) for a in algos)
    timesteps = args.timesteps or needed
    if timesteps < needed:
        parser.error(f"--timesteps {timesteps} is too few: {args.chunks + 1} chunks of at least one update "
                     f"of {num_envs} envs x the unroll length need {needed}")
    env = env_lib.make_env(args.terrain, args.preprocess, sim=sim)
    episode_length = args.episode_length or env.config.episode_steps
    if episode_length <= 0:
        parser.error("--episode-length must be positive")

    config = {"terrain": args.terrain, "preprocess": args.preprocess, "sim": dataclasses.asdict(sim),
              "timesteps": timesteps, "chunks": args.chunks,
              "episode_length": episode_length, "seed": args.seed,
              "physics_steps_per_env_step": PHYSICS_STEPS_PER_ENV_STEP}
    rows = []

    def save(complete: bool) -> tuple[Path, list[str]]:
        ratios, targets = check_targets(rows)
        notes = common.summary_notes(ratios, targets)
        path = common.write_results("train_throughput", info, rows, COLUMNS, out_dir=Path(args.out), notes=notes,
                                    extra={"config": config, "ratios": ratios, "targets": targets}, complete=complete)
        return path, notes

    for algo in algos:
        row = {"algo": algo, "num_envs": num_envs, **common.unless_out_of_memory(
            lambda: measure_training(algo, env, num_envs, timesteps, args.chunks, episode_length, args.seed))}
        rows.append(row)
        if row["status"] == "ok":
            print(f"{algo:9s} {num_envs} envs: {row['env_steps_per_s']:>12,.0f} env steps/s, "
                  f"{row['physics_steps_per_s']:>14,.0f} physics steps/s, compile {row['compile_s']:.1f} s, "
                  f"{row['slow_chunks']} slow chunks", flush=True)
        else:
            print(f"{algo:9s} {num_envs} envs: {row['status']} {row['error']}", flush=True)
        common.free_device_memory()
        save(complete=False)

    path, notes = save(complete=True)
    print("\n".join(notes))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
