"""A warm start for PPO on a staircase: the oracle's clock-timed gait schedule, cloned into the policy network.

On `paper_x4` the open-loop gait falls at the first edge. The oracle search (`experiments/oracle_gait_search.py`)
found a schedule that climbs on the first three gait steps and cruises after them. This script rolls that
schedule out in the MJX env (with exploration noise in half of the envs), fits the training networks to it
(`op3mjx.imitate`), evaluates the clone on the held evaluation episodes, and writes a run dir to start PPO from:

    python -m experiments.warm_start --dagger-rounds 3 --out runs/clone_paper_x4
    python -m op3mjx.train --algo ppo --terrain paper_x4 --set env.observe_gait_step=true \\
        --init-from runs/clone_paper_x4 --num-envs 4096 --timesteps 3000000 --out runs/ppo_warm

(~4-15 min on 2 CPU cores; `results/warm_start/paper_x4/` is the same made in the earlier default physics,
`--sim iterations=2,eulerdamp=1`; measured results: docs/log.md.)

With several `--terrain` the teacher rolls out `--num-envs` episodes on each and one clone is fitted to all
of them; a staircase-aware schedule (`results/oracle_gait_search/flat_and_paper_x4.json`) climbs harder on
its stair steps only where the terrain has up-steps, so the clone must tell the terrain from the window:

    python -m experiments.warm_start --schedule results/oracle_gait_search/flat_and_paper_x4.json \
        --terrain paper_x4 flat --num-envs 32 --out results/warm_start/flat_and_paper_x4

The run dir holds the networks of `op3mjx.train`'s defaults and the env config of the clone (the clock
observed; the first terrain's); a PPO run with another network or observation size refuses it.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax
from brax.training.agents.ppo import networks as ppo_networks

from experiments import oracle_gait_search
from op3mjx import deploy, env as env_lib, imitate, networks, rollout, run_config, scene
from op3mjx.preprocess import PREPROCESSINGS

REPO = Path(__file__).resolve().parent.parent
DEFAULT_SCHEDULE = REPO / "results" / "oracle_gait_search" / "paper_x4.json"


def _repo_relative(path: str) -> str:
    resolved = Path(path).resolve()
    return str(resolved.relative_to(REPO)) if resolved.is_relative_to(REPO) else str(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--schedule", default=str(DEFAULT_SCHEDULE), help="results file of oracle_gait_search")
    p.add_argument("--terrain", nargs="+", default=["paper_x4"], choices=tuple(scene.TERRAIN_PRESETS),
                   help="one or more terrains: --num-envs teacher episodes on each (a staircase-aware schedule "
                   "climbs harder where there are up-steps); the run dir keeps the first one's env config")
    p.add_argument("--preprocess", default="wavelet", choices=PREPROCESSINGS)
    p.add_argument("--num-envs", type=int, default=64, help="teacher rollouts (one episode each; on a small CPU "
                   "keep it <= 64: larger MJX batches hung there, see README 'Known problems')")
    p.add_argument("--noise-std", type=float, default=0.3, help="pre-tanh action noise in the noisy envs")
    p.add_argument("--noisy-fraction", type=float, default=0.5, help="share of envs that act with noise")
    p.add_argument("--init-std", type=float, default=0.3, help="the clone's pre-tanh action std")
    p.add_argument("--epochs", type=int, default=2000, help="full-batch Adam steps per network")
    p.add_argument("--learning-rate", type=float, default=1e-3)
    p.add_argument("--discount", type=float, default=0.99, help="for the value targets (PPO's discount)")
    p.add_argument("--dagger-rounds", type=int, default=1, help="rounds that roll out the last clone (with "
                   "the same noise) and add its states, labelled by the teacher, before refitting (DAgger)")
    p.add_argument("--eval-episodes", type=int, default=32, help="held episodes for the clone and teacher (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim", default="", help="physics: SimConfig overrides of the env's default, e.g. "
                   "iterations=2,eulerdamp=1 (kept in the run dir's env config; op3mjx.train --init-from says when it trains in other physics)")
    p.add_argument("--out", required=True, help="run dir to write (policy.json, params.msgpack, warm_start.json)")
    args = p.parse_args(argv)
    if args.num_envs < 1 or args.eval_episodes < 0 or args.dagger_rounds < 0:
        p.error("--num-envs must be >= 1, --eval-episodes and --dagger-rounds >= 0")
    try:
        sim = scene.sim_config_from_overrides(args.sim)
    except ValueError as err:
        p.error(f"--sim: {err}")
    network = networks.NetworkConfig()
    terrains = list(dict.fromkeys(args.terrain))
    configs = [env_lib.EnvConfig(terrain=t, preprocess=args.preprocess, observe_gait_step=True, sim=sim)
               for t in terrains]
    try:
        schedule = oracle_gait_search.load_step_schedule(args.schedule)
        gait_policy = deploy.Policy.load(oracle_gait_search.POLICY_DIR)
        teachers = [oracle_gait_search.step_schedule_teacher(gait_policy, c, schedule) for c in configs]
    except (OSError, ValueError, KeyError, IndexError, TypeError) as err:
        sys.exit(f"warm_start: --schedule {args.schedule}: {err}")
    envs = [env_lib.OP3Env(c) for c in configs]
    make_policy = networks.deterministic_policy(ppo_networks.make_inference_fn(
        networks.build_networks(network, envs[0].observation_size, envs[0].action_size)))
    t0, demos, behaviour, rounds = time.time(), None, None, []
    for k in range(1 + args.dagger_rounds):  # round 0 follows the teacher, later ones the last clone
        for terrain, env, teacher in zip(terrains, envs, teachers):
            new = imitate.collect_demonstrations(env, teacher, args.num_envs, args.noise_std, args.noisy_fraction,
                                                 args.discount, args.seed + k, behaviour=behaviour)
            demos = new if demos is None else demos + new
            rounds.append({"round": k, "terrain": terrain, "collected_by": "teacher" if k == 0 else "clone",
                           "samples": len(new.obs), "episodes": new.episodes, "crossed": new.successes})
        params, fit = imitate.fit_warm_start(demos, network, args.init_std, args.epochs, args.learning_rate,
                                             args.seed)
        clone = (params[0], params[1])
        behaviour = lambda obs, key, clone=clone: make_policy(clone, obs, key)[0]  # noqa: E731
        rounds[-1].update(fit=fit, seconds=time.time() - t0)
        collected = ", ".join(f"{r['terrain']} {r['samples']} samples ({r['crossed']}/{r['episodes']} crossed)"
                              for r in rounds[-len(terrains):])
        print(f"round {k}, by the {rounds[-1]['collected_by']}: {collected}; fit on {len(demos.obs)}: mean "
              f"|action error| {fit['mean_action_error']:.3f} ({time.time() - t0:.0f} s)", flush=True)

    evaluation = {}
    evaluated = list(zip(terrains, envs, teachers)) if args.eval_episodes else []
    for terrain, env, teacher in evaluated:
        for name, policy, kw in (("clone", make_policy, {"params": (params[0], params[1])}),
                                 ("teacher", teacher, {})):
            result = rollout.evaluate(env, policy, num_episodes=args.eval_episodes, seed=run_config.EVAL_SEED, **kw)
            key = name if len(terrains) == 1 else f"{name}_{terrain}"
            evaluation[key] = result.summary()
            print(f"{key}: success {evaluation[key]['success_rate']:.3f}, distance "
                  f"{evaluation[key]['mean_distance_m']:.2f} m, return {evaluation[key]['mean_return']:.1f}",
                  flush=True)

    info = {"what": "behaviour clone of the oracle's clock-timed gait schedule (experiments/warm_start.py)",
            "argv": sys.argv[1:] if argv is None else argv, "schedule_file": _repo_relative(args.schedule), "schedule": schedule,
            "terrain": terrains[0] if len(terrains) == 1 else terrains, "preprocess": args.preprocess, "num_envs": args.num_envs,
            "noise_std": args.noise_std, "noisy_fraction": args.noisy_fraction, "init_std": args.init_std,
            "epochs": args.epochs, "learning_rate": args.learning_rate, "discount": args.discount,
            "dagger_rounds": args.dagger_rounds, "sim": dataclasses.asdict(sim),
            "samples": len(demos.obs), "rounds": rounds, "fit": fit, "seconds": time.time() - t0, "eval_seed": run_config.EVAL_SEED,
            "evaluation": evaluation, "device": str(jax.devices()[0])}
    out = imitate.write_warm_start(args.out, params, network, configs[0], info)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
