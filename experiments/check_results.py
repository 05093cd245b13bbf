"""Re-measure the project's recorded research numbers and report any drift (opt-in; not part of the tests).

The test suite tests code. The numbers earlier runs measured (how often each shipped policy crosses the
staircase in native MuJoCo, how often the oracle's step schedule does) are checked here instead: run this after
a change to the physics, the evaluator, the gait or a shipped policy to see whether the results still hold.

    python -m experiments.check_results            # the recorded episode counts (about 5 min on 2 CPU cores)
    python -m experiments.check_results --quick    # at most 16 episodes (9 start offsets) per check (~1 min):
                                                   # catches only large changes
    python -m experiments.check_results --only oracle

Each check is a rate recorded as `count` of `episodes` (crossings or walks on flat ground that reach the finish
line, native MuJoCo) and re-measured over `episodes` episodes (fewer with --quick). drift = measured rate -
recorded rate; ok when |drift| is within three standard errors of the difference of two binomial samples of the
recorded rate (plus half an episode): a re-measurement with other start offsets or fewer episodes passes (a
false alarm about once in 300 checks), a real change of more than that does not.
Exit status 1 when any check drifted.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from experiments import oracle_gait_search as oracle
from op3mjx import deploy, evaluate, gait, scene
from op3mjx.env import EnvConfig

REPO = Path(__file__).resolve().parent.parent
POLICIES = REPO / "results" / "warm_start" / "policies"  # the clone-era policies whose numbers are recorded
SHIPPED = REPO / "assets" / "policies"  # the learned generalists
STEP_SCHEDULE = REPO / "results" / "oracle_gait_search" / "paper_x4.json"
OFFSETS_41 = tuple(float(x) for x in np.round(np.linspace(-0.05, 0.05, 41), 4))  # m, 2.5 mm apart
OFFSETS_11 = tuple(float(x) for x in np.round(np.linspace(-0.05, 0.05, 11), 4))  # m, 1 cm apart
QUICK_EPISODES = 16
QUICK_OFFSETS = 9
EVAL_SEED = 0  # the start offsets of evaluate_mujoco (the seed of the recorded 128-episode runs)


@dataclasses.dataclass(frozen=True)
class Check:
    """A rate an earlier run recorded as `count` of `episodes`, and `measure(n)`: how many of n new episodes
    have that outcome. `quick`: the episodes --quick runs."""

    name: str
    count: int
    episodes: int
    measure: Callable[[int], int]
    quick: int = QUICK_EPISODES

    def __post_init__(self):
        if not 0 <= self.count <= self.episodes or self.episodes < 1:
            raise ValueError(f"{self.name}: recorded count {self.count} of {self.episodes} episodes")
        if self.quick < 1:
            raise ValueError(f"{self.name}: quick episodes must be >= 1, got {self.quick}")


@dataclasses.dataclass(frozen=True)
class Row:
    """One check's outcome: recorded and measured counts (episodes that had the outcome) of their episodes."""

    check: str
    expected_count: int
    expected_episodes: int
    measured_count: int
    measured_episodes: int

    @property
    def expected_rate(self) -> float:
        return self.expected_count / self.expected_episodes

    @property
    def measured_rate(self) -> float:
        return self.measured_count / self.measured_episodes

    @property
    def drift(self) -> float:
        return self.measured_rate - self.expected_rate

    @property
    def ok(self) -> bool:
        return abs(self.drift) <= tolerance(self.expected_rate, self.expected_episodes, self.measured_episodes)


def tolerance(rate: float, recorded_episodes: int, episodes: int) -> float:
    """Largest |drift| (in rate) taken for sampling noise between a rate recorded over `recorded_episodes` and
    one measured over `episodes`: 3 standard errors of the difference of two binomial rates of `rate`, plus half
    an episode (so that a rate of 0 or 1 tolerates no change of outcome)."""
    if not 0.0 <= rate <= 1.0 or recorded_episodes < 1 or episodes < 1:
        raise ValueError(f"tolerance needs a rate in [0, 1] and episodes >= 1, got {rate}, {recorded_episodes}, "
                         f"{episodes}")
    return 3.0 * math.sqrt(rate * (1.0 - rate) * (1.0 / recorded_episodes + 1.0 / episodes)) + 0.5 / episodes


