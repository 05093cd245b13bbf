"""The sweep's report: summary.csv, summary.md and the figures from the cells finished in OUT, each cell's
row read back from its run dir; --report-only, and --merge-from (the cells finished in a copy of the same
sweep made on another machine, copied in first).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from pathlib import Path

from experiments import figures as figures_lib
from experiments import paper_results as paper
from experiments import tables
from experiments import videos as videos_lib
from experiments.sweep.plan import (Cell, Plan, acquire_lock, check_out_dir, read_cell_summary, record_done,
                                    rerun_command)
from experiments.sweep.presets import (BASELINE_FILE, BASELINE_RECORD, CELLS_DIR, CONFIG_FILE, FIGURES_DIR,
                                       POLICY_EXPORT_DIR, RECORDS_DIR, SUMMARY_CSV, SUMMARY_MD, SweepError, fmt_s,
                                       log_line)
from op3mjx import provenance, run_io
from op3mjx.run_dir import CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR, TB_DIR, checkpointed_update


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
            **{k: ev.get(k) for k in tables.EVAL_COLUMNS},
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
            **{k: ev.get(k) for k in tables.EVAL_COLUMNS},
            "training_time_s": 0.0, "env_steps": 0, "env_steps_per_s": None, "eval_episodes": b["eval_episodes"],
            "eval_seed": b["eval_seed"], "terrain": settings["terrain"], "run_dir": BASELINE_FILE,
            "device": (b.get("device") or {}).get("kind")}


def write_summaries(plan: Plan, config: dict, success_target: float = tables.DEFAULT_SUCCESS_TARGET) -> list[dict]:
    rows = [r for r in [baseline_row(plan.out, plan.settings)] if r is not None]
    rows += [r for r in (cell_row(c, plan.out) for c in sorted(plan.cells, key=_cell_order)) if r is not None]
    for r in rows:  # the same held episodes everywhere, or the comparison means nothing
        if (r["eval_episodes"], r["eval_seed"]) != (plan.settings["eval_episodes"], plan.settings["eval_seed"]):
            raise RuntimeError(f"{r['run_dir']} was evaluated on other episodes ({r['eval_episodes']} with seed "
                               f"{r['eval_seed']}) than the sweep's")
    tables.write_summary_csv(plan.out / SUMMARY_CSV, rows)
    run_io.atomic_write_text(plan.out / SUMMARY_MD, tables.build_markdown(rows, config, success_target))
    return rows


def write_report(plan: Plan, config: dict, figures: bool, t0: float,
                 success_target: float = tables.DEFAULT_SUCCESS_TARGET, videos: int = 0) -> list[dict]:
    """summary.csv, summary.md and (if `figures`) figures/*.png from what is finished in plan.out; a cell walks
    when its mean success rate is at least `success_target`. `videos` > 0: also one native film per algorithm
    of its best cell, the first crossing of that many tries (`experiments.videos.sweep_videos`), in figures/."""
    rows = write_summaries(plan, config, success_target)
    paths = []
    if figures:
        paths = figures_lib.make_figures(plan.out, rows, config, success_target)
    log_line(f"wrote {plan.out / SUMMARY_CSV}, {plan.out / SUMMARY_MD}"
             + (f" and {len(paths)} figures in {plan.out / FIGURES_DIR}" if paths else "")
             + f" ({fmt_s(time.time() - t0)})")
    if videos:
        films = videos_lib.sweep_videos(plan.out, rows, plan.out / FIGURES_DIR, POLICY_EXPORT_DIR, tries=videos)
        log_line("videos: " + (", ".join(f"{f['algo']} / {f['preprocess']} s{f['seed']}: " + (
            f"not filmed ({f['error']})" if "error" in f else
            f"{f['video']}, {'crossed' if f['crossed'] else 'did not cross'} at try {f['tries']}")
            for f in films) or "none (no exported policy)"))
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
    copied, records = [], []  # records: of the finished cells copied
    for cell in sorted(plan.cells, key=_cell_order):
        there, here = src / CELLS_DIR / cell.name, Path(cell.run_config.out_dir)
        finished = read_cell_summary(there) is not None
        if read_cell_summary(here) is not None:
            if finished:
                log_line(f"merge: {cell.name} is finished in both; kept {here}")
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


def report_only(plan: Plan, figures: bool, merge_from: Path | None = None,
                success_target: float = tables.DEFAULT_SUCCESS_TARGET, videos: int = 0) -> int:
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
            log_line(f"merged from {merge_from}: {', '.join(copied) or 'nothing new'}")
            if copied:
                config = {**config, "merges": [*config.get("merges", []), {
                    "at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "from": str(merge_from), "copied": copied}]}
                run_io.write_json(plan.out / CONFIG_FILE, config)
        # the grid of this command, as the Rerun line: config.json's is that of the last sweep that trained here
        here = {"device": provenance.environment_info()["device"], "grid": plan.grid,
                "command": rerun_command(plan)}
        rows = write_report(plan, {**config, **here}, figures=figures, t0=t0, success_target=success_target,
                            videos=videos)
    finally:
        lock.unlink(missing_ok=True)
    log_line(f"report of {sum(not tables.is_baseline(r) for r in rows)} of {len(plan.cells)} cells "
             f"(+ the baseline: {'yes' if any(tables.is_baseline(r) for r in rows) else 'not finished'}); "
             "nothing trained")
    return 0


def _cell_order(c: Cell):
    algo_i = paper.ALGOS.index(c.algo) if c.algo in paper.ALGOS else 99
    prep_i = paper.PREPROCESSINGS.index(c.preprocess) if c.preprocess in paper.PREPROCESSINGS else 99
    return (algo_i, prep_i, c.seed)
