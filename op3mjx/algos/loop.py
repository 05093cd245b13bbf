"""Shared on-policy training loop for PPO / A2C / TRPO (multi-device, resumable).

Call shape follows ``brax.training.agents.ppo.train.train``::

    make_policy, params, metrics = train_ppo(env, num_timesteps, num_envs=...,
        episode_length=..., seed=0, network_factory=..., **hyperparams)

``params = (normalizer_params, policy_params, value_params)``: brax's layout,
so ``brax.training.agents.ppo.networks.make_inference_fn`` and the returned
``make_policy`` work on it.

Units / sizes.  One update = one rollout of ``unroll_length`` env steps in
each of ``num_envs`` envs (``num_envs * unroll_length * action_repeat`` env
steps, counted in ``env_steps``) followed by the algorithm's update.
``num_updates = ceil(num_timesteps / steps_per_update)``.  Envs are split
evenly over the local devices (``jax.pmap``, axis ``'i'``); the learner
state is replicated and kept identical by ``pmean``-ed gradients / FVPs
(host <-> device moves: ``op3mjx.algos.devices``).

Several processes (``op3mjx.distributed``): the pmap spans every process's
devices, so the ``pmean``/``psum`` above average over all of them and the
learner state is identical in every process.  ``num_envs`` is the total;
each process resets and steps its devices' share, from its rows of the same
global env keys (and ``fold_in(axis_index)`` rollout keys), so no two
processes simulate the same envs.  Process 0 alone writes checkpoints; at the
start it sends its (restored or fresh) learner state to the others, whose
envs then start new episodes (on a resume only process 0's envs continue
exactly).  A time budget stops every process at process 0's boundary.

Structure.  ``training_step`` (one update: ``acting.generate_unroll`` with
brax's policy, normaliser update, ``algorithm.update``) is a plain function;
``training_chunk`` runs it ``n`` times in a ``lax.fori_loop`` whose trip
count is a traced argument, so the pmapped chunk is compiled ONCE for any
chunk length and the arithmetic per update does not depend on where the
host loop stops (a resumed run is bitwise the straight run on the same
devices).  The host loop stops at eval points, checkpoint points
(multiples of ``checkpoint_every`` updates) and the end.

Env wrapping: brax's Vmap (or DomainRandomizationVmap) + EpisodeWrapper,
then ``FinalObsWrapper`` (records the pre-reset observation in
``state.info['final_obs']``) and brax's AutoResetWrapper.  The recorded
final obs becomes ``Transition.next_observation`` so time-limit truncation
can bootstrap from V(final obs) (see ``op3mjx.algos.returns``).

Resume.  A checkpoint (``op3mjx.algos.checkpoint``) holds the WHOLE state:
``TrainState`` (params, optimiser state, normaliser, ``update_step``, the
learner PRNG key) and the current batched env state (so episodes continue
mid-way exactly).  Saving happens only at chunk boundaries, after the
chunk's updates are complete, so a checkpoint at update ``k`` is exactly
the state after ``k`` updates; a run killed at any time restarts from the
latest complete checkpoint and redoes the updates after it: no step is
lost or counted twice.  ``progress_fn`` sees a boundary before its
checkpoint is written, so every checkpointed update has been reported (a
report past the latest checkpoint is redone on resume).  ``resume=True`` with an empty directory starts
fresh; ``resume=False`` with existing checkpoints raises (never clobbers).
Eval rollouts use the evaluator's own key stream (not checkpointed), so
only eval numbers, not training, differ after a resume.

Portable checkpoints.  The env state is most of a checkpoint (~113 kB an
OP3 env: ~0.9 GB at 8192 envs), too big to carry between machines (a
device call brings back at most 64 MiB).  With ``portable_checkpoint_dir``
every save also writes the ``TrainState`` alone there (a few MB; the
latest one is kept).  A resume uses the full checkpoint when it is at
least as far; else it continues from the portable one with freshly reset
envs (keys from the seed and the update count): the learner state is
exact, the episodes in flight restart, so the run is no longer bitwise the
straight one (logged as a warning).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time
from typing import Any, Callable, Dict, Optional, Sequence, Tuple, Union

from brax import envs
from brax.envs.base import State, Wrapper
from brax.envs.wrappers import training as brax_wrappers
from brax.training import acting
from brax.training import types
from brax.training.acme import running_statistics
from brax.training.acme import specs
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
import flax
import jax
from jax.experimental import multihost_utils
import jax.numpy as jnp
import numpy as np

from op3mjx.algos import a2c as a2c_lib
from op3mjx.algos import base
from op3mjx.algos import checkpoint as ckpt_lib
from op3mjx.algos import devices as devices_lib
from op3mjx.algos import ppo as ppo_lib
from op3mjx.algos import trpo as trpo_lib
from op3mjx.algos.compat import ensure_brax_compat
from op3mjx.algos.devices import AXIS

ALGORITHM_SPECS: Dict[str, base.Algorithm] = {
    "ppo": ppo_lib.ALGORITHM,
    "a2c": a2c_lib.ALGORITHM,
    "trpo": trpo_lib.ALGORITHM,
}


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


class FinalObsWrapper(Wrapper):
    """Stores the observation before auto-reset in ``info['final_obs']``.

    Must sit between ``EpisodeWrapper`` and ``AutoResetWrapper``.
    """

    def reset(self, rng: jax.Array) -> State:
        state = self.env.reset(rng)
        state.info["final_obs"] = state.obs
        return state

    def step(self, state: State, action: jax.Array) -> State:
        state = self.env.step(state, action)
        state.info["final_obs"] = state.obs
        return state


def wrap_for_training(env: envs.Env, episode_length: int,
                      action_repeat: int = 1,
                      randomization_fn: Optional[Callable] = None) -> Wrapper:
    """brax's ``envs.training.wrap`` plus ``FinalObsWrapper``."""
    if randomization_fn is None:
        env = brax_wrappers.VmapWrapper(env)
    else:
        env = brax_wrappers.DomainRandomizationVmapWrapper(env, randomization_fn)
    env = brax_wrappers.EpisodeWrapper(env, episode_length, action_repeat)
    env = FinalObsWrapper(env)
    return brax_wrappers.AutoResetWrapper(env)


