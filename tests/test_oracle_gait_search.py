"""experiments.oracle_gait_search: the oracle climbs only in its window before an up-step edge or on its gait
steps, and the CLI's options (terrains, height scales, randomised robots, physics) reach the episodes and the
report. How often its schedules cross is a research number, re-measured by `python -m experiments.check_results`."""

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from experiments import oracle_gait_search as og
from op3mjx import deploy, gait, scene
from op3mjx.env import EnvConfig

NAMES = gait.POLICY_PARAM_NAMES
X4 = scene.get_terrain("paper_x4")
RESULTS = Path(__file__).resolve().parent.parent / "results" / "oracle_gait_search" / "paper_x4.json"


@pytest.fixture(scope="module")
def policy():
    return deploy.Policy.load(og.POLICY_DIR)


def oracle_setting(policy, near=0.058, far=0.151):
    """The best schedule of results/oracle_gait_search/paper_x4.json, rounded."""
    cruise = policy.action_to_values(np.zeros(policy.action_size))
    cruise[NAMES.index("x_move")] = 0.0365
    climb = np.array([0.05, 0.0872, 0.0373, 0.06, 0.0151, 0.1869])
    return {"cruise": cruise, "climb": climb, "near": near, "far": far}


def test_climbs_only_inside_the_window_before_up_edges(policy):
    s = oracle_setting(policy, near=0.05, far=0.15)
    oracle = og.OracleSchedule(policy, X4, s["cruise"], s["climb"], s["near"], s["far"])
    # paper_x4 steps: +2.0 cm at 0.25, down at 0.50 and 0.75, up at 1.00, down at 1.25 (m)
    assert oracle.up_edges == pytest.approx([0.25, 1.0])
    for x, climbs in ((0.0, False), (0.12, True), (0.19, True), (0.22, False), (0.45, False), (0.9, True)):
        oracle.frame(None, SimpleNamespace(qpos=np.array([x])), 0)
        values = oracle.act(np.zeros((128, 3))).values
        np.testing.assert_allclose(values, s["climb"] if climbs else s["cruise"], atol=1e-6, err_msg=str(x))
    assert oracle.climb_steps == 3


def test_position_window_climbs_reach_the_episode(policy):
    """A window before the edges climbs in the episode and changes where the robot gets; a window out of reach
    never climbs."""
    config = EnvConfig(terrain="paper_x4", preprocess=policy.preprocessing)
    model = scene.build_model(X4, config.sim)
    timed = og.evaluate_candidate(policy, model, config, oracle_setting(policy), [0.0])
    never = og.evaluate_candidate(policy, model, config, oracle_setting(policy, near=1.0, far=1.0), [0.0])
    assert timed["episodes"] == never["episodes"] == 1
    assert timed["climb_steps_per_episode"] >= 1 and never["climb_steps_per_episode"] == 0
    assert timed["mean_x_at_end_m"] != never["mean_x_at_end_m"]


