"""Can this gait generator cross a staircase at all when it knows where the edges are? An oracle search.

The learned controller sees only the trunk accelerometer. This oracle sees the true trunk x and the
platform edges: it walks with a `cruise` setting of the six policy parameters and switches to a `climb`
setting for each gait step that starts with the next up-step edge between `near` and `far` m ahead of the
trunk. Random search over (cruise, climb, near, far) in native MuJoCo (`op3mjx.native_episode.run_episode`, the
env's episode rules), counting crossings from several start offsets. Reading: if the best oracle crosses
reliably, the gait can do the task and a policy must get the edge timing from the accelerometer; if it
cannot, no policy over these six parameters can either (see `constant_gait_search` for the constant case).

`--trigger step` times the climb by the gait-step index alone instead of the trunk position: the schedule is
then a function of the episode clock, which `EnvConfig.observe_gait_step` adds to the paper's state (one
step's accelerometer window and the last action, which hold neither the position nor the step count).

With several `--terrain` a candidate is ranked by its crossings on the worst of them. `--stair-climb-from`
makes the oracle staircase-aware: the candidate's climb on the `--climb-at` steps everywhere, and the given
file's best climb, perturbed, on the `--stair-climb-at` steps only where the terrain has up-steps (the teacher
of one controller for flat ground and the staircase). `--height-scales` ranks each scale of the platform heights as its own terrain;
`--randomize-robot N` runs each offset in N robots drawn with `op3mjx.randomize`'s robot ranges as native
models (`randomize.native_episodes`, the same N for every candidate). Each results file records its `sim`.
Measured results (results/oracle_gait_search/): docs/log.md.

    python -m experiments.oracle_gait_search --terrain paper_x4 --samples 1000 --out /tmp/oracle.json
    python -m experiments.oracle_gait_search --around /tmp/oracle.json --samples 300 --out /tmp/oracle_refined.json
    python -m experiments.oracle_gait_search --trigger step --around results/oracle_gait_search/paper_x4.json \
        --sigma 0 --samples 1 --offsets=-0.05,-0.025,0,0.025,0.05      # re-check the step schedule
    python -m experiments.oracle_gait_search --trigger step --around results/oracle_gait_search/paper_x4.json \
        --keep-climb-at --sigma 0.1 --terrain flat paper_x4 --samples 150 --out /tmp/both.json
    python -m experiments.oracle_gait_search --trigger step --around /tmp/both.json --climb-at 0,1 \
        --stair-climb-from results/oracle_gait_search/paper_x4.json --stair-climb-at 2 --sigma 0.08 \
        --terrain flat paper_x4 --samples 300 --out /tmp/aware.json
    python -m experiments.oracle_gait_search --trigger step --around results/oracle_gait_search/paper_x4.json \
        --sigma 0 --samples 1 --sim iterations=2,eulerdamp=1     # in the physics it was found in (SimConfig overrides)
    python -m experiments.oracle_gait_search --trigger step --around results/oracle_gait_search/paper_x4.json \
        --keep-climb-at --sigma 0.15 --height-scales 0.75,1,1.25 --samples 150 --out /tmp/heights.json
    python -m experiments.oracle_gait_search --trigger step --around results/oracle_gait_search/paper_x4.json \
        --keep-climb-at --sigma 0.15 --randomize-robot 6 --samples 100 --seed 2 --out /tmp/robots.json
    python -m experiments.oracle_gait_search --mjx-check results/oracle_gait_search/paper_x4.json \
        --mjx-episodes 32 --out results/oracle_gait_search/paper_x4_mjx_step_schedule.json

`--mjx-check` runs the file's step schedule in the MJX training env itself (`OP3Env` with the episode
clock observed, `rollout.evaluate`, the training evaluation's start offsets) as a jnp policy of the
observation alone: the schedule is then exactly something a clock-observing policy can represent.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from op3mjx import deploy, evaluate, gait, native_episode, randomize, rollout, run_config, scene
from op3mjx.env import EnvConfig, OP3Env

POLICY_DIR = Path(__file__).resolve().parent.parent / "assets" / "policies" / "ppo_course_gpu"  # gait mapping only


class OracleSchedule:
    """A stand-in for `deploy.Policy` in `native_episode.run_episode`: chooses each gait step's six parameters from
    the true trunk x (read from the episode's MjData, which it gets through the frame callback) or, with
    `climb_at`, from the gait step's index alone (climb at those indices, 0 = the first step). With
    `stair_climb`, a terrain with up-steps uses that setting on the steps in `stair_climb_at` instead (a
    staircase-aware oracle: a policy could tell the terrain apart from those steps' windows on)."""

    def __init__(self, policy: deploy.Policy, terrain: scene.TerrainConfig, cruise: np.ndarray,
                 climb: np.ndarray, near: float, far: float, climb_at: tuple[int, ...] | None = None,
                 stair_climb: np.ndarray | None = None, stair_climb_at: tuple[int, ...] = ()):
        self.policy, self.cruise, self.climb, self.near, self.far = policy, cruise, climb, near, far
        self.climb_at = None if climb_at is None else frozenset(climb_at)
        self.observes_gait_step = False  # run_episode's question to a Policy: it counts steps itself
        self.observes_proprio = False
        self.step = 0
        self.base_gait, self.period_time = policy.base_gait, policy.period_time
        self.up_edges = up_step_edges(terrain)
        self.stair_climb = stair_climb if self.up_edges else None
        self.stair_climb_at = frozenset(stair_climb_at)
        self.data = None
        self.climb_steps = 0

    def frame(self, model, data, step) -> None:
        self.data = data

    def act(self, window, current_gait=None, swing_flag=1.0, gait_step=None, proprio=None) -> deploy.GaitCommand:
        """run_episode's call of `deploy.Policy.act`; the schedule reads the robot's position, not its sensors."""
        if self.stair_climb is not None and self.step in self.stair_climb_at:
            climbing, values = True, self.stair_climb
        else:
            if self.climb_at is not None:
                climbing = self.step in self.climb_at
            else:
                x = float(self.data.qpos[0])
                ahead = [e - x for e in self.up_edges if e - x > -0.05]
                climbing = bool(ahead) and self.near <= ahead[0] <= self.far
            values = self.climb if climbing else self.cruise
        self.step += 1
        self.climb_steps += climbing
        return self.policy.command(self.policy.values_to_action(values))


def up_step_edges(terrain: scene.TerrainConfig) -> list[float]:
    """x (m) of the platform edges where the ground steps up; [] for flat ground."""
    heights = (0.0,) + terrain.heights + (0.0,)
    return [x for x, h0, h1 in zip(terrain.platform_edges, heights[:-1], heights[1:]) if h1 > h0]


def scaled_terrains(name: str, scales) -> list[scene.TerrainConfig]:
    """Terrain `name` with its platform heights times each of `scales` (named `<name>_x<scale>`; a scale of 1
    keeps the name); a terrain without up-steps once, as it is."""
    base = scene.get_terrain(name)
    if not up_step_edges(base) or list(scales) == [1.0]:
        return [base]
    return [base if s == 1.0 else dataclasses.replace(base, name=f"{name}_x{s:g}", height_scale=base.height_scale * s)
            for s in scales]


def sample_candidate(rng: np.random.Generator, default: np.ndarray) -> dict:
    """cruise: the default gait with x_move in [0.02, 0.05] m; climb: uniform in the bounds with foot_height
    >= 0.06 m; near/far: a window of 0-0.25 m ahead of the trunk."""
    lo, hi = gait.policy_param_bounds()
    names = gait.POLICY_PARAM_NAMES
    cruise = default.copy()
    cruise[names.index("x_move")] = rng.uniform(0.02, 0.05)
    climb = lo + rng.random(len(names)) * (hi - lo)
    climb[names.index("foot_height")] = rng.uniform(0.06, hi[names.index("foot_height")])
    near = rng.uniform(0.0, 0.15)
    return {"cruise": cruise, "climb": climb, "near": near, "far": near + rng.uniform(0.03, 0.12)}


def perturb_candidate(rng: np.random.Generator, best: dict, sigma: float) -> dict:
    """A Gaussian perturbation (sigma x each range) of a result row, clipped to the bounds."""
    lo, hi = gait.policy_param_bounds()
    names = gait.POLICY_PARAM_NAMES

    def jitter(values: dict) -> np.ndarray:
        v = np.array([values[n] for n in names]) + rng.normal(size=len(names)) * sigma * (hi - lo)
        return np.clip(v, lo, hi)

    cruise = np.array([best["cruise"][n] for n in names])
    cruise[names.index("x_move")] = jitter(best["cruise"])[names.index("x_move")]
    near = float(np.clip(best["near_m"] + rng.normal() * sigma * 0.15, 0.0, 0.2))
    far = float(max(near + 0.02, best["far_m"] + rng.normal() * sigma * 0.15))
    return {"cruise": cruise, "climb": jitter(best["climb"]), "near": near, "far": far}


def sample_climb_steps(rng: np.random.Generator) -> tuple[int, ...]:
    """Two runs of 1-3 climb steps: one starting at gait step 0-11, one 8-35 steps after it."""
    k1 = int(rng.integers(0, 12))
    k2 = int(rng.integers(k1 + 8, 36))
    return tuple(range(k1, k1 + int(rng.integers(1, 4)))) + tuple(range(k2, k2 + int(rng.integers(1, 4))))


def evaluate_candidate(policy, model, config: EnvConfig, candidate: dict, offsets) -> dict:
    """One episode per start offset in `model`, or per offset and model of a list of models (e.g. randomised
    robots, `randomize.native_episodes`)."""
    terrain = scene.get_terrain(config.terrain)
    models = [model] if isinstance(model, mujoco.MjModel) else list(model)
    crossed, reached, climbs = 0, [], 0
    for model, x0 in ((m, x0) for m in models for x0 in offsets):
        oracle = OracleSchedule(policy, terrain, candidate["cruise"], candidate["climb"], candidate["near"],
                                candidate["far"], candidate.get("climb_at"), candidate.get("stair_climb"),
                                tuple(candidate.get("stair_climb_at", ())))
        ep = native_episode.run_episode(oracle, model, config, float(x0), frame_callback=oracle.frame)
        crossed += bool(ep.success)
        reached.append(float(oracle.data.qpos[0]))
        climbs += oracle.climb_steps
    names = gait.POLICY_PARAM_NAMES
    return {"cruise": dict(zip(names, map(float, candidate["cruise"]))),
            "climb": dict(zip(names, map(float, candidate["climb"]))),
            "near_m": float(candidate["near"]), "far_m": float(candidate["far"]),
            "climb_at": None if candidate.get("climb_at") is None else [int(k) for k in candidate["climb_at"]],
            **({} if candidate.get("stair_climb") is None else {
                "stair_climb": dict(zip(names, map(float, candidate["stair_climb"]))),
                "stair_climb_at": [int(k) for k in candidate["stair_climb_at"]]}),
            "crossed": crossed, "episodes": len(reached), "mean_x_at_end_m": float(np.mean(reached)),
            "climb_steps_per_episode": climbs / len(reached)}


def evaluate_on_terrains(policy, setups, candidate: dict, offsets) -> dict:
    """`evaluate_candidate` on each (terrain name, model, config) of `setups`, merged into one row: `crossed`
    and `episodes` summed, `crossed_per_terrain` {name: crossings}, the other numbers averaged."""
    rows = {name: evaluate_candidate(policy, model, config, candidate, offsets) for name, model, config in setups}
    first = next(iter(rows.values()))
    if len(rows) == 1:
        return first
    return {**first, "crossed": sum(r["crossed"] for r in rows.values()),
            "episodes": sum(r["episodes"] for r in rows.values()),
            "crossed_per_terrain": {name: r["crossed"] for name, r in rows.items()},
            "mean_x_at_end_m": float(np.mean([r["mean_x_at_end_m"] for r in rows.values()])),
            "climb_steps_per_episode": float(np.mean([r["climb_steps_per_episode"] for r in rows.values()]))}


def rank_key(row: dict) -> tuple:
    """Best first: the fewest crossings on any one terrain (all of them must be crossed), then the total, then
    the distance."""
    worst = min(row.get("crossed_per_terrain", {"": row["crossed"]}).values())
    return (-worst, -row["crossed"], -row["mean_x_at_end_m"])


def clock_schedule_policy(episode_steps: int, climb_action, cruise_action, climb_at):
    """jnp policy `(obs, key) -> (6,) action` for an `OP3Env` that observes its episode clock (the last
    observation entry, `env.gait_step_feature`): `climb_action` on the gait steps in `climb_at` (0 = the
    first), `cruise_action` on all others (an action, or another such policy)."""
    climb_at = jnp.asarray(sorted(climb_at), jnp.int32)
    climb_action = jnp.asarray(climb_action, jnp.float32)
    if callable(cruise_action):
        otherwise = cruise_action
    else:
        cruise = jnp.asarray(cruise_action, jnp.float32)
        otherwise = lambda obs, key: cruise  # noqa: E731

    def act(obs, key):
        step = jnp.round((obs[-1] + 1.0) * episode_steps / 2.0).astype(jnp.int32)
        return jnp.where(jnp.any(step == climb_at), climb_action, otherwise(obs, key))

    return act


def step_schedule_teacher(policy: deploy.Policy, config: EnvConfig, schedule: dict):
    """`clock_schedule_policy` of a step-timed `schedule` (a result row with climb_at and SI-unit climb /
    cruise values), for an env of `config` (which must observe its clock); `policy` gives the gait mapping.
    A staircase-aware row (stair_climb, stair_climb_at) uses its stair setting on those steps when
    `config.terrain` has up-steps: the teacher knows the terrain, as the oracle did."""
    if not schedule.get("climb_at"):
        raise ValueError("a step-timed schedule is needed (a result with climb_at, from --trigger step)")
    if not config.observe_gait_step:
        raise ValueError("the schedule is timed by the episode clock: the env must observe it (observe_gait_step)")
    names = gait.POLICY_PARAM_NAMES
    keys = ("climb", "cruise") + (("stair_climb",) if schedule.get("stair_climb") else ())
    actions = {k: policy.values_to_action(np.array([schedule[k][n] for n in names])) for k in keys}
    act = clock_schedule_policy(config.episode_steps, actions["climb"], actions["cruise"], schedule["climb_at"])
    if "stair_climb" not in actions or not up_step_edges(scene.get_terrain(config.terrain)):
        return act
    return clock_schedule_policy(config.episode_steps, actions["stair_climb"], act, schedule["stair_climb_at"])


def load_step_schedule(path: str | Path) -> dict:
    """The chosen schedule of a results file of this script: its `step_schedule` entry, else its best result."""
    found = json.loads(Path(path).read_text())
    return found["step_schedule"]["candidate"] if "step_schedule" in found else found["results"][0]


def check_step_schedule_mjx(policy: deploy.Policy, terrain: str, schedule: dict, episodes: int,
                            seed: int, sim: scene.SimConfig | None = None) -> dict:
    """The step-timed `schedule` (a result row with climb_at) in the MJX training env (in `sim`, default the
    policy's physics), `episodes` episodes from the training evaluation's start offsets of `seed`:
    `rollout.EvalResult.summary()` + per-episode success."""
    config = dataclasses.replace(evaluate.env_config_for(policy, terrain), observe_gait_step=True)
    config = dataclasses.replace(config, sim=sim) if sim is not None else config
    act = step_schedule_teacher(policy, config, schedule)
    result = rollout.evaluate(OP3Env(config), act, num_episodes=episodes, seed=seed)
    return {**result.summary(), "success_per_episode": result.success.astype(int).tolist()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--terrain", nargs="+", default=["paper_x4"], choices=tuple(scene.TERRAIN_PRESETS),
                   help="one or more terrains: a candidate is ranked by its crossings on the worst of them")
    p.add_argument("--height-scales", default="1", help="platform height scales, comma separated: each terrain "
                   "with up-steps counts once per scale (as `<terrain>_x<scale>`) in the worst-of ranking")
    p.add_argument("--randomize-robot", type=int, default=0, metavar="N",
                   help="every (terrain, offset) in N randomised robots (op3mjx.randomize's robot ranges, the same N "
                        "robots for every candidate) instead of the nominal one")
    p.add_argument("--randomize", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="with --randomize-robot: change a range (as op3mjx.evaluate --randomize), e.g. kp_scale=0.9,1.1")
    p.add_argument("--samples", type=int, default=60)
    p.add_argument("--sim", default="", help="physics: SimConfig overrides of the env's default, e.g. "
                   "iterations=1,eulerdamp=0 (as benchmarks.physics_throughput's model suffix)")
    p.add_argument("--offsets", default="-0.04,-0.02,0,0.02,0.04",
                   help="start x offsets (m), comma-separated (a leading minus needs --offsets=...)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--trigger", choices=("position", "step"), default="position",
                   help="climb by the distance to the next up-step edge, or at sampled gait-step indices")
    p.add_argument("--around", help="a JSON file this script wrote: perturb its best result instead of sampling")
    p.add_argument("--sigma", type=float, default=0.1, help="with --around: perturbation, x each range")
    p.add_argument("--keep-climb-at", action="store_true", help="with --around and --trigger step: perturb the "
                   "values but keep its climb steps")
    p.add_argument("--climb-at", help="with --trigger step: these climb steps (comma separated) for every candidate")
    p.add_argument("--stair-climb-from", help="with --around and --trigger step: a results file whose best climb "
                   "setting, perturbed, is used on terrains with up-steps at --stair-climb-at (an oracle that knows "
                   "the terrain from those steps on)")
    p.add_argument("--stair-climb-at", default="2", help="with --stair-climb-from: gait steps, comma separated")
    p.add_argument("--out", help="JSON file for the results (sorted, best first)")
    p.add_argument("--mjx-check", metavar="JSON", help="instead of searching: run this file's step schedule "
                   "(its step_schedule, else its best result with climb_at) in the MJX env")
    p.add_argument("--mjx-episodes", type=int, default=32, help="with --mjx-check: episodes")
    p.add_argument("--eval-seed", type=int, default=run_config.EVAL_SEED, help="with --mjx-check: the start offsets' seed "
                   "(default: op3mjx.train's final evaluation)")
    args = p.parse_args(argv)
    if args.samples < 1 or args.mjx_episodes < 1:
        p.error("--samples and --mjx-episodes must be >= 1")
    if (args.keep_climb_at or args.stair_climb_from) and not (args.around and args.trigger == "step"):
        p.error("--keep-climb-at and --stair-climb-from need --around and --trigger step")
    if args.climb_at is not None and args.trigger != "step":
        p.error("--climb-at needs --trigger step")
    try:
        sim = scene.sim_config_from_overrides(args.sim)
    except ValueError as err:
        p.error(f"--sim: {err}")
    if args.mjx_check:
        if len(args.terrain) > 1:
            p.error("--mjx-check runs on one --terrain")
        return _mjx_check(args, sim if args.sim else None)
    offsets = [float(v) for v in args.offsets.split(",")]
    try:
        scales = [float(v) for v in args.height_scales.split(",")]
    except ValueError:
        p.error(f"--height-scales takes numbers, comma separated; got {args.height_scales!r}")
    if not scales or min(scales) <= 0:
        p.error("--height-scales must be > 0")
    if args.randomize_robot < 0 or (args.randomize and not args.randomize_robot):
        p.error("--randomize-robot must be >= 0, and --randomize needs it")
    try:
        robots = evaluate.randomization_with(
            dataclasses.replace(randomize.RandomizationConfig(), platform_height_scale=(1.0, 1.0)), args.randomize)
        if tuple(robots.platform_height_scale) != (1.0, 1.0):
            raise ValueError("--randomize-robot draws the robot only (platform_height_scale stays 1,1): "
                             "--height-scales varies the platforms")
        robot_keys = jax.random.split(jax.random.PRNGKey(args.seed), max(args.randomize_robot, 1))
        policy = deploy.Policy.load(POLICY_DIR)
        setups = []
        for name in dict.fromkeys(args.terrain):
            for terrain in scaled_terrains(name, scales):
                config = EnvConfig(terrain=terrain, preprocess=policy.preprocessing, sim=sim)
                model = scene.build_model(terrain, config.sim)
                if args.randomize_robot:
                    model = [m for _, m in randomize.native_episodes(terrain, config.sim, robots, robot_keys)]
                setups.append((terrain.name, model, config))
    except ValueError as err:
        p.error(str(err))
    default = policy.action_to_values(np.zeros(policy.action_size))
    rng = np.random.default_rng(args.seed)
    try:
        around = load_step_schedule(args.around) if args.around else None
        stair_from = load_step_schedule(args.stair_climb_from) if args.stair_climb_from else None
    except (OSError, ValueError, KeyError, IndexError) as err:
        p.error(f"--around / --stair-climb-from: not a results file of this script ({err})")
    if stair_from is not None:  # a staircase-aware result is refined around its own stair setting
        stair_from = {**stair_from, "climb": stair_from.get("stair_climb", stair_from["climb"])}
    climb_at = None if args.climb_at is None else tuple(int(k) for k in args.climb_at.split(","))
    stair_climb_at = tuple(int(k) for k in args.stair_climb_at.split(","))
    t0, results = time.time(), []
    for i in range(args.samples):
        candidate = perturb_candidate(rng, around, args.sigma) if around else sample_candidate(rng, default)
        if args.trigger == "step":  # fresh climb steps, unless --sigma 0 or --keep-climb-at keeps those of --around
            prior = around.get("climb_at") if around else None
            keep = prior is not None and (args.sigma == 0 or args.keep_climb_at)
            candidate["climb_at"] = tuple(prior) if keep else sample_climb_steps(rng)
            if climb_at is not None:
                candidate["climb_at"] = climb_at
        if stair_from is not None:
            candidate["stair_climb"] = perturb_candidate(rng, stair_from, args.sigma)["climb"]
            candidate["stair_climb_at"] = stair_climb_at
        results.append(evaluate_on_terrains(policy, setups, candidate, offsets))
        best = min(results, key=rank_key)
        print(f"[{i + 1}/{args.samples}] crossed {_crossings(results[-1])}; best so far {_crossings(best)} "
              f"({time.time() - t0:.0f} s)", flush=True)
    results.sort(key=rank_key)
    report = {"terrain": args.terrain[0] if len(setups) == 1 else [name for name, _, _ in setups],
              "offsets": offsets, "seed": args.seed, "samples": args.samples,
              "trigger": args.trigger, "height_scales": scales, "sim": dataclasses.asdict(sim),
              "randomized_robots": args.randomize_robot and {"count": args.randomize_robot,
                                                            "ranges": dataclasses.asdict(robots)},
              "around": around, "sigma": args.sigma if around else None,
              "seconds": time.time() - t0, "results": results}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1))
    print(json.dumps(results[0], indent=1))
    return 0


