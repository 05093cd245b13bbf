"""Learning curves of training runs: success and return of the training episodes against env steps and against
wall-clock (compile included), one line per run dir, from each run's `metrics.csv`.

    python -m experiments.learning_curves RUN_DIR [RUN_DIR ...] --out curves.png [--label NAME ...]
        [--target 0.8]

Prints, per run, the first progress point whose training success reaches `--target` (env steps and seconds),
or that it never did; a run resumed across sessions adds each session's time to the last. Where the run had a
progress evaluator (`--train-eval-envs N`; with `--course` it walks the terrain's own course, e.g. `paper_x4`)
its success is drawn dashed and its time to the target printed too.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path


def read_curve(run_dir: str | Path) -> dict[str, list[float]]:
    """{env_steps, wall_s, success_rate, episode_return, eval_success_rate} of the training rows of
    run_dir/metrics.csv; wall_s is the run's total seconds (each resumed session's time added to the sessions
    before it); eval_success_rate is the progress evaluator's success, NaN where it did not run."""
    path = Path(run_dir) / "metrics.csv"
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found (expected an op3mjx.train run dir)")
    with path.open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("source") == "train" and r.get("success_rate")]
    if not rows:
        raise ValueError(f"{path} has no training rows with a success rate")
    out = {"env_steps": [], "wall_s": [], "success_rate": [], "episode_return": [], "eval_success_rate": []}
    offset, session, last = 0.0, None, 0.0
    for r in rows:
        if r["session"] != session:  # a resumed session's clock starts again at 0
            offset, session = offset + last, r["session"]
        last = float(r["session_time_s"])
        out["env_steps"].append(float(r["env_steps"]))
        out["wall_s"].append(offset + last)
        out["success_rate"].append(float(r["success_rate"]))
        out["episode_return"].append(float(r["episode_return"]))
        out["eval_success_rate"].append(float(r.get("eval_success_rate") or "nan"))
    return out


def time_to(curve: dict[str, list[float]], target: float, key: str = "success_rate") -> tuple[float, float] | None:
    """(env steps, wall s) of the first progress point whose `key` (training success, or the evaluator's
    eval_success_rate) is >= target, or None."""
    for steps, wall, success in zip(curve["env_steps"], curve["wall_s"], curve[key]):
        if success >= target:
            return steps, wall
    return None


def _reached(hit: tuple[float, float] | None, target: float) -> str:
    return f"success >= {target:g} at {hit[0]:.0f} env steps, {hit[1]:.0f} s" if hit else f"never reached {target:g}"


def plot(curves: dict[str, dict[str, list[float]]], out: str | Path, title: str = "", target: float | None = None):
    """A 2 x 2 figure: success and return against env steps and wall-clock."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 2, figsize=(11, 7), sharey="row")
    for label, c in curves.items():
        evaluated = [i for i, v in enumerate(c["eval_success_rate"]) if not math.isnan(v)]
        for col, x in enumerate(("env_steps", "wall_s")):
            line, = axes[0, col].plot(c[x], c["success_rate"], marker=".", label=label)
            axes[1, col].plot(c[x], c["episode_return"], marker=".", label=label)
            if evaluated:
                axes[0, col].plot([c[x][i] for i in evaluated], [c["eval_success_rate"][i] for i in evaluated],
                                  ls="--", marker="x", color=line.get_color(), label=f"{label} (evaluator)")
    for col, xlabel in enumerate(("env steps (gait steps)", "wall-clock (s, compile included)")):
        axes[1, col].set_xlabel(xlabel)
        for row in range(2):
            axes[row, col].grid(alpha=0.3)
        if target is not None:
            axes[0, col].axhline(target, color="gray", ls="--", lw=0.8)
    axes[0, 0].set_ylabel("success (solid: training episodes)")
    axes[1, 0].set_ylabel("training-episode return")
    axes[0, 0].set_ylim(-0.02, 1.02)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.learning_curves", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="op3mjx.train run dirs")
    p.add_argument("--label", action="append", default=None, help="one per run (default: the folder names)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--title", default="")
    p.add_argument("--target", type=float, default=0.8, help="training success to report the time to")
    args = p.parse_args(argv)
    labels = args.label or [Path(r).name for r in args.runs]
    if len(labels) != len(args.runs):
        print("error: give one --label per run", file=sys.stderr)
        return 2
    if not 0 < args.target <= 1:
        print(f"error: --target must be in (0, 1], got {args.target}", file=sys.stderr)
        return 2
    try:
        curves = {label: read_curve(r) for label, r in zip(labels, args.runs)}
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    plot(curves, args.out, args.title, args.target)
    for label, c in curves.items():
        final = f"final success {c['success_rate'][-1]:.3f} at {c['env_steps'][-1]:.0f} env steps, {c['wall_s'][-1]:.0f} s"
        line = f"{label}: {_reached(time_to(c, args.target), args.target)}; {final}"
        if not all(math.isnan(v) for v in c["eval_success_rate"]):
            line += f"; evaluator {_reached(time_to(c, args.target, 'eval_success_rate'), args.target)}"
        print(line)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
