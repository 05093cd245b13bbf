"""summary.csv and summary.md of a sweep: per-cell numbers, the paper-format tables, claim verdicts.

No jax here: everything works from summary.csv alone (`python -m experiments.tables SWEEP_DIR` rewrites
summary.md from it).

Statistics and claim verdicts: `experiments.claims`.

Walking. A cell walks when its success rate on the held episodes (mean over seeds) is at least the success
target (DEFAULT_SUCCESS_TARGET, `--success-target`); summary.md names every cell below it with its success
rate, and each claim's verdict says whether the cells it compares walk ("among walking policies", or
"policies do not walk: ..."): the study compares controllers that cross the staircase, so only a verdict
among walking policies speaks to its claims. Next to the Average column, the Average over the successful
episodes alone (each seed's mean over its successful episodes, then mean ± CI over the seeds that have one).
"""

from __future__ import annotations

import argparse
import csv
import io
import math
import os
import sys
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from experiments import paper_results as paper
from experiments.claims import Estimate, cell_label, claim_verdicts, fmt
from op3mjx.run_io import atomic_write_text

BASELINE_ALGO = "default_gait"  # summary.csv's algo for the untrained default gait (action 0)
BASELINE_PREPROCESS = "none"
ACC_COLUMNS = ("acc_std_x", "acc_std_y", "acc_std_z", "acc_std_avg")
# the same over the successful episodes alone; empty where none succeeded, or in a cell evaluated before
# EvalResult.summary wrote them (then the success rate tells the two apart)
SUCCESS_ACC_COLUMNS = ("success_acc_std_x", "success_acc_std_y", "success_acc_std_z", "success_acc_std_avg")
EVAL_COLUMNS = (*ACC_COLUMNS, *SUCCESS_ACC_COLUMNS, "success_rate", "fall_rate", "mean_return", "mean_distance_m",
                "mean_length_steps")  # a row's numbers from its evaluation summary (EvalResult.summary's keys)
SUMMARY_COLUMNS = (
    "algo", "preprocess", "seed", *EVAL_COLUMNS, "training_time_s", "env_steps", "env_steps_per_s", "eval_episodes",
    "eval_seed", "terrain", "run_dir", "device",
)
NUMERIC_COLUMNS = tuple(c for c in SUMMARY_COLUMNS if c not in ("algo", "preprocess", "run_dir", "terrain", "device"))
# extra columns of the markdown tables (the paper has none of these): (column, header, digits)
EXTRA_COLUMNS = (("success_rate", "Success rate", 2), ("mean_return", "Mean return", 2),
                 ("mean_distance_m", "Distance (m)", 3), ("training_time_s", "Training time (s)", 0))
DEFAULT_SUCCESS_TARGET = 0.8  # a cell walks when its success rate (mean over seeds) is at least this


# ------------------------------------------------------------------------------------------- csv ---

def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ""
    return str(v)


def summary_csv_text(rows: Iterable[Mapping[str, Any]]) -> str:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for row in rows:
        w.writerow({k: _cell(row.get(k)) for k in SUMMARY_COLUMNS})
    return buf.getvalue()


def write_summary_csv(path: str | os.PathLike, rows: Iterable[Mapping[str, Any]]) -> None:
    atomic_write_text(path, summary_csv_text(rows))


def _parse(column: str, text: str) -> Any:
    if column not in NUMERIC_COLUMNS:
        return text
    if text is None or text.strip() == "":
        return None
    x = float(text)
    if column in ("seed", "env_steps", "eval_episodes", "eval_seed") and x.is_integer():
        return int(x)
    return x


def read_summary_csv(path: str | os.PathLike) -> list[dict[str, Any]]:
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in ("algo", "preprocess", "seed", "acc_std_avg") if c not in (reader.fieldnames or ())]
        if missing:
            raise ValueError(f"{path}: not a sweep summary.csv (missing columns {missing})")
        return [{k: _parse(k, v) for k, v in row.items() if k in SUMMARY_COLUMNS} for row in reader]


# ------------------------------------------------------------------------------------ aggregation ---

def is_baseline(row: Mapping[str, Any]) -> bool:
    return row.get("algo") == BASELINE_ALGO


