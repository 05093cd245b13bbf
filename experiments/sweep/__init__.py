"""The study's experiment grid: every algorithm x preprocessing, several seeds, trained and evaluated alike.

    python -m experiments.sweep                       # whole 3 x 4 grid, preset for this machine
    python -m experiments.sweep --preset paper        # the GPU-scale run (3 seeds, 4096 envs, 6M env steps)
    python -m experiments.sweep --algos ppo,a2c --preprocess raw,wavelet --seeds 0,1 --preset smoke \\
        --out /tmp/sweep [--terrain paper] [--timesteps 64] [--num-envs 4] [--jobs 2] [--dry-run]
    python -m experiments.sweep --preset paper --seeds 0 --out results/paper --report-only   # tables only
    python -m experiments.sweep --preset paper --out results/paper --report-only --videos    # + a film per algo
    python -m experiments.sweep --scenario vibrating   # every cell trains and evaluates in that scenario

Each cell (algorithm, preprocessing, seed) is one `op3mjx.train.run` in OUT/cells/<algo>_<prep>_s<seed>/;
its final deterministic evaluation runs on the SAME held episodes for every cell (one eval seed, one episode
count: `eval_seed`, `eval_episodes`). The untrained default gait (action 0; the policy input, hence the
preprocessing, does not matter) is evaluated once on those episodes as the baseline row, as the cells'
policy network with zeroed weights: the same compiled evaluation program as the raw cells' own.

Presets (`presets.PRESETS`: smoke for CI, cpu without a GPU, paper on a GPU; their sizes in
`experiments.sweep.presets`): --terrain/--timesteps/--num-envs/--seeds/--eval-episodes/--episode-steps override.

Resuming: rerun the same command. A finished cell (its summary.json exists) is skipped and its results read
back; a cell killed mid-training resumes from its last checkpoint (train.run with resume=True), before any
new cell starts (--dry-run lists the order: the first seed of every cell, then the other seeds by
preprocessing, algorithm and seed, so that cells that share compiled programs run one after another); the
baseline and the figure records are done once. Every file the sweep writes is atomic (tmp + os.replace). An
OUT folder that holds a different sweep (other settings, the physics `scene.SimConfig` included: a folder
written before 2026-12-20 ran in the old default) is refused; changing only the grid (algos, preprocess,
seeds) in the same folder adds cells and reuses the finished ones (summary.csv/.md and the figures then
cover the latest command's grid). A live sweep holds OUT/.sweep.lock; a second one in the same folder is
refused.
--report-only trains nothing: it rewrites summary.csv, summary.md and the figures from the cells finished in
OUT (e.g. after a sweep cut before its figures). --merge-from DIR does the same after copying in the cells
finished in DIR, a copy of the same sweep from another machine, and the cells cut there with their portable
checkpoint (`op3mjx.run_dir.PORTABLE_CHECKPOINT_SUBDIR`, the learner state alone: a few MB where the full checkpoint
of 8192 envs is ~0.9 GB), so that the next run here (or on a third machine given OUT) resumes them.

Outputs in OUT (default results/sweep_<preset>/):
  config.json     settings, grid, the command line, preset, versions (jax, mujoco, brax, ...), device
  summary.csv     one row per cell and seed (+ the default_gait baseline row), each with the device(s) it ran on
  summary.md      Tables 3-5 in the paper's format with our extra columns, the paper's numbers side by
                  side, and each of the paper's claims marked reproduced / not reproduced / inconclusive
  figures/*.png   reward curves, acceleration records before/after training, gait parameters, success
  figures/video_<algo>.mp4, videos.json   with --videos: a native film of each algorithm's best cell
                  (`experiments.videos`), the first of --videos start offsets that crosses, else the last
  baseline.json   the default gait's evaluation
  records/*.npz   per-step records (acc windows, gait parameters, trunk x) of evaluation episode 0
  cells/*/        the train.run directories; logs/*.log  per-cell output when cells run in parallel
  cells/*/policy_export/  each finished cell's policy for op3mjx.deploy (a robot's CPU), checked on export

Several GPUs (one host): the cells run one per GPU, each in a worker process that sees only its GPU
(CUDA_VISIBLE_DEVICES, the GPUs the sweep was given), at most --jobs at a time. The sweep's own process,
which plans, validates and reports, sees the first of them only and runs with
XLA_PYTHON_CLIENT_PREALLOCATE=false; each worker preallocates 45% of its GPU (enough for the paper preset;
the next cell's worker may start before the last one's memory is freed); config.json's sessions list the
GPUs. --jobs 1 runs the cells one after another, each spread over all GPUs (train.run's data-parallel mode).

Exit codes: 0 done; 2 bad input or an OUT conflict (message on stderr); 1 a cell failed.

The package, one stage a module: `presets` (sizes, file names, small helpers), `plan` (settings, cells and
the OUT folder), `runner` (the baseline, each cell, the worker processes), `report` (summary.csv/.md, the
figures, --report-only and --merge-from) and `cli` (the command line, which machine). The XLA flags and
compile cache it sets: `op3mjx.jax_setup`.
"""

from experiments.sweep.cli import build_parser, device_slots, main, probe_backend
from experiments.sweep.plan import (LOCK_FILE, Cell, Plan, acquire_lock, check_out_dir, make_plan,
                                    read_cell_summary, resolve_settings)
from experiments.sweep.presets import FORMAT, POLICY_EXPORT_DIR, PRESETS, VALID_ALGOS, Preset, SweepError, parse_seeds
from experiments.sweep.report import cell_devices, merge_cells, report_only, write_summaries
from experiments.sweep.runner import (WORKER_GPU_MEM_FRACTION, cells_to_run, claim_gpu, release_gpu, run_baseline,
                                      run_cell, worker_gpu_env)
from op3mjx.jax_setup import CPU_COMPILE_FLAGS
from op3mjx.jax_setup import configure as configure_jax_environment

__all__ = ["CPU_COMPILE_FLAGS", "FORMAT", "LOCK_FILE", "POLICY_EXPORT_DIR", "PRESETS", "VALID_ALGOS",
           "WORKER_GPU_MEM_FRACTION", "Cell", "Plan", "Preset", "SweepError", "acquire_lock", "build_parser",
           "cell_devices", "cells_to_run", "check_out_dir", "claim_gpu", "configure_jax_environment",
           "device_slots", "main", "make_plan", "merge_cells", "parse_seeds", "probe_backend", "read_cell_summary",
           "release_gpu", "report_only", "resolve_settings", "run_baseline", "run_cell", "worker_gpu_env",
           "write_summaries"]
