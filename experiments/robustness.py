"""Robustness report: a trained policy and the untrained default gait on every scenario and on held-out
terrains (logic in `op3mjx.robustness`).

    python -m experiments.robustness POLICY_DIR|RUN_DIR [--scenarios vibrating,impacts ...] [--episodes N]
        [--steps K] [--seed S] [--heldout P] [--scales 0.5,1.5] [--backend mjx|mujoco] [--out DIR]
        [--resume | --overwrite] [--randomize [FIELD=VALUE ...]] [--note TEXT] [--jax-cache DIR]

--episodes is the number of parallel episodes per case and subject (MJX batch size): 128-1024 on a GPU,
a handful on a CPU. Writes DIR/report.md, report.json, scenarios.png, heldout.png (default DIR:
results/robustness_<subject folder name>) and prints the time taken. The files are rewritten after every
case (report.json `"complete": false` and a PARTIAL line in report.md until the last one), so a run that
is cut off keeps what it evaluated, and `--resume` finishes it later (possibly on another machine: each
row names its device) without evaluating the kept cases again; the settings must be the same. A folder
that already holds a report is refused unless `--resume` or `--overwrite` says what to do with it.
--randomize runs every case in randomised robots, one per episode: the ranges the subject trained
with (`op3mjx.randomize`'s defaults if none), FIELD=VALUE changing one (as `op3mjx.evaluate --randomize`).
Exit code 2: bad input (unknown scenario, missing or corrupt policy folder or report, other settings).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path


def _split(values: list[str] | None) -> list[str]:
    return [v for item in values or [] for v in item.split(",") if v]


def _existing_report(out: Path, resume: bool, overwrite: bool) -> dict | None:
    """The report already in `out` when resuming (None if there is none or it is to be replaced)."""
    path = out / "report.json"
    if not path.exists():
        return None
    if overwrite:
        return None
    if not resume:
        raise ValueError(f"{out} already holds a report: --resume continues it, --overwrite replaces it")
    try:
        previous = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"cannot resume from {path}: {err}") from err
    if not isinstance(previous, dict) or not isinstance(previous.get("rows"), list):
        raise ValueError(f"cannot resume from {path}: not a robustness report")
    return previous


def build_parser() -> argparse.ArgumentParser:
    from op3mjx import robustness, scenarios
    from op3mjx.typed_config import finite_floats
    p = argparse.ArgumentParser(prog="python -m experiments.robustness", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("subject", help="exported policy folder or finished op3mjx.train run dir")
    p.add_argument("--scenarios", nargs="+", help=f"comma/space separated (default all: {', '.join(scenarios.SCENARIOS)})")
    p.add_argument("--episodes", type=int, default=128, help="parallel episodes per case and subject")
    p.add_argument("--steps", type=int, default=None, help="gait steps per episode (default: the env's limit)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--heldout", type=int, default=robustness.HELDOUT_PERMUTATIONS,
                   help="permutations of the training platform heights (0: no held-out terrains)")
    p.add_argument("--scales", type=finite_floats, default=tuple(robustness.HELDOUT_SCALES),
                   help="height scales (>= 0) of the held-out terrains, comma separated "
                        f"(default {','.join(f'{s:g}' for s in robustness.HELDOUT_SCALES)})")
    p.add_argument("--backend", choices=robustness.BACKENDS, default="mjx")
    p.add_argument("--out", default=None, help="output folder")
    again = p.add_mutually_exclusive_group()
    again.add_argument("--resume", action="store_true",
                       help="keep the cases of the report already in --out and evaluate only the others")
    again.add_argument("--overwrite", action="store_true", help="replace the report already in --out")
    p.add_argument("--randomize", nargs="*", default=None, metavar="FIELD=VALUE",
                   help="each episode in its own randomised robot (the subject's training ranges or "
                        "op3mjx.randomize's defaults; FIELD=VALUE changes one, e.g. kp_scale=0.9,1.1)")
    p.add_argument("--courses", action="store_true",
                   help="also the held-out course suite (op3mjx.course.heldout_suite: moved edges, other depths, "
                        "other heights, more platforms, flat, paper_x4), success per family")
    p.add_argument("--course-seed", type=int, default=0, help="seed of the held-out suite's random courses")
    p.add_argument("--note", default="", help="a line written at the top of report.md")
    p.add_argument("--jax-cache", default=os.path.join("~", ".cache", "op3mjx", "jax_cache"),
                   help="persistent XLA compilation cache ('' to disable)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    started = time.time()
    import jax
    if args.jax_cache:
        jax.config.update("jax_compilation_cache_dir", os.path.expanduser(args.jax_cache))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    from op3mjx import course, evaluate, robustness, robustness_report, scenarios
    try:
        names = _split(args.scenarios) or list(scenarios.SCENARIOS)
        for name in names:
            scenarios.get_scenario(name)
        scales = list(args.scales)
        if any(s < 0 for s in scales):
            raise ValueError("--scales must be >= 0 (platform height factors), got "
                             + ",".join(f"{s:g}" for s in scales))
        subject = robustness.load_subject(args.subject)
        randomization = (None if args.randomize is None
                         else evaluate.randomization_with(subject.trained_randomization, args.randomize))
        out = Path(args.out or Path("results") / f"robustness_{Path(args.subject).resolve().name}")
        previous = _existing_report(out, args.resume, args.overwrite)
        report = robustness.run(subject, names, episodes=args.episodes, seed=args.seed, steps=args.steps,
                                heldout=args.heldout, scales=scales, backend=args.backend,
                                log=lambda m: print(f"[robustness] {m}", file=sys.stderr, flush=True),
                                on_row=lambda partial: robustness_report.write(partial, out, args.note),
                                previous=previous, randomization=randomization,
                                courses=course.heldout_suite(seed=args.course_seed) if args.courses else None)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    paths = robustness_report.write(report, out, args.note)
    print(f"wrote {', '.join(str(p) for p in paths)} in {time.time() - started:.0f} s on {report['device']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