def aggregate_cell(rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One cell's seeds: {'n': seeds, 'seeds': [...], 'seeds_with_success': seeds with a successful episode,
    column: Estimate over the seeds that have it}."""
    agg: dict[str, Any] = {"n": len(rows), "seeds": sorted(r.get("seed") for r in rows),
                           "seeds_with_success": sum((r.get("success_rate") or 0.0) > 0.0 for r in rows)}
    for col in NUMERIC_COLUMNS:
        agg[col] = Estimate.of([r.get(col) for r in rows])
    return agg


def aggregate(rows: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str], dict[str, Any]]:
    """{(algo, preprocess): aggregate_cell of its rows} over the trained cells."""
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for row in rows:
        if not is_baseline(row):
            groups.setdefault((row["algo"], row["preprocess"]), []).append(row)
    return {key: aggregate_cell(rs) for key, rs in groups.items()}


def walks(agg: Mapping[str, Any], success_target: float) -> bool:
    """Does the cell walk: its success rate, mean over seeds, at least `success_target`?"""
    est = agg.get("success_rate")
    return est is not None and est.mean >= success_target


def success_acc_text(agg: Mapping[str, Any], digits: int = 3) -> str:
    """The cell's Average acc std over its successful episodes alone: mean ± CI over the seeds with one;
    'no success' where no episode of any seed succeeded; 'not recorded' for cells evaluated before it was
    kept (EvalResult.summary's success_acc_std_*)."""
    est = agg.get("success_acc_std_avg")
    if agg.get("success_rate") is None:
        return "–"
    if agg["seeds_with_success"] == 0:
        return "no success"
    if est is None:
        return "not recorded"
    text = fmt(est, digits)
    return text if est.n == agg["n"] else f"{text} ({est.n} of {agg['n']} seeds)"


def paper_estimates() -> dict[tuple[str, str], Estimate]:
    """The paper's Average column as exact numbers."""
    return {(a, p): Estimate(v[3], 1, exact=True) for a, t in paper.PAPER_TABLES.items() for p, v in t.items()}


# -------------------------------------------------------------------------------------- markdown ---

def _md_escape(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(_md_escape(c) for c in r) + " |" for r in rows]
    return lines


def algo_table_rows(algo: str, agg: Mapping, baseline: Mapping[str, Any] | None,
                    preprocessings: Sequence[str] = paper.PREPROCESSINGS) -> list[list[str]]:
    """The rows of one algorithm's table (the cells' strings), the paper's row order, then the baseline."""
    rows = []
    ptab = paper.PAPER_TABLES.get(algo, {})
    for prep in preprocessings:
        a = agg.get((algo, prep))
        cols = [paper.METHOD_LABELS.get(prep, prep)]
        cols += [fmt(a[c] if a else None, 3) for c in ACC_COLUMNS]
        cols.append(success_acc_text(a) if a else "–")
        cols += [fmt(a[c] if a else None, d) for c, _, d in EXTRA_COLUMNS]
        cols.append(str(a["n"]) if a else "0")
        cols += [f"{v:.6f}".rstrip("0") for v in ptab[prep]] if prep in ptab else ["–"] * 4
        rows.append(cols)
    if baseline is not None:
        b = aggregate_cell([baseline])
        cols = ["Default gait (untrained)"]
        cols += [fmt(b[c], 3) for c in ACC_COLUMNS]
        cols.append(success_acc_text(b))
        cols += [fmt(b[c], d) if c != "training_time_s" else "0" for c, _, d in EXTRA_COLUMNS]
        cols += ["–"] + ["–"] * 4
        rows.append(cols)
    return rows


TABLE_HEADER = ("Method", "Acc (x)", "Acc (y)", "Acc (z)", "Average", "Average, successful episodes",
                *(h for _, h, _ in EXTRA_COLUMNS), "Seeds",
                "Paper Acc (x)", "Paper Acc (y)", "Paper Acc (z)", "Paper Average")


def devices_line(rows: Sequence[Mapping[str, Any]], written_on: Mapping[str, Any] | None) -> str:
    """Which device each row was trained and evaluated on (a sweep resumed on other machines mixes them; a
    cell resumed on another card names both, " + "-joined), and the one this summary was written on."""
    by_device: dict[str, list[str]] = {}
    for r in rows:
        label = "the baseline" if is_baseline(r) else f"{r['algo']}/{r['preprocess']} s{r['seed']}"
        by_device.setdefault(r.get("device") or "not recorded", []).append(label)
    parts = [f"{device} ({', '.join(labels)})" for device, labels in by_device.items()]
    line = "Devices: " + ("; ".join(parts) if parts else "no rows yet")
    if written_on:
        line += f". This summary was written on {written_on.get('kind')} ({written_on.get('platform')})"
    return line + "."


def walking_lines(rows: Sequence[Mapping[str, Any]], success_target: float) -> list[str]:
    """The summary's paragraph on which cells walk: every cell below `success_target` (mean success over seeds)
    named with its success rate and its seeds', and the default gait's."""
    agg = aggregate(rows)
    below = [(cell, a) for cell, a in sorted(agg.items(), key=lambda kv: _cell_key(kv[0]))
             if not walks(a, success_target)]
    head = f"Walking: a cell walks when its success rate on the held episodes, mean over seeds, is at least " \
           f"{success_target:.2f} (`--success-target`)."
    if not agg:
        text = head + " No trained cell yet."
    elif not below:
        text = head + f" Every one of the {len(agg)} cells walks."
    else:
        per_seed = {}
        for r in rows:
            if not is_baseline(r) and r.get("success_rate") is not None:
                per_seed.setdefault((r["algo"], r["preprocess"]), []).append(f"s{r['seed']} {r['success_rate']:.3f}")
        named = "; ".join(f"{cell_label(cell)} {a['success_rate'].mean:.3f} ({', '.join(per_seed.get(cell, []))})"
                          for cell, a in below)
        lead = (f"**No cell walks: all {len(agg)} are below the target**, so the acc-std tables and the claims compare "
                "policies that fall or stand, not walking controllers." if len(below) == len(agg) else
                f"**{len(below)} of the {len(agg)} cells are below the target.**")
        text = f"{head} {lead} Below the target (success rate, mean over seeds; per seed): {named}."
    baselines = [r for r in rows if is_baseline(r) and r.get("success_rate") is not None]
    if baselines:
        rate = baselines[0]["success_rate"]
        text += f" The default gait (untrained): success rate {rate:.3f}, " + \
                ("it walks." if rate >= success_target else "below the target.")
    return [text, ""]


def _cell_key(cell: tuple[str, str]) -> tuple[int, int, str, str]:
    algo, prep = cell
    return (paper.ALGOS.index(algo) if algo in paper.ALGOS else 99,
            paper.PREPROCESSINGS.index(prep) if prep in paper.PREPROCESSINGS else 99, algo, prep)


def walking_qualifier(cells: Sequence[tuple[str, str]], agg: Mapping, success_target: float) -> str:
    """Whether the cells a claim compares walk: the words that follow its verdict."""
    present = [c for c in cells if c in agg]
    if not present:
        return "no cell to compare"
    below = [c for c in present if not walks(agg[c], success_target)]
    if not below:
        return "among walking policies"
    if len(below) == len(present):
        return "policies do not walk: the comparison is not between walking controllers"
    return (f"{len(present) - len(below)} of {len(present)} cells walk; below the success target: "
            + ", ".join(cell_label(c) for c in below))


def build_markdown(rows: Sequence[Mapping[str, Any]], meta: Mapping[str, Any] | None = None,
                   success_target: float = DEFAULT_SUCCESS_TARGET) -> str:
    """summary.md from summary.csv's rows; `meta` (the sweep's config.json) adds the settings block; a cell
    walks when its mean success rate is at least `success_target` (in (0, 1])."""
    if not 0.0 < success_target <= 1.0:
        raise ValueError(f"success_target must be in (0, 1], got {success_target}")
    meta = dict(meta or {})
    settings = meta.get("settings", {})
    agg = aggregate(rows)
    baselines = [r for r in rows if is_baseline(r)]
    baseline = baselines[0] if baselines else None
    algos = [a for a in paper.ALGOS if any(k[0] == a for k in agg)] + sorted({k[0] for k in agg} - set(paper.ALGOS))
    # every paper row, so the paper's numbers stand beside a sub-grid too ("–": not in this sweep)
    preps = list(paper.PREPROCESSINGS) + sorted({k[1] for k in agg} - set(paper.PREPROCESSINGS))
    lines = [f"# Sweep results: algorithm x preprocessing on terrain `{settings.get('terrain', '?')}`", ""]
    if meta.get("small_scale"):
        lines += [f"> **Small-scale run (preset `{meta.get('preset')}`): these numbers are NOT the paper-scale "
                  f"result.** {settings.get('num_envs', '?')} envs and {settings.get('timesteps', '?')} env steps "
                  "per cell exercise the whole pipeline; the policies are barely trained. Use `--preset paper` on a "
                  "GPU for the study's scale.", ""]
    if settings:
        shown = {**{k: settings.get(k) for k in ("preset", "terrain", "num_envs", "timesteps", "episode_steps",
                                                 "eval_episodes", "eval_seed")},
                 "seeds": ",".join(map(str, meta.get("grid", {}).get("seeds", []))) or None}
        lines += ["Settings: " + ", ".join(f"{k} = {v}" for k, v in shown.items() if v is not None) + "."]
        if meta.get("command"):
            lines += [f"Rerun: `{meta['command']}`."]
        lines += [devices_line(rows, meta.get("device"))]
        lines += [""]
    lines += walking_lines(rows, success_target)
    lines += ["Std of trunk acceleration (m/s^2) over each held evaluation episode (the same episodes for every "
              "cell), averaged over the episodes; Average = mean of x, y, z; Average, successful episodes: the same over "
              "the episodes that crossed the finish line alone (mean over the seeds that have one; 'no success': "
              "none did; 'not recorded': evaluated before the sweep kept it). Each entry: mean ± 95% CI over seeds "
              "(t-distribution); one seed: the value alone. Success rate: fraction of evaluation episodes that "
              "crossed the finish line; mean return and distance (m) over the same episodes; training time "
              "(s) of train.run over all of a cell's sessions (compiles included; work redone after a cut not "
              "counted). Paper columns: the study's Tables 3-5.", ""]
    for algo in algos:
        num = paper.TABLE_NUMBERS.get(algo)
        title = f"Table {num} (ours). " if num else ""
        lines += [f"## {title}{paper.ALGO_LABELS.get(algo, algo)}", ""]
        lines += _table(TABLE_HEADER, algo_table_rows(algo, agg, baseline, preps))
        lines += [""]

    est = {k: v["acc_std_avg"] for k, v in agg.items() if v["acc_std_avg"] is not None}
    ours = claim_verdicts(est)
    theirs = {c["key"]: c for c in claim_verdicts(paper_estimates())}
    lines += ["## Claims of section 4.1", "",
              "Tested on the Average column (Welch 95% CI of each difference; see `experiments/tables.py`). "
              "reproduced: every comparison significant in the claimed direction; not reproduced: one "
              "significant the other way; inconclusive: neither (e.g. one seed per cell: no CI). After the verdict: "
              "whether the compared cells walk (success target above); a verdict says something about the study's "
              "claims only among walking policies.", ""]
    seeds_per_cell = [v["n"] for v in agg.values()]
    if max(seeds_per_cell, default=0) < 2:
        lines += ["With fewer than 2 seeds in a cell there is no confidence interval, so every claim is "
                  "inconclusive; the evidence column still shows the point-estimate differences.", ""]
    elif min(seeds_per_cell) < 2:
        lines += ["Cells with fewer than 2 seeds have no confidence interval: a comparison that involves one is "
                  "unresolved (the evidence column shows its point-estimate difference), so a claim that needs "
                  "one is at best inconclusive, or not reproduced where another comparison is significant the "
                  "other way.", ""]
    claim_rows = [[c["claim"], c["paper_words"], c["tested_as"],
                   f"**{c['verdict']}**; {walking_qualifier(c['cells'], agg, success_target)}", c["evidence"],
                   theirs[c["key"]]["verdict"]] for c in ours]
    lines += _table(("Claim", "Paper", "Tested as", "Verdict (this sweep)", "Evidence (Average, m/s^2)",
                     "On the paper's own numbers"), claim_rows)
    lines += [""]
    return "\n".join(lines)


def rewrite(sweep_dir: str | os.PathLike, success_target: float = DEFAULT_SUCCESS_TARGET) -> Path:
    """Rebuilds summary.md from the sweep folder's summary.csv (and config.json)."""
    import json
    sweep_dir = Path(sweep_dir)
    rows = read_summary_csv(sweep_dir / "summary.csv")
    meta = {}
    if (sweep_dir / "config.json").is_file():
        meta = json.loads((sweep_dir / "config.json").read_text())
    atomic_write_text(sweep_dir / "summary.md", build_markdown(rows, meta, success_target))
    return sweep_dir / "summary.md"


def success_target_arg(text: str) -> float:
    """argparse type of --success-target: a fraction in (0, 1]."""
    value = float(text)
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1], got {text}")
    return value


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.tables", description="rewrites SWEEP_DIR/summary.md "
                                "from its summary.csv and config.json")
    p.add_argument("sweep_dir")
    p.add_argument("--success-target", type=success_target_arg, default=DEFAULT_SUCCESS_TARGET,
                   help="success rate (mean over seeds) at which a cell walks (default %(default)s)")
    args = p.parse_args(argv)
    print(rewrite(args.sweep_dir, args.success_target))
    return 0


if __name__ == "__main__":
    sys.exit(main())
