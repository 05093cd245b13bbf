"""The sweep's figures (PNG, readable without the code), from the files a sweep leaves in its folder.

    python -m experiments.figures SWEEP_DIR      # (re)draws SWEEP_DIR/figures/*.png

learning_curves_<algo>.png  success rate and mean return of the training episodes against env steps and
                       wall-clock per cell, one line per seed (the study's Figure 10), from each cell's
                       metrics.csv (`experiments.learning_curves.read_curve`)
acc_<prep>.png         trunk acceleration x / y / z over evaluation episode 0 before training (the default
                       gait) and after training with that preprocessing (Figures 11-20; Figure 15 = before,
                       Figures 16-20 = after): the 128-sample windows of the episode's steps, concatenated,
                       time axis in s (dt = 0.3 s / 128)
gait_params.png        the six policy gait parameters over the same episode without (default gait) and with
                       the trained controller (Figure 9), lengths in mm, the torso lean in deg
success_rate.png       success rate on the held episodes per algorithm x preprocessing (mean over seeds)
acc_std_avg.png        Average acc std per cell, mean +- 95% CI over seeds, over all held episodes and over the
                       successful ones alone, next to the paper's Tables 3-5

No jax: numpy + matplotlib (Agg) only.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from experiments import paper_results as paper  # noqa: E402
from experiments import claims, tables  # noqa: E402
from experiments.learning_curves import read_curve  # noqa: E402
from op3mjx import run_io  # noqa: E402

DT = 0.3 / 128  # s between accelerometer samples (one physics step)
STEP_S = 0.3  # s per gait step (one RL step)
PREP_COLOURS = {"raw": "tab:blue", "wavelet": "tab:orange", "fuzzy_a": "tab:green", "fuzzy_b": "tab:red"}
# POLICY_PARAM_NAMES order (op3mjx.gait): label, SI -> plotted factor, unit
GAIT_PARAMS = (
    ("swing_right_left", "swing scale: lateral sway", 1e3, "mm"),
    ("foot_height", "step scale: foot lift", 1e3, "mm"),
    ("z_offset", "step offset: crouch", 1e3, "mm"),
    ("x_move", "Vx scale: step length", 1e3, "mm"),
    ("y_offset", "Vy scale: extra foot spacing", 1e3, "mm"),
    ("hip_pitch_offset", "torso lean", 180.0 / math.pi, "deg"),
)


def _load_records(path: Path) -> dict[str, np.ndarray] | None:
    if not path.is_file():
        return None
    with np.load(path) as z:
        return {k: np.asarray(z[k]) for k in z.files}


def acc_trace(rec: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(time s, (N, 3) acc m/s^2) of the episode's active steps, windows concatenated in order."""
    active = np.asarray(rec["active"]) > 0.5
    windows = np.asarray(rec["acc"])[active]  # (steps, 128, 3)
    acc = windows.reshape(-1, 3)
    t = (np.arange(acc.shape[0]) + 1) * DT
    return t, acc


