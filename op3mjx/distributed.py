"""Multi-process (multi-host) training: `jax.distributed` settings from CLI flags or the environment.

One training run can span several processes, typically one per host, each driving that host's
accelerators. Every process runs the same command; they meet at a coordinator (process 0's address)
and then act as one pmap over all their devices (`op3mjx.algos.loop`):

- ``num_envs`` is the total over all processes (each process steps ``num_envs / process_count``);
- gradients, Fisher-vector products and observation statistics are averaged over every process's
  devices, so the learner state stays identical everywhere;
- each process resets and steps its own envs (its devices' rows of the global env keys), so the
  processes never simulate the same episodes;
- process 0 alone writes the run directory (checkpoints, metrics, TensorBoard, params, summary);
  the others leave their ``--out`` untouched.

Where the settings come from (``settings``), first match wins for each of the three values:

  ``--coordinator-address HOST:PORT``  or ``JAX_COORDINATOR_ADDRESS``  process 0's host, a free port
  ``--num-processes N``                or ``JAX_NUM_PROCESSES``        how many processes in all
  ``--process-id I``                   or ``JAX_PROCESS_ID``           this process, 0 .. N-1

None of them: a single process (``jax.distributed`` is not started). Some but not all: an error.
``--distributed auto`` lets jax detect what is missing from the cluster it runs in (SLURM, Open MPI,
Kubernetes, Cloud TPU: ``jax.distributed.initialize``'s auto-detection); it is opt-in so that a
single-process run inside a SLURM allocation stays a single process. JAX itself reads only
``JAX_COORDINATOR_ADDRESS`` of the three variables; op3mjx reads the other two.

On CPU, cross-process collectives need ``jax_cpu_collectives_implementation`` (gloo, jax 0.10's
default; ``initialize`` turns gloo on where it is 'none', and keeps a chosen 'mpi'). On GPUs they go
through NCCL. See docs/cluster.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from typing import Mapping

import jax

from op3mjx.typed_config import RunConfigError

ENV_COORDINATOR_ADDRESS = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
AUTO = "auto"  # --distributed auto: jax's cluster auto-detection fills what is not given
_CPU_COLLECTIVES = "jax_cpu_collectives_implementation"  # 'gloo' (jax 0.10's default), 'mpi' or 'none'


@dataclasses.dataclass(frozen=True)
class DistributedConfig:
    """Validated settings of one process of a multi-process run (``settings`` builds it).

    ``None`` fields are left to jax's cluster auto-detection (only with ``auto_detect``).
    """
    coordinator_address: str | None  # "HOST:PORT" of the coordination service that process 0 runs
    num_processes: int | None  # processes in the run, >= 1
    process_id: int | None  # this process, in [0, num_processes)
    auto_detect: bool  # --distributed auto


def _int(text: str, name: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise RunConfigError(f"{name} must be an integer, got {text!r}") from None


def _check_address(address: str, name: str) -> None:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise RunConfigError(f"{name} must be HOST:PORT with a port in 1..65535, got {address!r}")


def settings(coordinator_address: str | None = None, num_processes: int | None = None,
             process_id: int | None = None, mode: str | None = None,
             environ: Mapping[str, str] = os.environ) -> DistributedConfig | None:
    """The settings of this process from flags (the arguments) and ``environ``; None for a single process.

    Args:
      coordinator_address, num_processes, process_id: the flags' values (None: not given); each falls
        back on its environment variable (module docstring).
      mode: None, or ``'auto'`` for jax's cluster auto-detection of what is still missing.
      environ: the environment to read (``os.environ``).

    Raises:
      RunConfigError: an unknown mode, some but not all of the three values (without ``auto``), or a value
        out of range (a port outside 1..65535, ``num_processes < 1``, ``process_id`` outside
        ``[0, num_processes)``).
    """
    if mode not in (None, AUTO):
        raise RunConfigError(f"--distributed must be {AUTO!r}, got {mode!r}")
    given = {
        "--coordinator-address": (coordinator_address, ENV_COORDINATOR_ADDRESS),
        "--num-processes": (num_processes, ENV_NUM_PROCESSES),
        "--process-id": (process_id, ENV_PROCESS_ID),
    }
    values = {}
    for flag, (value, variable) in given.items():
        if value is None and environ.get(variable, "") != "":
            value = environ[variable]
            name = variable
        else:
            name = flag
        if value is not None and flag != "--coordinator-address":
            value = _int(str(value), name)
        values[flag] = (value, name)
    (address, address_name), (count, count_name), (index, index_name) = values.values()
    if mode is None:
        if address is None and count is None and index is None:
            return None
        missing = [f"{flag} (or {variable})" for flag, (_, variable) in given.items() if values[flag][0] is None]
        if missing:
            raise RunConfigError(f"a multi-process run needs all of --coordinator-address, --num-processes and "
                                 f"--process-id; missing: {', '.join(missing)} (or pass --distributed auto "
                                 "inside a cluster that jax detects)")
    if address is not None:
        _check_address(address, address_name)
    if count is not None and count < 1:
        raise RunConfigError(f"{count_name} must be >= 1, got {count}")
    if index is not None and index < 0:
        raise RunConfigError(f"{index_name} must be >= 0, got {index}")
    if count is not None and index is not None and index >= count:
        raise RunConfigError(f"{index_name}={index} must be below the number of processes ({count})")
    return DistributedConfig(address, count, index, mode == AUTO)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The multi-process flags of a CLI (read back by ``from_args``)."""
    group = parser.add_argument_group(
        "multi-process (multi-host) training", "one process per host, all running the same command; see "
        "op3mjx.distributed and docs/cluster.md. Without these flags (and their JAX_* variables) the run "
        "is a single process.")
    group.add_argument("--coordinator-address", metavar="HOST:PORT",
                       help=f"process 0's host and a free port (or {ENV_COORDINATOR_ADDRESS})")
    group.add_argument("--num-processes", type=int, metavar="N",
                       help=f"number of processes (or {ENV_NUM_PROCESSES})")
    group.add_argument("--process-id", type=int, metavar="I",
                       help=f"this process, 0 .. N-1; process 0 writes the run dir (or {ENV_PROCESS_ID})")
    group.add_argument("--distributed", choices=(AUTO,), default=None,
                       help="let jax detect the missing settings from the cluster (SLURM, Open MPI, "
                            "Kubernetes); off by default")