def run_checks(checks: Sequence[Check], quick: bool = False, progress=None) -> list[Row]:
    """Measure each check (`quick`: min(check.quick, recorded episodes) episodes) into a Row;
    `progress(row)` after each."""
    rows = []
    for check in checks:
        episodes = min(check.quick, check.episodes) if quick else check.episodes
        measured = int(check.measure(episodes))
        if not 0 <= measured <= episodes:
            raise ValueError(f"{check.name}: measured {measured} of {episodes} episodes")
        rows.append(Row(check.name, check.count, check.episodes, measured, episodes))
        if progress is not None:
            progress(rows[-1])
    return rows


def format_table(rows: Sequence[Row]) -> str:
    """Markdown table: check | expected | measured | drift | ok (counts of episodes and their rates)."""
    lines = ["| check | expected | measured | drift | ok |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.check} | {r.expected_count}/{r.expected_episodes} ({r.expected_rate:.3f}) "
                     f"| {r.measured_count}/{r.measured_episodes} ({r.measured_rate:.3f}) | {r.drift:+.3f} "
                     f"| {'yes' if r.ok else 'DRIFT'} |")
    return "\n".join(lines)


def spread(values: Sequence[float], n: int) -> list[float]:
    """n of `values`, evenly spread over them (the first and last included); all of them when n >= len."""
    if n >= len(values):
        return list(values)
    return [values[i] for i in np.round(np.linspace(0, len(values) - 1, n)).astype(int)]


def policy_successes(name: str, terrain: str, folder: Path = POLICIES) -> Callable[[int], int]:
    """n native MuJoCo episodes of the policy folder/<name> (default: the archived results/warm_start/policies) on
    `terrain`, in the physics it was trained in: how many reach the finish line."""
    def measure(episodes: int) -> int:
        policy = deploy.Policy.load(folder / name)
        return int(evaluate.evaluate_mujoco(policy, terrain, episodes=episodes, seed=EVAL_SEED).success.sum())
    return measure


def schedule_crossings(offsets: Sequence[float], climb_at: tuple[int, ...] | None = None,
                       height_scale: float = 1.0, sim: scene.SimConfig = scene.SimConfig()) -> Callable[[int], int]:
    """The oracle's committed step schedule (results/oracle_gait_search/paper_x4.json; `climb_at` replaces its
    climb steps) on paper_x4 with platform heights x `height_scale`, in `sim`, from n of the start `offsets`
    (m, spread over them): how many cross."""
    def measure(episodes: int) -> int:
        policy = deploy.Policy.load(oracle.POLICY_DIR)
        row = oracle.load_step_schedule(STEP_SCHEDULE)
        names = gait.POLICY_PARAM_NAMES
        candidate = {"cruise": np.array([row["cruise"][n] for n in names]),
                     "climb": np.array([row["climb"][n] for n in names]), "near": row["near_m"], "far": row["far_m"],
                     "climb_at": tuple(row["climb_at"] if climb_at is None else climb_at)}
        (terrain,) = oracle.scaled_terrains("paper_x4", [height_scale])
        config = EnvConfig(terrain=terrain, preprocess=policy.preprocessing, sim=sim)
        model = scene.build_model(terrain, config.sim)
        return oracle.evaluate_candidate(policy, model, config, candidate, spread(offsets, episodes))["crossed"]
    return measure


OLD_PHYSICS = scene.SimConfig(iterations=2, eulerdamp=True)  # the default before 2026-12-20

