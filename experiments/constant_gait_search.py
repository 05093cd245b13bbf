"""How far can an open-loop gait get? Random search over constant settings of the six policy parameters.

The learned controller changes the gait parameters every gait step; this measures the ceiling without
feedback: each candidate holds one setting for the whole walk (native MuJoCo, `op3mjx.walk.walk`) from
several start offsets, and counts crossings (finish line reached before any fall) and the x reached at
the first fall. Candidates are uniform in the policy bounds (x_move in `--x-move-range`); with
`--around JSON` they are Gaussian perturbations (`--sigma` x each range) of a given setting instead.

    python -m experiments.constant_gait_search --terrain paper_x4 --samples 50 --out results/gait_search.json
    python -m experiments.constant_gait_search --around '{"foot_height": 0.085, ...}' --samples 30

Measured on paper_x4: results/constant_gait_search/, docs/log.md.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from op3mjx import gait, scene, walk


def sample_settings(rng: np.random.Generator, samples: int, around: dict[str, float] | None, sigma: float,
                    x_move_range: tuple[float, float]) -> np.ndarray:
    """(samples, 6) settings in `gait.POLICY_PARAM_NAMES` order, inside the policy bounds."""
    names = gait.POLICY_PARAM_NAMES
    lo, hi = gait.policy_param_bounds()
    if around is None:
        values = lo + rng.random((samples, len(names))) * (hi - lo)
        values[:, names.index("x_move")] = rng.uniform(*x_move_range, samples)
        return values
    unknown = set(around) - set(names)
    if unknown or len(around) != len(names):
        raise ValueError(f"--around must give exactly {', '.join(names)}; got {sorted(around)}")
    center = np.array([around[k] for k in names])
    values = np.clip(center + rng.normal(0.0, sigma, (samples, len(names))) * (hi - lo), lo, hi)
    values[0] = center
    return values


def first_fall_x(result: walk.WalkResult) -> float:
    """Trunk x (m) at the first fallen physics step, or at the end when it never fell."""
    traj = result.trajectory
    fallen = (walk.tilt_deg(traj[:, 3:7]) > walk.FALL_RULES.fall_tilt_deg) | (traj[:, 2] < walk.FALL_RULES.fall_height)
    index = int(np.argmax(fallen)) if fallen.any() else -1
    return float(traj[index, 0])


def evaluate_setting(values: np.ndarray, terrain: str, seconds: float, offsets: list[float]) -> dict:
    """Walks one constant setting from each start offset; returns the setting, crossings and fall x."""
    names = gait.POLICY_PARAM_NAMES
    params = gait.replace_policy_params(gait.GaitParams.default(), jnp.asarray(values, jnp.float32))
    gait.validate_gait_params(params)
    crossed, reached = 0, []
    for start_x in offsets:
        result = walk.walk(terrain, seconds, float(values[names.index("x_move")]), params=params, start_x=start_x)
        crossed += int(result.crossed_finish)
        reached.append(first_fall_x(result))
    return {**dict(zip(names, map(float, values))), "crossed": crossed, "episodes": len(offsets),
            "mean_x_at_fall_or_end_m": float(np.mean(reached))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--terrain", default="paper_x4")
    parser.add_argument("--samples", type=int, default=50)
    parser.add_argument("--offsets", type=float, nargs="+", default=[-0.04, 0.0, 0.04], help="start offsets (m)")
    parser.add_argument("--seconds", type=float, default=15.0, help="walk length (s); the env's limit is 15 s")
    parser.add_argument("--x-move-range", type=float, nargs=2, default=[0.02, 0.05], help="x_move range (m)")
    parser.add_argument("--around", default=None, help="JSON object with the six parameters: search near it")
    parser.add_argument("--sigma", type=float, default=0.1, help="perturbation std, as a fraction of each range")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write all results as JSON here")
    args = parser.parse_args(argv)
    try:
        scene.get_terrain(args.terrain)
        if args.samples < 1 or args.seconds <= 0 or args.sigma <= 0:
            raise ValueError("--samples, --seconds and --sigma must be positive")
        around = json.loads(args.around) if args.around else None
        values = sample_settings(np.random.default_rng(args.seed), args.samples, around, args.sigma,
                                 tuple(args.x_move_range))
    except (ValueError, json.JSONDecodeError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    results = []
    for row in values:
        try:
            results.append(evaluate_setting(row, args.terrain, args.seconds, args.offsets))
        except ValueError as err:  # outside the generator's reachable set: skip, say so
            print(f"skipped {np.round(row, 4).tolist()}: {err}", file=sys.stderr)
            continue
        print(json.dumps(results[-1]), flush=True)
    best = max(results, key=lambda r: (r["crossed"], r["mean_x_at_fall_or_end_m"]), default=None)
    print(f"best: {json.dumps(best)}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        tmp = args.out.with_suffix(args.out.suffix + ".tmp")
        tmp.write_text(json.dumps({"terrain": args.terrain, "offsets": args.offsets, "seconds": args.seconds,
                                   "results": results, "best": best}, indent=1))
        tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
