"""Training CLI and Python API: train one algorithm on one OP3 env setup, evaluate, write a run directory.

CLI::

    python -m op3mjx.train --algo ppo --preprocess wavelet --terrain paper --num-envs 2048 \\
        --timesteps 20000000 --seed 0 --out runs/ppo_wavelet_paper_s0 \\
        [--set learning_rate=1e-3 --set env.step_length=0.02 --set net.policy_hidden_layer_sizes=64,64] \\
        [--episode-steps 50] [--eval-episodes 64] [--checkpoint-every 10] [--num-evals 20] [--resume] \\
        [--randomize [--set env.randomization.kp_scale=0.8,1.2]] [--set env.scenario=vibrating] \\
        [--time-budget 300] [--init-std 0.1] \\
        [--init-from runs/earlier_stage | --start-at-default-gait | --start-at-action 0.3,0,0,0,-0.3,-0.3]
        [--coordinator-address HOST:PORT --num-processes N --process-id I | --distributed auto]

    python -m op3mjx.train --algo trpo --list-keys      # every --set key with its type and default

Python API (what the sweep calls)::

    from op3mjx.run_config import RunConfig, validate
    from op3mjx.train import run
    from op3mjx.networks import load_policy
    cfg = RunConfig(algo="ppo", preprocess="raw", terrain="flat", num_envs=2048, timesteps=10_000_000,
                    seed=0, out_dir="runs/x", algo_overrides=(("learning_rate", 1e-3),))
    validate(cfg)                    # all input checks, no env built, nothing compiled
    summary = run(cfg)               # train + evaluate + write out_dir; returns summary.json's content
    policy, env_config = load_policy("runs/x")   # policy(obs, key) -> (action, {}), deterministic

`--set` keys (`op3mjx.run_config`): a bare key (or `algo.<key>`) is a field of the algorithm's config
dataclass; `env.<field>[.<field>]` an EnvConfig field; `net.<field>` a `NetworkConfig` field.

`--randomize` turns on per-env domain randomisation (`op3mjx.randomize`: friction, link masses, servo kp and
damping, platform heights, IMU noise and bias) with `RandomizationConfig`'s default ranges, for every
algorithm (through brax's `randomization_fn`); `--set env.randomization.<field>=...` changes a range.
`--set env.scenario=NAME` trains in a robustness scenario (`op3mjx.scenarios.SCENARIOS`).

Run directory (`out_dir`)::

    config.json        everything needed to rerun (RunConfig, resolved algo/env/network configs, the CLI
                       line, versions, device, git commit) + one entry per session (fresh start / resume)
    metrics.csv        one row per progress call (env steps, time, steps/s, episode return, success,
                       reward terms ...); rewritten atomically; on resume rows past the checkpoint are dropped
    tb/                TensorBoard event files (tensorboardX), step = env steps
    checkpoints/       the algos loop's orbax checkpoints (exact resume; not for ppo_brax)
    checkpoints_portable/  the latest checkpoint's learner state alone (a few MB; `loop.train`'s portable
                       checkpoints): what a resume on another machine continues from, with new episodes
    params.msgpack     trained (normalizer, policy, value) params, flax msgpack of their state dict
    policy.json        what load_policy needs to rebuild the networks (obs/action size, network config,
                       env config)
    policy_check.npz   observations and the trained policy's deterministic actions on them (reload check)
    eval_record.npz    the final evaluation's episode 0, step by step (`EvalResult.episode_record_npz`)
    summary.json       written last, only when the run completed: timings, throughput, final eval

Several processes (one per host, `op3mjx.distributed`, docs/cluster.md) train one run: `--num-envs` is their
total, and process 0 alone writes `--out` (the others train in a scratch directory that is removed).

Every JSON/CSV/params file is written atomically (tmp + os.replace). Units: one env step = one gait step =
128 physics steps (`PHYSICS_STEPS_PER_ENV_STEP`).

Exit codes: 0 done; 2 bad input, out-dir conflict, corrupt or mismatched checkpoint (message on stderr).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import math
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from op3mjx import env as env_lib
from op3mjx import preprocess as preprocess_lib
from op3mjx import distributed, gait, provenance, run_io, scene
from op3mjx.algos import ALGORITHMS, CheckpointError, CheckpointMismatchError
from op3mjx.brax_env import randomization_fn, training_env
from op3mjx.networks import (FORMAT, NetworkConfig, deterministic_policy, load_run, network_factory,
                             policy_actions, write_params)
from op3mjx.run_config import (ENV_FLAG_FIELDS, EVAL_SEED, LOOP_ALGOS, Plan, RunConfig, preprocessor_class,
                               to_argv, validate)
from op3mjx.typed_config import RunConfigError, field_keys, type_name

PHYSICS_STEPS_PER_ENV_STEP = env_lib.WINDOW  # 128 physics steps per gait (env) step
CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR = "checkpoints", "checkpoints_portable"
MAX_CHECKPOINTS = 3
CONFIG_FILE, METRICS_FILE, SUMMARY_FILE = "config.json", "metrics.csv", "summary.json"
PREVIOUS_SUMMARY_FILE = "summary.previous.json"  # the summary of a complete run that --resume extends
POLICY_CHECK_FILE, TB_DIR = "policy_check.npz", "tb"  # params.msgpack, policy.json: op3mjx.networks
EVAL_RECORD_FILE = "eval_record.npz"

METRIC_COLUMNS = (
    "session", "env_steps", "update_step", "physics_steps", "timestamp", "session_time_s", "steps_per_s",
    "physics_steps_per_s", "source", "episodes", "episode_return", "episode_length", "success_rate",
    "fall_rate", "timeout_rate", "nonfinite_rate", "distance_m", "reward_forward", "reward_lateral",
    "reward_descent", "reward_acc_std", "reward_fall_remaining", "reward_success_bonus",
    "eval_episode_return", "eval_success_rate", "eval_distance_m",
)
REWARD_TERMS = env_lib.REWARD_TERMS


# ----------------------------------------------------------------------------------- run directory ---

def _identity(plan: Plan) -> dict:
    """What must match for a resume to continue the same run (JSON form)."""
    c = plan.config
    return run_io.jsonable({
        "algo": c.algo, "preprocess": c.preprocess, "terrain": c.terrain, "num_envs": c.num_envs,
        "seed": c.seed, "episode_steps": c.episode_steps, "algo_config": plan.algo_config,
        "env_config": plan.env_config, "network": plan.network, "freeze_normalizer": c.freeze_normalizer,
    })


def _sim_changes(there: scene.SimConfig, here: scene.SimConfig) -> str:
    """'iterations 2 there, 1 here; ...' for the SimConfig fields that differ."""
    return "; ".join(f"{f.name} {getattr(there, f.name)!r} there, {getattr(here, f.name)!r} here"
                     for f in dataclasses.fields(here) if getattr(there, f.name) != getattr(here, f.name))


def _with_legacy_fields(identity: dict) -> dict:
    """A stored identity with the sim fields it predates at the values it ran with (SimConfig.LEGACY_FIELDS)."""
    sim = identity.get("env_config", {}).get("sim")
    if not isinstance(sim, dict):
        return identity
    return {**identity, "env_config": {**identity["env_config"], "sim": {**scene.SimConfig.LEGACY_FIELDS, **sim}}}


def _flatten(d: Any, prefix: str = "") -> dict:
    if isinstance(d, dict):
        out = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def _checkpoint_steps(ckpt_dir: Path) -> list[int]:
    if not ckpt_dir.is_dir():
        return []
    return sorted(int(p.name) for p in ckpt_dir.iterdir() if p.is_dir() and p.name.isdigit())


def checkpointed_update(out: Path) -> int:
    """The update a resume of the run in `out` continues from (0: no checkpoint), full or portable."""
    return max([0, *_checkpoint_steps(out / CHECKPOINT_SUBDIR), *_checkpoint_steps(out / PORTABLE_CHECKPOINT_SUBDIR)])


def _latest_checkpoint(out: Path) -> tuple[int | None, dict | None, Path | None]:
    """(update, meta, folder) of the checkpoint a resume continues from: the furthest of the full and the
    portable ones, the full one on a tie (as `loop.train` picks). CheckpointError if unreadable."""
    from op3mjx.algos import checkpoint as ckpt_lib
    best = (None, None, None)
    for sub in (CHECKPOINT_SUBDIR, PORTABLE_CHECKPOINT_SUBDIR):
        if not _checkpoint_steps(out / sub):
            continue
        checkpointer = ckpt_lib.Checkpointer(str(out / sub), None)
        try:
            latest = checkpointer.latest_step()
            if latest is not None and (best[0] is None or latest > best[0]):
                best = (latest, checkpointer.read_meta(latest), out / sub)
        finally:
            checkpointer.close()
    return best


@dataclasses.dataclass
class _DirState:
    previous: dict | None  # the stored config.json
    start_update: int
    start_env_steps: int
    complete_summary: dict | None  # summary.json of an already complete, identical run


def _inspect_out_dir(plan: Plan) -> _DirState:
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
        old = _flatten(_with_legacy_fields(previous.get("identity", {})))
        new = _flatten(_identity(plan))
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
        return _DirState(None, 0, 0, None)
    summary = None
    if previous is not None and (out / SUMMARY_FILE).is_file():
        try:
            summary = run_io.read_json(out / SUMMARY_FILE)
        except (OSError, ValueError):
            summary = None
    if cfg.algo not in LOOP_ALGOS:
        if summary is not None and summary.get("requested_timesteps") == cfg.timesteps:
            return _DirState(previous, 0, 0, summary)
        if previous is not None:
            raise RunConfigError(f"{out} holds an unfinished {cfg.algo} run and {cfg.algo} cannot resume "
                                 "(brax's ppo.train has no exact resume); use --algo ppo for resumable runs, "
                                 "or another --out")
        return _DirState(None, 0, 0, None)
    if not last_update:
        return _DirState(previous, 0, 0, None)
    latest, meta, where = _latest_checkpoint(out)
    if latest is None:
        return _DirState(previous, 0, 0, None)
    if meta.get("algorithm") != cfg.algo:
        raise CheckpointMismatchError(f"checkpoint {where / str(latest)} was written by "
                                      f"{meta.get('algorithm')!r}, this run is {cfg.algo!r}")
    env_steps = int(meta.get("env_steps", latest * plan.steps_per_update))
    if latest > plan.total_updates:
        raise RunConfigError(f"the latest checkpoint in {out} is at update {latest} ({env_steps} env steps), "
                             f"beyond the requested --timesteps {cfg.timesteps} ({plan.total_updates} updates)")
    if summary is not None and latest == plan.total_updates and summary.get("requested_timesteps") == cfg.timesteps:
        return _DirState(previous, latest, env_steps, summary)
    return _DirState(previous, latest, env_steps, None)


# ----------------------------------------------------------------------------------- metrics ---

def _finite(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def training_time_over_sessions(rows: list[dict], session: int, this_session_s: float) -> float:
    """Training time (s, compiles included) of the work a run kept: each earlier session's `session_time_s`
    at its last metrics row kept on resume (what it did after its last checkpoint was redone, so it is not
    counted) plus `this_session_s`, the time of session `session`."""
    earlier: dict[str, float] = {}
    for r in rows:
        t = _finite(r.get("session_time_s"))
        if str(r.get("session")) != str(session) and t is not None:
            earlier[str(r["session"])] = max(earlier.get(str(r["session"]), 0.0), t)
    return sum(earlier.values()) + this_session_s


def _metrics_row(metrics: dict, env_steps: int, plan: Plan, session: int, session_time: float,
                 sps: float | None) -> dict:
    m = metrics
    row = {"session": session, "env_steps": int(env_steps),
           "update_step": int(m.get("update_step", env_steps // plan.steps_per_update)),
           "physics_steps": int(env_steps) * PHYSICS_STEPS_PER_ENV_STEP, "timestamp": round(time.time(), 3),
           "session_time_s": session_time, "steps_per_s": sps,
           "physics_steps_per_s": None if sps is None else sps * PHYSICS_STEPS_PER_ENV_STEP}
    episodes = _finite(m.get("training/episodes"))
    if plan.config.algo in LOOP_ALGOS:  # means over the training episodes that ended since the last report
        row.update(source="train", episodes=episodes or 0.0)
    if plan.config.algo in LOOP_ALGOS and episodes:
        p = "training/episode_"
        row.update(episode_return=_finite(m.get(p + "sum_reward")),
                   episode_length=_finite(m.get(p + "length")), success_rate=_finite(m.get(p + "success")),
                   fall_rate=_finite(m.get(p + "fell")), timeout_rate=_finite(m.get(p + "timeout")),
                   nonfinite_rate=_finite(m.get(p + "nonfinite")), distance_m=_finite(m.get(p + "distance")),
                   **{f"reward_{t}": _finite(m.get(p + t)) for t in REWARD_TERMS})
    elif plan.config.algo not in LOOP_ALGOS and "eval/episode_reward" in m:  # ppo_brax: brax's evaluator
        p = "eval/episode_"
        row.update(source="eval", episodes=None, episode_return=_finite(m.get(p + "reward")),
                   episode_length=_finite(m.get("eval/avg_episode_length")),
                   success_rate=_finite(m.get(p + "success")), fall_rate=_finite(m.get(p + "fell")),
                   timeout_rate=_finite(m.get(p + "timeout")), nonfinite_rate=_finite(m.get(p + "nonfinite")),
                   distance_m=_finite(m.get(p + "distance")),
                   **{f"reward_{t}": _finite(m.get(p + t)) for t in REWARD_TERMS})
    if "eval/episode_reward" in m:  # brax's evaluator (ppo_brax, or --train-eval-envs > 0)
        row.update(eval_episode_return=_finite(m["eval/episode_reward"]),
                   eval_success_rate=_finite(m.get("eval/episode_success")),
                   eval_distance_m=_finite(m.get("eval/episode_distance")))
    return row


_TB_SKIP = ("acc_sum_", "acc_sq_sum_", "acc_count")


class _Reporter:
    """progress_fn of the training loop: metrics.csv, TensorBoard, tqdm bar, timings."""

    def __init__(self, plan: Plan, out: Path, session: int, rows: list[dict], start_env_steps: int,
                 t0: float, progress: bool, tb_purge_step: int | None):
        from tensorboardX import SummaryWriter

        self.plan, self.out, self.session, self.rows = plan, out, session, rows
        self.start_env_steps, self.t0 = start_env_steps, t0
        self.calls: list[tuple[float, int]] = []  # (time, env steps) of reports after training started
        self.last_env_steps = start_env_steps
        self.tb = SummaryWriter(logdir=str(out / TB_DIR), purge_step=tb_purge_step, flush_secs=30)
        self.bar = None
        if progress:
            from tqdm import tqdm
            c = plan.config
            self.bar = tqdm(total=plan.planned_env_steps, initial=start_env_steps, unit="step", unit_scale=True,
                            desc=f"{c.algo}/{c.preprocess}/{c.terrain}", dynamic_ncols=True, file=sys.stderr,
                            smoothing=0.3)
            self.bar.set_postfix_str("compiling...")

    def __call__(self, env_steps: int, metrics: dict) -> None:
        now, env_steps = time.time(), int(env_steps)
        sps = _finite(metrics.get("training/sps"))
        if sps is None and self.calls and env_steps > self.calls[-1][1]:
            sps = (env_steps - self.calls[-1][1]) / max(now - self.calls[-1][0], 1e-9)
        if env_steps > self.start_env_steps:
            self.calls.append((now, env_steps))
        row = _metrics_row(metrics, env_steps, self.plan, self.session, now - self.t0, sps)
        self.rows.append(row)
        run_io.write_csv(self.out / METRICS_FILE, METRIC_COLUMNS, self.rows)
        for k, v in metrics.items():
            x = _finite(v)
            if x is not None and not any(s in k for s in _TB_SKIP) and not isinstance(v, bool):
                self.tb.add_scalar(k, x, env_steps)
        for k in ("episode_return", "success_rate", "distance_m", "physics_steps_per_s"):
            if row.get(k) is not None:
                self.tb.add_scalar(f"run/{k}", row[k], env_steps)
        self.tb.flush()
        if self.bar is not None:
            self.bar.update(max(env_steps - self.last_env_steps, 0))
            ret = row.get("episode_return")
            self.bar.set_postfix_str(f"sps={sps or 0:,.0f} return={'-' if ret is None else f'{ret:.2f}'}")
        self.last_env_steps = max(self.last_env_steps, env_steps)

    def timings(self) -> dict:
        """Time to the first report after training started, steady throughput after it, compile estimate."""
        out = {"time_to_first_progress_s": None, "env_steps_per_s_steady": None, "compile_time_s": None}
        if not self.calls:
            return out
        (t1, s1), (tn, sn) = self.calls[0], self.calls[-1]
        out["time_to_first_progress_s"] = t1 - self.t0
        if len(self.calls) > 1 and tn > t1:
            steady = (sn - s1) / (tn - t1)
            out["env_steps_per_s_steady"] = steady
            out["compile_time_s"] = max((t1 - self.t0) - (s1 - self.start_env_steps) / steady, 0.0)
        return out

    def close(self):
        if self.bar is not None:
            self.bar.close()
        self.tb.close()


# ----------------------------------------------------------------------------------- run ---

def _log(msg: str) -> None:
    print(f"[op3mjx.train] {msg}", file=sys.stderr, flush=True)


def run(config: RunConfig, progress: bool = True, argv: list[str] | None = None) -> dict:
    """Trains, evaluates and writes `config.out_dir` (see the module docstring); returns the summary ({} in the
    processes other than 0 of a multi-process run, which stop after training).

    Raises RunConfigError (bad input, out-dir conflict) before anything is built or compiled, and the algos
    loop's CheckpointError / CheckpointMismatchError for a corrupt / mismatched checkpoint on resume.
    """
    plan = validate(config)
    cfg = plan.config
    out = Path(cfg.out_dir)
    state = _inspect_out_dir(plan)
    if state.complete_summary is not None:
        _log(f"{out} already holds this run, complete ({SUMMARY_FILE}); nothing to do")
        return state.complete_summary

    import jax
    from op3mjx import rollout

    t_start = time.time()
    try:
        environment = env_lib.OP3Env(plan.env_config)  # builds the MuJoCo model; nothing compiled yet
    except ValueError as e:
        raise RunConfigError(f"invalid environment settings: {e}") from e
    obs_size, action_size = int(environment.observation_size), int(environment.action_size)
    out.mkdir(parents=True, exist_ok=True)
    for p in run_io.remove_stale_tmp_files(out):  # a killed run's half-written files
        _log(f"removed {p}, left by a killed writer")
    resuming = state.start_update > 0
    env_info = provenance.environment_info()
    sessions = list((state.previous or {}).get("sessions", []))
    session = len(sessions)
    sessions.append({"started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "resumed_from_update": state.start_update,
                     "resumed_from_env_steps": state.start_env_steps, "argv": argv, **env_info})
    run_io.write_json(out / CONFIG_FILE, {
        "format": FORMAT,
        "run_config": cfg,
        "cli": "python -m op3mjx.train " + shlex.join(to_argv(dataclasses.replace(cfg, resume=False))),
        "identity": _identity(plan),
        "resolved": {"algo_config": plan.algo_config, "env_config": plan.env_config, "network": plan.network},
        "derived": {"observation_size": obs_size, "action_size": action_size,
                    "steps_per_update": plan.steps_per_update, "total_updates": plan.total_updates,
                    "planned_env_steps": plan.planned_env_steps,
                    "physics_steps_per_env_step": PHYSICS_STEPS_PER_ENV_STEP, "num_devices": plan.num_devices,
                    "checkpoint_dir": CHECKPOINT_SUBDIR if cfg.algo in LOOP_ALGOS else None},
        "sessions": sessions,
        **env_info,
    })
    if (out / SUMMARY_FILE).exists():  # its presence means "finished": not any more (run extended)
        os.replace(out / SUMMARY_FILE, out / PREVIOUS_SUMMARY_FILE)

    rows: list[dict] = []
    if state.previous is not None and (out / METRICS_FILE).is_file():
        rows = [r for r in run_io.read_csv(out / METRICS_FILE)
                if r.get("env_steps") and int(r["env_steps"]) <= state.start_env_steps]
    run_io.write_csv(out / METRICS_FILE, METRIC_COLUMNS, rows)
    if resuming:
        _log(f"resuming {out} from update {state.start_update} ({state.start_env_steps} env steps)")

    t_train = time.time()
    reporter = _Reporter(plan, out, session, rows, state.start_env_steps, t_train, progress,
                         tb_purge_step=state.start_env_steps + 1 if state.previous is not None else None)
    entry = ALGORITHMS[cfg.algo]
    kwargs = dict(num_envs=cfg.num_envs, episode_length=cfg.episode_steps, seed=cfg.seed, config=plan.algo_config,
                  network_factory=network_factory(plan.network),
                  normalize_observations=plan.network.normalize_observations, progress_fn=reporter,
                  deterministic_eval=True, randomization_fn=randomization_fn(environment))
    if cfg.algo in LOOP_ALGOS:
        kwargs.update(num_evals=cfg.num_evals, run_evals=cfg.train_eval_envs > 0,
                      num_eval_envs=max(cfg.train_eval_envs, 1), checkpoint_dir=str(out / CHECKPOINT_SUBDIR),
                      portable_checkpoint_dir=str(out / PORTABLE_CHECKPOINT_SUBDIR),
                      checkpoint_every=cfg.checkpoint_every, resume=True, max_to_keep=MAX_CHECKPOINTS,
                      time_budget_s=cfg.time_budget_s, init_std=cfg.init_std, init_mean_action=cfg.init_action,
                      freeze_normalizer=cfg.freeze_normalizer)
        if cfg.init_from is not None and not resuming:
            warm = load_run(cfg.init_from)
            kwargs["init_params"] = warm.params
            if warm.env_config.sim != plan.env_config.sim:
                _log(f"note: {cfg.init_from} was trained in other physics ({_sim_changes(warm.env_config.sim, plan.env_config.sim)}); "
                     "to train in its physics, --set env.sim.FIELD=VALUE")
        if not resuming and (cfg.init_from is not None or cfg.init_std is not None or cfg.init_action is not None):
            start = "a fresh policy" if cfg.init_from is None else f"warm start from {cfg.init_from}"
            if cfg.init_action is not None:
                start += f" at the constant mean action {list(cfg.init_action)}"
            _log(start + ("" if cfg.init_std is None else f", exploration std {cfg.init_std}"))
    else:
        if cfg.checkpoint_every is not None:
            _log("ppo_brax does not checkpoint (no exact resume): --checkpoint-every is ignored")
        kwargs.update(num_evals=plan.brax_num_evals, num_eval_envs=cfg.train_eval_envs or cfg.eval_episodes)
    try:
        make_policy, params, final_metrics = entry.train(training_env(environment), cfg.timesteps, **kwargs)
    finally:
        reporter.close()
    train_time = time.time() - t_train
    if jax.process_index() > 0:  # several processes: process 0 alone exports, evaluates, writes the summary
        return {}
    env_steps = int(final_metrics.get("env_steps", reporter.last_env_steps)) if cfg.algo in LOOP_ALGOS \
        else reporter.last_env_steps
    params = jax.device_get(params)

    # trained params + what rebuilds the policy
    write_params(out, params, cfg.algo, env_steps, plan.network, plan.env_config, obs_size, action_size)
    policy = make_policy(params, deterministic=True)
    probe_obs = np.clip(np.random.default_rng(0).normal(size=(8, obs_size)), -plan.env_config.obs_clip,
                        plan.env_config.obs_clip).astype(np.float32)
    buf = io.BytesIO()
    np.savez(buf, obs=probe_obs, actions=policy_actions(policy, probe_obs))
    run_io.atomic_write_bytes(out / POLICY_CHECK_FILE, buf.getvalue())

    # final deterministic evaluation on held episodes
    t_eval = time.time()
    # the weights as an argument, not constants: runs with the same env and policy network (other algorithms,
    # seeds, a resumed run) share one compiled evaluation through the persistent compile cache
    result = rollout.evaluate(environment, deterministic_policy(make_policy), num_episodes=cfg.eval_episodes,
                              seed=cfg.eval_seed, record_episodes=1, params=(params[0], params[1]))
    eval_summary = result.summary()
    eval_time = time.time() - t_eval
    run_io.atomic_write_bytes(out / EVAL_RECORD_FILE, result.episode_record_npz())

    trained = env_steps - state.start_env_steps
    timings = reporter.timings()
    steady = timings.pop("env_steps_per_s_steady")
    summary = {
        "format": FORMAT, "completed_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "algo": cfg.algo, "preprocess": cfg.preprocess, "terrain": cfg.terrain, "num_envs": cfg.num_envs,
        "seed": cfg.seed, "requested_timesteps": cfg.timesteps, "env_steps": env_steps,
        "time_budget_s": cfg.time_budget_s,
        "init_from": cfg.init_from,
        "stopped_by_time_budget": bool(final_metrics.get("stopped_by_time_budget", False)),
        "physics_steps": env_steps * PHYSICS_STEPS_PER_ENV_STEP, "updates": env_steps // plan.steps_per_update,
        "sessions": session + 1, "resumed_from_env_steps": state.start_env_steps,
        "env_steps_this_session": trained,
        "training_time_s": train_time,
        "training_time_total_s": training_time_over_sessions(rows, session, train_time),
        "env_steps_per_s": trained / train_time if train_time > 0 else None,
        "physics_steps_per_s": trained * PHYSICS_STEPS_PER_ENV_STEP / train_time if train_time > 0 else None,
        "env_steps_per_s_steady": steady,
        "physics_steps_per_s_steady": None if steady is None else steady * PHYSICS_STEPS_PER_ENV_STEP,
        **timings,
        "setup_time_s": t_train - t_start, "eval_time_s": eval_time, "total_time_s": time.time() - t_start,
        "final_train_metrics": {k: v if v is None or isinstance(v, (int, float)) else _finite(v)
                                for k, v in (rows[-1] if rows else {}).items()
                                if k not in ("session", "timestamp", "source")},
        "eval": eval_summary, "eval_episodes": cfg.eval_episodes, "eval_seed": cfg.eval_seed,
        "device": env_info["device"],
    }
    summary = run_io.jsonable(summary)
    _write_final_tb(out, eval_summary, env_steps)
    run_io.write_json(out / SUMMARY_FILE, summary)
    return summary


def _write_final_tb(out: Path, eval_summary: dict, env_steps: int) -> None:
    from tensorboardX import SummaryWriter
    w = SummaryWriter(logdir=str(out / TB_DIR))
    for k, v in eval_summary.items():
        if _finite(v) is not None:
            w.add_scalar(f"final_eval/{k}", float(v), env_steps)
    w.close()


# ----------------------------------------------------------------------------------- CLI ---

def _list_keys(algo: str, preprocess: str) -> str:
    def fmt(rows):
        return "\n".join(f"  {k:<42} {type_name(t) or t!s:<28} default {d!r}" for k, t, d in rows)
    pre_cls = preprocessor_class(preprocess)
    lines = [f"algorithm {algo} ({ALGORITHMS[algo].config_cls.__name__}):", fmt(field_keys(ALGORITHMS[algo].config_cls)),
             "environment (EnvConfig):",
             fmt([r for r in field_keys(env_lib.EnvConfig, "env.") if r[0][4:] not in ENV_FLAG_FIELDS
                  and r[0] != "env.preprocess_params"]),
             f"preprocessing {preprocess} ({pre_cls.__name__}):",
             fmt([r for r in field_keys(pre_cls, "env.preprocess_params.") if r[0].split(".")[-1] != "family"]),
             "network (NetworkConfig):", fmt(field_keys(NetworkConfig, "net."))]
    return "\n".join(lines)


def _action_values(text: str) -> tuple[float, ...]:
    """--start-at-action's comma-separated numbers (range and count are checked with the rest of the config)."""
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m op3mjx.train", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train one RL algorithm on the OP3 gait-adjustment env, evaluate it, write a run dir.",
        epilog="Run dir: config.json, metrics.csv, tb/, checkpoints/, params.msgpack, policy.json, "
               "policy_check.npz, eval_record.npz, summary.json (last, only when complete). Exit code 2: bad "
               "input, out-dir conflict, corrupt or mismatched checkpoint.")
    p.add_argument("--algo", default="ppo", choices=tuple(ALGORITHMS), help="algorithm (default ppo)")
    p.add_argument("--preprocess", default="wavelet", choices=preprocess_lib.PREPROCESSINGS,
                   help="accelerometer-window preprocessing (default wavelet)")
    p.add_argument("--terrain", default="paper", choices=tuple(scene.TERRAIN_PRESETS), help="terrain preset")
    p.add_argument("--num-envs", type=int, default=2048, help="parallel envs (divisible by the device count)")
    p.add_argument("--timesteps", type=int, help="env steps (gait steps) to train; rounded up to whole updates")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="run directory")
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its latest checkpoint (starts fresh if it has none)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a hyperparameter: KEY (algo config), env.KEY (EnvConfig), net.KEY "
                        "(NetworkConfig); repeatable; see --list-keys")
    p.add_argument("--episode-steps", type=int, default=env_lib.EnvConfig.episode_steps,
                   help="episode time limit in gait steps (0.3 s each)")
    p.add_argument("--eval-episodes", type=int, default=16, help="episodes of the final deterministic eval")
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED, help="seed of the final eval's episodes")
    p.add_argument("--checkpoint-every", type=int, default=None,
                   help="checkpoint every K updates (default: at each progress point)")
    p.add_argument("--num-evals", type=int, default=20, help="progress points (reports/evals) over training")
    p.add_argument("--train-eval-envs", type=int, default=0,
                   help="envs of brax's evaluator at each progress point (0: off; ppo_brax always evaluates)")
    p.add_argument("--time-budget", type=float, default=None, metavar="SECONDS",
                   help="stop training after SECONDS of wall-clock (compile included), then evaluate and save "
                        "as usual; --resume continues it (not for ppo_brax)")
    p.add_argument("--init-from", default=None, metavar="RUN_DIR",
                   help="start from the trained params of this finished run (same network and observation "
                        "size; e.g. a curriculum stage); not for ppo_brax")
    p.add_argument("--init-std", type=float, default=None, metavar="STD",
                   help="start exploring with this pre-tanh action std in every state, from a fresh init or "
                        "--init-from (default: the warm start's own, a fresh init's ~0.69); not for ppo_brax")
    p.add_argument("--freeze-normalizer", action="store_true",
                   help="keep the starting observation normaliser (a warm start's) instead of updating it on "
                        "the rollouts; for fine-tuning a clone; not for ppo_brax")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--start-at-default-gait", action="store_true",
                       help="a fresh policy starts at mean action 0 in every state (the default gait) and learns "
                            "adjustments from there; not with --init-from or ppo_brax")
    start.add_argument("--start-at-action", type=_action_values, default=None, metavar="A1,...,A6",
                       help="like --start-at-default-gait, at this constant mean action (policy units in (-1, 1), "
                            f"in the order {', '.join(gait.POLICY_PARAM_NAMES)}; e.g. a gait found by search)")
    p.add_argument("--randomize", action="store_true",
                   help="per-env domain randomisation (op3mjx.randomize; ranges: --set env.randomization.<field>)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--list-keys", action="store_true", help="list every --set key of --algo and exit")
    distributed.add_arguments(p)
    return p


