"""``ppo_brax``: brax's own ``ppo.train`` with paper Table 2 settings.

A thin call through the jax compat shim (``compat.ensure_brax_compat``).
Every PPO hyperparameter is passed explicitly (brax's defaults differ).
``batch_size`` (brax's minibatch size, in trajectory segments) defaults to
``num_envs // num_minibatches`` so one update consumes one
``num_envs x unroll_length`` rollout, like our ``ppo``.

Limitations (why ``ppo`` = our loop exists): brax's ``ppo.train`` cannot
restore optimiser state, step count, env state or RNG, so there is NO exact
resume: ``resume=True`` raises ``NotImplementedError``.  ``checkpoint_dir``
is passed as brax's ``save_checkpoint_path`` (brax saves params +
normaliser only, at each eval).  Truncation is handled as brax does
(truncated steps are dropped from the loss, no bootstrap).
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional

from brax.training.agents.ppo import networks as ppo_networks

from op3mjx.algos import base
from op3mjx.algos.compat import ensure_brax_compat


@dataclasses.dataclass(frozen=True)
class PPOBraxConfig:
    """brax ppo.train hyperparameters (defaults: paper Table 2)."""
    learning_rate: float = 2.5e-4
    discounting: float = 0.99
    entropy_cost: float = 0.01
    vf_loss_coefficient: float = 0.5
    max_grad_norm: Optional[float] = 0.5
    gae_lambda: float = 0.95
    num_minibatches: int = 4
    num_updates_per_batch: int = 4
    clipping_epsilon: float = 0.2
    normalize_advantage: bool = True
    reward_scaling: float = 1.0
    unroll_length: int = 20
    batch_size: Optional[int] = None  # None: num_envs // num_minibatches


def minibatch_size(cfg: PPOBraxConfig, num_envs: int) -> int:
    """brax's minibatch size (envs per minibatch): `cfg.batch_size`, or num_envs / num_minibatches; ValueError
    where brax's batching does not divide."""
    batch = cfg.batch_size
    if batch is None:
        if num_envs % cfg.num_minibatches:
            raise ValueError(f"num_envs={num_envs} must be divisible by num_minibatches={cfg.num_minibatches} "
                             "(or set batch_size)")
        batch = num_envs // cfg.num_minibatches
    if (batch * cfg.num_minibatches) % num_envs:
        raise ValueError(f"batch_size x num_minibatches = {batch} x {cfg.num_minibatches} must be divisible by "
                         f"num_envs={num_envs}")
    return batch


def train_ppo_brax(
    environment,
    num_timesteps: int,
    num_envs: int = 1,
    episode_length: Optional[int] = None,
    seed: int = 0,
    *,
    config: Optional[PPOBraxConfig] = None,
    network_factory: Callable[..., Any] = ppo_networks.make_ppo_networks,
    normalize_observations: bool = True,
    action_repeat: int = 1,
    randomization_fn: Optional[Callable] = None,
    progress_fn: Callable[..., None] = lambda *a: None,
    eval_env=None,
    num_evals: int = 1,
    num_eval_envs: int = 128,
    deterministic_eval: bool = False,
    checkpoint_dir: Optional[str] = None,
    checkpoint_every: Optional[int] = None,
    resume: bool = False,
    **hyperparams: Any,
):
    """Run ``brax.training.agents.ppo.train.train`` (see module docstring)."""
    if resume:
        raise NotImplementedError(
            "ppo_brax cannot resume exactly (brax's ppo.train does not restore "
            "optimizer state / step count); use algorithm 'ppo'")
    del checkpoint_every  # brax saves at eval points only
    cfg = base.make_config(PPOBraxConfig, config, **hyperparams)
    base.check_positive(num_envs=num_envs, num_minibatches=cfg.num_minibatches,
                        unroll_length=cfg.unroll_length)
    batch_size = minibatch_size(cfg, num_envs)
    ensure_brax_compat()
    from brax.training.agents.ppo import train as brax_ppo  # after the shim

    return brax_ppo.train(
        environment, num_timesteps=num_timesteps, num_envs=num_envs,
        episode_length=episode_length, action_repeat=action_repeat,
        randomization_fn=randomization_fn, seed=seed,
        learning_rate=cfg.learning_rate, discounting=cfg.discounting,
        entropy_cost=cfg.entropy_cost,
        vf_loss_coefficient=cfg.vf_loss_coefficient,
        max_grad_norm=cfg.max_grad_norm, gae_lambda=cfg.gae_lambda,
        num_minibatches=cfg.num_minibatches,
        num_updates_per_batch=cfg.num_updates_per_batch,
        clipping_epsilon=cfg.clipping_epsilon,
        normalize_advantage=cfg.normalize_advantage,
        reward_scaling=cfg.reward_scaling, unroll_length=cfg.unroll_length,
        batch_size=batch_size, normalize_observations=normalize_observations,
        network_factory=network_factory, progress_fn=progress_fn,
        eval_env=eval_env, num_evals=num_evals, num_eval_envs=num_eval_envs,
        deterministic_eval=deterministic_eval,
        save_checkpoint_path=checkpoint_dir)
