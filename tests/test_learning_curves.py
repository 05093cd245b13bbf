"""experiments.learning_curves: the curve of a run resumed across sessions, the evaluator's curve, the CLI."""

import csv
import math

import pytest

from experiments import learning_curves
from op3mjx.reporter import METRIC_COLUMNS


def _write_metrics(run, rows):
    run.mkdir(parents=True, exist_ok=True)
    with (run / "metrics.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, METRIC_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({c: r.get(c, "") for c in METRIC_COLUMNS})


def _row(session, steps, t, success, ret, eval_success=""):
    return {"session": session, "env_steps": steps, "session_time_s": t, "source": "train", "success_rate": success,
            "episode_return": ret, "eval_success_rate": eval_success}


@pytest.fixture
def resumed_run(tmp_path):
    run = tmp_path / "run"
    _write_metrics(run, [_row(0, 100, 50.0, 0.1, -5, 0.0), _row(0, 200, 90.0, 0.5, 1, ""),
                         _row(1, 300, 30.0, 0.85, 6, 0.6), _row(1, 400, 60.0, 0.9, 8, 0.95)])
    return run


def test_resumed_sessions_add_up_and_the_evaluator_has_its_own_curve(resumed_run):
    c = learning_curves.read_curve(resumed_run)
    assert c["wall_s"] == [50.0, 90.0, 120.0, 150.0]  # the second session's clock starts after the first's 90 s
    assert c["eval_success_rate"][0] == 0.0 and math.isnan(c["eval_success_rate"][1])
    assert learning_curves.time_to(c, 0.8) == (300.0, 120.0)
    assert learning_curves.time_to(c, 0.8, "eval_success_rate") == (400.0, 150.0)
    assert learning_curves.time_to(c, 0.99) is None


def test_cli_prints_both_times_and_writes_the_figure(resumed_run, tmp_path, capsys):
    out = tmp_path / "curves.png"
    assert learning_curves.main([str(resumed_run), "--out", str(out), "--label", "ppo"]) == 0
    printed = capsys.readouterr().out
    assert "ppo: success >= 0.8 at 300 env steps, 120 s" in printed
    assert "evaluator success >= 0.8 at 400 env steps, 150 s" in printed
    assert out.stat().st_size > 1000


def test_cli_rejects_a_folder_without_training_rows(tmp_path, capsys):
    _write_metrics(tmp_path / "empty", [])
    assert learning_curves.main([str(tmp_path / "empty"), "--out", str(tmp_path / "x.png")]) == 2
    assert "no training rows" in capsys.readouterr().err
