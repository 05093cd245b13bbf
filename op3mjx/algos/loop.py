"""Shared on-policy training loop for PPO / A2C / TRPO (multi-device, resumable).

Every setting is a field of one ``LoopConfig`` (``op3mjx.algos.loop_config``, checked when made)::

    config = LoopConfig(num_timesteps=..., num_envs=..., episode_length=..., seed=0,
                        algorithm="ppo", algo_config=PPOConfig(...))
    make_policy, params, metrics = train(env, config, network_factory=...)

The registry's keyword call (``op3mjx.algos.ALGORITHMS[name].train(env, num_timesteps, **settings)``,
the call shape of ``brax.training.agents.ppo.train.train``, shared with ``ppo_brax``) makes that
LoopConfig with ``LoopConfig.from_keywords``.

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

Structure.  ``op3mjx.algos.host_loop`` holds one update (``training_step``), a chunk of them compiled
once for any length, the chunk schedule and the host loop; ``op3mjx.algos.loop_env`` the env wrapping
(``FinalObsWrapper``: time-limit truncation bootstraps from V(final obs)), rollouts and the evaluator;
this module builds the envs, networks and learner state, restores checkpoints and runs the host loop.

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
import time
from typing import Any, Callable, Dict, Optional, Tuple

from brax import envs
from brax.training.acme import running_statistics
from brax.training.acme import specs
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks
import jax
from jax.experimental import multihost_utils
import jax.numpy as jnp
import numpy as np

from op3mjx.algos import base
from op3mjx.algos import checkpoint as ckpt_lib
from op3mjx.algos import devices as devices_lib
from op3mjx.algos.compat import ensure_brax_compat
from op3mjx.algos.devices import AXIS
from op3mjx.algos.host_loop import (BUDGET_CHUNKS, HostLoopParts, NonFiniteTrainingError, TrainState,
                                    inference_params, run_host_loop, training_step)
from op3mjx.algos.loop_config import ALGORITHM_SPECS, LoopConfig
from op3mjx.algos.loop_env import FinalObsWrapper, make_evaluator, reset_envs, wrap_for_training

# what other modules and tests use as op3mjx.algos.loop.<name>
__all__ = ["ALGORITHM_SPECS", "BUDGET_CHUNKS", "FinalObsWrapper", "LoopConfig", "NonFiniteTrainingError",
           "TrainState", "train", "train_a2c", "train_ppo", "train_trpo", "training_step", "wrap_for_training"]


def train(
    environment: envs.Env,
    config: LoopConfig,
    *,
    network_factory: Callable[..., ppo_networks.PPONetworks] = ppo_networks.make_ppo_networks,
    randomization_fn: Optional[Callable] = None,
    wrap_env_fn: Optional[Callable[..., Any]] = None,
    eval_env: Optional[envs.Env] = None,
    init_params: Optional[Tuple[Any, Any, Any]] = None,
    progress_fn: Callable[[int, Dict[str, Any]], None] = lambda *a: None,
    policy_params_fn: Callable[..., None] = lambda *a: None,
):
    """Train ``config.algorithm`` on ``environment`` as ``config`` says (see module docstring).

    Args:
      environment: un-batched brax ``Env`` (actions in [-1, 1]^A).
      config: every setting (``LoopConfig``; its fields were checked when it was made).
      network_factory: ``(obs_size, action_size, preprocess_observations_fn)
        -> PPONetworks`` (brax's ``make_ppo_networks`` or a partial of it).
      randomization_fn: ``(sys, rng) -> (sys_v, in_axes)`` as in brax.
      wrap_env_fn: replaces ``wrap_for_training``; must keep
        ``FinalObsWrapper`` (``state.info['final_obs']``).
      eval_env: the evaluator's env (None: ``environment``).
      init_params: ``(normalizer_params, policy_params, value_params)`` of an
        earlier run (same networks and observation size) to start from
        instead of a fresh init (warm start, e.g. a terrain curriculum); the
        optimiser state, step count and key are fresh.  A checkpoint in
        ``config.checkpoint_dir`` (``resume=True``) takes precedence.
        ``config.init_std`` applies to it; ``config.init_mean_action`` must be None.
      progress_fn: ``(env_steps, metrics)`` at every chunk boundary.
      policy_params_fn: ``(env_steps, make_policy, params)`` at the start and every chunk boundary.

    Returns:
      ``(make_policy, (normalizer_params, policy_params, value_params),
      metrics)``; ``metrics`` is the last progress dict (with
      ``'env_steps'`` and ``'update_step'``; ``'stopped_by_time_budget'``
      when ``config.time_budget_s`` ended it early).
    """
    t_begin = time.time()  # the time budget counts from here
    if not isinstance(config, LoopConfig):
        raise TypeError(f"config must be a LoopConfig, got {type(config).__name__}")
    if config.init_mean_action is not None and init_params is not None:
        raise ValueError("init_mean_action starts a fresh policy at a constant mean action; not with init_params")
    algorithm, algo_config, num_envs = config.spec, config.algo_config, config.num_envs
    ensure_brax_compat()
    # all processes' devices (one process: the local ones); ndev counts them all
    devices = devices_lib.pmap_devices(config.max_devices_per_host or None)
    ndev = len(devices)
    if num_envs % ndev:
        raise ValueError(
            f"num_envs={num_envs} is not divisible by the number of devices "
            f"({ndev}); each device must get the same number of envs")
    envs_per_device = num_envs // ndev
    algorithm.validate(algo_config, envs_per_device, algo_config.unroll_length)

    key = jax.random.PRNGKey(config.seed)
    key_policy, key_value, key_env, key_eval, key_train = jax.random.split(key, 5)

    v_randomization_fn = None
    if randomization_fn is not None:  # all devices share one randomisation
        v_randomization_fn = functools.partial(
            randomization_fn, rng=jax.random.split(key_env, envs_per_device))
    wrap = wrap_env_fn or wrap_for_training
    env = wrap(environment, episode_length=config.episode_length,
               action_repeat=config.action_repeat, randomization_fn=v_randomization_fn)

    pmapped_reset = jax.pmap(env.reset, axis_name=AXIS, devices=devices)
    env_state = reset_envs(pmapped_reset, key_env, num_envs, devices)
    if "final_obs" not in env_state.info:
        raise ValueError("the wrapped env must record state.info['final_obs'] "
                         "(keep op3mjx.algos.loop.FinalObsWrapper in wrap_env_fn)")
    obs_shape = jax.tree_util.tree_map(lambda x: x.shape[2:], env_state.obs)

    normalize = (running_statistics.normalize if config.normalize_observations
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
            params=params, opt_state=algorithm.init_opt_state(algo_config, params, normalizer_params),
            normalizer_params=normalizer_params,
            update_step=jnp.zeros((), jnp.int32), key=key_train)

    ts_host = devices_lib.to_host(init_train_state(key_policy, key_value, key_train))
    if config.init_mean_action is not None:
        init_params = base.with_constant_mean(inference_params(ts_host), config.init_mean_action)
    if config.init_std is not None:
        init_params = base.with_exploration_std(
            inference_params(ts_host) if init_params is None else init_params, config.init_std)
    if init_params is not None:
        ts_host = _warm_start(algorithm, algo_config, ts_host, init_params)
    env_host = devices_lib.merge_envs(env_state)
    del env_state

    meta = dict(
        algorithm=algorithm.name, config=dataclasses.asdict(algo_config),
        observation_size=jax.tree_util.tree_map(list, obs_shape,
                                                is_leaf=lambda s: isinstance(s, tuple)),
        action_size=int(environment.action_size), num_envs=int(num_envs),
        unroll_length=int(algo_config.unroll_length),
        episode_length=int(config.episode_length), action_repeat=int(config.action_repeat),
        normalize_observations=bool(config.normalize_observations),
        steps_per_update=int(config.steps_per_update), seed=int(config.seed),
        num_devices=ndev, network_factory=repr(network_factory))

    writer = jax.process_index() == 0  # several processes: process 0 alone reads and writes checkpoints
    checkpointer = (None if config.checkpoint_dir is None or not writer else
                    ckpt_lib.Checkpointer(config.checkpoint_dir, config.max_to_keep))
    portable = (None if config.portable_checkpoint_dir is None or not writer else
                ckpt_lib.Checkpointer(config.portable_checkpoint_dir, 1))
    try:
        if checkpointer is not None:
            ts_host, env_host = _restore_or_fresh(
                checkpointer, portable, config.resume, ts_host, env_host, meta,
                lambda step: devices_lib.merge_envs(reset_envs(
                    pmapped_reset, jax.random.fold_in(key_env, step), num_envs, devices)))
        if jax.process_count() > 1:  # every process starts from process 0's learner state (module docstring)
            ts_host = multihost_utils.broadcast_one_to_all(ts_host)
        evaluator = None
        if config.run_evals and config.num_evals > 0:
            evaluator = make_evaluator(
                eval_env or environment, make_policy, config.episode_length,
                config.action_repeat, randomization_fn, config.num_eval_envs,
                config.deterministic_eval, key_eval)
        step_fn = functools.partial(training_step, algorithm, algo_config, env,
                                    networks, make_policy, config.updates_normalizer)
        parts = HostLoopParts(step_fn=step_fn, devices=devices, checkpointer=checkpointer, portable=portable,
                              meta=meta, evaluator=evaluator, make_policy=make_policy, progress_fn=progress_fn,
                              policy_params_fn=policy_params_fn, t_begin=t_begin)
        ts_host, metrics = run_host_loop(config, parts, ts_host, env_host)
    finally:
        for c in (checkpointer, portable):
            if c is not None:
                c.close()
    return make_policy, inference_params(ts_host), metrics


# ------------------------------------------------------- train's pieces ---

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


def _keyword_train(algorithm: str) -> Callable:
    """The registry's keyword call of ``algorithm``: ``(environment, num_timesteps, config=None, **kwargs)``
    where ``kwargs`` are ``train``'s keyword arguments, ``LoopConfig`` fields and hyperparameters
    (``LoopConfig.from_keywords``)."""
    objects = ("network_factory", "randomization_fn", "wrap_env_fn", "eval_env", "init_params", "progress_fn",
               "policy_params_fn")

    def keyword_train(environment: envs.Env, num_timesteps: int, config: Any = None, **kwargs: Any):
        passed = {k: kwargs.pop(k) for k in objects if k in kwargs}
        return train(environment, LoopConfig.from_keywords(algorithm, num_timesteps, config, **kwargs), **passed)

    keyword_train.__name__ = keyword_train.__qualname__ = f"train_{algorithm}"
    keyword_train.__doc__ = (f"``train`` of {algorithm!r} called with keywords (``LoopConfig.from_keywords``); "
                             f"hyperparameters: ``{ALGORITHM_SPECS[algorithm].config_cls.__name__}``.")
    return keyword_train


train_ppo = _keyword_train("ppo")
train_a2c = _keyword_train("a2c")
train_trpo = _keyword_train("trpo")
