"""Course randomisation (op3mjx.course): draws inside their lattice, the curriculum, the held-out suite off it,
and an env whose fall detection, finish line and physics follow the drawn course, episode by episode."""

import csv
import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import course, scene
from op3mjx.course import CourseConfig

CONFIG = CourseConfig()


def _draws(config: CourseConfig, n: int = 512, level=None):
    keys = jax.random.split(jax.random.PRNGKey(3), n)
    edges, heights = jax.vmap(lambda k: course.draw(k, config, level))(keys)
    return np.asarray(edges, np.float64), np.asarray(heights, np.float64)


def test_draws_stay_on_the_lattice_inside_their_ranges():
    edges, heights = _draws(CONFIG)
    gaps, depths = edges[:, 0], np.diff(edges, axis=1)
    assert edges.shape == (512, CONFIG.slots + 1) and heights.shape == (512, CONFIG.slots)
    assert gaps.min() >= CONFIG.gap[0] - 1e-6 and gaps.max() <= CONFIG.gap[1] + 1e-6
    assert depths.min() >= CONFIG.depth[0] - 1e-6 and depths.max() <= CONFIG.depth[1] + 1e-6
    assert heights.min() >= 0 and heights.max() <= CONFIG.height[1] + 1e-6
    for values, lo, step in ((gaps, CONFIG.gap[0], CONFIG.gap_step), (depths.ravel(), CONFIG.depth[0], CONFIG.depth_step),
                             (heights.ravel(), CONFIG.height[0], CONFIG.height_step)):
        assert all(course.on_lattice(float(v), lo, step) for v in values)
    # every lattice value of the gap is drawn, and courses have ups and downs in any order
    assert len(np.unique(gaps.round(4))) == len(CONFIG.values("gap"))
    steps = np.diff(heights, axis=1)
    assert (steps > 1e-6).any() and (steps < -1e-6).any()
    assert len({tuple(h) for h in heights.round(4)}) > 300  # hundreds of distinct height sequences


def test_platform_count_is_drawn_and_the_rest_is_floor():
    config = CourseConfig(platforms=(2, 4), height=(0.01, 0.02))  # every platform >= 1 cm: the count is visible
    _, heights = _draws(config)
    count = (heights > 0).sum(axis=1)
    assert set(count) == {2, 3, 4}
    assert all((h[:c] > 0).all() and (h[c:] == 0).all() for h, c in zip(heights, count))


def test_curriculum_level_caps_the_heights_and_moves_with_outcomes():
    config = CourseConfig(levels=4)
    low = _draws(config, level=0)[1].max()
    top = _draws(config, level=3)[1].max()
    assert low <= config.height[1] / 4 + 1e-6 < top
    key = jax.random.PRNGKey(0)
    level = jnp.int32(1)
    assert int(course.next_level(level, jnp.bool_(True), jnp.bool_(False), 4, key)) == 2
    assert int(course.next_level(level, jnp.bool_(False), jnp.bool_(True), 4, key)) == 0
    assert int(course.next_level(level, jnp.bool_(False), jnp.bool_(False), 4, key)) == 1
    assert int(course.next_level(jnp.int32(0), jnp.bool_(False), jnp.bool_(True), 4, key)) == 0
    past_top = {int(course.next_level(jnp.int32(3), jnp.bool_(True), jnp.bool_(False), 4, k))
                for k in jax.random.split(key, 32)}
    assert past_top <= {0, 1, 2, 3} and len(past_top) > 1  # a random level, not all at the top


@pytest.mark.parametrize("bad", [dict(platforms=(0, 4)), dict(platforms=(3, 2)), dict(gap=(0.0, 0.3)),
                                 dict(height=(0.02, 0.01)), dict(height_step=0.0), dict(depth=(float("nan"), 0.3)),
                                 dict(levels=-1)])
def test_bad_course_configs_raise(bad):
    with pytest.raises(ValueError, match="course"):
        CourseConfig(**bad)


