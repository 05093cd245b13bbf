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

Optimiser: gradient clipping to ``max_grad_norm`` (0.5), then RMSprop(lr 7e-4,
decay 0.99, eps 1e-5; optax puts eps inside the sqrt, as TF/baselines' A2C
does).  With ``clip_per_network`` (the default; ours) the policy's and the
value's gradients are each clipped to that norm on their own; ``False`` is the
classic joint clip of both (baselines / stable-baselines), under which the
critic's gradient sets the actor's step: RMSprop's step of a parameter whose
clipped gradient g is well below sqrt(eps) ~ 3e-3 is lr g / sqrt(eps) ~ 0.22 g,
linear in g (a clipped norm of 0.5 spread over the OP3 networks' ~380k
parameters is ~1e-3 each), so A2C is then normalised gradient descent whose
step length is shared between the two networks in proportion to their
gradient norms; with OP3's returns (a fall costs ~50) the value loss is ~1e3
and its gradient, whose norm grows as the critic trains, takes most of that
length, until the policy hardly moves.
``experiments/a2c_diagnosis.py`` measures these parts on a rollout batch.
The mean-square estimate starts at ``rms_initial_scale``: 0 (optax's and
PyTorch's convention, the default) makes the first step of every parameter
whose gradient is above ~sqrt(eps / (1 - decay)) about ``lr / sqrt(1 - decay)``
= 10 x lr (below it the first step is the eps-limited one above, like every
later one); 1 is TF1's ``RMSPropOptimizer`` (the one baselines' A2C used),
whose first steps are at most lr x gradient / sqrt(decay).
Metrics: the losses, ``grad_norm`` (the whole gradient's norm before
clipping), ``policy_grad_norm`` and ``value_grad_norm`` (each network's part
of it) and ``policy_kl``, the mean exact KL(before || after the step) of the
pre-tanh Gaussians on the batch (nats per state).
Gradients are ``pmean``-ed over devices.
"""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Optional, Tuple

from brax.training import types
import jax
import jax.numpy as jnp
import optax

from op3mjx.algos import base
from op3mjx.algos import returns as returns_lib
from op3mjx.algos import trpo


@dataclasses.dataclass(frozen=True)
class A2CConfig:
    """A2C hyperparameters (defaults: the classic A2C settings, but for ``clip_per_network``)."""
    learning_rate: float = 7e-4
    rms_decay: float = 0.99  # RMSprop alpha
    rms_eps: float = 1e-5
    rms_initial_scale: float = 0.0  # RMSprop's mean-square start (1.0: TF1 / baselines)
    vf_loss_coefficient: float = 0.5
    entropy_cost: float = 0.01
    max_grad_norm: Optional[float] = 0.5
    clip_per_network: bool = True  # ours: policy and value gradients clipped each on its own (False: jointly)
    discounting: float = 0.99
    gae_lambda: float = 1.0  # 1.0 = n-step returns
    normalize_advantage: bool = False
    reward_scaling: float = 1.0
    unroll_length: int = 5

    # stored configs that predate a field ran with this value (op3mjx.typed_config.from_dict, run_dir)
    LEGACY_FIELDS: ClassVar[dict] = {"clip_per_network": False}


def clip_each_network(max_norm: float) -> optax.GradientTransformation:
    """``clip_by_global_norm(max_norm)`` of the policy's and of the value's part of
    ``PPONetworkParams``-shaped updates, each by its own norm; stateless, with the
    joint clip's (empty) state, so optimiser states of either kind restore."""
    clip = optax.clip_by_global_norm(max_norm)

    def f(updates, params=None):
        del params
        return updates.replace(policy=clip.update(updates.policy, optax.EmptyState())[0],
                               value=clip.update(updates.value, optax.EmptyState())[0])
    return optax.stateless(f)


def make_optimizer(config: A2CConfig) -> optax.GradientTransformation:
    """Clipping (module docstring) then RMSprop, for ``PPONetworkParams``."""
    opt = optax.rmsprop(learning_rate=config.learning_rate,
                        decay=config.rms_decay, eps=config.rms_eps,
                        initial_scale=config.rms_initial_scale)
    if config.max_grad_norm is not None:
        clip = clip_each_network if config.clip_per_network else optax.clip_by_global_norm
        opt = optax.chain(clip(config.max_grad_norm), opt)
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


def policy_kl(networks, normalizer_params, old_policy, new_policy,
              observation: jax.Array) -> jax.Array:
    """Mean exact KL(old || new) of the pre-tanh Gaussians over ``observation``
    ``[..., obs]`` (nats per state; tanh is a bijection, so it is the policies' KL)."""
    dist = networks.parametric_action_distribution
    old, new = (dist.create_dist(networks.policy_network.apply(normalizer_params, p, observation))
                for p in (old_policy, new_policy))
    return jnp.mean(trpo.gaussian_kl(old.loc, old.scale, new.loc, new.scale))


def update(config: A2CConfig, networks, params, opt_state, normalizer_params,
           data: types.Transition, key: jax.Array,
           axis_name: Optional[str] = None) -> Tuple[Any, Any, base.Metrics]:
    """One RMSprop step on the whole rollout."""
    (_, metrics), grads = jax.value_and_grad(a2c_loss, has_aux=True)(
        params, normalizer_params, data, key, networks, config)
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name=axis_name)
    metrics["policy_grad_norm"] = optax.tree_utils.tree_norm(grads.policy)
    metrics["value_grad_norm"] = optax.tree_utils.tree_norm(grads.value)
    metrics["grad_norm"] = optax.tree_utils.tree_norm(grads)
    updates, opt_state = make_optimizer(config).update(grads, opt_state, params)
    new_params = optax.apply_updates(params, updates)
    metrics["policy_kl"] = policy_kl(networks, normalizer_params, params.policy,
                                     new_params.policy, data.observation)
    return new_params, opt_state, metrics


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
