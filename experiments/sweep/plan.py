"""Planning a sweep: its settings from the command line and the preset, its cells (one `RunConfig` each,
validated) in the order they run, and its OUT folder (whose config.json must match, and whose lock a live
sweep holds); what each cell has finished, read back from its folder.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import time
from pathlib import Path

from experiments.sweep.presets import (CELLS_DIR, CONFIG_FILE, FORMAT, LEGACY_SIM_CHANGES, PRESETS, VALID_ALGOS,
                                       SweepError, cell_name, check_names, parse_seeds, split_list)
from op3mjx import preprocess as preprocess_lib
from op3mjx import provenance, run_io, scenarios, scene
from op3mjx.run_config import EVAL_SEED, RunConfig, validate

@dataclasses.dataclass(frozen=True)
class Cell:
    algo: str
    preprocess: str
    seed: int
    run_config: RunConfig
    record: bool  # writes records/<name>.npz for the figures
    planned_env_steps: int  # env steps the validated run_config trains (whole updates)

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
    algos = check_names("algorithm(s)", "--algos", split_list(args.algos) or list(VALID_ALGOS), VALID_ALGOS)
    preps = check_names("preprocessing(s)", "--preprocess",
                         split_list(args.preprocess) or list(preprocess_lib.PREPROCESSINGS),
                         preprocess_lib.PREPROCESSINGS)
    seeds = parse_seeds(args.seeds) or p.seeds
    terrain = args.terrain or p.terrain
    if terrain not in scene.TERRAIN_PRESETS:
        raise SweepError(f"unknown terrain {terrain!r} (--terrain); valid: {', '.join(scene.TERRAIN_PRESETS)}")
    scenario = args.scenario
    if scenario is not None:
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
        "eval_episodes": args.eval_episodes or p.eval_episodes, "eval_seed": EVAL_SEED,
        "num_evals": p.num_evals, "checkpoint_every": p.checkpoint_every,
        "algo_overrides": {a: [list(kv) for kv in p.algo_overrides.get(a, ())] for a in VALID_ALGOS},
        "record": p.record,
        "scenario": scenario,  # None: the default (op3mjx.scenarios.DEFAULT_SCENARIO), as before --scenario existed
        "sim": dataclasses.asdict(scene.SimConfig()),  # the physics every cell and the baseline run in
    }
    grid = {"algos": algos, "preprocess": preps, "seeds": list(seeds)}
    return settings, grid, args.jobs or p.jobs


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
                    planned = validate(cfg).planned_env_steps  # all of train.run's input checks, nothing built
                except ValueError as e:
                    raise SweepError(f"cell {cell_name(algo, prep, seed)}: {e}") from e
                cells.append(Cell(algo, prep, seed, cfg, (algo, prep, seed) in record, planned))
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
        stored = {**stored, "sim": {**dataclasses.asdict(scene.SimConfig()), **LEGACY_SIM_CHANGES}}
    diffs = [f"{k}: {stored.get(k)!r} there, {settings.get(k)!r} now" for k in sorted(set(stored) | set(settings))
             if stored.get(k) != settings.get(k)]
    if diffs:
        raise SweepError(f"{out} holds a different sweep ({'; '.join(diffs)}); use another --out, or rerun with "
                         "that sweep's settings to resume it")
    return old


def write_config(plan: Plan, argv: list[str], env_vars: dict) -> dict:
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


def record_done(path_json: Path) -> bool:
    return path_json.is_file() and path_json.with_suffix(".npz").is_file()


def read_cell_summary(run_dir: Path) -> dict | None:
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return None
    try:
        s = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return s if isinstance(s, dict) and isinstance(s.get("eval"), dict) else None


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