def from_args(args: argparse.Namespace) -> DistributedConfig | None:
    """``settings`` from the flags ``add_arguments`` defines, and the environment."""
    return settings(args.coordinator_address, args.num_processes, args.process_id, args.distributed)


def initialize(config: DistributedConfig | None) -> dict:
    """Starts ``jax.distributed`` for ``config`` (nothing for None) and returns ``describe()``.

    Must run before any other jax computation in the process (jax raises a RuntimeError otherwise).
    Raises RunConfigError when ``auto`` detection leaves a setting unknown.
    """
    if config is not None:
        if jax.config.values.get(_CPU_COLLECTIVES, "gloo") in (None, "none"):  # CPU collectives across processes
            jax.config.update(_CPU_COLLECTIVES, "gloo")
        try:
            jax.distributed.initialize(coordinator_address=config.coordinator_address,
                                       num_processes=config.num_processes, process_id=config.process_id,
                                       cluster_detection_method=None if config.auto_detect else "deactivate")
        except (ValueError, TypeError) as e:
            raise RunConfigError(f"jax.distributed.initialize: {e}") from e
    return describe()


def describe() -> dict:
    """This process's place in the run: ``process_index``, ``process_count``, ``local_devices`` (names),
    ``global_device_count``, ``platform``."""
    return {"process_index": jax.process_index(), "process_count": jax.process_count(),
            "local_devices": [str(d) for d in jax.local_devices()],
            "global_device_count": jax.device_count(), "platform": jax.devices()[0].platform}

