"""The study's experiment grid: every algorithm x preprocessing, several seeds, trained and evaluated alike.

    python -m experiments.sweep                       # whole 3 x 4 grid, preset for this machine
    python -m experiments.sweep --preset paper        # the GPU-scale run (3 seeds, 8192 envs)
    python -m experiments.sweep --algos ppo,a2c --preprocess raw,wavelet --seeds 0,1 --preset smoke \\
        --out /tmp/sweep [--terrain paper] [--timesteps 64] [--num-envs 4] [--jobs 2] [--dry-run]
    python -m experiments.sweep --preset paper --seeds 0 --out results/paper --report-only   # tables only
    python -m experiments.sweep --scenario vibrating   # every cell trains and evaluates in that scenario

Each cell (algorithm, preprocessing, seed) is one `op3mjx.train.run` in OUT/cells/<algo>_<prep>_s<seed>/;
its final deterministic evaluation runs on the SAME held episodes for every cell (one eval seed, one episode
count: `eval_seed`, `eval_episodes`). The untrained default gait (action 0; the policy input, hence the
preprocessing, does not matter) is evaluated once on those episodes as the baseline row, as the cells'
policy network with zeroed weights: the same compiled evaluation program as the raw cells' own.

Presets (`PRESETS`; --terrain/--timesteps/--num-envs/--seeds/--eval-episodes/--episode-steps override):
  smoke  tiny (CI tests): 4 envs, 2 updates of 16 env steps per cell, 2 eval episodes of 8 gait steps, on
         the flat floor (8 sole-floor contact pairs instead of 40: the cheapest MJX compile).
  cpu    the default without a GPU: the whole grid, 1 seed, on the paper staircase; 8 envs, 2 updates of
         32 env steps per cell, 4 eval episodes of 24 gait steps (the default gait needs ~20 to finish).
         Sized for ~15 minutes on 2 idle CPU cores: MJX compiles dominate (measured on 2 cores, one process,
         before CPU_COMPILE_FLAGS had the older fusion emitters, which halve an env-step compile: ~30-40 s
         per env-reset / training-chunk / evaluation compile, ~2 min a cell, ~1 min for the baseline; a
         cell's figure records come from its final evaluation), so two cells run at a time. A SMALL-SCALE
         run: its numbers are not the paper-scale result, and it says so on screen and in summary.md.
  paper  the default on a GPU: 8192 envs, 6M env steps per cell, 3 seeds, 128 eval episodes of 50 gait
         steps, terrain paper_x4 (the study's staircase at 4x height: our default gait crosses the printed
         heights unaided, but falls on paper_x4, as the study's robot did before training, Figure 15).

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
checkpoint (`train.PORTABLE_CHECKPOINT_SUBDIR`, the learner state alone: a few MB where the full checkpoint
of 8192 envs is ~0.9 GB), so that the next run here (or on a third machine given OUT) resumes them.

Outputs in OUT (default results/sweep_<preset>/):
  config.json     settings, grid, the command line, preset, versions (jax, mujoco, brax, ...), device
  summary.csv     one row per cell and seed (+ the default_gait baseline row), each with the device(s) it ran on
  summary.md      Tables 3-5 in the paper's format with our extra columns, the paper's numbers side by
                  side, and each of the paper's claims marked reproduced / not reproduced / inconclusive
  figures/*.png   reward curves, acceleration records before/after training, gait parameters, success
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
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.metadata
import importlib.util
import json
import os
import shlex
import shutil
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

from experiments import paper_results as paper
from experiments import tables
from op3mjx import run_io

FORMAT = "experiments.sweep/1"
VALID_ALGOS = ("ppo", "trpo", "a2c")  # the study's three (ppo_brax cannot resume exactly)
CONFIG_FILE, SUMMARY_CSV, SUMMARY_MD, BASELINE_FILE = "config.json", "summary.csv", "summary.md", "baseline.json"
# the physics of sweeps whose settings predate their "sim" entry: scene.SimConfig's defaults before 2026-12-20
LEGACY_SIM_CHANGES = {"iterations": 2, "eulerdamp": True}
CELLS_DIR, RECORDS_DIR, FIGURES_DIR, LOGS_DIR = "cells", "records", "figures", "logs"
POLICY_EXPORT_DIR = "policy_export"  # in each cell: its trained policy as an op3mjx.deploy folder
BASELINE_RECORD = "default_gait"


class SweepError(ValueError):
    """Bad input or an OUT-folder conflict, detected before any work (exit code 2)."""


@dataclasses.dataclass(frozen=True)
class Preset:
    """Sizes of one sweep. Env steps = gait steps (0.3 s, 128 physics steps each)."""

    description: str
    small_scale: bool  # numbers are not paper-scale: printed and written into summary.md
    terrain: str
    num_envs: int
    timesteps: int  # env steps per cell (rounded up to whole updates by train.run)
    seeds: tuple[int, ...]
    episode_steps: int
    eval_episodes: int
    num_evals: int  # progress points (metrics.csv rows) over training
    checkpoint_every: int | None  # updates
    algo_overrides: dict[str, tuple[tuple[str, Any], ...]]  # per algorithm, op3mjx.run_config.RunConfig.algo_overrides
    record: str  # which cells get per-step records for the figures: "all" (first seed of every
    # algorithm x preprocessing) or "one_per_preprocess" (first seed of one algorithm, PPO if swept)
    jobs: int  # cells run at a time on a CPU (processes: compiles are single-threaded); on a host of several
    # GPUs the default is one cell per GPU (device_slots)


_TINY = (("unroll_length", 4),)
PRESETS: dict[str, Preset] = {
    "smoke": Preset(
        description="tiny sizes for CI tests on the flat floor (the cheapest MJX compile); checks the pipeline only",
        small_scale=True, terrain="flat", num_envs=4, timesteps=32, seeds=(0,), episode_steps=8,
        eval_episodes=2, num_evals=2, checkpoint_every=1,
        algo_overrides={"ppo": _TINY + (("num_minibatches", 2),), "trpo": _TINY, "a2c": _TINY},
        record="one_per_preprocess", jobs=2),
    "cpu": Preset(
        description="small-scale run that fits ~15 min on 2 CPU cores (compiles dominate); not the paper's scale",
        small_scale=True, terrain="paper", num_envs=8, timesteps=64, seeds=(0,), episode_steps=24,
        eval_episodes=4, num_evals=2, checkpoint_every=1,
        algo_overrides={"ppo": _TINY, "trpo": _TINY, "a2c": _TINY},
        record="one_per_preprocess", jobs=2),
    "paper": Preset(
        description="GPU scale: 8192 envs, 6M env steps per cell, 3 seeds, 128 held eval episodes, paper_x4",
        small_scale=False, terrain="paper_x4", num_envs=8192, timesteps=6_000_000, seeds=(0, 1, 2),
        episode_steps=50, eval_episodes=128, num_evals=20, checkpoint_every=5,
        algo_overrides={}, record="all", jobs=1),
}


# ------------------------------------------------------------------------------------ small helpers ---

def _log(msg: str) -> None:
    print(f"[sweep] {msg}", flush=True)


def _fmt_s(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


def _split_list(values: Sequence[str] | None) -> list[str] | None:
    if values is None:
        return None
    out = [v.strip() for item in values for v in str(item).split(",") if v.strip()]
    return out


def parse_seeds(values: Sequence[str] | None) -> tuple[int, ...] | None:
    """'0,1,2', '0-2' or '0 1 2' -> (0, 1, 2)."""
    items = _split_list(values)
    if items is None:
        return None
    seeds: list[int] = []
    for item in items:
        try:
            if "-" in item[1:]:
                lo, hi = item.split("-", 1) if not item.startswith("-") else (item, item)
                seeds += list(range(int(lo), int(hi) + 1))
            else:
                seeds.append(int(item))
        except ValueError:
            raise SweepError(f"--seeds: {item!r} is not a seed (use e.g. 0,1,2 or 0-2)") from None
    if not seeds or any(s < 0 for s in seeds):
        raise SweepError(f"--seeds must be non-negative integers, got {values!r}")
    if len(set(seeds)) != len(seeds):
        raise SweepError(f"--seeds lists a seed twice: {seeds}")
    return tuple(seeds)


def _check_names(kind: str, flag: str, names: list[str], valid: Sequence[str]) -> list[str]:
    unknown = [n for n in names if n not in valid]
    if unknown:
        raise SweepError(f"unknown {kind} {', '.join(map(repr, unknown))} ({flag}); valid: {', '.join(valid)}")
    if not names:
        raise SweepError(f"{flag} is empty; valid: {', '.join(valid)}")
    if len(set(names)) != len(names):
        raise SweepError(f"{flag} lists a name twice: {names}")
    return names


def cell_name(algo: str, prep: str, seed: int) -> str:
    return f"{algo}_{prep}_s{seed}"


def _gpu_plugin_installed() -> bool:
    """Whether a jax GPU plugin is installed (decided without importing jax)."""
    for dist in importlib.metadata.distributions():
        name = (dist.metadata.get("Name") or "").lower().replace("_", "-")
        if name.startswith(("jax-cuda", "jax-rocm", "jaxlib-cuda")) or name in ("jax-tpu", "libtpu"):
            return True
    return any(importlib.util.find_spec(m) is not None for m in ("jax_cuda12_plugin", "jax_cuda13_plugin"))


# XLA flags for CPU-only runs, which are compile bound at small sizes: LLVM optimisation level 0 and XLA's
# older CPU fusion emitters. Together they halve an MJX env-step compile (paper terrain, 4 envs, 2 cores:
# 30 s -> 16 s, bit-identical results); level 0 runs slower (a gait step of 4 envs 1.6 s instead of 0.35 s).
CPU_COMPILE_FLAGS = (("--xla_backend_optimization_level", "0"), ("--xla_cpu_use_fusion_emitters", "false"))


def configure_jax_environment(cache_dir: str | None) -> dict:
    """Sets, before jax is imported, the XLA flags and compile cache that every cell process inherits.

    Without a GPU: CPU_COMPILE_FLAGS, each unless XLA_FLAGS already sets it. Always (unless cache_dir is
    'none'): JAX's persistent compilation cache, so a rerun or a resumed cell does not compile again, and
    cells with the same env share identical programs (the env reset)."""
    cpu_only = os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu" or not _gpu_plugin_installed()
    for flag, value in CPU_COMPILE_FLAGS if cpu_only else ():
        if flag not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}={value}".strip()
    if cache_dir and cache_dir.lower() != "none":
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(os.path.expanduser(cache_dir)))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1.0")
    if "jax" in sys.modules and os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        import jax  # already imported (tests): set the cache through the config instead
        if not jax.config.values.get("jax_compilation_cache_dir"):
            jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
    return {"XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR")}


def probe_backend() -> tuple[str, int] | None:
    """(jax's default backend, its local device count), without initialising a backend in this process.

    ('cpu', 0) when JAX_PLATFORMS is cpu; with a GPU plugin installed, asked of a child process (a few
    seconds), so that this one can still choose the GPU memory settings it starts with (see
    device_slots). None (this process asks jax itself, and runs cells one at a time) without a GPU
    plugin or if the child fails."""
    if os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu":
        return "cpu", 0
    if not _gpu_plugin_installed():
        return None
    code = "import jax; print('backend', jax.default_backend(), jax.local_device_count())"
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE="false"))
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("backend ")][-1]
        _, backend, count = line.split()
        return backend, int(count)
    except (OSError, subprocess.SubprocessError, IndexError, ValueError) as e:
        _log(f"could not ask a child process for the jax backend ({type(e).__name__}: {e}); cells run one "
             "at a time in this process")
        return None


# a worker's share of its GPU's memory when cells run one per GPU: the next cell's worker may start on a
# GPU before the last one's process has let go of its memory; a paper-scale cell needs < 10 GB of 80
WORKER_GPU_MEM_FRACTION = "0.45"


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


# ------------------------------------------------------------------------------------------ planning ---

@dataclasses.dataclass(frozen=True)
class Cell:
    algo: str
    preprocess: str
    seed: int
    run_config: Any  # op3mjx.run_config.RunConfig
    record: bool  # writes records/<name>.npz for the figures

    @property
    def name(self) -> str:
        return cell_name(self.algo, self.preprocess, self.seed)

    @property
    def label(self) -> str:
        return f"{self.algo}/{self.preprocess} seed {self.seed}"


@dataclasses.dataclass(frozen=True)
class Plan:
    preset: str
    settings: dict  # what must match to reuse an OUT folder
    grid: dict  # algos, preprocess, seeds
    out: Path
    cells: tuple[Cell, ...]
    jobs: int
    small_scale: bool
    gpus: tuple[str, ...] = ()  # one cell per GPU in worker processes (device_slots); () on a CPU / one GPU
    worker_env: dict = dataclasses.field(default_factory=dict)  # what a GPU worker sets (worker_gpu_env)


def resolve_settings(args: argparse.Namespace, preset_name: str) -> tuple[dict, dict, int]:
    p = PRESETS[preset_name]
    algos = _check_names("algorithm(s)", "--algos", _split_list(args.algos) or list(VALID_ALGOS), VALID_ALGOS)
    from op3mjx import preprocess as preprocess_lib  # no jax import
    preps = _check_names("preprocessing(s)", "--preprocess",
                         _split_list(args.preprocess) or list(preprocess_lib.PREPROCESSINGS),
                         preprocess_lib.PREPROCESSINGS)
    seeds = parse_seeds(args.seeds) or p.seeds
    from op3mjx import scene
    terrain = args.terrain or p.terrain
    if terrain not in scene.TERRAIN_PRESETS:
        raise SweepError(f"unknown terrain {terrain!r} (--terrain); valid: {', '.join(scene.TERRAIN_PRESETS)}")
    scenario = args.scenario
    if scenario is not None:
        from op3mjx import scenarios
        try:
            scenarios.get_scenario(scenario)
        except ValueError as e:
            raise SweepError(f"{e} (--scenario)") from None
    for flag, value in (("--timesteps", args.timesteps), ("--num-envs", args.num_envs), ("--jobs", args.jobs),
                        ("--eval-episodes", args.eval_episodes), ("--episode-steps", args.episode_steps)):
        if value is not None and value < 1:
            raise SweepError(f"{flag} must be a positive integer, got {value}")
    settings = {
        "preset": preset_name, "terrain": terrain,
        "num_envs": args.num_envs or p.num_envs, "timesteps": args.timesteps or p.timesteps,
        "episode_steps": args.episode_steps or p.episode_steps,
        "eval_episodes": args.eval_episodes or p.eval_episodes, "eval_seed": _train_eval_seed(),
        "num_evals": p.num_evals, "checkpoint_every": p.checkpoint_every,
        "algo_overrides": {a: [list(kv) for kv in p.algo_overrides.get(a, ())] for a in VALID_ALGOS},
        "record": p.record,
        "scenario": scenario,  # None: the default (op3mjx.scenarios.DEFAULT_SCENARIO), as before --scenario existed
        "sim": dataclasses.asdict(scene.SimConfig()),  # the physics every cell and the baseline run in
    }
    grid = {"algos": algos, "preprocess": preps, "seeds": list(seeds)}
    return settings, grid, args.jobs or p.jobs


def _train_eval_seed() -> int:
    from op3mjx.run_config import EVAL_SEED  # imports jax (after configure_jax_environment); initialises nothing
    return EVAL_SEED


def _record_cells(settings: dict, grid: dict) -> set[tuple[str, str]]:
    first = grid["seeds"][0]
    if settings["record"] == "all":
        return {(a, p, first) for a in grid["algos"] for p in grid["preprocess"]}
    algo = "ppo" if "ppo" in grid["algos"] else grid["algos"][0]
    return {(algo, p, first) for p in grid["preprocess"]}


def make_plan(args: argparse.Namespace, preset_name: str) -> Plan:
    settings, grid, jobs = resolve_settings(args, preset_name)
    out = Path(args.out or os.path.join("results", f"sweep_{preset_name}"))
    check_out_dir(out, settings)
    from op3mjx.run_config import RunConfig, validate
    record = _record_cells(settings, grid)
    cells = []
    for algo in grid["algos"]:
        for prep in grid["preprocess"]:
            for seed in grid["seeds"]:
                cfg = RunConfig(
                    algo=algo, preprocess=prep, terrain=settings["terrain"], num_envs=settings["num_envs"],
                    timesteps=settings["timesteps"], seed=seed,
                    out_dir=str(out / CELLS_DIR / cell_name(algo, prep, seed)), resume=True,
                    algo_overrides=tuple(tuple(kv) for kv in settings["algo_overrides"].get(algo, ())),
                    env_overrides=(("scenario", settings["scenario"]),) if settings["scenario"] else (),
                    episode_steps=settings["episode_steps"], eval_episodes=settings["eval_episodes"],
                    checkpoint_every=settings["checkpoint_every"], num_evals=settings["num_evals"],
                    eval_seed=settings["eval_seed"])
                try:
                    validate(cfg)  # all of train.run's input checks, nothing built
                except ValueError as e:
                    raise SweepError(f"cell {cell_name(algo, prep, seed)}: {e}") from e
                cells.append(Cell(algo, prep, seed, cfg, (algo, prep, seed) in record))
    # first seed: the figures' cells, then the rest, so a cut-short sweep has its figures and one seed's
    # table; later seeds by preprocessing, then algorithm, then seed, so that on one machine a cell's
    # second seed finds the first's compiled training program in the compile cache, and every cell after
    # the first of a preprocessing its evaluation program (the same for every algorithm that has the same
    # policy network, as all three have by default)
    first = grid["seeds"][0]

    def run_order(c: Cell) -> tuple:  # a stable sort: grid order (algorithm, preprocessing, seed) within a key
        if c.seed == first:
            return 0, not c.record
        return 1, grid["preprocess"].index(c.preprocess)
    cells.sort(key=run_order)
    return Plan(preset_name, settings, grid, out, tuple(cells), jobs, PRESETS[preset_name].small_scale)


def check_out_dir(out: Path, settings: dict) -> dict | None:
    """Raises SweepError if `out` holds something other than a sweep with these settings."""
    if out.exists() and not out.is_dir():
        raise SweepError(f"--out {out} exists and is not a folder")
    path = out / CONFIG_FILE
    if not path.exists():
        return None
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise SweepError(f"{path} is not readable JSON ({e}); use another --out") from e
    if not isinstance(old, dict) or old.get("format") != FORMAT:
        what = "an op3mjx.train run" if isinstance(old, dict) and "run_config" in old else "not a sweep"
        raise SweepError(f"{path} is {what} (format {old.get('format') if isinstance(old, dict) else None!r}, "
                         f"expected {FORMAT!r}); use another --out")
    stored = old.get("settings", {})
    if isinstance(stored, dict) and "sim" not in stored:  # written before settings named the physics
        from op3mjx import scene
        stored = {**stored, "sim": {**dataclasses.asdict(scene.SimConfig()), **LEGACY_SIM_CHANGES}}
    diffs = [f"{k}: {stored.get(k)!r} there, {settings.get(k)!r} now" for k in sorted(set(stored) | set(settings))
             if stored.get(k) != settings.get(k)]
    if diffs:
        raise SweepError(f"{out} holds a different sweep ({'; '.join(diffs)}); use another --out, or rerun with "
                         "that sweep's settings to resume it")
    return old


def write_config(plan: Plan, argv: list[str], env_vars: dict) -> dict:
    from op3mjx import provenance
    old = check_out_dir(plan.out, plan.settings) or {}
    info = provenance.environment_info()
    sessions = list(old.get("sessions", []))
    sessions.append({"started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "argv": argv, "grid": plan.grid,
                     "jobs": plan.jobs, "gpus": list(plan.gpus), **env_vars})
    config = {
        "format": FORMAT, "preset": plan.preset, "small_scale": plan.small_scale,
        "preset_description": PRESETS[plan.preset].description,
        "settings": plan.settings, "grid": plan.grid, "jobs": plan.jobs,
        "command": rerun_command(plan),
        "cells": [c.name for c in plan.cells], "record_cells": [c.name for c in plan.cells if c.record],
        "baseline": "the untrained default gait (action 0 = every gait parameter at its default), "
                    "evaluated on the same held episodes",
        **env_vars, **info, "sessions": sessions,
    }
    plan.out.mkdir(parents=True, exist_ok=True)
    run_io.write_json(plan.out / CONFIG_FILE, config)
    return config


def rerun_command(plan: Plan) -> str:
    return "python -m experiments.sweep " + shlex.join(to_argv(plan))


def to_argv(plan: Plan) -> list[str]:
    s, g = plan.settings, plan.grid
    return ["--preset", plan.preset, "--algos", ",".join(g["algos"]), "--preprocess", ",".join(g["preprocess"]),
            "--seeds", ",".join(map(str, g["seeds"])), "--terrain", s["terrain"], "--timesteps", str(s["timesteps"]),
            "--num-envs", str(s["num_envs"]), "--episode-steps", str(s["episode_steps"]),
            "--eval-episodes", str(s["eval_episodes"]), "--out", str(plan.out)] + (
                ["--scenario", s["scenario"]] if s.get("scenario") else [])


# -------------------------------------------------------------------------------------------- jobs ---

def record_done(path_json: Path) -> bool:
    return path_json.is_file() and path_json.with_suffix(".npz").is_file()


def run_baseline(out: Path, run_config, eval_episodes: int, eval_seed: int) -> dict:
    """The default gait (action 0) on the held episodes; writes records/default_gait.* and baseline.json.

    run_config: a cell's op3mjx.run_config.RunConfig (raw preprocessing): its env, and its policy network with zeroed
    weights as the policy, so the evaluation is the same compiled program as that cell's own."""
    from op3mjx import env as env_lib
    from op3mjx import networks, provenance, rollout
    from op3mjx.run_config import validate
    t0 = time.time()
    plan = validate(run_config)
    env_config = plan.env_config
    env = env_lib.OP3Env(env_config)
    policy, params = networks.default_gait_policy(plan.network, int(env.observation_size), int(env.action_size))
    result = rollout.evaluate(env, policy, num_episodes=eval_episodes, seed=eval_seed, record_episodes=1,
                              params=params)
    rec = out / RECORDS_DIR / f"{BASELINE_RECORD}.npz"
    run_io.atomic_write_bytes(rec, result.episode_record_npz())
    summary = {"policy": "default gait (action 0)", "eval": result.summary(), "eval_episodes": eval_episodes,
               "eval_seed": eval_seed, "env_config": env_config, "eval_time_s": time.time() - t0,
               "records": str(rec.relative_to(out)), "device": provenance.environment_info()["device"]}
    run_io.write_json(out / BASELINE_FILE, summary)
    run_io.write_json(rec.with_suffix(".json"), summary)
    return summary


def run_cell(cell: Cell, out: Path, progress: bool) -> dict:
    """Trains (or resumes, or skips) one cell, then writes its figure records if it is a record cell."""
    from op3mjx import train
    cfg = cell.run_config
    run_dir = Path(cfg.out_dir)
    status = "skipped (finished)"
    t0 = time.time()
    if read_cell_summary(run_dir) is None:
        status = "resumed from checkpoint" if train.checkpointed_update(run_dir) else "trained"
        train.run(cfg, progress=progress)
    rec_json = out / RECORDS_DIR / f"{cell.name}.json"
    if cell.record and not record_done(rec_json):
        t1 = time.time()
        if (run_dir / train.EVAL_RECORD_FILE).is_file():  # the final evaluation recorded episode 0
            run_io.atomic_write_bytes(rec_json.with_suffix(".npz"), (run_dir / train.EVAL_RECORD_FILE).read_bytes())
            eval_summary = read_cell_summary(run_dir)["eval"]
        else:  # a run dir from before train.run kept its record: evaluate again, with the record
            from op3mjx import env as env_lib
            from op3mjx import networks, rollout
            policy, env_config = networks.load_policy(run_dir)
            result = rollout.evaluate(env_lib.OP3Env(env_config), policy, num_episodes=cfg.eval_episodes,
                                      seed=cfg.eval_seed, record_episodes=1)
            run_io.atomic_write_bytes(rec_json.with_suffix(".npz"), result.episode_record_npz())
            eval_summary = result.summary()
        run_io.write_json(rec_json, {"cell": cell.name, "algo": cell.algo, "preprocess": cell.preprocess,
                                     "seed": cell.seed, "eval": eval_summary, "eval_episodes": cfg.eval_episodes,
                                     "eval_seed": cfg.eval_seed, "eval_time_s": time.time() - t1})
        status += " + records"
    if export_cell_policy(run_dir):
        status += " + policy export"
    return {"cell": cell.name, "status": status, "seconds": time.time() - t0}


def export_cell_policy(run_dir: Path) -> bool:
    """Writes run_dir/POLICY_EXPORT_DIR: the finished cell's trained policy as an op3mjx.deploy folder
    (policy.json + weights.npz, ~40 KB for the paper's network; no ONNX), which op3mjx.export checks against
    the run's policy_check.npz. A sweep folder can keep these where the params (~1.2 MB, the value network
    included) are left out. Lands by a rename (no half-written folder). False when there is nothing to do:
    already there, or no params (a cell finished before this step existed, or merged without its weights)."""
    from op3mjx import export
    if not policy_export_pending(run_dir):
        return False
    target = run_dir / POLICY_EXPORT_DIR
    tmp = run_dir / f".{POLICY_EXPORT_DIR}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)  # of a kill midway
    export.export_run(run_dir, tmp, onnx=False)
    shutil.rmtree(target, ignore_errors=True)  # a folder without policy.json: not a valid export
    os.replace(tmp, target)
    return True


def policy_export_pending(run_dir: Path) -> bool:
    """The cell's trained params are there but its policy export is not (e.g. the sweep was killed after
    summary.json, before the export landed)."""
    from op3mjx import deploy, networks
    exported = (run_dir / POLICY_EXPORT_DIR / deploy.POLICY_FILE).is_file()
    return (run_dir / networks.PARAMS_FILE).is_file() and not exported


def read_cell_summary(run_dir: Path) -> dict | None:
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    try:
        s = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and isinstance(s.get("eval"), dict) else None


def cell_devices(run_dir: Path, summary: dict) -> str | None:
    """The cards a cell was trained on, in order and " + "-joined (a cell resumed on another machine ran on
    two), from its config.json's sessions; the summary's (the last session's, which evaluated it) where
    the sessions do not say."""
    last = (summary.get("device") or {}).get("kind")
    try:
        sessions = run_io.read_json(Path(run_dir) / CONFIG_FILE).get("sessions", [])  # the cell's, as train writes it
        kinds = [(sess.get("device") or {}).get("kind") for sess in sessions]
    except (OSError, ValueError, AttributeError):
        kinds = []
    return " + ".join(kind for kind in dict.fromkeys([*kinds, last]) if kind) or None


def cell_row(cell: Cell, out: Path) -> dict | None:
    s = read_cell_summary(Path(cell.run_config.out_dir))
    if s is None:
        return None
    ev = s["eval"]
    return {"algo": cell.algo, "preprocess": cell.preprocess, "seed": cell.seed,
            **{k: ev.get(k) for k in (*tables.ACC_COLUMNS, "success_rate", "fall_rate", "mean_return",
                                      "mean_distance_m", "mean_length_steps")},
            "training_time_s": s.get("training_time_total_s", s.get("training_time_s")),
            "env_steps": s.get("env_steps"),
            "env_steps_per_s": s.get("env_steps_per_s"), "eval_episodes": s.get("eval_episodes"),
            "eval_seed": s.get("eval_seed"), "terrain": s.get("terrain"),
            "run_dir": os.path.relpath(cell.run_config.out_dir, out),
            "device": cell_devices(Path(cell.run_config.out_dir), s)}


def baseline_row(out: Path, settings: dict) -> dict | None:
    path = out / BASELINE_FILE
    if not path.is_file():
        return None
    b = json.loads(path.read_text(encoding="utf-8"))
    ev = b["eval"]
    return {"algo": tables.BASELINE_ALGO, "preprocess": tables.BASELINE_PREPROCESS, "seed": None,
            **{k: ev.get(k) for k in (*tables.ACC_COLUMNS, "success_rate", "fall_rate", "mean_return",
                                      "mean_distance_m", "mean_length_steps")},
            "training_time_s": 0.0, "env_steps": 0, "env_steps_per_s": None, "eval_episodes": b["eval_episodes"],
            "eval_seed": b["eval_seed"], "terrain": settings["terrain"], "run_dir": BASELINE_FILE,
            "device": (b.get("device") or {}).get("kind")}


def write_summaries(plan: Plan, config: dict) -> list[dict]:
    rows = [r for r in [baseline_row(plan.out, plan.settings)] if r is not None]
    rows += [r for r in (cell_row(c, plan.out) for c in sorted(plan.cells, key=_cell_order)) if r is not None]
    for r in rows:  # the same held episodes everywhere, or the comparison means nothing
        if (r["eval_episodes"], r["eval_seed"]) != (plan.settings["eval_episodes"], plan.settings["eval_seed"]):
            raise RuntimeError(f"{r['run_dir']} was evaluated on other episodes ({r['eval_episodes']} with seed "
                               f"{r['eval_seed']}) than the sweep's")
    tables.write_summary_csv(plan.out / SUMMARY_CSV, rows)
    run_io.atomic_write_text(plan.out / SUMMARY_MD, tables.build_markdown(rows, config))
    return rows


def write_report(plan: Plan, config: dict, figures: bool, t0: float) -> list[dict]:
    """summary.csv, summary.md and (if `figures`) figures/*.png from what is finished in plan.out."""
    rows = write_summaries(plan, config)
    paths = []
    if figures:
        from experiments import figures as figures_lib
        paths = figures_lib.make_figures(plan.out, rows, config)
    _log(f"wrote {plan.out / SUMMARY_CSV}, {plan.out / SUMMARY_MD}"
         + (f" and {len(paths)} figures in {plan.out / FIGURES_DIR}" if paths else "")
         + f" ({_fmt_s(time.time() - t0)})")
    return rows


def _copy_atomic(src: Path, dst: Path) -> None:
    run_io.atomic_write_bytes(dst, src.read_bytes())


def check_merge_source(plan: Plan, src: Path) -> None:
    """Raises SweepError unless `src` holds a sweep with plan's settings (another sweep's cells would compare
    other things) and is not plan.out itself."""
    if src.resolve() == plan.out.resolve():
        raise SweepError(f"--merge-from {src} is --out itself")
    if not (src / CONFIG_FILE).is_file():
        raise SweepError(f"--merge-from {src} holds no sweep ({CONFIG_FILE} missing)")
    check_out_dir(src, plan.settings)


def merge_cells(plan: Plan, src: Path) -> list[str]:
    """Copies into plan.out the cells of this grid that are finished in `src` (checked by check_merge_source)
    and not in plan.out, with their figure records, and the baseline if plan.out has none; without their
    checkpoints and tb/. A cell cut mid-training in src comes with its portable checkpoint (what a resume
    here continues from) if it got further than plan.out's attempt at it. Each cell lands by a rename, so a
    kill leaves no half-copied cell that reads as finished; an unfinished attempt in plan.out is replaced.
    Returns the names of the cells copied (a cut one as 'NAME (cut at update K)')."""
    from op3mjx.train import CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR, TB_DIR, checkpointed_update
    copied, records = [], []  # records: of the finished cells copied
    for cell in sorted(plan.cells, key=_cell_order):
        there, here = src / CELLS_DIR / cell.name, Path(cell.run_config.out_dir)
        finished = read_cell_summary(there) is not None
        if read_cell_summary(here) is not None:
            if finished:
                _log(f"merge: {cell.name} is finished in both; kept {here}")
            continue
        cut_at = 0 if finished else checkpointed_update(there)
        if not finished and cut_at <= checkpointed_update(here):
            continue
        tmp, old = here.with_name(f".{cell.name}.merging"), here.with_name(f".{cell.name}.replaced")
        for leftover in (tmp, old):  # of a merge killed midway
            shutil.rmtree(leftover, ignore_errors=True)
        left_out = (CHECKPOINT_SUBDIR, TB_DIR) + ((PORTABLE_CHECKPOINT_SUBDIR,) if finished else ())
        shutil.copytree(there, tmp, ignore=shutil.ignore_patterns(*left_out))
        if here.exists():
            os.replace(here, old)
        os.replace(tmp, here)
        shutil.rmtree(old, ignore_errors=True)
        copied.append(cell.name if finished else f"{cell.name} (cut at update {cut_at})")
        if finished and cell.record:
            records.append(cell.name)
    baseline = not (plan.out / BASELINE_FILE).is_file() and (src / BASELINE_FILE).is_file()
    (plan.out / RECORDS_DIR).mkdir(parents=True, exist_ok=True)
    for name in records + [BASELINE_RECORD] * baseline:  # the .npz first: record_done() needs both
        rec_here, rec_there = plan.out / RECORDS_DIR / f"{name}.json", src / RECORDS_DIR / f"{name}.json"
        if record_done(rec_there):
            _copy_atomic(rec_there.with_suffix(".npz"), rec_here.with_suffix(".npz"))
            _copy_atomic(rec_there, rec_here)
    if baseline:
        _copy_atomic(src / BASELINE_FILE, plan.out / BASELINE_FILE)
        copied.append("baseline")
    return copied


def report_only(plan: Plan, figures: bool, merge_from: Path | None = None) -> int:
    """--report-only: the report of the cells finished in plan.out, trained by this or other machines; trains
    nothing and leaves config.json as it is. summary.md says where it was written and gives the command for
    this folder. --merge-from DIR: first copies in what merge_cells takes from DIR, and config.json notes it."""
    t0 = time.time()
    try:
        config = check_out_dir(plan.out, plan.settings)
        if config is None:
            raise SweepError(f"{plan.out} holds no sweep ({CONFIG_FILE} missing): nothing to report")
        if merge_from is not None:
            check_merge_source(plan, merge_from)
        lock = acquire_lock(plan.out)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        if merge_from is not None:
            copied = merge_cells(plan, merge_from)
            _log(f"merged from {merge_from}: {', '.join(copied) or 'nothing new'}")
            if copied:
                config = {**config, "merges": [*config.get("merges", []), {
                    "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "from": str(merge_from), "copied": copied}]}
                run_io.write_json(plan.out / CONFIG_FILE, config)
        from op3mjx import provenance
        # the grid of this command, as the Rerun line: config.json's is that of the last sweep that trained here
        here = {"device": provenance.environment_info()["device"], "grid": plan.grid,
                "command": rerun_command(plan)}
        rows = write_report(plan, {**config, **here}, figures=figures, t0=t0)
    finally:
        lock.unlink(missing_ok=True)
    _log(f"report of {sum(not tables.is_baseline(r) for r in rows)} of {len(plan.cells)} cells "
         f"(+ the baseline: {'yes' if any(tables.is_baseline(r) for r in rows) else 'not finished'}); nothing trained")
    return 0


def _cell_order(c: Cell):
    algo_i = paper.ALGOS.index(c.algo) if c.algo in paper.ALGOS else 99
    prep_i = paper.PREPROCESSINGS.index(c.preprocess) if c.preprocess in paper.PREPROCESSINGS else 99
    return (algo_i, prep_i, c.seed)


# ------------------------------------------------------------------------------- parallel workers ---

def _watch_parent(parent: int) -> None:
    """A worker exits as soon as the sweep process is gone (even SIGKILLed), so no orphan keeps writing."""
    def watch():
        while True:
            if os.getppid() != parent:
                os._exit(3)
            time.sleep(0.5)
    threading.Thread(target=watch, daemon=True).start()


_worker_gpu: tuple[Any, str] | None = None  # (the free-GPU queue, this worker's GPU id) in a GPU worker


def claim_gpu(free_gpus, env: dict[str, str | None]) -> str:
    """Takes a GPU id from `free_gpus` (a queue) for this process, before jax starts in it: sets
    CUDA_VISIBLE_DEVICES to it and `env` (None: unset). release_gpu gives it back."""
    global _worker_gpu
    gpu = free_gpus.get(timeout=3600)
    for key, value in env.items():
        if value is None:
            os.environ.pop(key, None)
        else:
            os.environ[key] = value
    os.environ["CUDA_VISIBLE_DEVICES"] = gpu
    _worker_gpu = (free_gpus, gpu)
    return gpu


def release_gpu() -> None:
    global _worker_gpu
    if _worker_gpu is not None:
        free_gpus, gpu = _worker_gpu
        _worker_gpu = None
        free_gpus.put(gpu)


def _worker_init(parent: int, free_gpus=None, gpu_env: dict | None = None) -> None:
    _watch_parent(parent)
    where = f" on GPU {claim_gpu(free_gpus, gpu_env or {})}" if free_gpus is not None else ""
    print(f"[sweep] worker process {os.getpid()} ready{where}", flush=True)


def _worker_job(kind: str, payload: dict, log_path: str) -> dict:
    """One job in a worker process, its output (fds 1 and 2, XLA's included) in log_path."""
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    saved = os.dup(1), os.dup(2)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    try:
        if kind == "baseline":
            run_baseline(Path(payload["out"]), payload["run_config"], payload["eval_episodes"], payload["eval_seed"])
            return {"cell": "baseline", "status": "evaluated"}
        return run_cell(payload["cell"], Path(payload["out"]), progress=True)  # train.run's bar: in the log
    except BaseException:
        traceback.print_exc()
        raise
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(fd)
        release_gpu()  # the worker exits next (one cell per process); the next one may take its GPU


class _Progress:
    """The sweep's status lines; with parallel cells also the env steps of each running cell (metrics.csv)."""

    def __init__(self, plan: Plan):
        self.plan, self.t0 = plan, time.time()
        self.total = len(plan.cells)
        self.done = 0
        self.running: dict[str, tuple[Cell | None, float]] = {}
        self.durations: list[float] = []
        from op3mjx.run_config import validate
        self.planned = {c.name: validate(c.run_config).planned_env_steps for c in plan.cells}

    def index(self, cell: Cell) -> int:
        return self.plan.cells.index(cell) + 1

    def start(self, cell: Cell) -> None:
        self.running[cell.name] = (cell, time.time())
        _log(f"cell {self.index(cell)}/{self.total} {cell.label}: started ({cell.run_config.out_dir})")

    def finish(self, cell: Cell, result: dict) -> None:
        _, t = self.running.pop(cell.name, (None, time.time()))
        self.done += 1
        if not result["status"].startswith("skipped"):
            self.durations.append(time.time() - t)
        left = self.total - self.done
        eta = ""
        if self.durations and left:
            eta = f", ~{_fmt_s(sum(self.durations) / len(self.durations) * left / max(self.plan.jobs, 1))} left"
        _log(f"cell {self.index(cell)}/{self.total} {cell.label}: {result['status']} in "
             f"{_fmt_s(time.time() - t)} ({self.done}/{self.total} done, elapsed {_fmt_s(time.time() - self.t0)}"
             f"{eta})")

    def status(self) -> None:
        parts = []
        for name, (cell, t) in self.running.items():
            if cell is None:
                parts.append(f"baseline {_fmt_s(time.time() - t)}")
                continue
            steps = _metrics_env_steps(Path(cell.run_config.out_dir))
            what = "compiling/evaluating" if not steps else f"{steps}/{self.planned[name]} env steps"
            parts.append(f"{cell.algo}/{cell.preprocess} s{cell.seed} {what} ({_fmt_s(time.time() - t)})")
        if parts:
            _log("running: " + "; ".join(parts))


def _metrics_env_steps(run_dir: Path) -> int:
    path = run_dir / "metrics.csv"
    try:
        lines = path.read_text(encoding="utf-8").strip().splitlines()
        header = lines[0].split(",")
        return int(float(lines[-1].split(",")[header.index("env_steps")])) if len(lines) > 1 else 0
    except (OSError, ValueError, IndexError):
        return 0


def cells_to_run(plan: Plan) -> list[Cell]:
    """The cells still to train, to record or to export, in the order they run: those cut mid-training (with
    a checkpoint) first, so a partly trained cell is finished before new ones start; then the plan's order."""
    from op3mjx.train import checkpointed_update
    todo = [c for c in plan.cells if read_cell_summary(Path(c.run_config.out_dir)) is None
            or (c.record and not record_done(plan.out / RECORDS_DIR / f"{c.name}.json"))
            or policy_export_pending(Path(c.run_config.out_dir))]
    return sorted(todo, key=lambda c: checkpointed_update(Path(c.run_config.out_dir)) == 0)


def execute(plan: Plan, config: dict, baseline_run_config) -> list[str]:
    """Runs the baseline and every unfinished cell; returns the failures (cell: error)."""
    progress = _Progress(plan)
    failures: list[str] = []
    s = plan.settings
    need_baseline = not (plan.out / BASELINE_FILE).is_file() or not record_done(
        plan.out / RECORDS_DIR / f"{BASELINE_RECORD}.json")
    todo = cells_to_run(plan)
    for c in plan.cells:
        if c not in todo:
            progress.done += 1
            _log(f"cell {progress.index(c)}/{progress.total} {c.label}: skipped (finished; summary.json read back)")
    if not need_baseline:
        _log("baseline (default gait): skipped (baseline.json read back)")
    jobs = min(plan.jobs, max(len(todo) + need_baseline, 1))
    if jobs <= 1:
        if need_baseline:
            _log("baseline: evaluating the untrained default gait on the held episodes")
            t = time.time()
            run_baseline(plan.out, baseline_run_config, s["eval_episodes"], s["eval_seed"])
            _log(f"baseline: done in {_fmt_s(time.time() - t)}")
        for cell in todo:
            progress.start(cell)
            try:
                result = run_cell(cell, plan.out, progress=True)
            except Exception as e:  # noqa: BLE001 - a failed cell stops the sweep with its message
                failures.append(f"{cell.name}: {type(e).__name__}: {e}")
                _log(f"cell {progress.index(cell)}/{progress.total} {cell.label}: FAILED: {e}")
                break
            progress.finish(cell, result)
            write_summaries(plan, config)
            _drop_compiled_programs()  # the same accumulation as in the worker processes below
        return failures

    import concurrent.futures as cf
    import multiprocessing as mp
    (plan.out / LOGS_DIR).mkdir(parents=True, exist_ok=True)
    _log(f"running {jobs} cells at a time in worker processes; each cell's output: {plan.out / LOGS_DIR}/<cell>.log")
    ctx = mp.get_context("spawn")
    initargs: tuple = (os.getpid(),)
    if plan.gpus:  # each worker takes a free GPU before its jax starts and gives it back when its cell ends
        free_gpus = ctx.Queue()
        for gpu in plan.gpus:
            free_gpus.put(gpu)
        initargs += (free_gpus, plan.worker_env)
    # One fresh process per cell: a long-lived worker accumulates every cell's compiled XLA programs, and
    # on CPU their code mappings run into the kernel's map-count limit after a few cells ("LLVM
    # compilation error: Cannot allocate memory", then a crash), seen with the cpu preset on 2 cores.
    pool = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1,
                                  initializer=_worker_init, initargs=initargs)
    futures = {}
    try:
        if need_baseline:
            _log("baseline: evaluating the untrained default gait on the held episodes")
            f = pool.submit(_worker_job, "baseline", {"out": str(plan.out), "run_config": baseline_run_config,
                                                      "eval_episodes": s["eval_episodes"],
                                                      "eval_seed": s["eval_seed"]},
                            str(plan.out / LOGS_DIR / "baseline.log"))
            futures[f] = None
            progress.running["baseline"] = (None, time.time())
        pending = list(todo)

        def submit_next():
            cell = pending.pop(0)
            progress.start(cell)
            f = pool.submit(_worker_job, "cell", {"cell": cell, "out": str(plan.out)},
                            str(plan.out / LOGS_DIR / f"{cell.name}.log"))
            futures[f] = cell

        while pending and len(futures) < jobs:
            submit_next()
        last_status = time.time()
        while futures:
            done, _ = cf.wait(list(futures), timeout=5.0, return_when=cf.FIRST_COMPLETED)
            for f in done:
                cell = futures.pop(f)
                try:
                    result = f.result()
                except Exception as e:  # noqa: BLE001
                    name = "baseline" if cell is None else cell.name
                    log = plan.out / LOGS_DIR / f"{name}.log"
                    failures.append(f"{name}: {type(e).__name__}: {e} (log: {log})")
                    _log(f"{name}: FAILED: {e} (see {log})")
                    progress.running.pop(name, None)
                    pending.clear()  # stop starting cells; the running ones finish
                    continue
                if cell is None:
                    _, t = progress.running.pop("baseline")
                    _log(f"baseline: done in {_fmt_s(time.time() - t)}")
                else:
                    progress.finish(cell, result)
                write_summaries(plan, config)
                if pending:
                    submit_next()
            if time.time() - last_status > 30 and futures:
                progress.status()
                last_status = time.time()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
    return failures


def worker_gpu_env(user_env) -> dict[str, str | None]:
    """The GPU memory settings of a GPU worker from the XLA_PYTHON_CLIENT_* variables of `user_env` (the
    environment as the user set it; the sweep's own process then runs with preallocation off, main):
    theirs, else a preallocated WORKER_GPU_MEM_FRACTION of its GPU. None: unset."""
    return {"XLA_PYTHON_CLIENT_PREALLOCATE": user_env.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
            "XLA_PYTHON_CLIENT_MEM_FRACTION": user_env.get("XLA_PYTHON_CLIENT_MEM_FRACTION")
            or WORKER_GPU_MEM_FRACTION}


def _drop_compiled_programs() -> None:
    """Frees the finished cell's compiled programs (the next cell compiles its own; the persistent cache
    keeps them on disk)."""
    import gc
    import jax
    jax.clear_caches()
    gc.collect()


# ----------------------------------------------------------------------------------------- main ---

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


LOCK_FILE = ".sweep.lock"


def acquire_lock(out: Path) -> Path:
    """OUT/.sweep.lock with our pid; a live sweep's lock is an error, a dead one's (killed) is taken over."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_FILE
    for _ in range(3):
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                pid = int(path.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid and pid != os.getpid() and run_io.pid_alive(pid):
                raise SweepError(f"another sweep (pid {pid}) is running in {out}; wait for it or stop it "
                                 f"(a stale {path} of a dead process is taken over)") from None
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return path
    raise SweepError(f"cannot take {path}")


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    env_vars = configure_jax_environment(args.jax_cache)
    try:
        preset = args.preset
        resolve_settings(args, preset or "cpu")  # bad names fail here, before jax is even initialised
        probe = probe_backend()
        if probe is None:
            import jax  # initialised here: were there GPUs, no worker could choose its own any more
            probe = jax.default_backend(), 0 if jax.default_backend() == "cpu" else 1
        backend, n_devices = probe
        if preset is None:
            preset = "cpu" if backend == "cpu" else "paper"
            _log(f"no --preset: jax backend is {backend!r}, so preset {preset!r}")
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
        _log(note)
    s, g = plan.settings, plan.grid
    _log(f"preset {plan.preset}: {len(g['algos'])} algorithms x {len(g['preprocess'])} preprocessings x "
         f"{len(g['seeds'])} seed(s) = {len(plan.cells)} cells + the default-gait baseline; terrain {s['terrain']}, "
         f"{s['num_envs']} envs, {s['timesteps']} env steps per cell, {s['eval_episodes']} held eval episodes "
         f"(seed {s['eval_seed']}) of up to {s['episode_steps']} gait steps; {plan.jobs} at a time; out {plan.out}")
    if plan.small_scale:
        _log(_banner(plan))
    if args.dry_run:
        from op3mjx.train import checkpointed_update
        for c in plan.cells:
            _log(f"  {c.name}{' (+records)' if c.record else ''}: {c.run_config.out_dir}")
        order = [f"{c.name} (cut at update {k})" if (k := checkpointed_update(Path(c.run_config.out_dir)))
                 else c.name for c in cells_to_run(plan)]
        _log(f"to run, in this order: {', '.join(order) or 'nothing'}")
        return 0
    if args.report_only or args.merge_from:
        return report_only(plan, figures=not args.no_figures,
                           merge_from=Path(args.merge_from) if args.merge_from else None)
    t0 = time.time()
    try:
        lock = acquire_lock(plan.out)
    except SweepError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for p in run_io.remove_stale_tmp_files(plan.out):  # a killed sweep's half-written files
        _log(f"removed {p}, left by a killed writer")
    try:
        config = write_config(plan, argv, env_vars)
        from op3mjx.run_config import validate
        raw_cfg = dataclasses.replace(plan.cells[0].run_config, preprocess="raw")
        validate(raw_cfg)  # bad settings fail here, before any worker starts
        failures = execute(plan, config, raw_cfg)  # the baseline: the cells' env and network, weights zeroed
        write_report(plan, config, figures=not args.no_figures, t0=t0)
    finally:
        lock.unlink(missing_ok=True)
    if plan.small_scale:
        _log(_banner(plan))
    if failures:
        for f in failures:
            print(f"error: cell failed: {f}", file=sys.stderr)
        print("rerun the same command to resume", file=sys.stderr)
        return 1
    _log("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
