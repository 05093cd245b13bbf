"""The shared loop's host side: one update (``training_step``), a chunk of them (``training_chunk``),
the schedule of chunk boundaries and the host loop that runs chunks, evaluates, reports and checkpoints.

``training_chunk`` runs ``training_step`` ``n`` times in a ``lax.fori_loop`` whose trip count is a traced
argument, so the pmapped chunk is compiled ONCE for any chunk length and the arithmetic per update does not
depend on where the host loop stops (a resumed run is bitwise the straight run on the same devices).  The
host loop stops at eval points, checkpoint points (multiples of ``checkpoint_every`` updates), every
``ceil(total_updates / BUDGET_CHUNKS)`` updates under a time budget, and the end (``op3mjx.algos.loop``'s
module docstring: resume, several processes).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from typing import Any, Callable, Dict, NamedTuple, Optional, Tuple

from brax.envs.base import State
from brax.training.acme import running_statistics
from brax.training.agents.ppo import losses as ppo_losses
import flax
import jax
from jax.experimental import multihost_utils
import jax.numpy as jnp
import numpy as np

from op3mjx.algos import base
from op3mjx.algos import devices as devices_lib
from op3mjx.algos.devices import AXIS
from op3mjx.algos.loop_config import LoopConfig
from op3mjx.algos.loop_env import rollout


class NonFiniteTrainingError(RuntimeError):
    """Training diverged: a loss, metric or parameter became NaN or infinite (nothing of it is saved)."""


@flax.struct.dataclass
class TrainState:
    """Learner state (replicated over devices)."""
    params: ppo_losses.PPONetworkParams
    opt_state: Any
    normalizer_params: running_statistics.RunningStatisticsState
    update_step: jax.Array  # int32 scalar: completed updates
    key: jax.Array  # uint32[2]: learner PRNG key, split once per update


def inference_params(ts: TrainState):
    """brax's (normalizer_params, policy_params, value_params)."""
    return (ts.normalizer_params, ts.params.policy, ts.params.value)



# ------------------------------------------------------------ one update ---

def training_step(algorithm: base.Algorithm, config: Any, env, networks,
                  make_policy, update_normalizer: bool,
                  carry: Tuple[TrainState, State]):
    """One rollout + one update (inside ``pmap`` over ``AXIS``); the
    normaliser takes in the rollout's observations if ``update_normalizer``."""
    ts, env_state = carry
    key, key_roll, key_update = jax.random.split(ts.key, 3)
    key_roll = jax.random.fold_in(key_roll, jax.lax.axis_index(AXIS))
    policy = make_policy((ts.normalizer_params, ts.params.policy,
                          ts.params.value))
    env_state, data, stats = rollout(env, env_state, policy, key_roll,
                                     config.unroll_length)
    normalizer_params = ts.normalizer_params
    if update_normalizer:  # before the update, like brax ppo
        normalizer_params = running_statistics.update(
            normalizer_params, data.observation, pmap_axis_name=AXIS)
    params, opt_state, metrics = algorithm.update(
        config, networks, ts.params, ts.opt_state, normalizer_params, data,
        key_update, AXIS)
    metrics = dict(metrics, reward_mean=jnp.mean(data.reward))
    new_ts = TrainState(params=params, opt_state=opt_state,
                        normalizer_params=normalizer_params,
                        update_step=ts.update_step + 1, key=key)
    return (new_ts, env_state), (metrics, stats)


def training_chunk(step_fn, zeros, ts: TrainState, env_state: State,
                   num_updates: jax.Array):
    """``num_updates`` (traced int) training steps; sums metrics and stats."""

    def body(_, carry):
        ts, env_state, msum, ssum = carry
        (ts, env_state), (m, s) = step_fn((ts, env_state))
        add = lambda a, b: a + b  # noqa: E731
        return (ts, env_state, jax.tree_util.tree_map(add, msum, m),
                jax.tree_util.tree_map(add, ssum, s))

    ts, env_state, msum, ssum = jax.lax.fori_loop(
        0, num_updates, body, (ts, env_state) + zeros)
    ssum = jax.lax.psum(ssum, axis_name=AXIS)
    return ts, env_state, msum, ssum


# ------------------------------------------------------------- schedule ---

