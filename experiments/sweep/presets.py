"""The sweep's sizes (`PRESETS`), its file names and format, and the small helpers every stage uses.

Presets (--terrain/--timesteps/--num-envs/--seeds/--eval-episodes/--episode-steps override):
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
"""

from __future__ import annotations

import dataclasses
from typing import Any, Sequence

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
        description="GPU scale: 4096 envs, 6M env steps per cell, 3 seeds, 128 held eval episodes, paper_x4",
        small_scale=False, terrain="paper_x4", num_envs=4096, timesteps=6_000_000, seeds=(0, 1, 2),
        episode_steps=50, eval_episodes=128, num_evals=20, checkpoint_every=5,
        algo_overrides={}, record="all", jobs=1),
}


# ------------------------------------------------------------------------------------ small helpers ---

def log_line(msg: str) -> None:
    """One '[sweep] ...' progress line on stdout, flushed."""
    print(f"[sweep] {msg}", flush=True)


def fmt_s(seconds: float) -> str:
    """A duration (s) as '1m05s' or '42s'."""
    seconds = int(round(seconds))
    return f"{seconds // 60}m{seconds % 60:02d}s" if seconds >= 60 else f"{seconds}s"


def split_list(values: Sequence[str] | None) -> list[str] | None:
    """A flag's values, comma- or space-separated, as one list (None: the flag was not given)."""
    if values is None:
        return None
    out = [v.strip() for item in values for v in str(item).split(",") if v.strip()]
    return out


def parse_seeds(values: Sequence[str] | None) -> tuple[int, ...] | None:
    """'0,1,2', '0-2' or '0 1 2' -> (0, 1, 2)."""
    items = split_list(values)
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


def check_names(kind: str, flag: str, names: list[str], valid: Sequence[str]) -> list[str]:
    """`names` if it is not empty, names each at most once and only `valid` ones; else SweepError naming `flag`."""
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