def gait_trace(rec: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(step edges s (steps + 1,), (steps, 6) params SI) of the active steps."""
    active = np.asarray(rec["active"]) > 0.5
    g = np.asarray(rec["gait"])[active]
    return np.arange(g.shape[0] + 1) * STEP_S, g


def _outcome(rec: Mapping[str, np.ndarray]) -> str:
    if "success" not in rec:
        return ""
    what = "crossed the finish" if bool(rec["success"]) else "fell" if bool(rec["fell"]) else "time limit"
    return f"{what}, return {float(rec['episode_return']):.1f}"


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = run_io.tmp_path_for(path)
    fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)
    tmp.replace(path)
    return path


def learning_curve_figures(out: Path, rows: Sequence[Mapping[str, Any]], baseline: Mapping | None,
                           success_target: float | None = None) -> list[Path]:
    """learning_curves_<algo>.png: success and return of the training episodes against env steps and against
    wall-clock (s, compiles included, a resumed cell's sessions added up; `learning_curves.read_curve`), one
    line per seed, coloured by preprocessing (the study's Figure 10). The success plots draw `success_target`,
    the return plots the default gait's mean return on the held episodes."""
    cells = [r for r in rows if not tables.is_baseline(r)]
    algos = [a for a in paper.ALGOS if any(r["algo"] == a for r in cells)]
    algos += sorted({r["algo"] for r in cells} - set(algos))
    paths = []
    for algo in algos:
        fig, axes = plt.subplots(2, 2, figsize=(11, 7.5), sharey="row", squeeze=False)
        plotted, without = set(), []
        for r in cells:
            if r["algo"] != algo:
                continue
            try:
                curve = read_curve(out / r["run_dir"])
            except (FileNotFoundError, ValueError):  # no metrics.csv, or no training episode ended yet
                without.append(f"{r['preprocess']} s{r['seed']}")
                continue
            prep = r["preprocess"]
            label = paper.METHOD_LABELS.get(prep, prep) if prep not in plotted else None
            plotted.add(prep)
            for col, x in enumerate(("env_steps", "wall_s")):
                for row, y in enumerate(("success_rate", "episode_return")):
                    axes[row][col].plot(curve[x], curve[y], ".-", ms=3, lw=1.0, color=PREP_COLOURS.get(prep),
                                        label=label if (row, col) == (0, 0) else None)
        for col, xlabel in enumerate(("env steps (gait steps of 0.3 s)", "wall-clock [s], compiles included")):
            axes[1][col].set_xlabel(xlabel)
            if success_target is not None:
                axes[0][col].axhline(success_target, color="gray", ls="--", lw=0.8,
                                     label=f"success target {success_target:g}" if col == 0 else None)
            if baseline is not None and baseline.get("mean_return") is not None:
                axes[1][col].axhline(baseline["mean_return"], color="k", ls="--", lw=1,
                                     label="default gait (held episodes)" if col == 0 else None)
            for row in range(2):
                axes[row][col].grid(alpha=0.3)
        axes[0][0].set_ylim(-0.02, 1.02)
        axes[0][0].set_ylabel("success rate of the training episodes [-]")
        axes[1][0].set_ylabel("mean return of the training episodes")
        for row in range(2):
            if axes[row][0].get_legend_handles_labels()[0]:
                axes[row][0].legend(fontsize=8, title="one line per seed" if row == 0 else None, title_fontsize=8)
        if not plotted:
            axes[0][0].text(0.5, 0.5, "no training episode ended yet", transform=axes[0][0].transAxes, ha="center")
        note = f"\nno training curve yet: {', '.join(without)}" if without else ""
        fig.suptitle(f"{paper.ALGO_LABELS.get(algo, algo)}: success and return during training "
                     f"(cf. the study's Figure 10){note}")
        fig.tight_layout()
        paths.append(_save(fig, out / "figures" / f"learning_curves_{algo}.png"))
    return paths


def _record_cells(out: Path, config: Mapping) -> list[dict]:
    """The trained cells with records: [{'algo', 'preprocess', 'seed', 'rec'}] (the first seed's)."""
    found = []
    for name in config.get("record_cells", []):
        meta_path = out / "records" / f"{name}.json"
        rec = _load_records(out / "records" / f"{name}.npz")
        if rec is None or not meta_path.is_file():
            continue
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        found.append({"algo": meta["algo"], "preprocess": meta["preprocess"], "seed": meta["seed"], "rec": rec})
    return found


def acc_figures(out: Path, before: Mapping | None, trained: list[dict], preps: Sequence[str]) -> list[Path]:
    paths = []
    axes_names = ("x", "y", "z")
    for prep in preps:
        after = [c for c in trained if c["preprocess"] == prep]
        columns = ([("Before training: default gait", before)] if before is not None else []) + [
            (f"After training: {c['algo'].upper()} + {paper.METHOD_LABELS.get(prep, prep)} (seed {c['seed']})",
             c["rec"]) for c in after]
        if not columns:
            continue
        fig, axes = plt.subplots(3, len(columns), figsize=(6 * len(columns), 7.5), sharey="row", squeeze=False)
        for j, (title, rec) in enumerate(columns):
            t, acc = acc_trace(rec)
            for i, name in enumerate(axes_names):
                ax = axes[i][j]
                ax.plot(t, acc[:, i], lw=0.6, color=("0.35" if j == 0 and before is not None else
                                                     PREP_COLOURS.get(prep, "tab:blue")))
                ax.grid(alpha=0.3)
                ax.set_ylabel(f"acc {name} [m/s²]")
                if i == 2:
                    ax.set_xlabel("time [s]")
            std = np.std(acc, axis=0) if len(acc) else np.full(3, np.nan)
            axes[0][j].set_title(f"{title}\n{_outcome(rec)}; std x/y/z = "
                                 f"{std[0]:.2f} / {std[1]:.2f} / {std[2]:.2f} m/s²", fontsize=9)
        sep = " " if len(columns) > 1 else "\n"  # one column is too narrow for the title on one line
        fig.suptitle(f"Trunk acceleration over evaluation episode 0,{sep}policy input: "
                     f"{paper.METHOD_LABELS.get(prep, prep)} preprocessing{sep}(cf. the study's Figures 15-20)"
                     + ("" if after else "\nno trained cell with this preprocessing yet"))
        fig.tight_layout()
        paths.append(_save(fig, out / "figures" / f"acc_{prep}.png"))
    return paths


def gait_figure(out: Path, before: Mapping | None, trained: list[dict]) -> Path | None:
    if before is None and not trained:
        return None
    algo = "ppo" if any(c["algo"] == "ppo" for c in trained) else (trained[0]["algo"] if trained else None)
    shown = [c for c in trained if c["algo"] == algo]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5), squeeze=False)
    for k, (name, label, factor, unit) in enumerate(GAIT_PARAMS):
        ax = axes[k // 3][k % 3]
        if before is not None:
            edges, g = gait_trace(before)
            if len(g):
                ax.stairs(g[:, k] * factor, edges, baseline=None, color="k", ls="--", lw=1.5,
                          label="without controller (default gait)")
        for c in shown:
            edges, g = gait_trace(c["rec"])
            if len(g):
                ax.stairs(g[:, k] * factor, edges, baseline=None, color=PREP_COLOURS.get(c["preprocess"]), lw=1.3,
                          label=f"with {c['algo'].upper()} + {paper.METHOD_LABELS.get(c['preprocess'], c['preprocess'])}")
        ax.set_title(f"{label} ({name})", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{name} [{unit}]")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle("Gait parameters over evaluation episode 0, without and with the trained controller "
                 "(cf. the study's Figure 9)")
    fig.tight_layout()
    return _save(fig, out / "figures" / "gait_params.png")


def success_figure(out: Path, rows: Sequence[Mapping[str, Any]], baseline: Mapping | None) -> Path:
    agg = tables.aggregate(rows)
    algos = [a for a in paper.ALGOS if any(k[0] == a for k in agg)]
    preps = [p for p in paper.PREPROCESSINGS if any(k[1] == p for k in agg)]
    grid = np.full((max(len(algos), 1), max(len(preps), 1)), np.nan)
    fig, ax = plt.subplots(figsize=(max(1.9 * len(preps) + 2.5, 7.5), 1.1 * max(len(algos), 1) + 2.2))
    for i, a in enumerate(algos):
        for j, p in enumerate(preps):
            est = agg.get((a, p), {}).get("success_rate")
            if est is not None:
                grid[i, j] = est.mean
                ax.text(j, i, f"{claims.fmt(est, 2)}\n(n = {agg[(a, p)]['n']})", ha="center", va="center",
                        fontsize=9, color="k")
    im = ax.imshow(grid, vmin=0.0, vmax=1.0, cmap="RdYlGn", aspect="auto")
    ax.set_xticks(range(len(preps)), [paper.METHOD_LABELS.get(p, p) for p in preps])
    ax.set_yticks(range(len(algos)), [a.upper() for a in algos])
    ax.set_xlabel("preprocessing of the accelerometer window")
    ax.set_ylabel("algorithm")
    fig.colorbar(im, ax=ax, label="success rate on the held episodes [-]")
    base = "" if baseline is None or baseline.get("success_rate") is None else \
        f"; default gait (untrained): {baseline['success_rate']:.2f}"
    ax.set_title(f"Success rate on the held evaluation episodes (crossed the finish line)\n"
                 f"mean ± 95% CI over seeds{base}", fontsize=10)
    fig.tight_layout()
    return _save(fig, out / "figures" / "success_rate.png")


def acc_std_figure(out: Path, rows: Sequence[Mapping[str, Any]], baseline: Mapping | None) -> Path:
    """acc_std_avg.png: per cell the Average acc std over all held episodes (bars, mean ± 95% CI over seeds) and
    over the successful episodes alone (white diamonds, where a seed has one), beside the paper's Tables 3-5."""
    agg = tables.aggregate(rows)
    walked_label = "successful episodes only"
    algos = [a for a in paper.ALGOS if any(k[0] == a for k in agg)]
    preps = list(paper.PREPROCESSINGS)
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5))
    width = 0.8 / len(preps)
    for j, p in enumerate(preps):
        xs = np.arange(len(algos)) + (j - (len(preps) - 1) / 2) * width
        have = [i for i, a in enumerate(algos) if agg.get((a, p), {}).get("acc_std_avg") is not None]
        if have:
            ests = [agg[(algos[i], p)]["acc_std_avg"] for i in have]
            axes[0].bar(xs[have], [e.mean for e in ests], width, color=PREP_COLOURS[p], label=paper.METHOD_LABELS[p])
            with_ci = [(x, e) for x, e in zip(xs[have], ests) if e.halfwidth is not None]  # one seed: no whisker
            if with_ci:
                axes[0].errorbar([x for x, _ in with_ci], [e.mean for _, e in with_ci],
                                 yerr=[e.halfwidth for _, e in with_ci], fmt="none", ecolor="k", capsize=3)
            for x, e in zip(xs[have], ests):
                axes[0].text(x, e.mean + (e.halfwidth or 0.0), f"n={e.n}", ha="center", va="bottom", fontsize=7)
            walked = [(x, e) for x, i in zip(xs[have], have)
                      if (e := agg[(algos[i], p)].get("success_acc_std_avg")) is not None]
            if walked:
                axes[0].errorbar([x for x, _ in walked], [e.mean for _, e in walked],
                                 yerr=[e.halfwidth or 0.0 for _, e in walked], fmt="D", ms=4, mfc="white", mec="k",
                                 ecolor="0.45", capsize=2, label=walked_label)
                walked_label = None  # one legend entry
        axes[1].bar(xs, [paper.PAPER_TABLES[a][p][3] for a in algos], width, color=PREP_COLOURS[p],
                    label=paper.METHOD_LABELS[p])
    tops = [e.mean + (e.halfwidth or 0.0) for v in agg.values() for c in ("acc_std_avg", "success_acc_std_avg")
            if (e := v.get(c)) is not None]
    if baseline is not None and baseline.get("acc_std_avg") is not None:
        axes[0].axhline(baseline["acc_std_avg"], color="k", ls="--", lw=1, label="default gait (untrained)")
        tops.append(baseline["acc_std_avg"])
    titles = ("This sweep (mean ± 95% CI over n seeds; one seed: no whisker)\nbars: all held episodes; "
              "diamonds: the successful ones alone", "The paper (Tables 3-5)")
    for ax, title in zip(axes, titles):
        ax.set_xticks(range(len(algos)), [a.upper() for a in algos])
        ax.set_xlim(-0.5, len(algos) - 0.5)
        ax.set_ylabel("Average std of trunk acceleration [m/s²]")
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylim(0.0, 1.4 * max(tops, default=1.0))  # headroom above the bars for the legend
    axes[0].legend(fontsize=8, ncol=3, loc="upper center")
    axes[1].legend(fontsize=8)
    axes[1].set_ylim(1.1, 1.42)
    fig.suptitle("Average (x, y, z) std of trunk acceleration over the held evaluation episodes")
    fig.tight_layout()
    return _save(fig, out / "figures" / "acc_std_avg.png")