def config_from_args(args: argparse.Namespace) -> RunConfig:
    algo, env, net = [], [], []
    for item in args.overrides:
        if "=" not in item:
            raise RunConfigError(f"--set needs KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        key = key.strip()
        if key.startswith("env."):
            env.append((key[4:], value))
        elif key.startswith("net."):
            net.append((key[4:], value))
        else:
            algo.append((key[5:] if key.startswith("algo.") else key, value))
    return RunConfig(algo=args.algo, preprocess=args.preprocess, terrain=args.terrain, num_envs=args.num_envs,
                     timesteps=args.timesteps, seed=args.seed, out_dir=args.out, resume=args.resume,
                     algo_overrides=tuple(algo), env_overrides=tuple(env), net_overrides=tuple(net),
                     episode_steps=args.episode_steps, eval_episodes=args.eval_episodes,
                     checkpoint_every=args.checkpoint_every, num_evals=args.num_evals,
                     train_eval_envs=args.train_eval_envs, eval_seed=args.eval_seed, randomize=args.randomize,
                     time_budget_s=args.time_budget, init_from=args.init_from, init_std=args.init_std,
                     freeze_normalizer=args.freeze_normalizer,
                     init_action=(0.0,) * len(gait.POLICY_PARAM_NAMES) if args.start_at_default_gait
                     else args.start_at_action)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.list_keys:
        print(_list_keys(args.algo, args.preprocess))
        return 0
    missing = [flag for flag, v in (("--timesteps", args.timesteps), ("--out", args.out)) if v is None]
    if missing:
        parser.error(f"the following arguments are required: {', '.join(missing)}")
    try:
        processes = distributed.initialize(distributed.from_args(args))  # before any other jax computation
        if processes["process_count"] > 1:
            _log(f"process {processes['process_index']} of {processes['process_count']}: devices "
                 f"{', '.join(processes['local_devices'])} of {processes['global_device_count']}")
            if args.algo not in LOOP_ALGOS:
                raise RunConfigError(f"--algo {args.algo} runs in one process; several processes train "
                                     f"{', '.join(LOOP_ALGOS)}")
        if processes["process_index"] > 0:  # process 0 writes --out; this one trains in a scratch dir
            with tempfile.TemporaryDirectory(prefix="op3mjx_train_process_") as scratch:
                run(dataclasses.replace(config_from_args(args), out_dir=scratch), progress=False, argv=argv)
            return 0
        summary = run(config_from_args(args), progress=not args.no_progress, argv=argv)
    except (RunConfigError, CheckpointError, CheckpointMismatchError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    ev = summary["eval"]
    print(f"done: {args.out}: {summary['env_steps']} env steps in {summary['training_time_s']:.1f} s; eval "
          f"success {ev['success_rate']:.2f}, return {ev['mean_return']:.2f}, distance {ev['mean_distance_m']:.3f} m"
          + (f" (stopped by --time-budget {summary['time_budget_s']:g} s; --resume continues it)"
             if summary.get("stopped_by_time_budget") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
