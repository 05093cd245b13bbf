"""experiments.backend_agreement: the episode-by-episode comparison of two evaluations."""

import json
from pathlib import Path

import pytest

from experiments import backend_agreement as ba
from op3mjx import evaluate

SHIPPED = Path(__file__).resolve().parent.parent / "assets" / "policies" / "ppo_proprio_course_gpu"


def _record(success, distance, backend="mujoco", starts=None, terrain="paper_x4"):
    n = len(success)
    return {"backend": backend, "terrain": terrain, "episodes": n,
            "per_episode": {"start_x_m": starts or [0.01 * i for i in range(n)], "success": success,
                            "distance_m": distance}}


def test_mcnemar_matches_the_binomial_tail():
    # 17 against 8 discordant pairs: 2 P(X <= 8), X ~ B(25, 1/2) = 0.10775 (scipy.stats.binomtest)
    assert ba.mcnemar_exact_p(17, 8) == pytest.approx(0.107752, abs=1e-6)
    assert ba.mcnemar_exact_p(8, 17) == ba.mcnemar_exact_p(17, 8)
    assert ba.mcnemar_exact_p(0, 0) == 1.0 and ba.mcnemar_exact_p(3, 3) == 1.0
    assert ba.mcnemar_exact_p(10, 0) == pytest.approx(2 / 2 ** 10)


def test_the_table_counts_each_kind_of_pair():
    a = _record([True, True, False, True, False], [1.4, 1.4, 0.5, 1.4, 1.0])
    b = _record([True, False, False, False, True], [1.4, 1.1, 0.3, 0.9, 1.4], backend="mjx")
    out = ba.agreement(a, b)
    assert (out["both"], out["only_a"], out["only_b"], out["neither"]) == (1, 2, 1, 1)
    assert out["success_rate"] == [0.6, 0.4] and out["discordant_rate"] == pytest.approx(0.6)
    assert out["mean_fall_distance_m"] == [pytest.approx(0.75), pytest.approx((1.1 + 0.3 + 0.9) / 3)]
    assert out["mcnemar_p"] == pytest.approx(1.0)


def test_evaluations_that_do_not_pair_up_are_refused(tmp_path, capsys):
    a = _record([True, False], [1.4, 0.2])
    with pytest.raises(ValueError, match="start offsets"):
        ba.agreement(a, _record([True, True], [1.4, 1.4], starts=[0.0, 0.02]))
    with pytest.raises(ValueError, match="terrain"):
        ba.agreement(a, _record([True, True], [1.4, 1.4], terrain="paper"))
    (tmp_path / "a.json").write_text(json.dumps(a))
    (tmp_path / "bad.json").write_text("{not json")
    assert ba.main([str(tmp_path / "a.json"), str(tmp_path / "bad.json")]) == 2
    assert "not the JSON" in capsys.readouterr().err


def test_a_deterministic_backend_agrees_with_itself(tmp_path, capsys):
    for name in ("first", "second"):
        assert evaluate.main([str(SHIPPED), "--backend", "mujoco", "--terrain", "paper_x4", "--episodes", "2",
                              "--steps", "4", "--json"]) == 0
        (tmp_path / f"{name}.json").write_text(capsys.readouterr().out)
    assert ba.main([str(tmp_path / "first.json"), str(tmp_path / "second.json"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["episodes"] == 2 and out["only_a"] == out["only_b"] == 0 and out["mcnemar_p"] == 1.0
    assert out["both"] + out["neither"] == 2
    assert out["mean_fall_distance_m"][0] == out["mean_fall_distance_m"][1]  # the same episodes, step for step
