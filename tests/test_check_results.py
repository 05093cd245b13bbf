"""experiments.check_results' comparison and report on synthetic counts (no episodes run)."""

import math

import pytest

from experiments import check_results as cr


def test_tolerance_is_three_standard_errors_of_a_difference_plus_half_an_episode():
    assert cr.tolerance(0.5, 100, 100) == pytest.approx(3 * math.sqrt(0.25 * 0.02) + 0.005)
    assert cr.tolerance(1.0, 128, 16) == pytest.approx(0.5 / 16)  # a perfect record tolerates no failure
    for bad in ((1.5, 10, 10), (0.5, 0, 10), (0.5, 10, 0)):
        with pytest.raises(ValueError):
            cr.tolerance(*bad)


def test_rows_flag_drift_beyond_sampling_noise():
    same = cr.Row("a", 93, 128, 96, 128)
    assert same.drift == pytest.approx(3 / 128) and same.ok
    dropped = cr.Row("b", 93, 128, 40, 128)
    assert dropped.drift == pytest.approx(-53 / 128) and not dropped.ok
    risen = cr.Row("c", 10, 128, 60, 128)
    assert risen.drift > 0 and not risen.ok  # drift either way is reported
    assert not cr.Row("d", 128, 128, 127, 128).ok and cr.Row("e", 128, 128, 128, 128).ok
    assert cr.Row("f", 2, 41, 2, 9).ok  # fewer episodes (--quick): judged on rates
    assert not cr.Row("g", 0, 11, 1, 11).ok


def test_run_checks_quick_episodes_table_and_exit_status(monkeypatch, capsys):
    asked = []

    def measure_half(episodes):
        asked.append(episodes)
        return episodes // 2

    checks = (cr.Check("half as recorded", 64, 128, measure_half),
              cr.Check("never, recorded always", 11, 11, lambda n: 0, quick=5))
    rows = cr.run_checks(checks, quick=True)
    assert asked == [cr.QUICK_EPISODES] and [(r.measured_count, r.measured_episodes) for r in rows] == [(8, 16), (0, 5)]
    assert [r.ok for r in rows] == [True, False]
    table = cr.format_table(rows).splitlines()
    assert table[0] == "| check | expected | measured | drift | ok |"
    assert table[2] == "| half as recorded | 64/128 (0.500) | 8/16 (0.500) | +0.000 | yes |"
    assert table[3] == "| never, recorded always | 11/11 (1.000) | 0/5 (0.000) | -1.000 | DRIFT |"
    assert cr.run_checks(checks[:1])[0].measured_episodes == 128 and asked[-1] == 128
    with pytest.raises(ValueError, match="measured 9 of 5"):
        cr.run_checks([cr.Check("too many", 1, 5, lambda n: 9)])
    with pytest.raises(ValueError, match="recorded count 6 of 5"):
        cr.Check("bad record", 6, 5, measure_half)

    monkeypatch.setattr(cr, "CHECKS", checks)
    assert cr.main(["--quick", "--only", "never"]) == 1
    out = capsys.readouterr().out
    assert "never, recorded always" in out and "half as recorded" not in out and "1 of 1 checks drifted" in out
    assert cr.main(["--quick", "--only", "half"]) == 0
    with pytest.raises(SystemExit):
        cr.main(["--only", "no such check"])