def test_heldout_suite_never_overlaps_the_training_lattice():
    suite = course.heldout_suite(CONFIG, seed=0)
    assert set(suite) == set(course.HELDOUT_FAMILIES)
    for family, terrains in suite.items():
        assert terrains
        for t in terrains:
            if family in ("paper_x4", "flat"):  # the reference course and flat ground can be drawn in training
                assert course.overlaps_training(t, CONFIG)
            else:
                assert not course.overlaps_training(t, CONFIG), (family, t)
    for family in ("other_heights", "more_platforms"):
        heights = np.concatenate([t.heights for t in suite[family]])
        assert not any(course.on_lattice(h, CONFIG.height[0], CONFIG.height_step) for h in heights)
        assert heights.min() > CONFIG.height[0] and heights.max() < CONFIG.height[1]  # inside the range
    # longer courses than training draws: one and two platforms more than the model's slots
    counts = [len(t.platform_heights) for t in suite["more_platforms"]]
    assert sorted(set(counts)) == [CONFIG.slots + 1, CONFIG.slots + 2]
    assert all(len(t.depths) == n and len(t.colours) == n for t, n in zip(suite["more_platforms"], counts))
    assert len({t.name for ts in suite.values() for t in ts}) == sum(map(len, suite.values()))
    # a different seed, different random courses; the same seed, the same suite
    assert course.heldout_suite(CONFIG, seed=1)["other_heights"] != suite["other_heights"]
    assert course.heldout_suite(CONFIG, seed=0) == suite
    # the overlap check itself: a course drawn in training is recognised as such
    edges, heights = _draws(CONFIG, n=8)
    assert all(course.overlaps_training(course.terrain(e, h, scene.get_terrain("paper_x4")), CONFIG)
               for e, h in zip(edges, heights))


def test_terrain_height_at_matches_the_platforms():
    t = dataclasses.replace(scene.get_terrain("paper_x4"), gap=0.3, platform_depths=(0.2, 0.3, 0.25, 0.2))
    edges = t.platform_edges
    assert edges == pytest.approx((0.3, 0.5, 0.8, 1.05, 1.25))
    x = np.array([0.0, 0.31, 0.6, 0.9, 1.1, 1.3])
    np.testing.assert_allclose(t.height_at(x), [0.0, *t.heights, 0.0])
    np.testing.assert_allclose(np.asarray(t.height_at(jnp.asarray(x), jnp)), t.height_at(x), atol=1e-7)
    assert t.finish_x == pytest.approx(1.25 + t.finish_margin)
    with pytest.raises(ValueError, match="platform_depths"):
        dataclasses.replace(t, platform_depths=(0.2, 0.3))


@pytest.fixture(scope="module")
def course_env():
    from op3mjx.env import EnvConfig, OP3Env
    return OP3Env(EnvConfig(terrain="paper_x4", preprocess="raw", episode_steps=1,
                            course=CourseConfig(levels=3)))


def test_env_model_ground_and_finish_follow_the_course(course_env):
    env = course_env
    edges, heights = (jnp.asarray(a, jnp.float32) for a in ([0.2, 0.45, 0.7, 0.925, 1.175], [0.012, 0.0, 0.024, 0.006]))
    sys = env.course_model(env.sys, edges, heights)
    native = scene.build_model(course.terrain(edges, heights, env.terrain), env.config.sim)
    platforms = env._platforms
    np.testing.assert_allclose(np.asarray(sys.geom_pos)[platforms], native.geom_pos[platforms], atol=1e-6)
    np.testing.assert_allclose(np.asarray(sys.geom_size)[platforms], native.geom_size[platforms], atol=1e-6)
    x = jnp.asarray([0.1, 0.3, 0.5, 0.8, 1.0, 1.2])
    ground = jax.vmap(lambda xi: env.ground_height(xi, sys=sys))(x)
    np.testing.assert_allclose(np.asarray(ground), [0.0, 0.012, 0.0, 0.024, 0.006, 0.0], atol=1e-6)
    assert float(env.finish_x(sys)) == pytest.approx(1.175 + env.terrain.finish_margin, abs=1e-6)