def test_cli_search_and_refinement(tmp_path):
    out, refined = tmp_path / "search.json", tmp_path / "refined.json"
    assert og.main(["--samples", "2", "--offsets=0.0", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert len(report["results"]) == 2 and all(r["episodes"] == 1 for r in report["results"])
    lo = np.array([gait.POLICY_PARAM_BOUNDS[n][0] for n in NAMES])
    hi = np.array([gait.POLICY_PARAM_BOUNDS[n][1] for n in NAMES])
    climb = np.array([report["results"][0]["climb"][n] for n in NAMES])
    assert (climb >= lo).all() and (climb <= hi).all()
    assert og.main(["--around", str(out), "--sigma", "0", "--samples", "1", "--offsets=0.0", "--out", str(refined)]) == 0
    again = json.loads(refined.read_text())["results"][0]
    assert again["climb"] == report["results"][0]["climb"] and again["crossed"] == report["results"][0]["crossed"]


def test_step_trigger_climbs_at_its_indices_only(policy):
    s = oracle_setting(policy)
    oracle = og.OracleSchedule(policy, X4, s["cruise"], s["climb"], s["near"], s["far"], climb_at=(0, 1, 5))
    for step in range(8):
        oracle.frame(None, SimpleNamespace(qpos=np.array([0.19])), 0)  # inside the position window: ignored
        values = oracle.act(np.zeros((128, 3))).values
        np.testing.assert_allclose(values, s["climb"] if step in (0, 1, 5) else s["cruise"], atol=1e-6)
    assert oracle.climb_steps == 3


def test_stair_climb_only_on_terrains_with_up_steps(policy):
    s = oracle_setting(policy)
    stair = s["climb"] * 0.9
    for terrain, expected in ((X4, stair), (scene.get_terrain("flat"), s["cruise"])):
        oracle = og.OracleSchedule(policy, terrain, s["cruise"], s["climb"], s["near"], s["far"], climb_at=(0, 1),
                                   stair_climb=stair, stair_climb_at=(2,))
        got = [oracle.act(np.zeros((128, 3))).values for _ in range(4)]
        np.testing.assert_allclose(got[0], s["climb"], atol=1e-6)
        np.testing.assert_allclose(got[1], s["climb"], atol=1e-6)
        np.testing.assert_allclose(got[2], expected, atol=1e-6)
        np.testing.assert_allclose(got[3], s["cruise"], atol=1e-6)


def test_clock_schedule_policy_reads_the_step_from_the_episode_clock():
    from op3mjx.env import gait_step_feature
    climb, cruise = np.full(6, 0.5, np.float32), np.full(6, -0.25, np.float32)
    act = og.clock_schedule_policy(50, climb, cruise, climb_at=(0, 1, 2, 7))
    for k in range(12):
        obs = np.array([0.3, -2.0, gait_step_feature(k, 50)], np.float32)
        np.testing.assert_array_equal(np.asarray(act(obs, None)), climb if k in (0, 1, 2, 7) else cruise, err_msg=str(k))


def test_staircase_aware_teacher_climbs_harder_on_the_staircase_only(policy):
    from op3mjx.env import gait_step_feature
    row = dict(json.loads(RESULTS.read_text())["results"][0], climb_at=[0, 1], stair_climb_at=[2])
    row["stair_climb"] = dict(row["climb"], foot_height=0.09)
    actions = {}
    for terrain in ("flat", "paper_x4"):
        config = EnvConfig(terrain=terrain, preprocess=policy.preprocessing, observe_gait_step=True)
        act = og.step_schedule_teacher(policy, config, row)
        actions[terrain] = [np.asarray(act(np.array([0.0, gait_step_feature(k, config.episode_steps)], np.float32),
                                           None)) for k in range(4)]
    value = {k: policy.values_to_action(np.array([row[k][n] for n in NAMES])) for k in ("climb", "cruise", "stair_climb")}
    for k, expected_flat, expected_x4 in ((0, "climb", "climb"), (1, "climb", "climb"), (2, "cruise", "stair_climb"),
                                          (3, "cruise", "cruise")):
        np.testing.assert_allclose(actions["flat"][k], value[expected_flat], atol=1e-6)
        np.testing.assert_allclose(actions["paper_x4"][k], value[expected_x4], atol=1e-6)


def test_mjx_check_refuses_a_position_schedule_and_a_bad_file(tmp_path):
    position = tmp_path / "position.json"
    position.write_text(json.dumps({"results": [{"climb_at": None}]}))
    with pytest.raises(SystemExit, match="step-timed"):
        og.main(["--mjx-check", str(position)])
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(SystemExit, match="not a results file"):
        og.main(["--mjx-check", str(bad)])


def test_several_terrains_rank_by_the_worst_one(tmp_path):
    """With several --terrain a row counts crossings per terrain and the ranking puts a candidate that crosses
    both ahead of one with more crossings on one terrain only; --keep-climb-at keeps the climb steps."""
    both = {"crossed": 6, "episodes": 10, "crossed_per_terrain": {"flat": 3, "paper_x4": 3}, "mean_x_at_end_m": 1.0}
    lopsided = {"crossed": 9, "episodes": 10, "crossed_per_terrain": {"flat": 5, "paper_x4": 4}, "mean_x_at_end_m": 1.4}
    one_sided = {"crossed": 8, "episodes": 10, "crossed_per_terrain": {"flat": 5, "paper_x4": 0}, "mean_x_at_end_m": 1.4}
    assert sorted([one_sided, both, lopsided], key=og.rank_key) == [lopsided, both, one_sided]
    out = tmp_path / "both.json"
    assert og.main(["--trigger", "step", "--around", str(RESULTS), "--keep-climb-at", "--sigma", "0.05",
                    "--samples", "2", "--offsets=0.0", "--terrain", "flat", "paper_x4", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["terrain"] == ["flat", "paper_x4"]
    committed = json.loads(RESULTS.read_text())["results"][0]["climb_at"]
    for row in report["results"]:
        assert set(row["crossed_per_terrain"]) == {"flat", "paper_x4"} and row["episodes"] == 2
        assert row["crossed"] == sum(row["crossed_per_terrain"].values())
        assert row["climb_at"] == committed
    aware = tmp_path / "aware.json"
    assert og.main(["--trigger", "step", "--around", str(RESULTS), "--climb-at", "0,1", "--stair-climb-from",
                    str(RESULTS), "--stair-climb-at", "2", "--sigma", "0", "--samples", "1", "--offsets=0.0",
                    "--terrain", "flat", "paper_x4", "--out", str(aware)]) == 0
    row = json.loads(aware.read_text())["results"][0]
    assert row["climb_at"] == [0, 1] and row["stair_climb_at"] == [2]
    assert row["stair_climb"] == pytest.approx(json.loads(RESULTS.read_text())["results"][0]["climb"])
    for bad in (["--keep-climb-at"], ["--stair-climb-from", str(RESULTS)], ["--climb-at", "0"]):
        with pytest.raises(SystemExit):  # need --around and --trigger step
            og.main(bad + ["--samples", "1"])


def test_height_scales_rank_each_scaled_staircase_as_its_own_terrain(tmp_path):
    """--height-scales: paper_x4 counts once per scale (heights scaled, flat once as it is)."""
    scaled = og.scaled_terrains("paper_x4", [0.5, 1.0])
    assert [t.name for t in scaled] == ["paper_x4_x0.5", "paper_x4"]
    np.testing.assert_allclose(scaled[0].heights, 0.5 * np.asarray(X4.heights))
    assert og.scaled_terrains("flat", [0.5, 1.0]) == [scene.get_terrain("flat")]
    out = tmp_path / "scaled.json"
    assert og.main(["--trigger", "step", "--around", str(RESULTS), "--sigma", "0", "--samples", "1",
                    "--offsets=0.0", "--height-scales", "0.5,1", "--terrain", "flat", "paper_x4",
                    "--out", str(out)]) == 0
    row = json.loads(out.read_text())["results"][0]
    assert set(row["crossed_per_terrain"]) == {"flat", "paper_x4_x0.5", "paper_x4"} and row["episodes"] == 3
    assert row["crossed"] == sum(row["crossed_per_terrain"].values())
    for bad in ("0,1", "x"):
        with pytest.raises(SystemExit):
            og.main(["--height-scales", bad, "--samples", "1"])


def test_randomized_robots_multiply_the_episodes_and_are_recorded(tmp_path):
    """--randomize-robot N: each offset in N robots drawn by op3mjx.randomize (the same for every candidate), the
    ranges written to the report, the robots' episodes end elsewhere than the nominal robot's; --randomize
    without it, or a platform range (native: robot only), is refused."""
    out = tmp_path / "robots.json"
    args = ["--trigger", "step", "--around", str(RESULTS), "--sigma", "0", "--samples", "1", "--offsets=0.01",
            "--out", str(out)]
    assert og.main(args + ["--randomize-robot", "2", "--randomize", "kp_scale=0.5,0.6"]) == 0
    report = json.loads(out.read_text())
    row = report["results"][0]
    assert row["episodes"] == 2 and report["randomized_robots"]["count"] == 2
    assert report["randomized_robots"]["ranges"]["kp_scale"] == [0.5, 0.6]
    assert og.main(args) == 0
    nominal = json.loads(out.read_text())
    assert not nominal["randomized_robots"] and nominal["results"][0]["episodes"] == 1
    assert nominal["results"][0]["mean_x_at_end_m"] != row["mean_x_at_end_m"]  # servos at half strength
    for bad in (["--randomize", "kp_scale=0.9,1.1"], ["--randomize-robot", "2", "--randomize", "platform_height_scale=0.5,1"]):
        with pytest.raises(SystemExit):
            og.main(args + bad)


def test_sim_overrides_reach_the_episodes_and_are_recorded(tmp_path):
    """--sim: the search runs in that physics (the same schedule ends elsewhere with 1 and 2 Newton iterations)
    and the report records it."""
    out = tmp_path / "sim.json"
    args = ["--trigger", "step", "--around", str(RESULTS), "--sigma", "0", "--samples", "1", "--offsets=0.0",
            "--out", str(out)]
    reached = []
    for iterations in (1, 2):
        assert og.main(args + ["--sim", f"iterations={iterations},eulerdamp=1"]) == 0
        report = json.loads(out.read_text())
        assert (report["sim"]["iterations"], report["sim"]["eulerdamp"]) == (iterations, True)
        reached.append(report["results"][0]["mean_x_at_end_m"])
    assert reached[0] != reached[1]
    for bad in ("iteration=1", "eulerdamp=yes"):
        with pytest.raises(SystemExit):
            og.main(args + ["--sim", bad])
