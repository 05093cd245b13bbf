"""Moving the learner and env state between the host and the local devices of a ``jax.pmap``.

Host copies are numpy arrays (no weak types, so feeding them back never recompiles). Device
copies carry a leading device axis: the learner state is replicated (``[ndev, ...]``, identical
slices), the env state is split (``[ndev, num_envs // ndev, ...]``).
"""

from __future__ import annotations

import jax
import numpy as np

AXIS = "i"  # the pmap axis name that gradients, Fisher products and statistics are averaged over


def to_host(tree):
    """Host numpy copy of a pytree of (unsharded) arrays."""
    return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))


def unreplicate(tree):
    """Host numpy copy of device 0's slice of a pmapped pytree."""
    return jax.tree_util.tree_map(
        lambda x: np.asarray(x.addressable_shards[0].data)[0], tree)


def assert_replicated(tree):
    """Raises RuntimeError unless every device holds a bitwise-identical slice (pmean kept them equal)."""
    for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]:
        shards = [np.asarray(s.data) for s in x.addressable_shards]
        for other in shards[1:]:
            if not np.array_equal(shards[0], other, equal_nan=True):
                raise RuntimeError(
                    f"learner state diverged across devices at "
                    f"{jax.tree_util.keystr(path)}")


def replicate(tree, ndev: int):
    """Host ``[...]`` arrays -> host ``[ndev, ...]`` copies."""
    return jax.tree_util.tree_map(
        lambda x: np.ascontiguousarray(np.broadcast_to(x[None], (ndev,) + x.shape)),
        tree)


def split_envs(env_host, ndev: int):
    """Host ``[num_envs, ...]`` -> ``[ndev, num_envs // ndev, ...]`` (num_envs divisible by ndev)."""
    return jax.tree_util.tree_map(
        lambda x: x.reshape((ndev, x.shape[0] // ndev) + x.shape[1:]), env_host)


def merge_envs(env_dev):
    """``[ndev, envs per device, ...]`` (device or host) -> host ``[num_envs, ...]``; undoes split_envs."""
    return jax.tree_util.tree_map(
        lambda x: np.asarray(x).reshape((x.shape[0] * x.shape[1],) + x.shape[2:]),
        jax.device_get(env_dev))


def to_devices(tree, devices):
    """Host ``[ndev, ...]`` arrays -> device arrays split along axis 0 with the sharding pmap's outputs
    have. pmap keys its compile cache on the input sharding, so feeding it host arrays first and its own
    outputs afterwards compiles the chunk twice (minutes on a GPU)."""
    sharding = jax.sharding.NamedSharding(jax.sharding.Mesh(np.array(devices), (AXIS,)),
                                          jax.sharding.PartitionSpec(AXIS))
    return jax.device_put(tree, sharding)
