"""The robustness report CLI on the committed policy (tiny: one scenario, one held-out terrain, 2 episodes
of 2 gait steps) and its input errors."""

import importlib.metadata
import json
from pathlib import Path

import numpy as np
import pytest

from experiments import robustness as cli
from op3mjx import robustness, robustness_report, scene

POLICY = Path(__file__).resolve().parent.parent / "assets" / "policies" / "ppo_course_gpu"


def test_heldout_terrains_permute_and_scale_the_training_heights():
    base = scene.get_terrain("paper_x4")
    terrains = robustness.heldout_terrains(base, permutations=2, scales=(0.5, 1.5))
    assert len(terrains) == 4 and len({t.name for t in terrains}) == 4
    for t in terrains:
        assert sorted(t.platform_heights) == sorted(base.platform_heights)
        assert t.platform_heights != base.platform_heights  # never the training order
        assert t.height_scale in (base.height_scale * 0.5, base.height_scale * 1.5)
    assert robustness.heldout_terrains("flat") == []


def test_report_for_the_committed_policy(tmp_path, capsys, monkeypatch):
    out = tmp_path / "report"
    written, write = [], robustness_report.write

    def recording_write(report, out_dir, note=""):
        paths = write(report, out_dir, note)
        written.append((report, (Path(out_dir) / "report.md").read_text()))
        return paths

    monkeypatch.setattr(robustness_report, "write", recording_write)
    code = cli.main([str(POLICY), "--scenarios", "turn_left", "--episodes", "2", "--steps", "2", "--heldout", "1",
                     "--scales", "0.5", "--out", str(out), "--jax-cache", ""])
    assert code == 0
    assert "wrote" in capsys.readouterr().out
    report = json.loads((out / "report.json").read_text())
    cases = {r["case"]: r for r in report["rows"]}
    assert set(cases) == {"turn_left", "paper_x4_perm1_x0.5"}
    for row in cases.values():
        for who in ("policy", "default"):
            assert row[who]["episodes"] == 2 and 0.0 <= row[who]["no_fall_rate"] <= 1.0
    assert cases["turn_left"]["default"]["mean_distance_m"] != cases["turn_left"]["policy"]["mean_distance_m"]
    for row in cases.values():  # the paired difference over the same episodes is the difference of the means
        diff = row["acc_std_diff"]
        assert diff["episodes"] == 2 and diff["ci95"] >= 0.0
        assert diff["mean"] == pytest.approx(row["policy"]["acc_std_avg"] - row["default"]["acc_std_avg"], abs=1e-6)
    md = (out / "report.md").read_text()
    assert "| turn_left |" in md and "Held-out terrains" in md and report["device"] in md
    assert (out / "scenarios.png").stat().st_size > 1000 and (out / "heldout.png").stat().st_size > 1000
    # Saved after every finished case (partial, marked so), then complete at the end.
    assert [(len(r["rows"]), r["complete"]) for r, _ in written] == [(1, False), (2, False), (2, True)]
    assert "PARTIAL" in written[0][1] and "PARTIAL" not in md and report["complete"] is True
    assert all(r["device"] == report["device"] for r in report["rows"])
    assert report["versions"]["mujoco-mjx"] == importlib.metadata.version("mujoco-mjx")

    # The folder now holds a report: a rerun must say what to do with it.
    args = [str(POLICY), "--scenarios", "turn_left", "--episodes", "2", "--steps", "2", "--heldout", "1",
            "--scales", "0.5", "--out", str(out), "--jax-cache", ""]
    assert cli.main(args) == 2 and "--resume" in capsys.readouterr().err
    assert cli.main(args[:4] + ["3"] + args[5:] + ["--resume"]) == 2  # other settings: not comparable
    assert "episodes: 2 there, 3 now" in capsys.readouterr().err

    # Cut off after the scenario: --resume evaluates only the held-out terrain, elsewhere.
    partial = dict(report, complete=False, device="gpu: elsewhere",
                   rows=[dict(cases["turn_left"], device="gpu: elsewhere")])
    (out / "report.json").write_text(json.dumps(partial))
    evaluated = []

    def fake_case(subject, config, episodes, seed, steps, systems=(None,)):
        evaluated.append((config.scenario, len(systems)))
        kept = cases["paper_x4_perm1_x0.5"]
        return [(kept["policy"], kept["default"], kept["acc_std_diff"])] * len(systems)

    monkeypatch.setattr(robustness, "_mjx_case", fake_case)
    assert cli.main(args + ["--resume"]) == 0
    resumed = json.loads((out / "report.json").read_text())
    assert evaluated == [("staircase", 1)]  # the held-out systems only, turn_left kept
    assert [r["case"] for r in resumed["rows"]] == ["turn_left", "paper_x4_perm1_x0.5"]
    assert resumed["rows"][0] == partial["rows"][0] and resumed["complete"] is True
    assert "gpu: elsewhere" in resumed["device"] and report["device"] in resumed["device"]
    assert resumed["wall_s"] >= report["wall_s"]
    (out / "report.json").write_text("[1, 2]")
    assert cli.main(args + ["--resume"]) == 2 and "not a robustness report" in capsys.readouterr().err
    assert cli.main(args + ["--overwrite"]) == 0 and len(evaluated) == 3  # replaced: both cases again


