"""A training run's directory: its file names, its identity (what a resume must match), and what it holds
already (fresh start, resume from a checkpoint, a complete run, or a conflict). The layout is described in
`op3mjx.train`'s docstring; `op3mjx.train.run` writes it.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from op3mjx import run_io, scene
from op3mjx.algos import ALGORITHMS, CheckpointMismatchError
from op3mjx.networks import FORMAT
from op3mjx.run_config import LOOP_ALGOS, Plan
from op3mjx.typed_config import RunConfigError

CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR = "checkpoints", "checkpoints_portable"
CONFIG_FILE, METRICS_FILE, SUMMARY_FILE = "config.json", "metrics.csv", "summary.json"
PREVIOUS_SUMMARY_FILE = "summary.previous.json"  # the summary of a complete run that --resume extends
POLICY_CHECK_FILE, TB_DIR = "policy_check.npz", "tb"  # params.msgpack, policy.json: op3mjx.networks
EVAL_RECORD_FILE = "eval_record.npz"


def run_identity(plan: Plan) -> dict:
    """What must match for a resume to continue the same run (JSON form)."""
    c = plan.config
    return run_io.jsonable({
        "algo": c.algo, "preprocess": c.preprocess, "terrain": c.terrain, "num_envs": c.num_envs,
        "seed": c.seed, "episode_steps": c.episode_steps, "algo_config": plan.algo_config,
        "env_config": plan.env_config, "network": plan.network, "freeze_normalizer": c.freeze_normalizer,
    })


def sim_changes(there: scene.SimConfig, here: scene.SimConfig) -> str:
    """'iterations 2 there, 1 here; ...' for the SimConfig fields that differ."""
    return "; ".join(f"{f.name} {getattr(there, f.name)!r} there, {getattr(here, f.name)!r} here"
                     for f in dataclasses.fields(here) if getattr(there, f.name) != getattr(here, f.name))


def with_legacy_fields(identity: dict) -> dict:
    """A stored identity with the fields it predates at the values it ran with: the sim's
    (SimConfig.LEGACY_FIELDS) and its algorithm config's (the config class's LEGACY_FIELDS, if any)."""
    sim = identity.get("env_config", {}).get("sim")
    if isinstance(sim, dict):
        identity = {**identity, "env_config": {**identity["env_config"], "sim": {**scene.SimConfig.LEGACY_FIELDS, **sim}}}
    algo_config = identity.get("algo_config")
    entry = ALGORITHMS.get(identity.get("algo"))
    if isinstance(algo_config, dict) and entry is not None:
        identity = {**identity, "algo_config": {**getattr(entry.config_cls, "LEGACY_FIELDS", {}), **algo_config}}
    return identity


def _flatten(d: Any, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def checkpoint_steps(ckpt_dir: Path) -> list[int]:
    """The updates of the checkpoints in `ckpt_dir`, ascending ([] if there is none)."""
    if not ckpt_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit())


def checkpointed_update(out: Path) -> int:
    """The update a resume of the run in `out` continues from (0: no checkpoint), full or portable."""
    return max([0, *checkpoint_steps(out / CHECKPOINT_SUBDIR), *checkpoint_steps(out / PORTABLE_CHECKPOINT_SUBDIR)])


def latest_checkpoint(out: Path) -> tuple[int | None, dict | None, Path | None]:
    """(update, meta, folder) of the checkpoint a resume continues from: the newest readable one of the
    full and the portable ones, the full one on a tie, as `loop.train` picks (every array is read to
    know; a warning names unreadable newer ones). CheckpointError if none is readable."""
    from op3mjx.algos import checkpoint as ckpt_lib
    checkpointers = [ckpt_lib.Checkpointer(str(out / sub), None) if checkpoint_steps(out / sub) else None
                     for sub in (CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR)]
    try:
        candidates = ckpt_lib.resume_candidates(*checkpointers)
        if not candidates:
            return None, None, None
        checkpointer, update, meta = ckpt_lib.restore_newest_readable(
            candidates, lambda c, step: c.check_readable(step), set_aside=False,
            warn=lambda m: print(f"[op3mjx.train] warning: {m}", file=sys.stderr, flush=True))
        return update, meta, Path(checkpointer.directory)
    finally:
        for c in checkpointers:
            if c is not None:
                c.close()


@dataclasses.dataclass
class DirState:
    """What a run dir holds as a run starts in it (`inspect_out_dir`)."""

    previous: dict | None  # the stored config.json
    start_update: int
    start_env_steps: int
    complete_summary: dict | None  # summary.json of an already complete, identical run


def inspect_out_dir(plan: Plan) -> DirState:
    """Checks `out_dir` against the plan (fresh / resume / conflict); raises RunConfigError on conflicts."""
    cfg, out = plan.config, Path(plan.config.out_dir)
    if out.exists() and not out.is_dir():
        raise RunConfigError(f"--out {out} exists and is not a directory")
    previous = None
    if (out / CONFIG_FILE).is_file():
        try:
            previous = run_io.read_json(out / CONFIG_FILE)
            if previous.get("format") != FORMAT:
                raise ValueError(f"format {previous.get('format')!r}")
        except (OSError, ValueError, AttributeError) as e:
            raise RunConfigError(f"{out / CONFIG_FILE} is not a readable op3mjx.train config ({e}); "
                                 "use another --out") from e
        old = _flatten(with_legacy_fields(previous.get("identity", {})))
        new = _flatten(run_identity(plan))
        diffs = [f"{k}: {old[k]!r} in the run dir, {new[k]!r} now" for k in sorted(new) if k in old and old[k] != new[k]]
        if diffs:
            raise RunConfigError(f"{out} holds a run with a different config ({'; '.join(diffs)}); "
                                 "use another --out for a different config")
    last_update = checkpointed_update(out)
    if not cfg.resume:
        if last_update:
            raise RunConfigError(f"{out} already holds checkpoints (latest update {last_update}); pass --resume "
                                 "to continue that run, or use another --out (nothing is overwritten)")
        if previous is not None:
            raise RunConfigError(f"{out} already holds a run ({CONFIG_FILE}); pass --resume to continue it, "
                                 "or use another --out (nothing is overwritten)")
        return DirState(None, 0, 0, None)
    summary = None
    if previous is not None and (out / SUMMARY_FILE).is_file():
        try:
            summary = run_io.read_json(out / SUMMARY_FILE)
        except (OSError, ValueError):
            summary = None
    if cfg.algo not in LOOP_ALGOS:
        if summary is not None and summary.get("requested_timesteps") == cfg.timesteps:
            return DirState(previous, 0, 0, summary)
        if previous is not None:
            raise RunConfigError(f"{out} holds an unfinished {cfg.algo} run and {cfg.algo} cannot resume "
                                 "(brax's ppo.train has no exact resume); use --algo ppo for resumable runs, "
                                 "or another --out")
        return DirState(None, 0, 0, None)
    if not last_update:
        return DirState(previous, 0, 0, None)
    latest, meta, where = latest_checkpoint(out)
    if latest is None:
        return DirState(previous, 0, 0, None)
    if meta.get("algorithm") != cfg.algo:
        raise CheckpointMismatchError(f"checkpoint {where / str(latest)} was written by "
                                      f"{meta.get('algorithm')!r}, this run is {cfg.algo!r}")
    env_steps = int(meta.get("env_steps", latest * plan.steps_per_update))
    if latest > plan.total_updates:
        raise RunConfigError(f"the latest checkpoint in {out} is at update {latest} ({env_steps} env steps), "
                             f"beyond the requested --timesteps {cfg.timesteps} ({plan.total_updates} updates)")
    if summary is not None and latest == plan.total_updates and summary.get("requested_timesteps") == cfg.timesteps:
        return DirState(previous, latest, env_steps, summary)
    return DirState(previous, latest, env_steps, None)


