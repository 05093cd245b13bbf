"""Host <-> device moves of the learner and env state (one device here; two in test_algos_multidevice)."""

import jax
import numpy as np

from op3mjx.algos import devices


def test_split_then_merge_envs_is_the_identity_and_keeps_env_order():
    env = {"qpos": np.arange(6 * 2 * 3, dtype=np.float32).reshape(6, 2, 3), "t": np.arange(6)}
    split = devices.split_envs(env, 3)
    assert split["qpos"].shape == (3, 2, 2, 3) and split["t"].tolist() == [[0, 1], [2, 3], [4, 5]]
    merged = devices.merge_envs(split)
    for k in env:
        np.testing.assert_array_equal(merged[k], env[k])


def test_replicate_gives_contiguous_identical_copies():
    tree = {"w": np.arange(4.0).reshape(2, 2), "step": np.int32(7)}
    rep = devices.replicate(tree, 3)
    assert rep["w"].shape == (3, 2, 2) and rep["w"].flags["C_CONTIGUOUS"] and rep["step"].shape == (3,)
    assert all(np.array_equal(rep["w"][i], tree["w"]) for i in range(3))


def test_to_devices_round_trip_and_the_sharding_pmap_gives_its_outputs():
    devs = jax.local_devices()[:1]
    tree = devices.replicate({"w": np.arange(3.0, dtype=np.float32)}, 1)
    on_device = devices.to_devices(tree, devs)
    devices.assert_replicated(on_device)
    np.testing.assert_array_equal(devices.unreplicate(on_device)["w"], [0.0, 1.0, 2.0])
    out = jax.pmap(lambda x: x + 1.0, axis_name=devices.AXIS, devices=devs)(on_device["w"])
    assert out.sharding.is_equivalent_to(on_device["w"].sharding, out.ndim)
    host = devices.to_host({"w": out})
    assert type(host["w"]) is np.ndarray and host["w"].tolist() == [[1.0, 2.0, 3.0]]