BUDGET_CHUNKS = 50  # with a time budget, the host loop stops at least this often over a run


def schedule(start: int, total: int, num_evals: int,
              checkpoint_every: Optional[int],
              budget_every: Optional[int] = None) -> Tuple[list, set]:
    """Chunk boundaries in (start, total] and the subset that are evals
    (plus every ``budget_every`` updates, where a time budget is checked)."""
    evals = set()
    if num_evals == 1:
        evals.add(total)
    elif num_evals > 1:
        for i in range(1, num_evals):
            evals.add(max(1, round(i * total / (num_evals - 1))))
    points = set(e for e in evals)
    if checkpoint_every:
        points.update(range(checkpoint_every, total + 1, checkpoint_every))
    if budget_every:
        points.update(range(budget_every, total + 1, budget_every))
    points.add(total)
    return sorted(p for p in points if start < p <= total), evals


def checkpoint_due(current: int, total: int, eval_points: set,
                    checkpoint_every: Optional[int]) -> bool:
    if current == total:
        return True
    if checkpoint_every is None:
        return current in eval_points
    return current % checkpoint_every == 0


# ------------------------------------------------------------ host loop ---

def chunk_metrics(msum, ssum, n: int, dt: float, steps_per_update: int,
                   walltime: float) -> Dict[str, float]:
    ssum = dict(ssum)
    episodes = float(ssum.pop("episodes"))
    out = {f"training/{k}": float(v) / n for k, v in msum.items()}
    out.update({f"training/episode_{k}": float(v) / max(episodes, 1.0)
                for k, v in ssum.items()})
    out.update({"training/episodes": episodes,
                "training/sps": n * steps_per_update / dt,
                "training/walltime": walltime})
    return out


def nonfinite_parts(ts: TrainState, msum: Dict[str, Any]) -> list:
    """Names of what is not finite after a chunk: the algorithm's metrics (losses, KL, ...) summed over
    the chunk, and the parameters ('policy params: 12 of 3000 values')."""
    bad = [k for k, v in msum.items() if not np.all(np.isfinite(np.asarray(v)))]
    for name, tree in (("policy params", ts.params.policy), ("value params", ts.params.value),
                       ("observation normaliser", ts.normalizer_params)):
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)
                  if np.issubdtype(np.asarray(x).dtype, np.floating)]
        count = sum(int(np.sum(~np.isfinite(x))) for x in leaves)
        if count:
            bad.append(f"{name}: {count} of {sum(x.size for x in leaves)} values")
    return bad


class HostLoopParts(NamedTuple):
    """What the host loop runs besides the ``LoopConfig``: the objects ``loop.train`` built."""
    step_fn: Callable  # training_step bound to the algorithm, env and networks: carry -> (carry, (metrics, stats))
    devices: list  # every process's pmap devices
    checkpointer: Any  # ckpt_lib.Checkpointer of checkpoint_dir, or None (none given, or not process 0)
    portable: Any  # ckpt_lib.Checkpointer of portable_checkpoint_dir, or None
    meta: Dict[str, Any]  # the run's identity, saved with (and checked against) every checkpoint
    evaluator: Any  # brax acting.Evaluator, or None (no evals)
    make_policy: Callable
    progress_fn: Callable[[int, Dict[str, Any]], None]
    policy_params_fn: Callable[..., None]
    t_begin: float  # time.time() when train began: the time budget counts from here