def _crossings(row: dict) -> str:
    per = row.get("crossed_per_terrain")
    n = row["episodes"] // (len(per) if per else 1)
    return ", ".join(f"{k} {v}/{n}" for k, v in per.items()) if per else f"{row['crossed']}/{n}"


def _mjx_check(args: argparse.Namespace, sim: scene.SimConfig | None) -> int:
    try:
        schedule = load_step_schedule(args.mjx_check)
    except (OSError, ValueError, KeyError, IndexError) as err:
        sys.exit(f"--mjx-check {args.mjx_check}: not a results file of this script ({err})")
    t0 = time.time()
    try:
        summary = check_step_schedule_mjx(deploy.Policy.load(POLICY_DIR), args.terrain[0], schedule,
                                          args.mjx_episodes, args.eval_seed, sim)
    except ValueError as err:
        sys.exit(str(err))
    report = {"what": "the step-timed schedule of --mjx-check in the MJX training env (clock observed)",
              "source": str(args.mjx_check), "terrain": args.terrain[0], "eval_seed": args.eval_seed,
              "sim": dataclasses.asdict(sim) if sim is not None else "the policy's",
              "schedule": schedule, "seconds": time.time() - t0, "device": str(jax.devices()[0]), **summary}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(report, indent=1, default=float))
    print(json.dumps({k: report[k] for k in ("episodes", "success_rate", "mean_distance_m", "seconds")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