def test_every_training_episode_walks_its_own_course(course_env):
    """Through brax's auto-reset (`training_env`): a one-step episode per step, a new course each time, drawn at
    the env's curriculum level, which is kept across episodes."""
    from brax.envs import wrappers
    from op3mjx.brax_env import training_env
    env = wrappers.training.AutoResetWrapper(wrappers.training.EpisodeWrapper(
        wrappers.training.VmapWrapper(training_env(course_env)), episode_length=1, action_repeat=1))
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    state = reset(jax.random.split(jax.random.PRNGKey(0), 4))
    first = np.asarray(state.info["course_edges"])
    courses, levels = [], []
    for _ in range(3):
        state = step(state, jnp.zeros((4, 6)))
        courses.append(np.concatenate([np.asarray(state.info["course_edges"]),
                                       np.asarray(state.info["course_heights"])], axis=1))
        levels.append(np.asarray(state.info["course_level"]))
        assert np.asarray(state.done).all()  # each step ends an episode (the time limit)
    # each episode after the first starts on a new course in every env; edges stay on the training lattice
    assert not np.allclose(courses[1], courses[0]) and not np.allclose(courses[2], courses[1])
    assert (np.abs(courses[1] - courses[0]).max(axis=1) > 0).all()
    assert np.isfinite(first).all()
    assert all(course.on_lattice(float(g), CONFIG.gap[0], CONFIG.gap_step) for c in courses for g in c[:, 0])
    assert all(((lv >= 0) & (lv < 3)).all() for lv in levels)


def test_progress_evaluator_of_a_course_run_walks_the_terrains_own_course(tmp_path):
    """`--course --train-eval-envs N`: training episodes draw courses, the evaluator walks `paper_x4` itself."""
    from op3mjx import run_config, train
    def plan(**kw):
        return run_config.validate(run_config.RunConfig(algo="ppo", preprocess="raw", terrain="paper_x4", num_envs=4,
                                                        timesteps=40, seed=0, out_dir=str(tmp_path / "run"), **kw))
    assert train.reference_course_env(plan(course=True), 0) is None  # no evaluator
    assert train.reference_course_env(plan(), 2) is None  # no courses: the training env is the reference
    course_plan = plan(course=True, train_eval_envs=2)
    evaluator = train.reference_course_env(course_plan, 2)
    inner = evaluator.env
    assert inner.config.course is None and course_plan.env_config.course is not None
    assert dataclasses.replace(inner.config, course=course_plan.env_config.course) == course_plan.env_config
    reference = scene.get_terrain("paper_x4")
    x = jnp.asarray([0.1, 0.3, 0.6, 0.8, 1.05, 1.3])
    np.testing.assert_allclose(np.asarray(jax.vmap(inner.ground_height)(x)), reference.height_at(np.asarray(x)), atol=1e-6)
    state = jax.jit(evaluator.reset)(jax.random.PRNGKey(0))
    assert "course_edges" not in state.info


def test_the_recipe_improves_over_its_start_on_random_courses(tmp_path, monkeypatch):
    """The README's training recipe, shrunk to a CPU: PPO from scratch with Table 2's per-update settings, the
    rollout shape of the recipe (unroll 10), a new course every episode, 16 updates of 8 envs, episodes of 3
    gait steps. The deterministic policy, evaluated on `paper_x4` in 8 episodes before and after (brax's
    evaluator), goes further and earns more (measured: return -41.4 -> -39.4, distance 0.158 -> 0.188 m, rising
    at each of 5 progress points). The final evaluation walks `paper_x4` itself, not drawn courses."""
    from op3mjx import rollout, train
    out = tmp_path / "run"
    final_eval_envs = []
    evaluate = rollout.evaluate
    def spy(env, *args, **kwargs):
        final_eval_envs.append(env)
        return evaluate(env, *args, **kwargs)
    monkeypatch.setattr(rollout, "evaluate", spy)
    assert train.main(["--algo", "ppo", "--preprocess", "raw", "--terrain", "paper_x4", "--course", "--num-envs", "8",
                       "--set", "unroll_length=10", "--timesteps", "1280", "--train-eval-envs", "8", "--num-evals", "2",
                       "--episode-steps", "3", "--eval-episodes", "2", "--seed", "0", "--no-progress",
                       "--out", str(out)]) == 0
    evals = [r for r in csv.DictReader((out / "metrics.csv").open()) if r["eval_episode_return"]]
    first, last = evals[0], evals[-1]
    assert (int(first["env_steps"]), int(last["env_steps"])) == (0, 1280)
    assert float(last["eval_episode_return"]) > float(first["eval_episode_return"]) + 1.0
    assert float(last["eval_distance_m"]) > float(first["eval_distance_m"]) + 0.015
    (env,) = final_eval_envs
    assert env.config.course is None and env.config.terrain == "paper_x4"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["eval_terrain"] == "paper_x4" and summary["eval"]["episodes"] == 2
