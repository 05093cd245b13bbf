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
    summary.json       written last, only when the run completed: timings, throughput, final eval (on
                       `eval_terrain`, the --terrain's own course, also for --course runs; summaries
                       without that key, from before it, evaluated a --course run on drawn courses)

Several processes (one per host, `op3mjx.distributed`, docs/cluster.md) train one run: `--num-envs` is their
total, and process 0 alone writes `--out` (the others train in a scratch directory that is removed).

Every JSON/CSV/params file is written atomically (tmp + os.replace). Units: one env step = one gait step =
128 physics steps (`PHYSICS_STEPS_PER_ENV_STEP`). The run dir's file names, identity and resume checks live
in `op3mjx.run_dir`; metrics.csv, TensorBoard and the progress bar in `op3mjx.reporter`.

Exit codes: 0 done; 1 training diverged (a non-finite loss or parameter: the run stops at that update, keeps
its last checkpoint and writes no summary); 2 bad input (NaN or infinite settings included), out-dir
conflict, no readable or a mismatched checkpoint (message on stderr). `--resume` continues from the newest
readable checkpoint, with a warning naming any unreadable newer one and the updates lost; a metrics.csv
row cut short is repaired (its lost cells empty) with a warning.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import io
import os
import shlex
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from op3mjx import env as env_lib
from op3mjx import preprocess as preprocess_lib
from op3mjx import distributed, gait, provenance, run_io, scene
from op3mjx.algos import ALGORITHMS, CheckpointError, CheckpointMismatchError, loop
from op3mjx.algos.loop import LoopConfig, NonFiniteTrainingError
from op3mjx.brax_env import randomization_fn, training_env
from op3mjx.networks import (FORMAT, NetworkConfig, deterministic_policy, load_run, network_factory,
                             policy_actions, write_params)
from op3mjx.reporter import (METRIC_COLUMNS, PHYSICS_STEPS_PER_ENV_STEP, Reporter, finite,
                             training_time_over_sessions, write_final_tb)
from op3mjx.run_config import (ENV_FLAG_FIELDS, EVAL_SEED, LOOP_ALGOS, Plan, RunConfig, preprocessor_class, to_argv,
                               validate)
from op3mjx.run_dir import (CHECKPOINT_SUBDIR, CONFIG_FILE, EVAL_RECORD_FILE, METRICS_FILE, POLICY_CHECK_FILE,
                            PORTABLE_CHECKPOINT_SUBDIR, PREVIOUS_SUMMARY_FILE, SUMMARY_FILE, inspect_out_dir,
                            run_identity, sim_changes)
from op3mjx.typed_config import RunConfigError, field_keys, finite_float, finite_floats, type_name

MAX_CHECKPOINTS = 3


# ----------------------------------------------------------------------------------- run ---

def _log(msg: str) -> None:
    print(f"[op3mjx.train] {msg}", file=sys.stderr, flush=True)


def loop_config(plan: Plan, out: Path) -> LoopConfig:
    """The shared loop's settings of a validated run (ppo / a2c / trpo) writing to the run dir `out`."""
    cfg = plan.config
    return LoopConfig(
        num_timesteps=cfg.timesteps, num_envs=cfg.num_envs, episode_length=cfg.episode_steps, seed=cfg.seed,
        algorithm=cfg.algo, algo_config=plan.algo_config, normalize_observations=plan.network.normalize_observations,
        freeze_normalizer=cfg.freeze_normalizer, num_evals=cfg.num_evals, num_eval_envs=max(cfg.train_eval_envs, 1),
        deterministic_eval=True, run_evals=cfg.train_eval_envs > 0, checkpoint_dir=str(out / CHECKPOINT_SUBDIR),
        checkpoint_every=cfg.checkpoint_every, resume=True, portable_checkpoint_dir=str(out / PORTABLE_CHECKPOINT_SUBDIR),
        max_to_keep=MAX_CHECKPOINTS, time_budget_s=cfg.time_budget_s, init_std=cfg.init_std,
        init_mean_action=cfg.init_action)


def reference_env(plan: Plan) -> env_lib.OP3Env:
    """The env on the --terrain's own course (e.g. `paper_x4`, whose success is the headline): what the final
    evaluation walks, and a `--course` run's progress evaluator, while its training rows report the drawn
    courses. Without `--course` it is the training env's config."""
    return env_lib.OP3Env(dataclasses.replace(plan.env_config, course=None))


def reference_course_env(plan: Plan, train_eval_envs: int):
    """The progress evaluator's env of a `--course` run (`reference_env`, wrapped for training); None (the
    training env itself) without courses or evaluator."""
    if plan.env_config.course is None or train_eval_envs <= 0:
        return None
    return training_env(reference_env(plan))


