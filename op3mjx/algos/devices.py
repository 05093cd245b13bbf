"""Moving the learner and env state between the host and the local devices of a ``jax.pmap``.

Host copies are numpy arrays (no weak types, so feeding them back never recompiles). Device
copies carry a leading device axis: the learner state is replicated (``[ndev, ...]``, identical
slices), the env state is split (``[ndev, num_envs // ndev, ...]``).

In a multi-process run (``op3mjx.distributed``) the pmap spans every process's devices
(``pmap_devices``) so that its collectives average over all of them, while each process holds and
feeds only its own devices' slices (``local_devices``, ``local_rows``): ``ndev`` above is then the
number of this process's devices and ``num_envs`` this process's envs.
"""

from __future__ import annotations

import jax
import numpy as np

AXIS = "i"  # the pmap axis name that gradients, Fisher products and statistics are averaged over


def pmap_devices(max_per_process: int | None = None) -> list:
    """The devices a pmap spans: each process's first ``max_per_process`` devices (all: None), in
    ``jax.devices()`` order, the same list in every process; one process: its local devices."""
    taken: dict = {}
    out = []
    for d in jax.devices():
        if max_per_process is None or taken.get(d.process_index, 0) < max_per_process:
            taken[d.process_index] = taken.get(d.process_index, 0) + 1
            out.append(d)
    if len(set(taken.values())) > 1:
        raise ValueError(f"every process must have the same number of devices, got {taken} (process: count)")
    return out


def local_devices(devices) -> list:
    """This process's devices among ``devices``, in their order (the order a pmap feeds them)."""
    return [d for d in devices if d.process_index == jax.process_index()]


def local_rows(x, devices):
    """The rows of ``x`` (``[len(devices), ...]``) that go to this process's devices."""
    return x[np.array([i for i, d in enumerate(devices) if d.process_index == jax.process_index()])]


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
