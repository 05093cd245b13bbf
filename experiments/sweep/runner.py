"""Running a sweep's jobs: the default-gait baseline, each cell (train, figure records, policy export), one
after another in this process or in fresh worker processes (one per cell; on a host of several GPUs each
worker takes one free GPU), with the progress lines.
"""

from __future__ import annotations

import concurrent.futures as cf
import gc
import multiprocessing as mp
import os
import shutil
import sys
import threading
import time
import traceback
from pathlib import Path
from typing import Any

import jax

from experiments.sweep.plan import Cell, Plan, read_cell_summary, record_done
from experiments.sweep.presets import (BASELINE_FILE, BASELINE_RECORD, LOGS_DIR, POLICY_EXPORT_DIR, RECORDS_DIR,
                                       fmt_s, log_line)
from experiments.sweep.report import write_summaries
from op3mjx import deploy, export, networks, provenance, rollout, run_io, train
from op3mjx import env as env_lib
from op3mjx.run_config import validate
from op3mjx.run_dir import EVAL_RECORD_FILE, checkpointed_update


def run_baseline(out: Path, run_config, eval_episodes: int, eval_seed: int) -> dict:
    """The default gait (action 0) on the held episodes; writes records/default_gait.* and baseline.json.

    run_config: a cell's op3mjx.run_config.RunConfig (raw preprocessing): its env, and its policy network with zeroed
    weights as the policy, so the evaluation is the same compiled program as that cell's own."""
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
    cfg = cell.run_config
    run_dir = Path(cfg.out_dir)
    status = "skipped (finished)"
    t0 = time.time()
    if read_cell_summary(run_dir) is None:
        status = "resumed from checkpoint" if checkpointed_update(run_dir) else "trained"
        train.run(cfg, progress=progress)
    rec_json = out / RECORDS_DIR / f"{cell.name}.json"
    if cell.record and not record_done(rec_json):
        t1 = time.time()
        if (run_dir / EVAL_RECORD_FILE).is_file():  # the final evaluation recorded episode 0
            run_io.atomic_write_bytes(rec_json.with_suffix(".npz"), (run_dir / EVAL_RECORD_FILE).read_bytes())
            eval_summary = read_cell_summary(run_dir)["eval"]
        else:  # a run dir from before train.run kept its record: evaluate again, with the record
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
    exported = (run_dir / POLICY_EXPORT_DIR / deploy.POLICY_FILE).is_file()
    return (run_dir / networks.PARAMS_FILE).is_file() and not exported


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
        self.planned = {c.name: c.planned_env_steps for c in plan.cells}

    def index(self, cell: Cell) -> int:
        return self.plan.cells.index(cell) + 1

    def start(self, cell: Cell) -> None:
        self.running[cell.name] = (cell, time.time())
        log_line(f"cell {self.index(cell)}/{self.total} {cell.label}: started ({cell.run_config.out_dir})")

    def finish(self, cell: Cell, result: dict) -> None:
        _, t = self.running.pop(cell.name, (None, time.time()))
        self.done += 1
        if not result["status"].startswith("skipped"):
            self.durations.append(time.time() - t)
        left = self.total - self.done
        eta = ""
        if self.durations and left:
            eta = f", ~{fmt_s(sum(self.durations) / len(self.durations) * left / max(self.plan.jobs, 1))} left"
        log_line(f"cell {self.index(cell)}/{self.total} {cell.label}: {result['status']} in "
                 f"{fmt_s(time.time() - t)} ({self.done}/{self.total} done, elapsed {fmt_s(time.time() - self.t0)}"
                 f"{eta})")

    def status(self) -> None:
        parts = []
        for name, (cell, t) in self.running.items():
            if cell is None:
                parts.append(f"baseline {fmt_s(time.time() - t)}")
                continue
            steps = _metrics_env_steps(Path(cell.run_config.out_dir))
            what = "compiling/evaluating" if not steps else f"{steps}/{self.planned[name]} env steps"
            parts.append(f"{cell.algo}/{cell.preprocess} s{cell.seed} {what} ({fmt_s(time.time() - t)})")
        if parts:
            log_line("running: " + "; ".join(parts))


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
            log_line(f"cell {progress.index(c)}/{progress.total} {c.label}: skipped (finished; summary.json read back)")
    if not need_baseline:
        log_line("baseline (default gait): skipped (baseline.json read back)")
    jobs = min(plan.jobs, max(len(todo) + need_baseline, 1))
    if jobs <= 1:
        if need_baseline:
            log_line("baseline: evaluating the untrained default gait on the held episodes")
            t = time.time()
            run_baseline(plan.out, baseline_run_config, s["eval_episodes"], s["eval_seed"])
            log_line(f"baseline: done in {fmt_s(time.time() - t)}")
        for cell in todo:
            progress.start(cell)
            try:
                result = run_cell(cell, plan.out, progress=True)
            except Exception as e:  # noqa: BLE001 - a failed cell stops the sweep with its message
                failures.append(f"{cell.name}: {type(e).__name__}: {e}")
                log_line(f"cell {progress.index(cell)}/{progress.total} {cell.label}: FAILED: {e}")
                break
            progress.finish(cell, result)
            write_summaries(plan, config)
            _drop_compiled_programs()  # the same accumulation as in the worker processes below
        return failures

    (plan.out / LOGS_DIR).mkdir(parents=True, exist_ok=True)
    log_line(f"running {jobs} cells at a time in worker processes; each cell's output: "
             f"{plan.out / LOGS_DIR}/<cell>.log")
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
            log_line("baseline: evaluating the untrained default gait on the held episodes")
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
                    log_line(f"{name}: FAILED: {e} (see {log})")
                    progress.running.pop(name, None)
                    pending.clear()  # stop starting cells; the running ones finish
                    continue
                if cell is None:
                    _, t = progress.running.pop("baseline")
                    log_line(f"baseline: done in {fmt_s(time.time() - t)}")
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


# a worker's share of its GPU's memory when cells run one per GPU: the next cell's worker may start on a
# GPU before the last one's process has let go of its memory; a paper-scale cell needs < 10 GB of 80
WORKER_GPU_MEM_FRACTION = "0.45"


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
    jax.clear_caches()
    gc.collect()