def run(config: RunConfig, progress: bool = True, argv: list[str] | None = None) -> dict:
    """Trains, evaluates and writes `config.out_dir` (see the module docstring); returns the summary ({} in the
    processes other than 0 of a multi-process run, which stop after training).

    Raises RunConfigError (bad input, out-dir conflict) before anything is built or compiled, and the algos
    loop's CheckpointError / CheckpointMismatchError for a corrupt / mismatched checkpoint on resume.
    """
    plan = validate(config)
    cfg = plan.config
    out = Path(cfg.out_dir)
    state = inspect_out_dir(plan)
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
        "identity": run_identity(plan),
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
        stored, repairs = run_io.read_csv_checked(out / METRICS_FILE)
        kept = [r.get("env_steps", "").isdigit() and int(r["env_steps"]) <= state.start_env_steps for r in stored]
        for index, what in repairs:
            fate = ("" if index is None else "; kept so (its update is before the checkpoint, not redone)"
                    if kept[index] else "; dropped: this session logs that update again")
            _log(f"warning: {out / METRICS_FILE} was damaged: {what}{fate}")
        rows = [r for r, keep in zip(stored, kept) if keep]
    run_io.write_csv(out / METRICS_FILE, METRIC_COLUMNS, rows)
    if resuming:
        _log(f"resuming {out} from update {state.start_update} ({state.start_env_steps} env steps)")

    t_train = time.time()
    reporter = Reporter(plan, out, session, rows, state.start_env_steps, t_train, progress,
                         tb_purge_step=state.start_env_steps + 1 if state.previous is not None else None)
    common = dict(network_factory=network_factory(plan.network), randomization_fn=randomization_fn(environment),
                  progress_fn=reporter, eval_env=reference_course_env(plan, cfg.train_eval_envs))
    if cfg.algo in LOOP_ALGOS:
        init_params = None
        if cfg.init_from is not None and not resuming:
            warm = load_run(cfg.init_from)
            init_params = warm.params
            if warm.env_config.sim != plan.env_config.sim:
                _log(f"note: {cfg.init_from} was trained in other physics ({sim_changes(warm.env_config.sim, plan.env_config.sim)}); "
                     "to train in its physics, --set env.sim.FIELD=VALUE")
        if not resuming and (cfg.init_from is not None or cfg.init_std is not None or cfg.init_action is not None):
            start = "a fresh policy" if cfg.init_from is None else f"warm start from {cfg.init_from}"
            if cfg.init_action is not None:
                start += f" at the constant mean action {list(cfg.init_action)}"
            _log(start + ("" if cfg.init_std is None else f", exploration std {cfg.init_std}"))
        train_loop = functools.partial(loop.train, training_env(environment), loop_config(plan, out),
                                       init_params=init_params, **common)
    else:
        if cfg.checkpoint_every is not None:
            _log("ppo_brax does not checkpoint (no exact resume): --checkpoint-every is ignored")
        train_loop = functools.partial(
            ALGORITHMS[cfg.algo].train, training_env(environment), cfg.timesteps, num_envs=cfg.num_envs,
            episode_length=cfg.episode_steps, seed=cfg.seed, config=plan.algo_config,
            normalize_observations=plan.network.normalize_observations, deterministic_eval=True,
            num_evals=plan.brax_num_evals, num_eval_envs=cfg.train_eval_envs or cfg.eval_episodes, **common)
    try:
        make_policy, params, final_metrics = train_loop()
    finally:
        reporter.close()
    train_time = time.time() - t_train
    if jax.process_index() > 0:  # several processes: process 0 alone exports, evaluates, writes the summary
        return {}
    env_steps = int(final_metrics.get("env_steps", reporter.last_env_steps)) if cfg.algo in LOOP_ALGOS \
        else reporter.last_env_steps
    params = jax.device_get(params)
    nonfinite = sum(int(np.sum(~np.isfinite(x))) for x in map(np.asarray, jax.tree_util.tree_leaves(params))
                    if np.issubdtype(x.dtype, np.floating))
    if nonfinite:  # ppo_brax (our loops stop at the first such update): nothing is written
        raise NonFiniteTrainingError(f"training diverged: {nonfinite} trained parameter values are not finite; "
                                     "no params, evaluation, summary or export are written")

    # trained params + what rebuilds the policy
    write_params(out, params, cfg.algo, env_steps, plan.network, plan.env_config, obs_size, action_size)
    policy = make_policy(params, deterministic=True)
    probe_obs = np.clip(np.random.default_rng(0).normal(size=(8, obs_size)), -plan.env_config.obs_clip,
                        plan.env_config.obs_clip).astype(np.float32)
    buf = io.BytesIO()
    np.savez(buf, obs=probe_obs, actions=policy_actions(policy, probe_obs))
    run_io.atomic_write_bytes(out / POLICY_CHECK_FILE, buf.getvalue())

    # final deterministic evaluation on held episodes of the --terrain's own course (with --course too)
    t_eval = time.time()
    eval_env = environment if plan.env_config.course is None else reference_env(plan)
    # the weights as an argument, not constants: runs with the same env and policy network (other algorithms,
    # seeds, a resumed run) share one compiled evaluation through the persistent compile cache
    result = rollout.evaluate(eval_env, deterministic_policy(make_policy), num_episodes=cfg.eval_episodes,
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
        "final_train_metrics": {k: v if v is None or isinstance(v, (int, float)) else finite(v)
                                for k, v in (rows[-1] if rows else {}).items()
                                if k not in ("session", "timestamp", "source")},
        "eval": eval_summary, "eval_terrain": cfg.terrain, "eval_episodes": cfg.eval_episodes,
        "eval_seed": cfg.eval_seed,
        "device": env_info["device"],
    }
    summary = run_io.jsonable(summary)
    write_final_tb(out, eval_summary, env_steps)
    run_io.write_json(out / SUMMARY_FILE, summary)
    return summary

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


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m op3mjx.train", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Train one RL algorithm on the OP3 gait-adjustment env, evaluate it, write a run dir.",
        epilog="Run dir: config.json, metrics.csv, tb/, checkpoints/, params.msgpack, policy.json, "
               "policy_check.npz, eval_record.npz, summary.json (last, only when complete). Exit code 2: bad "
               "input, out-dir conflict, no readable or a mismatched checkpoint; 1: training diverged (non-finite).")
    p.add_argument("--algo", default="ppo", choices=tuple(ALGORITHMS), help="algorithm (default ppo)")
    p.add_argument("--preprocess", default="wavelet", choices=preprocess_lib.PREPROCESSINGS,
                   help="accelerometer-window preprocessing (default wavelet)")
    p.add_argument("--terrain", default="paper", choices=tuple(scene.TERRAIN_PRESETS), help="terrain preset")
    p.add_argument("--num-envs", type=int, default=4096, help="parallel envs (divisible by the device count)")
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
                   help="envs of brax's evaluator at each progress point (0: off; ppo_brax always evaluates); "
                        "with --course it walks the --terrain's own course (eval_success_rate in metrics.csv)")
    p.add_argument("--time-budget", type=finite_float, default=None, metavar="SECONDS",
                   help="stop training after SECONDS of wall-clock (compile included), then evaluate and save "
                        "as usual; --resume continues it (not for ppo_brax)")
    p.add_argument("--init-from", default=None, metavar="RUN_DIR",
                   help="start from the trained params of this finished run (same network and observation "
                        "size; e.g. a curriculum stage); not for ppo_brax")
    p.add_argument("--init-std", type=finite_float, default=None, metavar="STD",
                   help="start exploring with this pre-tanh action std in every state, from a fresh init or "
                        "--init-from (default: the warm start's own, a fresh init's ~0.69); not for ppo_brax")
    p.add_argument("--freeze-normalizer", action="store_true",
                   help="keep the starting observation normaliser (a warm start's) instead of updating it on "
                        "the rollouts; for fine-tuning a clone; not for ppo_brax")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--start-at-default-gait", action="store_true",
                       help="a fresh policy starts at mean action 0 in every state (the default gait) and learns "
                            "adjustments from there; not with --init-from or ppo_brax")
    start.add_argument("--start-at-action", type=finite_floats, default=None, metavar="A1,...,A6",
                       help="like --start-at-default-gait, at this constant mean action (policy units in (-1, 1), "
                            f"in the order {', '.join(gait.POLICY_PARAM_NAMES)}; e.g. a gait found by search)")
    p.add_argument("--randomize", action="store_true",
                   help="per-env domain randomisation (op3mjx.randomize; ranges: --set env.randomization.<field>)")
    p.add_argument("--course", action="store_true",
                   help="a new staircase every episode (op3mjx.course: first edge, depths, heights, platform count; "
                        "ranges and curriculum: --set env.course.<field>); --terrain gives width, margin, friction")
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
                     course=args.course,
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
    except NonFiniteTrainingError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    ev = summary["eval"]
    print(f"done: {args.out}: {summary['env_steps']} env steps in {summary['training_time_s']:.1f} s; eval on "
          f"{summary['eval_terrain']}: success {ev['success_rate']:.2f}, return {ev['mean_return']:.2f}, "
          f"distance {ev['mean_distance_m']:.3f} m"
          + (f" (stopped by --time-budget {summary['time_budget_s']:g} s; --resume continues it)"
             if summary.get("stopped_by_time_budget") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
