"""Synchronous advantage actor-critic (A2C).

One gradient step per rollout of ``[B, T]`` (all envs x ``unroll_length``),
on the loss

    L = -mean(log pi(u_t|s_t) * A_t)                      (policy)
        + vf_loss_coefficient * mean((R_t - V(s_t))^2)     (value)
        - entropy_cost * mean(H[pi(.|s_t)])                (entropy)

with ``R_t, A_t = compute_gae(...)`` from ``op3mjx.algos.returns`` (time-limit
truncation bootstraps from V of the final observation, termination does not;
``gae_lambda = 1.0`` = n-step bootstrapped returns over the unroll, the
classic A2C target).  ``u_t`` is the pre-tanh action: brax's tanh-Normal
log-prob differs from the Normal log-prob by a Jacobian term that does not
depend on the parameters, so the score function is the Gaussian one.
The value coefficient multiplies the plain squared error (the common A2C
convention; 0.5 * MSE).  Bootstrap values V(s'_t) are stop-gradient.

Optimiser: ``clip_by_global_norm(0.5)`` then RMSprop(lr 7e-4, decay 0.99,
eps 1e-5; optax puts eps inside the sqrt, as TF/baselines' A2C does).  The
mean-square estimate starts at ``rms_initial_scale``: 0 (optax's and
PyTorch's convention, the default) makes the first step of every parameter
whose gradient is above ~sqrt(eps / (1 - decay)) about ``lr / sqrt(1 - decay)``
= 10 x lr; 1 is TF1's ``RMSPropOptimizer`` (the one baselines' A2C used),
whose first steps are at most lr x gradient / sqrt(decay).
Gradients are ``pmean``-ed over devices.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Optional, Tuple

from brax.training import types
import jax
import jax.numpy as jnp
import optax

from op3mjx.algos import base
from op3mjx.algos import returns as returns_lib


@dataclasses.dataclass(frozen=True)
class A2CConfig:
    """A2C hyperparameters (defaults: the classic A2C settings)."""
    learning_rate: float = 7e-4
    rms_decay: float = 0.99  # RMSprop alpha
    rms_eps: float = 1e-5
    rms_initial_scale: float = 0.0  # RMSprop's mean-square start (1.0: TF1 / baselines)
    vf_loss_coefficient: float = 0.5
    entropy_cost: float = 0.01
    max_grad_norm: Optional[float] = 0.5
    discounting: float = 0.99
    gae_lambda: float = 1.0  # 1.0 = n-step returns
    normalize_advantage: bool = False
    reward_scaling: float = 1.0
    unroll_length: int = 5


def make_optimizer(config: A2CConfig) -> optax.GradientTransformation:
    opt = optax.rmsprop(learning_rate=config.learning_rate,
                        decay=config.rms_decay, eps=config.rms_eps,
                        initial_scale=config.rms_initial_scale)
    if config.max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), opt)
    return opt


def init_opt_state(config: A2CConfig, params, normalizer_params=None):
    return make_optimizer(config).init(params)


def a2c_loss(params, normalizer_params, data: types.Transition, key: jax.Array,
             networks, config: A2CConfig) -> Tuple[jax.Array, base.Metrics]:
    """A2C loss for a ``[B, T]`` batch (see module docstring)."""
    dist = networks.parametric_action_distribution
    data = jax.tree_util.tree_map(lambda x: jnp.swapaxes(x, 0, 1), data)  # [T, B]
    logits = networks.policy_network.apply(
        normalizer_params, params.policy, data.observation)
    values = networks.value_network.apply(
        normalizer_params, params.value, data.observation)
    next_values = jax.lax.stop_gradient(networks.value_network.apply(
        normalizer_params, params.value, data.next_observation))
    truncation = data.extras["state_extras"]["truncation"]
    termination = (1.0 - data.discount) * (1.0 - truncation)
    targets, advantages = returns_lib.compute_gae(
        rewards=data.reward * config.reward_scaling,
        values=jax.lax.stop_gradient(values), next_values=next_values,
        terminations=termination, truncations=truncation,
        discount=config.discounting, gae_lambda=config.gae_lambda)
    if config.normalize_advantage:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    log_prob = dist.log_prob(logits, data.extras["policy_extras"]["raw_action"])
    policy_loss = -jnp.mean(log_prob * advantages)
    v_loss = jnp.mean(jnp.square(targets - values))
    entropy = jnp.mean(dist.entropy(logits, key))
    total = (policy_loss + config.vf_loss_coefficient * v_loss
             - config.entropy_cost * entropy)
    return total, {"total_loss": total, "policy_loss": policy_loss,
                   "v_loss": v_loss, "entropy": entropy,
                   "advantage_mean": jnp.mean(advantages)}


def update(config: A2CConfig, networks, params, opt_state, normalizer_params,
           data: types.Transition, key: jax.Array,
           axis_name: Optional[str] = None) -> Tuple[Any, Any, base.Metrics]:
    """One RMSprop step on the whole rollout."""
    (_, metrics), grads = jax.value_and_grad(a2c_loss, has_aux=True)(
        params, normalizer_params, data, key, networks, config)
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name=axis_name)
    metrics["grad_norm"] = jnp.sqrt(sum(
        jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(grads)))
    updates, opt_state = make_optimizer(config).update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, metrics


def validate(config: A2CConfig, envs_per_device: int, unroll_length: int):
    del envs_per_device, unroll_length
    base.check_positive(learning_rate=config.learning_rate,
                        rms_eps=config.rms_eps,
                        unroll_length=config.unroll_length,
                        reward_scaling=config.reward_scaling)
    base.check_unit_interval(rms_decay=config.rms_decay,
                             discounting=config.discounting,
                             gae_lambda=config.gae_lambda)
    base.check_nonnegative(entropy_cost=config.entropy_cost,
                           vf_loss_coefficient=config.vf_loss_coefficient,
                           rms_initial_scale=config.rms_initial_scale)
    if config.max_grad_norm is not None:
        base.check_positive(max_grad_norm=config.max_grad_norm)


ALGORITHM = base.Algorithm(name="a2c", config_cls=A2CConfig,
                           init_opt_state=init_opt_state, update=update,
                           validate=validate)
