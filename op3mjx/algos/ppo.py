"""PPO update on top of brax's own loss (``compute_ppo_loss``).

Paper Table 2 hyperparameters are the ``PPOConfig`` defaults (brax's own
``ppo.train`` defaults differ, so every one is explicit here): lr 2.5e-4
(Adam), discount 0.99, entropy 0.01, value coefficient 0.5, max grad norm 0.5
(``optax.clip_by_global_norm`` before Adam, as brax), GAE lambda 0.95,
4 minibatches, 4 epochs, clipping 0.2; advantage normalisation on (brax
default).

One update = ``num_updates_per_batch`` epochs; each epoch shuffles the B
trajectory segments of shape ``[T]`` (like brax: permutation over the
segment axis, then ``reshape(num_minibatches, B / num_minibatches, T)``)
and runs one Adam step per minibatch on ``compute_ppo_loss`` with the
gradient ``pmean``-ed over devices.  This is line-for-line brax's
``sgd_step``/``minibatch_step``; ``tests/test_algos_ppo.py`` checks one
step against brax's loss + optax directly.

Difference from brax (switchable): ``bootstrap_on_truncation=True``.  Brax's
loss drops time-limit steps (it zeroes their TD error), losing their reward.
We instead fold the bootstrap into the data *before* calling brax's loss:
``reward += gamma * V(s'_t) / reward_scaling`` and ``truncation := 0`` on
truncated steps, where ``s'_t`` is the true final observation (recorded by
the loop) and V uses the value params at the start of the update (a fixed
target, like any bootstrap).  Since ``discount = 0`` there, brax's loss
then sees a terminal step with target ``r + gamma V(s')``, which is exactly
the truncation-bootstrapped TD target.  With ``False`` the loss is brax's
verbatim.

Optional, beyond the paper (off by default): ``anchor_kl_cost > 0`` adds
``anchor_kl_cost * mean KL(anchor || policy)`` of the pre-tanh Gaussians to
every minibatch loss, where the anchor is the policy the run started from
(a warm start such as a behaviour clone), frozen with its own observation
normaliser in the optimiser state (``AnchoredOptState``, so it is
checkpointed and survives ``--resume``).  It keeps fine-tuning near the
start, against the drift that undid the clone in randomised robots.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, NamedTuple, Optional, Tuple

from brax.training import types
from brax.training.agents.ppo import losses as ppo_losses
import jax
import jax.numpy as jnp
import optax

from op3mjx.algos import base, trpo


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters (defaults: paper Table 2)."""
    learning_rate: float = 2.5e-4
    discounting: float = 0.99
    entropy_cost: float = 0.01
    vf_loss_coefficient: float = 0.5
    max_grad_norm: Optional[float] = 0.5
    gae_lambda: float = 0.95
    num_minibatches: int = 4
    num_updates_per_batch: int = 4  # epochs per update
    clipping_epsilon: float = 0.2
    normalize_advantage: bool = True
    reward_scaling: float = 1.0
    unroll_length: int = 10  # env steps per env per update (ours, not Table 2: the rollout shape that learns)
    bootstrap_on_truncation: bool = True
    anchor_kl_cost: float = 0.0  # weight of KL(start policy || policy); 0 = off (paper)


class AnchoredOptState(NamedTuple):
    """Adam's state plus the frozen start policy that ``anchor_kl_cost`` pulls towards."""
    adam: Any
    anchor_normalizer: Any
    anchor_policy: Any


def make_optimizer(config: PPOConfig) -> optax.GradientTransformation:
    """Adam(lr) after global-norm clipping, exactly as brax ppo builds it."""
    opt = optax.adam(learning_rate=config.learning_rate)
    if config.max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), opt)
    return opt


def init_opt_state(config: PPOConfig, params: ppo_losses.PPONetworkParams,
                   normalizer_params: Any = None):
    """Adam's state; with ``anchor_kl_cost > 0`` an ``AnchoredOptState`` whose anchor is
    (``normalizer_params``, ``params.policy``), the policy training starts from."""
    adam = make_optimizer(config).init(params)
    if not config.anchor_kl_cost:
        return adam
    if normalizer_params is None:
        raise ValueError("anchor_kl_cost > 0 needs the start policy's normalizer_params")
    return AnchoredOptState(adam=adam, anchor_normalizer=normalizer_params,
                            anchor_policy=params.policy)


def anchor_kl(networks, policy_params, normalizer_params, anchor_policy,
              anchor_normalizer, observation: jax.Array) -> jax.Array:
    """Mean exact KL(anchor || policy) of the pre-tanh Gaussians over ``observation`` [..., obs]
    (each policy with its own normaliser; the anchor is not differentiated)."""
    dist = networks.parametric_action_distribution
    ref = dist.create_dist(jax.lax.stop_gradient(networks.policy_network.apply(
        anchor_normalizer, anchor_policy, observation)))
    cur = dist.create_dist(networks.policy_network.apply(
        normalizer_params, policy_params, observation))
    return jnp.mean(trpo.gaussian_kl(ref.loc, ref.scale, cur.loc, cur.scale))


