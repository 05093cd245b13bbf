"""jax compat shim + brax's own ppo.train (``ppo_brax``) on the probe env."""

import jax
import numpy as np
import pytest

from op3mjx.algos import ALGORITHMS, compat, probe


def test_shim_is_installed_only_where_jax_lacks_device_put_replicated(monkeypatch):
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)  # as in jax 0.10.2 and 0.11.2
    assert compat.ensure_brax_compat() is True
    assert jax.device_put_replicated is compat.device_put_replicated
    assert compat.ensure_brax_compat() is True  # idempotent: the shim stays
    assert jax.device_put_replicated is compat.device_put_replicated

    def native(x, devices):
        return x

    monkeypatch.setattr(jax, "device_put_replicated", native)  # a jax that still has it: left alone
    assert compat.ensure_brax_compat() is False
    assert jax.device_put_replicated is native


def test_shim_has_the_removed_functions_semantics():
    devices = jax.local_devices()
    x = {"a": np.arange(6.0, dtype=np.float32).reshape(2, 3), "b": np.int32(7)}
    y = compat.device_put_replicated(x, devices)
    assert y["a"].shape == (len(devices), 2, 3) and y["b"].shape == (len(devices),)
    for shard in y["a"].addressable_shards:  # one full copy per device
        np.testing.assert_array_equal(np.asarray(shard.data).squeeze(0), x["a"])
    assert {s.device for s in y["a"].addressable_shards} == set(devices)
    # brax's own pmap helper (which calls jax.device_put_replicated) works.
    from brax.training import pmap as brax_pmap
    z = brax_pmap.bcast_local_devices(x["a"], len(devices))
    np.testing.assert_array_equal(np.asarray(z)[0], x["a"])
    with pytest.raises(ValueError):
        compat.device_put_replicated(x, [])


def test_brax_ppo_train_runs_and_learns_through_the_shim():
    evals = []
    make_policy, params, metrics = ALGORITHMS["ppo_brax"].train(
        probe.PointMass(), 40_000, num_envs=32, episode_length=20, seed=0,
        network_factory=probe.probe_network_factory, num_evals=2,
        num_eval_envs=64, learning_rate=3e-3,
        progress_fn=lambda step, m: evals.append((step, float(m["eval/episode_reward"]))))
    assert len(evals) == 2 and evals[0][0] == 0 and evals[1][0] >= 40_000
    first, last = evals[0][1], evals[1][1]
    assert last > first + 8.0, evals  # clearly better than the initial policy
    # brax layout: (normalizer, policy, value) usable by make_policy.
    assert len(params) == 3
    act, _ = make_policy(params, deterministic=True)(np.zeros((1, 4), np.float32),
                                                     jax.random.PRNGKey(0))
    assert act.shape == (1, 2)


def test_ppo_brax_has_no_exact_resume():
    with pytest.raises(NotImplementedError, match="resume"):
        ALGORITHMS["ppo_brax"].train(probe.PointMass(), 1000, num_envs=4,
                                     episode_length=5, resume=True)
    with pytest.raises(TypeError, match="unknown"):
        ALGORITHMS["ppo_brax"].train(probe.PointMass(), 1000, num_envs=4,
                                     episode_length=5, bogus=1)
