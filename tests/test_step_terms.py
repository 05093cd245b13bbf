"""op3mjx.step_terms: one definition of termination and reward terms, the same numbers in NumPy and jnp, scaled
by name; and a learned policy's whole episode on paper_x4 judged alike by the MJX env and native MuJoCo."""

import dataclasses
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import deploy, evaluate, step_terms
from op3mjx.env import REWARD_TERMS, EnvConfig, RewardConfig

POLICY = Path(__file__).resolve().parent.parent / "assets" / "policies" / "ppo_course_gpu"


def _inputs(n: int = 256, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    return {"x": rng.uniform(-0.1, 1.6, n), "y": rng.normal(0, 0.05, n), "height": rng.uniform(0.05, 0.3, n),
            "cos_tilt": rng.uniform(0.4, 1.0, n), "progress": rng.normal(0.02, 0.03, n),
            "acc_std_mean": rng.uniform(0.5, 4.0, n), "finish_x": 1.35, "nonfinite": rng.random(n) < 0.05,
            "gait_step": rng.integers(1, 51, n)}


def test_numpy_and_jnp_give_the_same_outcome():
    config = EnvConfig(reward=RewardConfig(acc_std_per_m=0.5))
    args = _inputs()
    flags_np, terms_np = step_terms.outcome(np, config, **args)
    flags_j, terms_j = step_terms.outcome(jnp, config, **{k: jnp.asarray(v) for k, v in args.items()})
    assert set(terms_np) == set(REWARD_TERMS)
    for k in flags_np:
        np.testing.assert_array_equal(np.asarray(flags_j[k]), flags_np[k])
    for k in terms_np:
        np.testing.assert_allclose(np.asarray(terms_j[k]), terms_np[k], rtol=1e-5, atol=1e-6)
    # every flag happens in the sample, and a failure and a success never coincide
    assert all(flags_np[k].any() for k in flags_np)
    assert not (flags_np["failed"] & flags_np["success"]).any()


def test_terms_are_scaled_by_name():
    base = EnvConfig()
    args = _inputs(64, seed=1)
    _, terms = step_terms.outcome(np, base, **args)
    for name, field in (("forward", "forward"), ("lateral", "lateral"), ("descent", "descent"),
                        ("fall_remaining", "fall_remaining"), ("success_bonus", "success")):
        doubled = dataclasses.replace(base, reward=dataclasses.replace(base.reward, **{field: 2 * getattr(base.reward, field)}))
        _, changed = step_terms.outcome(np, doubled, **args)
        np.testing.assert_allclose(changed[name], 2 * terms[name])
        assert all(np.array_equal(changed[k], terms[k]) for k in terms if k != name)
    # the per-metre acc std term is logged within acc_std: forward progress x acc std x its scale
    per_m = dataclasses.replace(base, reward=dataclasses.replace(base.reward, acc_std_per_m=1.0))
    _, with_per_m = step_terms.outcome(np, per_m, **args)
    np.testing.assert_allclose(with_per_m["acc_std"] - terms["acc_std"],
                               -args["acc_std_mean"] * np.maximum(args["progress"], 0.0))


def test_fall_success_and_time_limit_rules():
    config = EnvConfig()
    flags, terms = step_terms.outcome(np, config, x=np.array([1.4, 1.4, 0.5, 0.5, 0.5]),
                                      y=np.zeros(5), height=np.array([0.2, 0.1, 0.2, 0.2, 0.2]),
                                      cos_tilt=np.array([1.0, 1.0, 1.0, 0.5, 1.0]), progress=np.zeros(5),
                                      acc_std_mean=np.ones(5), finish_x=1.35, nonfinite=np.zeros(5, bool),
                                      gait_step=np.array([3, 3, 50, 3, 3]))
    np.testing.assert_array_equal(flags["success"], [True, False, False, False, False])  # crossed, standing
    np.testing.assert_array_equal(flags["fell"], [False, True, False, True, False])     # too low; tilted 60 deg
    np.testing.assert_array_equal(flags["timeout"], [False, False, True, False, False])
    np.testing.assert_allclose(terms["fall_remaining"], [0.0, 0.0, -40 * 0.85, -40 * 0.85, 0.0])
    np.testing.assert_allclose(terms["success_bonus"], [10.0, 0, 0, 0, 0])


@pytest.mark.slow
def test_a_learned_episode_is_judged_alike_on_both_backends():
    """The shipped course policy on paper_x4, one whole episode each way: the same start, the same x every step
    while the physics agrees, the same outcome, and reward terms summed over the episode that agree."""
    policy = deploy.Policy.load(POLICY)
    mjx = evaluate.evaluate_mjx(policy, "paper_x4", episodes=1, seed=3, record_episodes=1)
    native = evaluate.evaluate_mujoco(policy, "paper_x4", episodes=1, seed=3)
    x_mjx, x_native = np.asarray(mjx.records["x"])[:, 0], np.asarray(native.records["x"])[:, 0]
    steps = min(int(native.length[0]), int(mjx.length[0]))
    assert steps >= 10  # a walk across the course, not a fall at the start
    np.testing.assert_allclose(x_mjx[:5], x_native[:5], atol=0.01)  # the first steps, before the physics drifts
    assert bool(mjx.success[0]) == bool(native.success[0]) and bool(native.success[0])
    assert bool(mjx.fell[0]) == bool(native.fell[0])
    s_mjx, s_native = mjx.summary(), native.summary()
    for term in ("forward", "success_bonus", "fall_remaining"):
        assert s_mjx[f"reward_{term}"] == pytest.approx(s_native[f"reward_{term}"], rel=0.1, abs=0.5), term