def test_paired_acc_std_diff_and_the_verdict_it_gives():
    from types import SimpleNamespace
    rng = np.random.default_rng(0)
    default = SimpleNamespace(acc_std=rng.uniform(1.5, 2.0, (64, 3)))
    smoother = SimpleNamespace(acc_std=default.acc_std - 0.1 + rng.normal(0, 0.01, (64, 3)))
    diff = robustness.paired_acc_std_diff(smoother, default)
    assert diff["episodes"] == 64 and diff["mean"] == pytest.approx(-0.1, abs=0.01) and 0 < diff["ci95"] < 0.01
    nan = SimpleNamespace(acc_std=np.where(np.arange(64)[:, None] < 4, np.nan, smoother.acc_std))
    assert robustness.paired_acc_std_diff(nan, default)["episodes"] == 60  # non-finite episodes left out
    assert robustness.paired_acc_std_diff(SimpleNamespace(acc_std=default.acc_std[:1]),
                                          SimpleNamespace(acc_std=default.acc_std[:1]))["ci95"] is None

    same = {"success_rate": 1.0, "no_fall_rate": 1.0}
    row = lambda diff, pol=same: {"policy": pol, "default": same, "acc_std_diff": diff}  # noqa: E731
    assert robustness_report.verdict(row(diff)) == "same, policy smoother"
    assert robustness_report.verdict(row({"mean": 0.2, "ci95": 0.05, "episodes": 8})) == "same, default smoother"
    assert robustness_report.verdict(row({"mean": -0.02, "ci95": 0.05, "episodes": 8})) == "same"  # CI holds 0
    assert robustness_report.verdict(row(None)) == "same"  # a report written before the difference was recorded
    assert robustness_report.verdict(row(diff, {"success_rate": 0.5, "no_fall_rate": 1.0})) == "default as good or better"


def test_bad_input_exits_2(tmp_path, capsys):
    assert cli.main([str(POLICY), "--scenarios", "earthquake", "--out", str(tmp_path)]) == 2
    assert "valid scenarios" in capsys.readouterr().err
    assert cli.main([str(tmp_path / "missing"), "--out", str(tmp_path)]) == 2
    assert "not a folder" in capsys.readouterr().err
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "policy.json").write_text("{not json")
    assert cli.main([str(broken), "--out", str(tmp_path)]) == 2
    assert "error:" in capsys.readouterr().err
    with pytest.raises(FileNotFoundError):
        robustness.load_subject(tmp_path / "missing")


def test_randomized_report_runs_every_episode_in_its_drawn_robot(tmp_path, capsys):
    """--randomize with a one-point range (servo kp x 0.5, all else off): the native report's episodes are
    exactly those of a hand-scaled model, the MJX report's the same robots, and both differ from the nominal
    robot's; the ranges are recorded, and a resume with others is refused."""
    import copy
    import dataclasses

    import mujoco
    import numpy as np
    from op3mjx import deploy, evaluate, native_episode
    out, native = tmp_path / "randomized", tmp_path / "native"
    common = [str(POLICY), "--scenarios", "flat", "--episodes", "2", "--steps", "2", "--heldout", "0", "--jax-cache", "",
              "--randomize", "friction=none", "mass_scale=1,1", "kp_scale=0.5,0.5", "damping_scale=1,1",
              "platform_height_scale=1,1", "imu_noise_std=0", "imu_bias_std=0"]
    assert cli.main(common + ["--out", str(out)]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["randomization"]["kp_scale"] == [0.5, 0.5] and report["randomization"]["friction"] is None
    assert "Randomised robot" in (out / "report.md").read_text()
    assert cli.main(common + ["--out", str(native), "--backend", "mujoco"]) == 0
    native_report = json.loads((native / "report.json").read_text())
    assert native_report["backend"] == "mujoco" and native_report["randomization"] == report["randomization"]
    (row,), (native_row,) = report["rows"], native_report["rows"]

    default = copy.copy(deploy.Policy.load(POLICY))  # the default gait, as the report makes it
    default.layers = robustness._zero_last_layer(list(default.layers))
    config = dataclasses.replace(robustness.load_subject(POLICY).env_config, scenario="flat", terrain="flat")
    weak = scene.build_model("flat", config.sim)
    servos = np.flatnonzero(weak.actuator_biastype == mujoco.mjtBias.mjBIAS_AFFINE)
    weak.actuator_gainprm[servos, 0] *= 0.5
    weak.actuator_biasprm[servos, 1] *= 0.5
    offsets = evaluate.start_offsets(config, 2, 0)
    expected = np.mean([native_episode.run_episode(default, weak, config, float(x0), 2).distance for x0 in offsets])
    nominal = evaluate.evaluate_mujoco(default, "flat", 2, 0, 2, config=config).distance.mean()
    assert native_row["default"]["mean_distance_m"] == pytest.approx(expected, abs=1e-6)
    assert row["default"]["mean_distance_m"] == pytest.approx(expected, abs=2e-3)  # MJX: the same robots
    assert abs(expected - nominal) > 0.02  # m: weaker servos walk otherwise

    assert cli.main(common[:-1] + ["imu_bias_std=0.1", "--out", str(out), "--resume"]) == 2
    assert "randomization" in capsys.readouterr().err
    assert cli.main(common + ["gravity=1,2", "--out", str(out), "--overwrite"]) == 2
    assert "FIELD one of" in capsys.readouterr().err
