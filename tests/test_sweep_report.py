"""The sweep's report on synthetic cell folders (no training): the success-only acc std, which cells walk, the
claims' walking qualifier, and the learning-curve figures."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import claims, figures, sweep, tables
from experiments import paper_results as paper
from op3mjx import rollout, run_io

ACC = {"x": 1.0, "y": 2.0, "z": 3.0}


def _eval(success_rate: float, acc_shift: float, walked_acc_shift: float | None, old_format: bool = False) -> dict:
    """A cell's summary.json 'eval': acc std x/y/z = ACC + acc_shift; over its successful episodes ACC +
    walked_acc_shift (None: no successful episode); old_format: written before the success-only keys existed."""
    ev = {"episodes": 4, "success_rate": success_rate, "fall_rate": 1.0 - success_rate, "mean_return": 1.0,
          "mean_distance_m": 2.0 * success_rate, "mean_length_steps": 8.0,
          **{f"acc_std_{k}": v + acc_shift for k, v in ACC.items()}, "acc_std_avg": 2.0 + acc_shift}
    if not old_format:
        ev.update({f"success_acc_std_{k}": None if walked_acc_shift is None else v + walked_acc_shift
                   for k, v in ACC.items()})
        ev["success_acc_std_avg"] = None if walked_acc_shift is None else 2.0 + walked_acc_shift
    return ev


def _plan(out: Path, preprocess: str):
    args = sweep.build_parser().parse_args(["--preset", "smoke", "--algos", "ppo", "--preprocess", preprocess,
                                            "--seeds", "0,1", "--out", str(out)])
    return sweep.make_plan(args, "smoke")


def _write_cell(plan, name: str, ev: dict) -> None:
    run_dir = Path(next(c for c in plan.cells if c.name == name).run_config.out_dir)
    run_io.write_json(run_dir / "summary.json", {"eval": ev, "env_steps": 64, "training_time_total_s": 10.0,
                                                 "eval_episodes": plan.settings["eval_episodes"],
                                                 "eval_seed": plan.settings["eval_seed"], "terrain": "paper"})


def _md_rows(md: str, heading: str) -> dict[str, dict[str, str]]:
    """{first column: {header: cell}} of the markdown table under the '## ' heading containing `heading`."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## ") and heading in line)
    table, header = {}, None
    for line in lines[start + 1:]:
        if line.startswith("## "):
            break
        if line.startswith("| ") and not line.startswith("|---"):
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            if header is None:
                header = cells
            else:
                table[cells[0]] = dict(zip(header, cells))
    return table


