"""The robustness report as files: report.md (tables per scenario, held-out terrain and course family, with
the paired acc-std differences and a verdict per case), report.json and the bar charts (`scenarios.png`,
`heldout.png`). `op3mjx.robustness.run` makes the report; `experiments.robustness` writes it with `write`.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from op3mjx import run_io


def family_summary(report: dict) -> list[dict]:
    """Per course family: cases, episodes, policy and default success (pooled over the family's courses) and the
    policy's worst course."""
    out = []
    families = dict.fromkeys(r["family"] for r in report["rows"] if r["kind"] == "course" and "policy" in r)
    for family in families:
        rows = [r for r in report["rows"] if r.get("family") == family and "policy" in r]
        worst = min(rows, key=lambda r: r["policy"]["success_rate"])
        out.append({"family": family, "courses": len(rows), "episodes": len(rows) * report["episodes"],
                    "policy_success": float(np.mean([r["policy"]["success_rate"] for r in rows])),
                    "default_success": float(np.mean([r["default"]["success_rate"] for r in rows])),
                    "policy_worst_success": worst["policy"]["success_rate"], "policy_worst_case": worst["case"]})
    return out


def _fmt(row: dict, who: str) -> list[str]:
    s = row[who]
    return [f"{s['success_rate']:.2f}", f"{s['no_fall_rate']:.2f}", f"{s['mean_distance_m']:.2f}",
            f"{s['acc_std_x']:.2f} / {s['acc_std_y']:.2f} / {s['acc_std_z']:.2f}"]


def _diff_text(row: dict) -> str:
    diff = row.get("acc_std_diff")  # absent in reports written before it was recorded
    if not diff or diff["mean"] is None:
        return "n/a"
    return f"{diff['mean']:+.3f}" + ("" if diff["ci95"] is None else f" ± {diff['ci95']:.3f}")


def verdict(row: dict) -> str:
    """Success and no-fall decide; where both are equal, the paired acc-std difference (if its 95% CI
    excludes 0) says which one walks more smoothly."""
    p, d = row["policy"], row["default"]
    key = lambda s: (round(s["success_rate"], 6), round(s["no_fall_rate"], 6))  # noqa: E731
    if key(p) == key(d):
        diff = row.get("acc_std_diff") or {}
        if diff.get("ci95") is not None and abs(diff["mean"]) > diff["ci95"]:
            return "same, policy smoother" if diff["mean"] < 0 else "same, default smoother"
        return "same"
    if p["success_rate"] >= d["success_rate"] and p["no_fall_rate"] >= d["no_fall_rate"]:
        return "policy better"
    if p["success_rate"] <= d["success_rate"] and p["no_fall_rate"] <= d["no_fall_rate"]:
        return "default as good or better"
    return "mixed"


def _range_text(value) -> str:
    if value is None:
        return "off"
    if isinstance(value, (list, tuple)):
        return f"{value[0]:g}-{value[1]:g}"
    return f"{value:g}"


def markdown(report: dict, note: str = "") -> str:
    """The report as markdown: settings, one table per kind, and where the default gait holds up."""
    lines = [f"# Robustness report: `{report['subject']}`", ""]
    if note:
        lines += [note, ""]
    if not report.get("complete", True):
        lines += ["**PARTIAL**: the run stopped (or is still running) before every case was evaluated; the "
                  "tables hold the cases finished so far.", ""]
    lines += [f"Device: {report['device']}; backend {report['backend']}; {report['episodes']} episodes per case "
              f"(seed {report['seed']}), up to {report['steps']} gait steps (0.3 s each); training terrain "
              f"`{report['training_terrain']}`; took {report['wall_s']:.0f} s.", "",
              "Success: crossed the finish line. No-fall: no fall and finite physics (a timeout counts as no "
              "fall; turning scenarios are judged by it). Distance: along the course (m). acc std: trunk "
              "accelerometer std x / y / z over the episode (m/s^2). Default: the untrained default gait "
              "(action 0). Δ acc std: policy minus default of the per-episode acc std (mean of x, y, z) over the "
              "same episodes, mean ± 95% CI; negative: the policy walks more smoothly.", ""]
    if report.get("randomization"):
        ranges = "; ".join(f"{k} {_range_text(v)}" for k, v in report["randomization"].items())
        lines += [f"Randomised robot: each episode in its own robot, terrain and IMU (`op3mjx.randomize`; the same "
                  f"draws for policy and default gait): {ranges}.", ""]
    header = ("| case | policy success | policy no-fall | policy dist (m) | policy acc std x/y/z | default success "
              "| default no-fall | default dist (m) | default acc std x/y/z | Δ acc std | verdict |")
    families = family_summary(report)
    if families:
        lines += ["## Held-out course families", "",
                  "| family | courses | episodes | policy success | worst course (policy) | default success |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {f['family']} | {f['courses']} | {f['episodes']} | {f['policy_success']:.3f} | "
                  f"{f['policy_worst_success']:.3f} (`{f['policy_worst_case']}`) | {f['default_success']:.3f} |"
                  for f in families] + [""]
    for kind, title in (("scenario", "Scenarios"), ("heldout", "Held-out terrains (unseen in training)"),
                        ("course", "Held-out courses (off the training lattice, `op3mjx.course`)")):
        rows = [r for r in report["rows"] if r["kind"] == kind]
        if not rows:
            continue
        lines += [f"## {title}", "", header, "|" + "---|" * 11]
        for r in rows:
            if "skipped" in r:
                lines.append(f"| {r['case']} | " + " | ".join(["n/a"] * 9) + f" | skipped ({r['skipped']}) |")
                continue
            lines.append(f"| {r['case']} | " + " | ".join(_fmt(r, "policy") + _fmt(r, "default")) +
                         f" | {_diff_text(r)} | {verdict(r)} |")
        lines += [""] + [f"- `{r['case']}`: {r['description']}" for r in rows] + [""]
    impulse = [r for r in report["rows"] if "policy" in r and "mean_ball_impulse" in r["policy"]]
    if impulse:
        lines += ["Ball impulse on the robot per episode (N s, mean): " + "; ".join(
            f"`{r['case']}` policy {r['policy']['mean_ball_impulse']:.3f}, default "
            f"{r['default']['mean_ball_impulse']:.3f}" for r in impulse) + ".", ""]
    holds = [r["case"] for r in report["rows"] if "policy" in r and verdict(r).startswith(("same", "default"))]
    if holds:
        lines += [f"The default gait survives as well as the trained policy (success and no-fall at least as "
                  f"high) in: {', '.join(f'`{c}`' for c in holds)}.", ""]
    lines += ["Figures: `scenarios.png`, `heldout.png` (bars: trained policy vs default gait).", ""]
    return "\n".join(lines)


def plot(report: dict, out_dir: Path) -> list[str]:
    """Bar charts (success, no-fall, distance, trunk-acc std) per case, policy vs default; returns the PNG
    names."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = []
    for kind, title, fname in (("scenario", "Scenarios", "scenarios.png"),
                               ("heldout", "Held-out terrains", "heldout.png"),
                               ("course", "Held-out courses", "courses.png")):
        rows = [r for r in report["rows"] if r["kind"] == kind and "policy" in r]
        if not rows:
            continue
        x = np.arange(len(rows))
        fig, axes = plt.subplots(4, 1, figsize=(max(6.0, 0.9 * len(rows) + 2), 11.5), sharex=True)
        for ax, (key, label) in zip(axes, (("success_rate", "success rate"), ("no_fall_rate", "no-fall rate"),
                                           ("mean_distance_m", "distance (m)"),
                                           ("acc_std_avg", "trunk acc std,\nmean of x/y/z (m/s$^2$)"))):
            for k, (who, colour) in enumerate((("policy", "tab:blue"), ("default", "tab:gray"))):
                ax.bar(x + (k - 0.5) * 0.38, [r[who][key] for r in rows], 0.38, color=colour,
                       label="trained policy" if who == "policy" else "default gait (action 0)")
            ax.set_ylabel(label)
            if key.endswith("_rate"):
                ax.set_ylim(0, 1.05)
            ax.grid(axis="y", alpha=0.3)
        axes[0].legend(loc="upper right", fontsize=8)
        axes[0].set_title(f"{title}: {report['episodes']} episodes each, {report['device']}, {report['backend']}")
        axes[-1].set_xticks(x, [r["case"] for r in rows], rotation=35, ha="right")
        fig.tight_layout()
        tmp = run_io.tmp_path_for(out_dir / fname)
        fig.savefig(tmp, dpi=110, format="png")
        plt.close(fig)
        tmp.replace(out_dir / fname)
        names.append(fname)
    return names


def write(report: dict, out_dir: str | Path, note: str = "") -> list[Path]:
    """report.json, report.md and the PNGs in out_dir (atomic writes); returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    report = dict(report, note=note)
    run_io.atomic_write_text(out_dir / "report.json", json.dumps(run_io.jsonable(report), indent=2) + "\n")
    run_io.atomic_write_text(out_dir / "report.md", markdown(report, note))
    pngs = plot(report, out_dir)
    return [out_dir / "report.json", out_dir / "report.md"] + [out_dir / p for p in pngs]