# Recorded numbers and where they are written down: README.md's table of shipped policies (assets/policies;
# results/course_recipe/ and results/sensing_proprio/) and results/warm_start/README.md (native MuJoCo, 128
# episodes); for the oracle,
# benchmarks/results/2026-12-20_oracle_step_schedule_per_offset.jsonl (41 start offsets), the docstring of
# experiments/oracle_gait_search.py and results/oracle_gait_search/paper_x4_height_scales.json (11 start offsets).
CHECKS = (
    Check("ppo_course_gpu crosses paper_x4", 115, 128, policy_successes("ppo_course_gpu", "paper_x4", SHIPPED)),
    Check("ppo_course_gpu walks flat ground", 128, 128, policy_successes("ppo_course_gpu", "flat", SHIPPED)),
    Check("ppo_proprio_course_gpu crosses paper_x4", 127, 128,
          policy_successes("ppo_proprio_course_gpu", "paper_x4", SHIPPED)),
    Check("ppo_proprio_course_gpu walks flat ground", 128, 128,
          policy_successes("ppo_proprio_course_gpu", "flat", SHIPPED)),
    Check("ppo_paper_x4_warm crosses paper_x4", 93, 128, policy_successes("ppo_paper_x4_warm", "paper_x4")),
    Check("ppo_paper_x4_warm walks flat ground", 0, 128, policy_successes("ppo_paper_x4_warm", "flat")),
    Check("clone_paper_x4 crosses paper_x4", 114, 128, policy_successes("clone_paper_x4", "paper_x4")),
    Check("ppo_paper_x4_dagger3 crosses paper_x4", 117, 128, policy_successes("ppo_paper_x4_dagger3", "paper_x4")),
    Check("ppo_paper_x4_gpu crosses paper_x4", 122, 128, policy_successes("ppo_paper_x4_gpu", "paper_x4")),
    Check("clone_flat_and_paper_x4 walks flat ground", 128, 128, policy_successes("clone_flat_and_paper_x4", "flat")),
    Check("clone_flat_and_paper_x4 crosses paper_x4", 73, 128, policy_successes("clone_flat_and_paper_x4", "paper_x4")),
    Check("ppo_flat_and_paper_x4 walks flat ground", 128, 128, policy_successes("ppo_flat_and_paper_x4", "flat")),
    Check("ppo_flat_and_paper_x4 crosses paper_x4", 90, 128, policy_successes("ppo_flat_and_paper_x4", "paper_x4")),
    Check("oracle step schedule crosses paper_x4", 33, 41, schedule_crossings(OFFSETS_41), QUICK_OFFSETS),
    Check("oracle step schedule crosses paper_x4, physics before 2026-12-20", 37, 41,
          schedule_crossings(OFFSETS_41, sim=OLD_PHYSICS), QUICK_OFFSETS),
    Check("oracle step schedule with climbs on steps 0-1 only crosses paper_x4", 2, 41,
          schedule_crossings(OFFSETS_41, climb_at=(0, 1)), QUICK_OFFSETS),
    Check("oracle step schedule crosses paper_x4 at half height, physics before 2026-12-20", 1, 11,
          schedule_crossings(OFFSETS_11, height_scale=0.5, sim=OLD_PHYSICS), QUICK_OFFSETS),
    Check("oracle step schedule crosses paper_x4 at 1.25 x height, physics before 2026-12-20", 2, 11,
          schedule_crossings(OFFSETS_11, height_scale=1.25, sim=OLD_PHYSICS), QUICK_OFFSETS),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help=f"at most {QUICK_EPISODES} episodes ({QUICK_OFFSETS} start offsets) per check")
    parser.add_argument("--only", nargs="+", metavar="TEXT", help="the checks whose name contains any TEXT")
    args = parser.parse_args(argv)
    checks = [c for c in CHECKS if not args.only or any(t in c.name for t in args.only)]
    if not checks:
        parser.error(f"--only {' '.join(args.only)}: no check matches; checks: {'; '.join(c.name for c in CHECKS)}")
    rows = run_checks(checks, args.quick, progress=lambda r: print(
        f"{r.check}: {r.measured_count}/{r.measured_episodes} ({'ok' if r.ok else 'DRIFT'})", file=sys.stderr,
        flush=True))
    print(format_table(rows))
    drifted = [r.check for r in rows if not r.ok]
    if drifted:
        print(f"\n{len(drifted)} of {len(rows)} checks drifted: {'; '.join(drifted)}")
    return 1 if drifted else 0


if __name__ == "__main__":
    sys.exit(main())