def run_host_loop(config: LoopConfig, parts: HostLoopParts, ts_host, env_host):
    """Run chunks up to ``config.total_updates`` (or ``config.time_budget_s`` after ``parts.t_begin``);
    checkpoint / eval / report. Returns (the host train state, the last progress metrics)."""
    step_fn, devices, checkpointer, portable, evaluator = (
        parts.step_fn, parts.devices, parts.checkpointer, parts.portable, parts.evaluator)
    total_updates, steps_per_update = config.total_updates, config.steps_per_update
    num_evals, time_budget_s = config.num_evals, config.time_budget_s
    ndev = len(devices_lib.local_devices(devices))  # the host copies hold this process's slices
    start = int(ts_host.update_step)
    ts_dev, env_dev = devices_lib.to_devices(
        (devices_lib.replicate(ts_host, ndev), devices_lib.split_envs(env_host, ndev)),
        devices_lib.local_devices(devices))
    # Metric structure (tracing only, no compile) for the chunk's zero sums.
    out_shape = jax.eval_shape(
        jax.pmap(step_fn, axis_name=AXIS, devices=devices), (ts_dev, env_dev))
    zeros = tuple(jax.tree_util.tree_map(
        lambda s: jnp.zeros(s.shape[1:], s.dtype), out_shape[1]))
    chunk = jax.pmap(functools.partial(training_chunk, step_fn, zeros),
                     axis_name=AXIS, devices=devices, donate_argnums=(0, 1))

    budget_every = (math.ceil(total_updates / BUDGET_CHUNKS)
                    if time_budget_s is not None else None)
    boundaries, eval_points = schedule(start, total_updates, num_evals,
                                       config.checkpoint_every, budget_every)
    metrics: Dict[str, Any] = {"env_steps": start * steps_per_update,
                               "update_step": start}
    if evaluator is not None and num_evals > 1 and start == 0:
        metrics = evaluator.run_evaluation(inference_params(ts_host), {})
        metrics.update(env_steps=0, update_step=0)
        parts.progress_fn(0, metrics)
    parts.policy_params_fn(start * steps_per_update, parts.make_policy,
                           inference_params(ts_host))

    current, walltime = start, 0.0
    for boundary in boundaries:
        n = boundary - current
        t0 = time.time()
        ts_dev, env_dev, msum, ssum = chunk(
            ts_dev, env_dev, np.full((ndev,), n, np.int32))
        msum, ssum = devices_lib.unreplicate((msum, ssum))
        dt = time.time() - t0
        walltime += dt
        current = boundary
        env_steps = current * steps_per_update
        ts_host = devices_lib.unreplicate(ts_dev)
        if int(ts_host.update_step) != current:  # cheap invariant
            raise RuntimeError(f"update_step {int(ts_host.update_step)} != {current}")
        nonfinite = nonfinite_parts(ts_host, msum)
        if nonfinite:  # before any report or checkpoint: the last checkpoint stays the last good state
            kept = None if checkpointer is None else checkpointer.latest_step()
            where = f"update {current}" if n == 1 else f"updates {current - n + 1}-{current}"
            last = "no checkpoint was written before it" if kept is None else f"the last checkpoint, update {kept}, is kept"
            raise NonFiniteTrainingError(
                f"training diverged in {where} (of {total_updates}): not finite: {'; '.join(nonfinite)}. Nothing of "
                f"it is saved; {last} (a smaller learning rate or reward scale may help)")
        metrics = chunk_metrics(msum, ssum, n, dt, steps_per_update, walltime)
        params_host = inference_params(ts_host)
        if evaluator is not None and current in eval_points:
            metrics = evaluator.run_evaluation(params_host, metrics)
        metrics = dict(metrics, env_steps=env_steps, update_step=current)
        parts.policy_params_fn(env_steps, parts.make_policy, params_host)
        # Report before checkpointing: a kill in between then leaves a report past the latest
        # checkpoint (which a resume redoes and replaces), never a checkpoint without its report.
        over_budget = (time_budget_s is not None and current < total_updates
                       and time.time() - parts.t_begin >= time_budget_s)
        if time_budget_s is not None and jax.process_count() > 1:  # all stop where process 0's clock says
            over_budget = bool(multihost_utils.broadcast_one_to_all(np.bool_(over_budget)))
        if over_budget:
            metrics["stopped_by_time_budget"] = True
        parts.progress_fn(env_steps, metrics)
        if checkpointer is not None and (over_budget or checkpoint_due(
                current, total_updates, eval_points, config.checkpoint_every)):
            step_meta = dict(parts.meta, update_step=current, env_steps=env_steps)
            checkpointer.save(current, {"train_state": ts_host,
                                        "env_state": devices_lib.merge_envs(env_dev)}, step_meta)
            if portable is not None:  # after the full one: a kill between leaves the full one further
                portable.save(current, {"train_state": ts_host}, dict(step_meta, env_state="reset on restore"))
        if over_budget:
            logging.info("time budget of %.0f s reached at update %d of %d",
                         time_budget_s, current, total_updates)
            break

    if boundaries:
        devices_lib.assert_replicated(ts_dev)
    return ts_host, metrics