def test_table_writer_handles_cells_that_walk_in_no_episode_and_in_every_episode(tmp_path):
    plan = _plan(tmp_path / "out", "raw,wavelet,fuzzy_a,fuzzy_b")
    for seed, shift in ((0, 0.0), (1, 0.2)):
        _write_cell(plan, f"ppo_raw_s{seed}", _eval(0.0, shift, None))  # walks in no episode
        _write_cell(plan, f"ppo_wavelet_s{seed}", _eval(1.0, shift, shift))  # walks in every episode
        _write_cell(plan, f"ppo_fuzzy_a_s{seed}", _eval(0.5, shift, None, old_format=True))  # before the keys
    _write_cell(plan, "ppo_fuzzy_b_s0", _eval(0.25, 0.0, -0.5))  # one seed walks once, the other never
    _write_cell(plan, "ppo_fuzzy_b_s1", _eval(0.0, 0.1, None))
    rows = sweep.write_summaries(plan, {"settings": plan.settings, "grid": plan.grid})

    back = tables.read_summary_csv(plan.out / "summary.csv")
    by_cell = {(r["preprocess"], r["seed"]): r for r in back}
    assert by_cell[("raw", 0)]["success_acc_std_avg"] is None and by_cell[("raw", 0)]["acc_std_avg"] == 2.0
    assert by_cell[("wavelet", 1)]["success_acc_std_z"] == pytest.approx(3.2)
    assert len(rows) == len(back) == 8
    md = (plan.out / "summary.md").read_text()
    ppo = _md_rows(md, "PPO")
    walked = "Average, successful episodes"
    assert ppo["Original"][walked] == "no success" and ppo["Original"]["Success rate"] == "0.00 ± 0.00"
    assert ppo["Original"]["Average"] == claims.fmt(claims.Estimate.of([2.0, 2.2]), 3)
    # every episode walked: the successful episodes' Average is the all-episode one
    assert ppo["Wavelet"][walked] == ppo["Wavelet"]["Average"] == claims.fmt(claims.Estimate.of([2.0, 2.2]), 3)
    assert ppo["Wavelet"]["Success rate"] == "1.00 ± 0.00" and ppo["Wavelet"]["Distance (m)"] == "2.000 ± 0.000"
    assert ppo["Fuzzy (type A)"][walked] == "not recorded"  # it succeeded, but its summary predates the keys
    assert ppo["Fuzzy (type B)"][walked] == "1.500 (1 of 2 seeds)"
    walking = next(line for line in md.splitlines() if line.startswith("Walking: "))
    assert "at least 0.80" in walking and "**3 of the 4 cells are below the target.**" in walking
    assert "PPO + Original 0.000 (s0 0.000, s1 0.000)" in walking
    assert "PPO + Fuzzy (type B) 0.125 (s0 0.250, s1 0.000)" in walking and "PPO + Wavelet" not in walking
    claim_rows = _md_rows(md, "Claims")
    verdict = claim_rows["Wavelet lowers the std (Average) for every algorithm"]["Verdict (this sweep)"]
    assert verdict == "**inconclusive**; 1 of 2 cells walk; below the success target: PPO + Original", verdict
    # a lower target: the cells at 0.5 walk too
    low = tables.build_markdown(back, {}, success_target=0.5)
    assert "**2 of the 4 cells are below the target.**" in low and "PPO + Fuzzy (type A)" not in \
        next(line for line in low.splitlines() if line.startswith("Walking: "))


def _grid(success: float) -> list[dict]:
    """The full 3 x 4 grid at the paper's numbers, 3 seeds a cell, every seed at this success rate."""
    rows = []
    for algo, table in paper.PAPER_TABLES.items():
        for prep, (x, y, z, avg) in table.items():
            for seed, d in enumerate((-1e-4, 0.0, 1e-4)):
                rows.append({"algo": algo, "preprocess": prep, "seed": seed, "acc_std_x": x + d, "acc_std_y": y + d,
                             "acc_std_z": z + d, "acc_std_avg": avg + d, "success_rate": success})
    return rows


@pytest.mark.parametrize("success, words", [
    (1.0, "among walking policies"),
    (0.1, "policies do not walk: the comparison is not between walking controllers"),
])
def test_claim_verdicts_say_whether_the_cells_walk(success, words):
    md = tables.build_markdown(_grid(success), {})
    claims = _md_rows(md, "Claims")
    claims.pop("Claim", None)
    assert len(claims) == 5
    for row in claims.values():  # the paper's own numbers: every claim holds, and the words say among what
        assert row["Verdict (this sweep)"] == f"**reproduced**; {words}", row
    walking = next(line for line in md.splitlines() if line.startswith("Walking: "))
    assert ("Every one of the 12 cells walks." in walking) == (success == 1.0)
    assert ("**No cell walks: all 12 are below the target**" in walking) == (success < 0.8)


def test_success_target_must_be_a_fraction():
    with pytest.raises(ValueError, match=r"success_target must be in \(0, 1\]"):
        tables.build_markdown(_grid(1.0), {}, success_target=0.0)
    with pytest.raises(SystemExit):
        sweep.build_parser().parse_args(["--success-target", "1.5"])
    assert sweep.build_parser().parse_args(["--success-target", "0.9"]).success_target == 0.9