def loss_fn(config: PPOConfig, networks) -> Any:
    """brax's ``compute_ppo_loss`` with this config bound."""
    return functools.partial(
        ppo_losses.compute_ppo_loss,
        ppo_network=networks,
        entropy_cost=config.entropy_cost,
        discounting=config.discounting,
        reward_scaling=config.reward_scaling,
        gae_lambda=config.gae_lambda,
        clipping_epsilon=config.clipping_epsilon,
        normalize_advantage=config.normalize_advantage,
        vf_coefficient=config.vf_loss_coefficient,
    )


def bootstrap_truncation(config: PPOConfig, networks, value_params,
                         normalizer_params, data: types.Transition
                         ) -> types.Transition:
    """Fold ``gamma V(s')`` into the reward of truncated steps (see docstring)."""
    trunc = data.extras["state_extras"]["truncation"]
    v_next = networks.value_network.apply(
        normalizer_params, value_params, data.next_observation)
    v_next = jax.lax.stop_gradient(v_next)
    reward = data.reward + trunc * config.discounting * v_next / config.reward_scaling
    extras = dict(data.extras)
    extras["state_extras"] = dict(extras["state_extras"],
                                  truncation=jnp.zeros_like(trunc))
    return data._replace(reward=reward, extras=extras)


def minibatch_step(config: PPOConfig, networks, optimizer, params, opt_state,
                   normalizer_params, minibatch: types.Transition,
                   key_loss: jax.Array, axis_name: Optional[str] = None):
    """One Adam step on brax's PPO loss (plus the anchor term, if on) for one ``[b, T]`` minibatch."""
    ppo_loss = loss_fn(config, networks)
    anchored = isinstance(opt_state, AnchoredOptState)

    def total(p):
        loss, metrics = ppo_loss(p, normalizer_params, minibatch, key_loss)
        if anchored:
            kl = anchor_kl(networks, p.policy, normalizer_params, opt_state.anchor_policy,
                           opt_state.anchor_normalizer, minibatch.observation)
            loss = loss + config.anchor_kl_cost * kl
            metrics = dict(metrics, anchor_kl=kl, total_loss=loss)
        return loss, metrics

    (_, metrics), grads = jax.value_and_grad(total, has_aux=True)(params)
    if axis_name is not None:
        grads = jax.lax.pmean(grads, axis_name=axis_name)
    if anchored:
        updates, adam = optimizer.update(grads, opt_state.adam)
        opt_state = opt_state._replace(adam=adam)
    else:
        updates, opt_state = optimizer.update(grads, opt_state)
    params = optax.apply_updates(params, updates)
    return params, opt_state, metrics


def update(config: PPOConfig, networks, params, opt_state, normalizer_params,
           data: types.Transition, key: jax.Array,
           axis_name: Optional[str] = None) -> Tuple[Any, Any, base.Metrics]:
    """``num_updates_per_batch`` epochs x ``num_minibatches`` steps (brax)."""
    optimizer = make_optimizer(config)
    if config.bootstrap_on_truncation:
        data = bootstrap_truncation(config, networks, params.value,
                                    normalizer_params, data)
    nmb = config.num_minibatches

    def mb_step(carry, minibatch):
        opt_state, params, key = carry
        key, key_loss = jax.random.split(key)
        params, opt_state, metrics = minibatch_step(
            config, networks, optimizer, params, opt_state, normalizer_params,
            minibatch, key_loss, axis_name)
        return (opt_state, params, key), metrics

    def epoch(carry, _):
        opt_state, params, key = carry
        key, key_perm, key_grad = jax.random.split(key, 3)

        def shuffle(x):
            x = jax.random.permutation(key_perm, x)
            return jnp.reshape(x, (nmb, -1) + x.shape[1:])

        shuffled = jax.tree_util.tree_map(shuffle, data)
        (opt_state, params, _), metrics = jax.lax.scan(
            mb_step, (opt_state, params, key_grad), shuffled, length=nmb)
        return (opt_state, params, key), metrics

    (opt_state, params, _), metrics = jax.lax.scan(
        epoch, (opt_state, params, key), (),
        length=config.num_updates_per_batch)
    metrics = jax.tree_util.tree_map(jnp.mean, metrics)
    return params, opt_state, metrics


def validate(config: PPOConfig, envs_per_device: int, unroll_length: int):
    base.check_positive(learning_rate=config.learning_rate,
                        num_minibatches=config.num_minibatches,
                        num_updates_per_batch=config.num_updates_per_batch,
                        unroll_length=config.unroll_length,
                        clipping_epsilon=config.clipping_epsilon,
                        reward_scaling=config.reward_scaling)
    base.check_unit_interval(discounting=config.discounting,
                             gae_lambda=config.gae_lambda)
    base.check_nonnegative(entropy_cost=config.entropy_cost,
                           vf_loss_coefficient=config.vf_loss_coefficient,
                           anchor_kl_cost=config.anchor_kl_cost)
    if config.max_grad_norm is not None:
        base.check_positive(max_grad_norm=config.max_grad_norm)
    if envs_per_device % config.num_minibatches:
        raise ValueError(
            f"PPO minibatches split the {envs_per_device} env segments per "
            f"device: envs per device must be divisible by num_minibatches="
            f"{config.num_minibatches}")


ALGORITHM = base.Algorithm(name="ppo", config_cls=PPOConfig,
                           init_opt_state=init_opt_state, update=update,
                           validate=validate)
