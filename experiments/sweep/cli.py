"""`python -m experiments.sweep`: the command line (its XLA flags and compile cache: `op3mjx.jax_setup`), which
machine it runs on (CPU, one GPU, or one cell per GPU of a host of several), and the order of the stages: plan, then
--dry-run / --report-only / --merge-from, or train every unfinished cell and write the report.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import sys
import time
from pathlib import Path

import jax

from experiments import tables
from experiments.sweep.plan import Plan, acquire_lock, make_plan, resolve_settings, write_config
from experiments.sweep.presets import PRESETS, VALID_ALGOS, SweepError, log_line
from experiments.sweep.report import report_only, write_report
from experiments.sweep.runner import cells_to_run, execute, worker_gpu_env
from op3mjx import jax_setup, run_io
from op3mjx.run_config import validate
from op3mjx.run_dir import checkpointed_update


def probe_backend() -> tuple[str, int] | None:
    """(jax's default backend, its local device count), without initialising a backend in this process.

    ('cpu', 0) when JAX_PLATFORMS is cpu; with a GPU plugin installed, asked of a child process (a few
    seconds), so that this one can still choose the GPU memory settings it starts with (see
    device_slots). None (this process asks jax itself, and runs cells one at a time) without a GPU
    plugin or if the child fails."""
    if os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu":
        return "cpu", 0
    if not jax_setup.gpu_plugin_installed():
        return None
    code = "import jax; print('backend', jax.default_backend(), jax.local_device_count())"
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false"))
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("backend ")][-1]
        _, backend, count = line.split()
        return backend, int(count)
    except (OSError, subprocess.SubprocessError, IndexError, ValueError) as e:
        log_line(f"could not ask a child process for the jax backend ({type(e).__name__}: {e}); cells run one "
                 "at a time in this process")
        return None


def device_slots(backend: str, n_devices: int, jobs_requested: int | None, preset_jobs: int,
                 visible: str | None) -> tuple[int, tuple[str, ...], str | None]:
    """How many cells run at a time, and on which GPUs: (jobs, gpu ids, a note to print or None).

    CPU: --jobs or the preset's (worker processes). One accelerator: 1 (cells would compete for it). A
    host of several GPUs: one cell per GPU, each worker process seeing only its GPU (CUDA_VISIBLE_DEVICES
    = one id of `visible`, the sweep's own CUDA_VISIBLE_DEVICES, else of 0..n-1), at most --jobs at a time;
    --jobs 1 runs the cells one after another in this process, each spread over every GPU (data-parallel,
    as train.run does with several local devices)."""
    if backend == "cpu":
        return jobs_requested or preset_jobs, (), None
    if n_devices <= 1:
        note = (f"--jobs {jobs_requested} on a {backend} backend of one device: cells would compete for it; "
                "using 1") if jobs_requested and jobs_requested > 1 else None
        return 1, (), note
    ids = tuple(v.strip() for v in (visible or "").split(",") if v.strip())[:n_devices]
    if len(ids) < n_devices:
        ids = tuple(str(i) for i in range(n_devices))
    jobs = min(jobs_requested or n_devices, n_devices)
    if jobs == 1:
        return 1, (), f"--jobs 1 on {n_devices} {backend} devices: one cell at a time, spread over all of them"
    note = f"{n_devices} {backend} devices: {jobs} cells at a time, one per GPU ({','.join(ids)})"
    if jobs_requested and jobs_requested > n_devices:
        note += f"; --jobs {jobs_requested} is more than the GPUs"
    return jobs, ids, note


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.sweep", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train and evaluate every algorithm x preprocessing cell (several seeds) on the same held "
                    "episodes; write summary.csv, summary.md (the paper's Tables 3-5 and claims) and figures.",
        epilog="Presets: " + "; ".join(f"{k}: {v.description}" for k, v in PRESETS.items()) +
               ". Rerun the same command to resume.")
    p.add_argument("--algos", nargs="+", help=f"algorithms, comma-separated (default all: {','.join(VALID_ALGOS)})")
    p.add_argument("--preprocess", nargs="+",
                   help="preprocessings, comma-separated (default all: raw,wavelet,fuzzy_a,fuzzy_b)")
    p.add_argument("--seeds", nargs="+", help="training seeds, e.g. 0,1,2 or 0-2 (default: the preset's)")
    p.add_argument("--terrain", help="terrain preset (default: the preset's)")
    p.add_argument("--scenario", help="robustness scenario of every cell (op3mjx.scenarios; default: staircase, "
                                      "the terrain without disturbance)")
    p.add_argument("--timesteps", type=int, help="env steps (gait steps) per cell (default: the preset's)")
    p.add_argument("--num-envs", type=int, help="parallel training envs per cell (default: the preset's)")
    p.add_argument("--eval-episodes", type=int, help="held evaluation episodes (default: the preset's)")
    p.add_argument("--episode-steps", type=int, help="episode time limit in gait steps (default: the preset's)")
    p.add_argument("--out", help="output folder (default results/sweep_<preset>)")
    p.add_argument("--preset", choices=tuple(PRESETS),
                   help="sizes (default: cpu without a GPU, paper with one)")
    p.add_argument("--jobs", type=int, help="cells run at a time, in worker processes (default on a CPU: the "
                                            "preset's, 2 for smoke and cpu, 1 for paper; on a host of several "
                                            "GPUs: one cell per GPU; one GPU: 1)")
    p.add_argument("--jax-cache", default=os.path.join("~", ".cache", "op3mjx", "jax_cache"),
                   help="JAX persistent compilation cache folder, or 'none' (default %(default)s; "
                        "JAX_COMPILATION_CACHE_DIR takes precedence)")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--videos", type=_positive_int, nargs="?", const=8, default=0, metavar="TRIES",
                   help="also film one native-MuJoCo episode per algorithm, of its best cell: the first of TRIES "
                        "(default 8) held start offsets that crosses, else the last (figures/video_<algo>.mp4, "
                        "experiments.videos; needs an OpenGL backend: on a GPU host without one, add them later "
                        "with --report-only --videos)")
    p.add_argument("--success-target", type=tables.success_target_arg, default=tables.DEFAULT_SUCCESS_TARGET,
                   help="success rate on the held episodes (mean over seeds) at which a cell walks; summary.md "
                        "names every cell below it (default %(default)s; the report only, not the training)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and exit (nothing is written)")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: rewrite summary.csv, summary.md and the figures from the cells finished "
                        "in --out (a sweep of the same settings)")
    p.add_argument("--merge-from", metavar="DIR",
                   help="train nothing: copy into --out the cells finished in DIR (the same sweep run elsewhere, "
                        "e.g. a device call's results; a cut cell comes with its portable checkpoint; full "
                        "checkpoints, tb/ and the lock are left out), then "
                        "rewrite the report as --report-only does")
    return p


SMALL_SCALE_BANNER = ("NOTE: preset {preset!r} is a SMALL-SCALE run ({num_envs} envs, {timesteps} env steps per "
                      "cell, {eval_episodes} eval episodes): it exercises the whole pipeline, but its numbers are NOT "
                      "the paper-scale result. Use --preset paper on a GPU for that.")


def _banner(plan: Plan) -> str:
    return SMALL_SCALE_BANNER.format(**{**plan.settings, "preset": plan.preset})


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    env_vars = jax_setup.configure(args.jax_cache)  # before jax's backend starts, which reads XLA_FLAGS
    try:
        preset = args.preset
        resolve_settings(args, preset or "cpu")  # bad names fail here, before jax is even initialised
        probe = probe_backend()
        if probe is None:
            # jax's backend starts here: were there GPUs, no worker could choose its own any more
            probe = jax.default_backend(), 0 if jax.default_backend() == "cpu" else 1
        backend, n_devices = probe
        if preset is None:
            preset = "cpu" if backend == "cpu" else "paper"
            log_line(f"no --preset: jax backend is {backend!r}, so preset {preset!r}")
        jobs, gpus, note = device_slots(backend, n_devices, args.jobs, PRESETS[preset].jobs,
                                        os.environ.get("CUDA_VISIBLE_DEVICES"))
        worker_env = worker_gpu_env(os.environ) if gpus else {}
        if gpus:  # this process plans and reports only: it must not take the GPUs' memory from the workers,
            # and it validates the cells as a worker sees them, on one GPU (before make_plan starts jax here)
            os.environ.update(XLA_PYTHON_CLIENT_PREALLOCATE="false", CUDA_VISIBLE_DEVICES=gpus[0])
        plan = dataclasses.replace(make_plan(args, preset), jobs=jobs, gpus=gpus, worker_env=worker_env)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if note:
        log_line(note)
    s, g = plan.settings, plan.grid
    log_line(f"preset {plan.preset}: {len(g['algos'])} algorithms x {len(g['preprocess'])} preprocessings x "
             f"{len(g['seeds'])} seed(s) = {len(plan.cells)} cells + the default-gait baseline; "
             f"terrain {s['terrain']}, {s['num_envs']} envs, {s['timesteps']} env steps per cell, "
             f"{s['eval_episodes']} held eval episodes (seed {s['eval_seed']}) of up to {s['episode_steps']} "
             f"gait steps; {plan.jobs} at a time; out {plan.out}")
    if plan.small_scale:
        log_line(_banner(plan))
    if args.dry_run:
        for c in plan.cells:
            log_line(f"  {c.name}{' (+records)' if c.record else ''}: {c.run_config.out_dir}")
        order = [f"{c.name} (cut at update {k})" if (k := checkpointed_update(Path(c.run_config.out_dir)))
                 else c.name for c in cells_to_run(plan)]
        log_line(f"to run, in this order: {', '.join(order) or 'nothing'}")
        return 0
    if args.report_only or args.merge_from:
        return report_only(plan, figures=not args.no_figures,
                           merge_from=Path(args.merge_from) if args.merge_from else None,
                           success_target=args.success_target, videos=args.videos)
    t0 = time.time()
    try:
        lock = acquire_lock(plan.out)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in run_io.remove_stale_tmp_files(plan.out):  # a killed sweep's half-written files
        log_line(f"removed {p}, left by a killed writer")
    try:
        config = write_config(plan, argv, env_vars)
        raw_cfg = dataclasses.replace(plan.cells[0].run_config, preprocess="raw")
        validate(raw_cfg)  # bad settings fail here, before any worker starts
        failures = execute(plan, config, raw_cfg)  # the baseline: the cells' env and network, weights zeroed
        write_report(plan, config, figures=not args.no_figures, t0=t0, success_target=args.success_target,
                     videos=args.videos)
    finally:
        lock.unlink(missing_ok=True)
    if plan.small_scale:
        log_line(_banner(plan))
    if failures:
        for f in failures:
            print(f"error: cell failed: {f}", file=sys.stderr)
        print("rerun the same command to resume", file=sys.stderr)
        return 1
    log_line("done")
    return 0