def test_eval_summary_keeps_the_successful_episodes_acc_std():
    n = np.zeros(3)
    acc = np.array([[1.0, 2.0, 3.0], [9.0, 9.0, 9.0], [3.0, 4.0, 5.0]])
    result = rollout.EvalResult(returns=n, success=np.array([True, False, True]), fell=n > 0, nonfinite=n > 0,
                                distance=n, length=n, acc_std=acc, terms={})
    s = result.summary()
    assert s["acc_std_avg"] == pytest.approx(acc.mean())
    assert [s[f"success_acc_std_{k}"] for k in ("x", "y", "z", "avg")] == pytest.approx([2.0, 3.0, 4.0, 3.0])
    none = rollout.EvalResult(returns=n, success=n > 0, fell=n > 0, nonfinite=n > 0, distance=n, length=n,
                              acc_std=acc, terms={}).summary()
    assert none["success_acc_std_avg"] is None and none["acc_std_x"] == pytest.approx(13.0 / 3)
    json.dumps(none, allow_nan=False)  # strict JSON, as summary.json is written


def test_learning_curves_per_algorithm_over_env_steps_and_wall_clock(tmp_path, monkeypatch):
    drawn = {}

    def keep_lines(fig, path):
        def xy(line):
            return np.asarray(line.get_xdata(), float).tolist(), np.asarray(line.get_ydata(), float).tolist()
        drawn[path.name] = {"title": fig.get_suptitle(), "lines": [[xy(ln) for ln in ax.get_lines()] for ax in fig.axes]}
        figures.plt.close(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep_lines)
    run = tmp_path / "cells" / "ppo_raw_s0"
    columns = ("session", "env_steps", "session_time_s", "source", "success_rate", "episode_return")
    run_io.write_csv(run / "metrics.csv", columns, [  # two sessions: the second's clock restarts at 0
        {"session": 0, "env_steps": 100, "session_time_s": 5.0, "source": "train", "success_rate": 0.0,
         "episode_return": -10.0},
        {"session": 1, "env_steps": 200, "session_time_s": 2.0, "source": "train", "success_rate": 0.5,
         "episode_return": 3.0}])
    rows = [{"algo": "ppo", "preprocess": "raw", "seed": 0, "run_dir": "cells/ppo_raw_s0"},
            {"algo": "ppo", "preprocess": "wavelet", "seed": 0, "run_dir": "cells/ppo_wavelet_s0"},  # no metrics
            {"algo": "default_gait", "preprocess": "none", "seed": None, "run_dir": "baseline.json",
             "mean_return": -20.0}]
    paths = figures.learning_curve_figures(tmp_path, rows, rows[2], success_target=0.8)
    assert [p.name for p in paths] == ["learning_curves_ppo.png"]
    fig = drawn["learning_curves_ppo.png"]
    assert "no training curve yet: wavelet s0" in fig["title"]
    success_steps, success_wall, return_steps, return_wall = fig["lines"]
    assert success_steps[0] == ([100.0, 200.0], [0.0, 0.5]) and success_steps[1] == ([0, 1], [0.8, 0.8])
    assert success_wall[0] == ([5.0, 7.0], [0.0, 0.5])  # wall-clock over the sessions
    assert return_steps[0] == ([100.0, 200.0], [-10.0, 3.0]) and return_wall[1][1] == [-20.0, -20.0]


def test_acc_std_figure_marks_the_successful_episodes_average(tmp_path, monkeypatch):
    marked = []

    def keep_markers(fig, path):
        marked.extend((float(x), float(y)) for ln in fig.axes[0].get_lines() if ln.get_marker() == "D"
                      for x, y in zip(ln.get_xdata(), ln.get_ydata()))
        figures.plt.close(fig)
        return path

    monkeypatch.setattr(figures, "_save", keep_markers)
    rows = [{"algo": "ppo", "preprocess": "raw", "seed": s, "acc_std_avg": 2.0, "success_rate": 0.0,
             "success_acc_std_avg": None} for s in range(2)]  # walks in no episode: no marker
    rows += [{"algo": "ppo", "preprocess": "wavelet", "seed": s, "acc_std_avg": 2.5, "success_rate": 1.0,
              "success_acc_std_avg": v} for s, v in enumerate((1.5, 1.7))]
    figures.acc_std_figure(tmp_path, rows, None)
    assert len(marked) == 1 and marked[0] == pytest.approx((-0.1, 1.6))  # at the Wavelet bar (2nd of 4)
