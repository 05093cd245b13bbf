"""experiments.videos: native films of a crossing, the best cell per algorithm, the sweep's films."""

import json
import shutil
from pathlib import Path

import imageio.v2 as imageio
import pytest

from experiments import videos
from op3mjx import export
from op3mjx.env import EnvConfig, OP3Env
from test_deploy import make_params

REPO = Path(__file__).resolve().parent.parent
SHIPPED = REPO / "assets" / "policies" / "ppo_proprio_course_gpu"


@pytest.fixture(scope="module")
def zero_policy(tmp_path_factory):
    """Action 0 in every state: the default gait, which falls on paper_x4."""
    env = OP3Env(EnvConfig(terrain="paper_x4", preprocess="raw"))
    _, params = make_params(env.observation_size, seed=3, zero_output=True)
    return export.export_policy(params, env.config, tmp_path_factory.mktemp("zero"), algo="trpo")


def _frames(path: Path) -> int:
    return len(imageio.mimread(path, memtest=False))


def test_the_shipped_policy_is_filmed_crossing_paper_x4(tmp_path):
    film = videos.film_crossing(SHIPPED, "paper_x4", tmp_path / "ppo.mp4", tries=4)
    assert film["crossed"] and 1 <= film["tries"] <= 4
    assert film["distance_m"] > 1.2  # the course is 1.35 m from the start line to the finish
    # the film lasts the episode (0.3 s per gait step) and the stance before it (under 1 s)
    walked = film["length_steps"] * 0.3 * videos.FPS
    assert walked <= _frames(tmp_path / "ppo.mp4") <= walked + videos.FPS


def test_a_policy_that_never_crosses_spends_its_tries_and_keeps_the_last_film(zero_policy, tmp_path):
    film = videos.film_crossing(zero_policy, "paper_x4", tmp_path / "zero.gif", tries=2, num_steps=2)
    assert not film["crossed"] and film["tries"] == 2 and film["length_steps"] == 2
    assert 2 * 0.3 * videos.FPS <= _frames(tmp_path / "zero.gif") <= (2 * 0.3 + 1) * videos.FPS


def test_bad_film_settings_are_refused_before_any_episode(zero_policy, tmp_path):
    with pytest.raises(ValueError, match="mp4 or .gif"):
        videos.film_crossing(zero_policy, "paper_x4", tmp_path / "film.avi")
    with pytest.raises(ValueError, match="tries"):
        videos.film_crossing(zero_policy, "paper_x4", tmp_path / "film.mp4", tries=0)
    assert not any(tmp_path.iterdir())


def test_best_cell_per_algo_takes_success_then_distance_and_skips_the_baseline():
    rows = [{"algo": "default", "seed": None, "success_rate": 1.0, "mean_distance_m": 1.4},
            {"algo": "ppo", "seed": 0, "success_rate": 0.5, "mean_distance_m": 0.9},
            {"algo": "ppo", "seed": 1, "success_rate": 0.5, "mean_distance_m": 1.1},
            {"algo": "ppo", "seed": 2, "success_rate": 0.2, "mean_distance_m": 1.3},
            {"algo": "a2c", "seed": 0, "success_rate": None, "mean_distance_m": 0.1}]
    best = videos.best_cell_per_algo(rows)
    assert set(best) == {"ppo", "a2c"} and best["ppo"]["seed"] == 1 and best["a2c"]["seed"] == 0


def test_sweep_videos_film_each_algorithms_best_cell_and_skip_cells_without_a_policy(zero_policy, tmp_path, capsys):
    out = tmp_path / "sweep"
    shutil.copytree(zero_policy, out / "cells" / "trpo_raw_s1" / "policy_export")
    (out / "cells" / "a2c_raw_s0").mkdir(parents=True)
    rows = [{"algo": "trpo", "preprocess": "raw", "seed": 0, "success_rate": 0.0, "run_dir": "cells/trpo_raw_s0",
             "terrain": "paper_x4"},
            {"algo": "trpo", "preprocess": "raw", "seed": 1, "success_rate": 0.1, "run_dir": "cells/trpo_raw_s1",
             "terrain": "paper_x4"},
            {"algo": "a2c", "preprocess": "raw", "seed": 0, "success_rate": 0.0, "run_dir": "cells/a2c_raw_s0",
             "terrain": "paper_x4"}]
    films = videos.sweep_videos(out, rows, out / "figures", "policy_export", tries=1, num_steps=1)
    assert [(f["algo"], f["seed"], f["video"]) for f in films] == [("trpo", 1, "figures/video_trpo.mp4")]
    assert (out / "figures" / "video_trpo.mp4").stat().st_size > 0
    assert json.loads((out / "figures" / videos.VIDEOS_FILE).read_text()) == films
    assert "a2c" in capsys.readouterr().err


def test_cli_films_each_policy_and_reports_a_missing_folder(zero_policy, tmp_path, capsys):
    out = tmp_path / "films"
    assert videos.main([str(zero_policy), "--out", str(out), "--tries", "1", "--terrain", "flat"]) == 0
    listed = json.loads((out / videos.VIDEOS_FILE).read_text())
    assert [Path(f["video"]).name for f in listed] == [f"{zero_policy.name}.mp4"] and listed[0]["crossed"]
    assert videos.main([str(tmp_path / "nowhere"), "--out", str(out)]) == 2
    assert "error" in capsys.readouterr().err