# ------------------------------------------------------------ one update ---

_STATE_EXTRAS = ("truncation", "final_obs", "episode_metrics", "episode_done")


def rollout(env, env_state, policy, key, unroll_length: int):
    """Unroll ``unroll_length`` steps; returns (env_state, data[B,T], stats).

    ``data.next_observation`` is the true successor (``final_obs``); stats
    are sums over completed episodes of brax's episode metrics + a count.
    """
    env_state, data = acting.generate_unroll(
        env, env_state, policy, key, unroll_length, extra_fields=_STATE_EXTRAS)
    se = data.extras["state_extras"]
    done = se["episode_done"]
    stats = {k: jnp.sum(v * done) for k, v in se["episode_metrics"].items()}
    stats["episodes"] = jnp.sum(done)
    data = types.Transition(
        observation=data.observation, action=data.action, reward=data.reward,
        discount=data.discount, next_observation=se["final_obs"],
        extras={"policy_extras": data.extras["policy_extras"],
                "state_extras": {"truncation": se["truncation"]}})
    data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), data)
    return env_state, data, stats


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


def _schedule(start: int, total: int, num_evals: int,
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


def _checkpoint_due(current: int, total: int, eval_points: set,
                    checkpoint_every: Optional[int]) -> bool:
    if current == total:
        return True
    if checkpoint_every is None:
        return current in eval_points
    return current % checkpoint_every == 0


def _validate_common(num_timesteps, num_envs, episode_length, action_repeat,
                     num_evals, num_eval_envs, checkpoint_every, resume,
                     checkpoint_dir, device_count, portable_checkpoint_dir):
    for name, v in dict(num_envs=num_envs, episode_length=episode_length,
                        action_repeat=action_repeat).items():
        if not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if not isinstance(num_timesteps, (int, np.integer)) or num_timesteps < 0:
        raise ValueError(f"num_timesteps must be an int >= 0, got {num_timesteps!r}")
    if num_evals < 0:
        raise ValueError(f"num_evals must be >= 0, got {num_evals}")
    if num_eval_envs <= 0:
        raise ValueError(f"num_eval_envs must be positive, got {num_eval_envs}")
    if checkpoint_every is not None and (
            not isinstance(checkpoint_every, (int, np.integer))
            or checkpoint_every <= 0):
        raise ValueError(
            f"checkpoint_every must be a positive int (updates), got {checkpoint_every!r}")
    if resume and checkpoint_dir is None:
        raise ValueError("resume=True needs a checkpoint_dir")
    if portable_checkpoint_dir is not None and checkpoint_dir is None:
        raise ValueError("portable_checkpoint_dir needs a checkpoint_dir")
    if num_envs % device_count:
        raise ValueError(
            f"num_envs={num_envs} is not divisible by the number of devices "
            f"({device_count}); each device must get the same number of envs")


# ----------------------------------------------------------------- train ---

def train(
    environment: envs.Env,
    num_timesteps: int,
    num_envs: int = 1,
    episode_length: Optional[int] = None,
    seed: int = 0,
    *,
    algorithm: Union[str, base.Algorithm] = "ppo",
    config: Optional[Any] = None,
    network_factory: Callable[..., ppo_networks.PPONetworks] = ppo_networks.make_ppo_networks,
    normalize_observations: bool = True,
    freeze_normalizer: bool = False,
    action_repeat: int = 1,
    randomization_fn: Optional[Callable] = None,
    wrap_env_fn: Optional[Callable[..., Any]] = None,
    max_devices_per_host: Optional[int] = None,
    progress_fn: Callable[[int, Dict[str, Any]], None] = lambda *a: None,
    policy_params_fn: Callable[..., None] = lambda *a: None,
    eval_env: Optional[envs.Env] = None,
    num_evals: int = 1,
    num_eval_envs: int = 128,
    deterministic_eval: bool = False,
    run_evals: bool = True,
    checkpoint_dir: Optional[str] = None,
    checkpoint_every: Optional[int] = None,
    resume: bool = False,
    portable_checkpoint_dir: Optional[str] = None,
    max_to_keep: Optional[int] = 3,
    time_budget_s: Optional[float] = None,
    init_params: Optional[Tuple[Any, Any, Any]] = None,
    init_std: Optional[float] = None,
    init_mean_action: Optional[Sequence[float]] = None,
    **hyperparams: Any,
):
    """Train ``algorithm`` on ``environment`` (see module docstring).

    Args:
      environment: un-batched brax ``Env`` (actions in [-1, 1]^A).
      num_timesteps: env steps to train for (rounded up to whole updates).
      num_envs: parallel envs (divisible by the number of devices).
      episode_length: time limit (env steps) for ``EpisodeWrapper``.
      seed: PRNG seed (networks, env resets, rollouts, minibatches).
      algorithm: ``'ppo' | 'a2c' | 'trpo'`` or an ``Algorithm``.
      config: the algorithm's config dataclass (defaults if None);
        ``**hyperparams`` override its fields (e.g. ``learning_rate=1e-3``).
      network_factory: ``(obs_size, action_size, preprocess_observations_fn)
        -> PPONetworks`` (brax's ``make_ppo_networks`` or a partial of it).
      normalize_observations: brax running mean/std normaliser.
      freeze_normalizer: keep the starting normaliser (a warm start's
        statistics) instead of updating it on every rollout.
      randomization_fn: ``(sys, rng) -> (sys_v, in_axes)`` as in brax.
      wrap_env_fn: replaces ``wrap_for_training``; must keep
        ``FinalObsWrapper`` (``state.info['final_obs']``).
      progress_fn: ``(env_steps, metrics)`` at every chunk boundary.
      eval_env, num_evals, num_eval_envs, deterministic_eval, run_evals: as
        brax (``acting.Evaluator``); ``num_evals`` counts the eval at step 0
        when > 1.
      checkpoint_dir / checkpoint_every / resume / max_to_keep: see module
        docstring; ``checkpoint_every`` is in updates (None: at eval points
        and at the end).
      portable_checkpoint_dir: also save the learner state alone here, at
        every checkpoint (module docstring); needs ``checkpoint_dir``.
      time_budget_s: stop at the first chunk boundary after this many
        seconds since this call began (env reset, init and every compile
        included), with a checkpoint there; the host loop then stops every
        ``ceil(total_updates / BUDGET_CHUNKS)`` updates too, so it overshoots
        by at most one such chunk.  None: run all updates.
      init_params: ``(normalizer_params, policy_params, value_params)`` of an
        earlier run (same networks and observation size) to start from
        instead of a fresh init (warm start, e.g. a terrain curriculum); the
        optimiser state, step count and key are fresh.  A checkpoint in
        ``checkpoint_dir`` (``resume=True``) takes precedence.
      init_std: pre-tanh exploration std the starting policy (fresh or
        ``init_params``) has in every state (``base.with_exploration_std``);
        None: the network's own.  A restored checkpoint takes precedence.
      init_mean_action: (A,) values in (-1, 1): the fresh policy's mean
        action is exactly this in every state (``base.with_constant_mean``;
        zeros are the gait env's default gait) and learning starts from
        there; not with ``init_params``.

    Returns:
      ``(make_policy, (normalizer_params, policy_params, value_params),
      metrics)``; ``metrics`` is the last progress dict (with
      ``'env_steps'`` and ``'update_step'``; ``'stopped_by_time_budget'``
      when ``time_budget_s`` ended it early).
    """
    t_begin = time.time()  # the time budget counts from here
    if time_budget_s is not None and not time_budget_s > 0:
        raise ValueError(f"time_budget_s must be > 0 seconds, got {time_budget_s}")
    if init_mean_action is not None and init_params is not None:
        raise ValueError("init_mean_action starts a fresh policy at a constant mean action; not with init_params")
    if init_std is not None and not init_std > base.MIN_STD:
        raise ValueError(f"init_std must be > {base.MIN_STD}, got {init_std!r}")
    if isinstance(algorithm, str):
        if algorithm not in ALGORITHM_SPECS:
            raise ValueError(f"unknown algorithm {algorithm!r}; "
                             f"choose from {sorted(ALGORITHM_SPECS)}")
        algorithm = ALGORITHM_SPECS[algorithm]
    config = base.make_config(algorithm.config_cls, config, **hyperparams)
    if episode_length is None:
        raise ValueError("episode_length must be given")
    ensure_brax_compat()
    # all processes' devices (one process: the local ones); ndev counts them all
    devices = devices_lib.pmap_devices(max_devices_per_host or None)
    ndev = len(devices)
    _validate_common(num_timesteps, num_envs, episode_length, action_repeat,
                     num_evals, num_eval_envs, checkpoint_every, resume,
                     checkpoint_dir, ndev, portable_checkpoint_dir)
    envs_per_device = num_envs // ndev
    algorithm.validate(config, envs_per_device, config.unroll_length)
    steps_per_update = num_envs * config.unroll_length * action_repeat
    total_updates = math.ceil(num_timesteps / steps_per_update)

    key = jax.random.PRNGKey(seed)
    key_policy, key_value, key_env, key_eval, key_train = jax.random.split(key, 5)

    v_randomization_fn = None
    if randomization_fn is not None:  # all devices share one randomisation
        v_randomization_fn = functools.partial(
            randomization_fn, rng=jax.random.split(key_env, envs_per_device))
    wrap = wrap_env_fn or wrap_for_training
    env = wrap(environment, episode_length=episode_length,
               action_repeat=action_repeat, randomization_fn=v_randomization_fn)

    pmapped_reset = jax.pmap(env.reset, axis_name=AXIS, devices=devices)
    env_state = _reset_envs(pmapped_reset, key_env, num_envs, devices)
    if "final_obs" not in env_state.info:
        raise ValueError("the wrapped env must record state.info['final_obs'] "
                         "(keep op3mjx.algos.loop.FinalObsWrapper in wrap_env_fn)")
    obs_shape = jax.tree_util.tree_map(lambda x: x.shape[2:], env_state.obs)

    normalize = (running_statistics.normalize if normalize_observations
                 else (lambda x, y: x))
    networks = network_factory(obs_shape, environment.action_size,
                               preprocess_observations_fn=normalize)
    make_policy = ppo_networks.make_inference_fn(networks)

    obs_spec = jax.tree_util.tree_map(
        lambda s: specs.Array(s, jnp.dtype("float32")), obs_shape,
        is_leaf=lambda s: isinstance(s, tuple))

    @jax.jit  # one compile instead of many eager ops
    def init_train_state(key_policy, key_value, key_train):
        params = ppo_losses.PPONetworkParams(
            policy=networks.policy_network.init(key_policy),
            value=networks.value_network.init(key_value))
        normalizer_params = running_statistics.init_state(obs_spec)
        return TrainState(
            params=params, opt_state=algorithm.init_opt_state(config, params, normalizer_params),
            normalizer_params=normalizer_params,
            update_step=jnp.zeros((), jnp.int32), key=key_train)

    ts_host = devices_lib.to_host(init_train_state(key_policy, key_value, key_train))
    if init_mean_action is not None:
        init_params = base.with_constant_mean(_inference_params(ts_host), init_mean_action)
    if init_std is not None:
        init_params = base.with_exploration_std(
            _inference_params(ts_host) if init_params is None else init_params, init_std)
    if init_params is not None:
        ts_host = _warm_start(algorithm, config, ts_host, init_params)
    env_host = devices_lib.merge_envs(env_state)
    del env_state

    meta = dict(
        algorithm=algorithm.name, config=dataclasses.asdict(config),
        observation_size=jax.tree_util.tree_map(list, obs_shape,
                                                is_leaf=lambda s: isinstance(s, tuple)),
        action_size=int(environment.action_size), num_envs=int(num_envs),
        unroll_length=int(config.unroll_length),
        episode_length=int(episode_length), action_repeat=int(action_repeat),
        normalize_observations=bool(normalize_observations),
        steps_per_update=int(steps_per_update), seed=int(seed),
        num_devices=ndev, network_factory=repr(network_factory))

    writer = jax.process_index() == 0  # several processes: process 0 alone reads and writes checkpoints
    checkpointer = (None if checkpoint_dir is None or not writer else
                    ckpt_lib.Checkpointer(checkpoint_dir, max_to_keep))
    portable = (None if portable_checkpoint_dir is None or not writer else
                ckpt_lib.Checkpointer(portable_checkpoint_dir, 1))
    try:
        if checkpointer is not None:
            ts_host, env_host = _restore_or_fresh(
                checkpointer, portable, resume, ts_host, env_host, meta,
                lambda step: devices_lib.merge_envs(_reset_envs(
                    pmapped_reset, jax.random.fold_in(key_env, step), num_envs, devices)))
        if jax.process_count() > 1:  # every process starts from process 0's learner state (module docstring)
            ts_host = multihost_utils.broadcast_one_to_all(ts_host)
        evaluator = None
        if run_evals and num_evals > 0:
            evaluator = _make_evaluator(
                eval_env or environment, make_policy, episode_length,
                action_repeat, randomization_fn, num_eval_envs,
                deterministic_eval, key_eval)
        step_fn = functools.partial(training_step, algorithm, config, env,
                                    networks, make_policy,
                                    normalize_observations and not freeze_normalizer)
        ts_host, metrics = _host_loop(
            step_fn, devices, ts_host, env_host, total_updates, steps_per_update,
            num_evals, checkpoint_every, checkpointer, portable, meta, evaluator,
            make_policy, progress_fn, policy_params_fn, time_budget_s, t_begin)
    finally:
        for c in (checkpointer, portable):
            if c is not None:
                c.close()
    return make_policy, _inference_params(ts_host), metrics


# ------------------------------------------------------- train's pieces ---

def _inference_params(ts: TrainState):
    """brax's (normalizer_params, policy_params, value_params)."""
    return (ts.normalizer_params, ts.params.policy, ts.params.value)


def _warm_start(algorithm, config, ts: TrainState, init_params) -> TrainState:
    """``ts`` with the given (normalizer, policy, value) params and an optimiser state made for them."""
    new = (ts.normalizer_params, ts.params.policy, ts.params.value)
    try:
        init_params = tuple(init_params)
        if len(init_params) != 3:
            raise ValueError(f"{len(init_params)} parts")
        for got, want in zip(init_params, new):
            got_leaves, got_tree = jax.tree_util.tree_flatten(got)
            want_leaves, want_tree = jax.tree_util.tree_flatten(want)
            if got_tree != want_tree or any(np.shape(g) != np.shape(w) for g, w in zip(got_leaves, want_leaves)):
                raise ValueError("structure or shapes differ")
    except (TypeError, ValueError) as err:
        raise ValueError("init_params must be (normalizer_params, policy_params, value_params) of the same "
                         f"networks and observation size as this run ({err})") from None
    normalizer, policy, value = jax.tree_util.tree_map(
        lambda g, w: np.asarray(g, dtype=np.asarray(w).dtype), init_params, new)
    params = ppo_losses.PPONetworkParams(policy=policy, value=value)
    return ts.replace(params=params, normalizer_params=normalizer,
                      opt_state=devices_lib.to_host(algorithm.init_opt_state(config, params, normalizer)))


def _reset_envs(pmapped_reset, key, num_envs: int, devices) -> State:
    """This process's share of ``num_envs`` envs reset from ``key`` by the pmapped batch reset: leaves
    [local devices, num_envs / len(devices), ...] (all of them in a single process)."""
    keys = jnp.reshape(jax.random.split(key, num_envs), (len(devices), num_envs // len(devices), -1))
    return pmapped_reset(devices_lib.local_rows(keys, devices))


def _restore_or_fresh(checkpointer, portable, resume: bool, ts_host, env_host, meta,
                      reset_envs: Callable[[int], Any]):
    """The newest readable checkpoint if any (validated), else the fresh state.

    Full checkpoints win ties; a further portable one (``portable`` may be None) gives the learner
    state with ``reset_envs(update_step)`` as the env state (module docstring). Unreadable newer ones
    are skipped with a warning and set aside (``checkpoint.restore_newest_readable``)."""
    latest = checkpointer.latest_step()
    latest_portable = None if portable is None else portable.latest_step()
    if latest is None and latest_portable is None:
        if resume:
            logging.info("resume=True but %s is empty: starting fresh",
                         checkpointer.directory)
        return ts_host, env_host
    if not resume:
        where = checkpointer if latest is not None else portable
        raise ValueError(
            f"checkpoint_dir {where.directory} already holds checkpoints "
            f"(latest update {latest if latest is not None else latest_portable}); "
            "pass resume=True to continue or use a new directory")

    def read(c, step):  # (train state, env state; None from a portable checkpoint)
        if c is checkpointer:
            restored, _ = c.restore(step, {"train_state": ts_host, "env_state": env_host}, meta)
            return restored["train_state"], restored["env_state"]
        return c.restore(step, {"train_state": ts_host}, meta)[0]["train_state"], None

    source, latest, (ts_host, env_host) = ckpt_lib.restore_newest_readable(
        ckpt_lib.resume_candidates(checkpointer, portable), read, set_aside=True)
    source = source.directory
    if env_host is None:
        env_host = reset_envs(latest)
        logging.warning("resuming from the portable checkpoint %s at update %d: the learner state is "
                        "exact, the envs start new episodes", source, latest)
    if int(ts_host.update_step) != latest:
        raise ckpt_lib.CheckpointError(
            f"checkpoint {latest} holds update_step {int(ts_host.update_step)}")
    logging.info("resumed from %s at update %d", source, latest)
    return ts_host, env_host


def _make_evaluator(eval_env, make_policy, episode_length, action_repeat,
                    randomization_fn, num_eval_envs, deterministic_eval, key):
    v_randomization_fn = None
    if randomization_fn is not None:
        v_randomization_fn = functools.partial(
            randomization_fn, rng=jax.random.split(key, num_eval_envs))
    wrapped = envs.training.wrap(eval_env, episode_length=episode_length,
                                 action_repeat=action_repeat,
                                 randomization_fn=v_randomization_fn)
    return acting.Evaluator(
        wrapped, functools.partial(make_policy, deterministic=deterministic_eval),
        num_eval_envs=num_eval_envs, episode_length=episode_length,
        action_repeat=action_repeat, key=key)


def _chunk_metrics(msum, ssum, n: int, dt: float, steps_per_update: int,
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


def _nonfinite_parts(ts: TrainState, msum: Dict[str, Any]) -> list:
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


def _host_loop(step_fn, devices, ts_host, env_host, total_updates: int,
               steps_per_update: int, num_evals: int,
               checkpoint_every: Optional[int], checkpointer, portable, meta, evaluator,
               make_policy, progress_fn, policy_params_fn, time_budget_s, t_begin):
    """Run chunks up to ``total_updates`` (or ``time_budget_s`` after ``t_begin``); checkpoint / eval / report."""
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
    boundaries, eval_points = _schedule(start, total_updates, num_evals,
                                        checkpoint_every, budget_every)
    metrics: Dict[str, Any] = {"env_steps": start * steps_per_update,
                               "update_step": start}
    if evaluator is not None and num_evals > 1 and start == 0:
        metrics = evaluator.run_evaluation(_inference_params(ts_host), {})
        metrics.update(env_steps=0, update_step=0)
        progress_fn(0, metrics)
    policy_params_fn(start * steps_per_update, make_policy,
                     _inference_params(ts_host))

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
        nonfinite = _nonfinite_parts(ts_host, msum)
        if nonfinite:  # before any report or checkpoint: the last checkpoint stays the last good state
            kept = None if checkpointer is None else checkpointer.latest_step()
            where = f"update {current}" if n == 1 else f"updates {current - n + 1}-{current}"
            last = "no checkpoint was written before it" if kept is None else f"the last checkpoint, update {kept}, is kept"
            raise NonFiniteTrainingError(
                f"training diverged in {where} (of {total_updates}): not finite: {'; '.join(nonfinite)}. Nothing of "
                f"it is saved; {last} (a smaller learning rate or reward scale may help)")
        metrics = _chunk_metrics(msum, ssum, n, dt, steps_per_update, walltime)
        params_host = _inference_params(ts_host)
        if evaluator is not None and current in eval_points:
            metrics = evaluator.run_evaluation(params_host, metrics)
        metrics = dict(metrics, env_steps=env_steps, update_step=current)
        policy_params_fn(env_steps, make_policy, params_host)
        # Report before checkpointing: a kill in between then leaves a report past the latest
        # checkpoint (which a resume redoes and replaces), never a checkpoint without its report.
        over_budget = (time_budget_s is not None and current < total_updates
                       and time.time() - t_begin >= time_budget_s)
        if time_budget_s is not None and jax.process_count() > 1:  # all stop where process 0's clock says
            over_budget = bool(multihost_utils.broadcast_one_to_all(np.bool_(over_budget)))
        if over_budget:
            metrics["stopped_by_time_budget"] = True
        progress_fn(env_steps, metrics)
        if checkpointer is not None and (over_budget or _checkpoint_due(
                current, total_updates, eval_points, checkpoint_every)):
            step_meta = dict(meta, update_step=current, env_steps=env_steps)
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


def train_ppo(environment: envs.Env, num_timesteps: int, **kwargs):
    """``train(..., algorithm='ppo')``; hyperparameters: ``PPOConfig``."""
    return train(environment, num_timesteps, algorithm="ppo", **kwargs)


def train_a2c(environment: envs.Env, num_timesteps: int, **kwargs):
    """``train(..., algorithm='a2c')``; hyperparameters: ``A2CConfig``."""
    return train(environment, num_timesteps, algorithm="a2c", **kwargs)


def train_trpo(environment: envs.Env, num_timesteps: int, **kwargs):
    """``train(..., algorithm='trpo')``; hyperparameters: ``TRPOConfig``."""
    return train(environment, num_timesteps, algorithm="trpo", **kwargs)