def make_figures(out: str | Path, rows: Sequence[Mapping[str, Any]], config: Mapping,
                 success_target: float | None = tables.DEFAULT_SUCCESS_TARGET) -> list[Path]:
    """Every figure of the sweep in `out` (rows: summary.csv's; config: the sweep's config.json; success_target:
    the line drawn on the learning curves' success plots, None for none)."""
    out = Path(out)
    baselines = [r for r in rows if tables.is_baseline(r)]
    baseline = baselines[0] if baselines else None
    before = _load_records(out / "records" / "default_gait.npz")
    trained = _record_cells(out, config)
    preps = [p for p in paper.PREPROCESSINGS if p in config.get("grid", {}).get("preprocess", paper.PREPROCESSINGS)]
    paths = learning_curve_figures(out, rows, baseline, success_target)
    paths += acc_figures(out, before, trained, preps)
    g = gait_figure(out, before, trained)
    if g is not None:
        paths.append(g)
    if any(not tables.is_baseline(r) for r in rows):
        paths += [success_figure(out, rows, baseline), acc_std_figure(out, rows, baseline)]
    return paths


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if len(argv) != 1:
        print("usage: python -m experiments.figures SWEEP_DIR", file=sys.stderr)
        return 2
    out = Path(argv[0])
    rows = tables.read_summary_csv(out / "summary.csv")
    config = json.loads((out / "config.json").read_text(encoding="utf-8"))
    for p in make_figures(out, rows, config):
        print(p)
    return 0


if __name__ == "__main__":
    sys.exit(main())
