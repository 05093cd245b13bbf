"""Trust-region policy optimisation (TRPO) with a separately fitted critic.

One update on a ``[B, T]`` rollout:

1. ``V(s_t)``, ``V(s'_t)`` with the current critic; GAE(gamma, lambda)
   advantages and value targets (``op3mjx.algos.returns``; truncation
   bootstraps from the final observation).  Advantages are normalised with
   the mean/std over all devices.
2. Policy step (``policy_step``), on the policy params only:
   surrogate ``L(theta) = mean(exp(logp_theta(u) - logp_old(u)) * A)``;
   ``g = grad L`` (pmean over devices); ``s = CG(F, g)`` with ``cg_iters``
   iterations, where ``F v = H_KL v + damping v`` and ``H_KL`` is the exact
   Hessian of the mean ``KL(pi_old || pi_theta)`` at ``theta_old`` (forward-
   over-reverse: ``jvp`` of ``grad``; pmean over devices); full step
   ``sqrt(2 max_kl / s.Fs) * s``; backtracking line search (x0.8, up to 10
   tries) accepting the first step with ``KL <= 1.5 max_kl`` and a strictly
   improved surrogate; if none is accepted the policy params are returned
   unchanged (bitwise).
3. Critic: ``vf_epochs`` epochs x ``vf_minibatches`` Adam(1e-3) steps on
   ``mean((V(s) - target)^2)`` over shuffled single transitions (grads
   pmean-ed).  Step 2 never touches the value params.

KL: brax's policy is a tanh-squashed diagonal Normal; tanh is a bijection so
the KL between two policies at a state is the KL of the pre-tanh Normals,
computed exactly by ``gaussian_kl`` (brax's ``kl_divergence`` adds 1e-5
inside the log, which would bias the Hessian).  Units: KL in nats per state
(summed over action dims, averaged over states).

Pure math lives in top-level functions (``gaussian_kl``,
``fisher_vector_product``, ``conjugate_gradient``,
``backtracking_line_search``, ``policy_step``, ``fit_value``) so tests can
reach them.  Flat vectors come from ``jax.flatten_util.ravel_pytree``.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, Optional, Tuple

from brax.training import types
import jax
from jax.flatten_util import ravel_pytree
import jax.numpy as jnp
import optax

from op3mjx.algos import base
from op3mjx.algos import returns as returns_lib


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    """TRPO hyperparameters."""
    max_kl: float = 0.01
    damping: float = 0.1
    cg_iters: int = 10
    cg_residual_tol: float = 1e-10
    backtrack_coef: float = 0.8
    max_backtracks: int = 10
    accept_kl_ratio: float = 1.5
    discounting: float = 0.99
    gae_lambda: float = 0.95
    normalize_advantage: bool = True
    entropy_cost: float = 0.0  # added to the surrogate (0 = classic TRPO)
    vf_learning_rate: float = 1e-3
    vf_epochs: int = 5
    vf_minibatches: int = 4
    vf_max_grad_norm: Optional[float] = None
    reward_scaling: float = 1.0
    unroll_length: int = 10  # env steps per env per update (ours: the rollout shape that learns)


# ----------------------------------------------------------------- math ---

def gaussian_kl(loc_p: jax.Array, scale_p: jax.Array, loc_q: jax.Array,
                scale_q: jax.Array) -> jax.Array:
    """Exact ``KL(N(loc_p, scale_p^2) || N(loc_q, scale_q^2))``, diagonal.

    Summed over the last (action) axis; shapes ``[..., A]`` -> ``[...]``.
    """
    var_p, var_q = jnp.square(scale_p), jnp.square(scale_q)
    kl = (jnp.log(scale_q) - jnp.log(scale_p)
          + (var_p + jnp.square(loc_p - loc_q)) / (2.0 * var_q) - 0.5)
    return jnp.sum(kl, axis=-1)


def fisher_vector_product(kl_fn: Callable[[Any], jax.Array], params: Any,
                          vector: Any, damping: float = 0.0) -> Any:
    """``(Hessian of kl_fn at params) @ vector + damping * vector`` (pytrees).

    Exact: forward-mode derivative (``jvp``) of the reverse-mode gradient.
    ``kl_fn(params)`` is the mean KL from a fixed old policy; at
    ``params == theta_old`` its Hessian is the Fisher information matrix.
    """
    _, hvp = jax.jvp(jax.grad(kl_fn), (params,), (vector,))
    return jax.tree_util.tree_map(lambda h, v: h + damping * v, hvp, vector)


def conjugate_gradient(matvec: Callable[[jax.Array], jax.Array], b: jax.Array,
                       iters: int = 10, residual_tol: float = 1e-10
                       ) -> jax.Array:
    """Solve ``A x = b`` for SPD ``A`` (given as ``matvec``), flat vectors.

    ``iters`` CG iterations in a ``lax.fori_loop`` starting from x = 0; once
    the squared residual drops below ``residual_tol`` the iterate is frozen
    (so there is no division by ~0).
    """

    def body(_, carry):
        x, r, p, rr = carry
        active = rr > residual_tol
        ap = matvec(p)
        pap = jnp.vdot(p, ap)
        alpha = jnp.where(active, rr / jnp.where(active, pap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        rr_new = jnp.vdot(r, r)
        beta = jnp.where(active, rr_new / jnp.where(active, rr, 1.0), 0.0)
        p = jnp.where(active, r + beta * p, p)
        rr = jnp.where(active, rr_new, rr)
        return x, r, p, rr

    x0 = jnp.zeros_like(b)
    x, *_ = jax.lax.fori_loop(0, iters, body, (x0, b, b, jnp.vdot(b, b)))
    return x


def backtracking_line_search(
    surrogate_fn: Callable[[Any], jax.Array],
    kl_fn: Callable[[Any], jax.Array],
    params: Any,
    full_step: Any,
    max_kl: float,
    accept_kl_ratio: float = 1.5,
    backtrack_coef: float = 0.8,
    max_backtracks: int = 10,
) -> Tuple[Any, Dict[str, jax.Array]]:
    """Try ``params + coef^k * full_step``, k = 0..max_backtracks-1.

    Accepts the first candidate with ``kl_fn <= accept_kl_ratio * max_kl``
    and ``surrogate_fn(candidate) > surrogate_fn(params)`` (both finite).
    Returns ``(new_params, info)``; ``new_params`` is ``params`` itself
    (bitwise) when nothing is accepted.  All tries are evaluated in a
    fixed-length ``fori_loop`` so every device runs the same program.
    """
    flat0, unravel = ravel_pytree(params)
    flat_step, _ = ravel_pytree(full_step)
    surr0 = surrogate_fn(params)
    limit = accept_kl_ratio * max_kl

    def body(k, carry):
        found, best, frac_best, kl_best, imp_best = carry
        frac = backtrack_coef ** k.astype(flat0.dtype)
        cand = flat0 + frac * flat_step
        cand_params = unravel(cand)
        kl = kl_fn(cand_params)
        improve = surrogate_fn(cand_params) - surr0
        ok = (kl <= limit) & (improve > 0) & jnp.isfinite(kl) & jnp.isfinite(improve)
        take = ok & jnp.logical_not(found)
        return (found | ok, jnp.where(take, cand, best),
                jnp.where(take, frac, frac_best), jnp.where(take, kl, kl_best),
                jnp.where(take, improve, imp_best))

    zero = jnp.zeros((), flat0.dtype)
    found, best, frac, kl, improve = jax.lax.fori_loop(
        0, max_backtracks, body,
        (jnp.array(False), flat0, zero, zero, zero))
    new_params = jax.tree_util.tree_map(
        lambda new, old: jnp.where(found, new, old), unravel(best), params)
    return new_params, {"accepted": found.astype(jnp.float32),
                        "step_fraction": frac, "kl": kl,
                        "surrogate_improvement": improve,
                        "surrogate_before": surr0}


# ------------------------------------------------------------ the update ---

def _pmean(x, axis_name):
    return x if axis_name is None else jax.lax.pmean(x, axis_name=axis_name)


def compute_advantages(config: TRPOConfig, networks, value_params,
                       normalizer_params, data: types.Transition,
                       axis_name: Optional[str] = None):
    """GAE on a ``[B, T]`` batch -> ``(value_targets, advantages)`` ``[B, T]``."""
    v_apply = networks.value_network.apply
    values = v_apply(normalizer_params, value_params, data.observation)
    next_values = v_apply(normalizer_params, value_params, data.next_observation)
    trunc = data.extras["state_extras"]["truncation"]
    term = (1.0 - data.discount) * (1.0 - trunc)
    tm = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731  [B,T] <-> [T,B]
    targets, adv = returns_lib.compute_gae(
        rewards=tm(data.reward * config.reward_scaling), values=tm(values),
        next_values=tm(next_values), terminations=tm(term),
        truncations=tm(trunc), discount=config.discounting,
        gae_lambda=config.gae_lambda)
    targets, adv = tm(targets), tm(adv)
    if config.normalize_advantage:
        mean = _pmean(jnp.mean(adv), axis_name)
        var = _pmean(jnp.mean(jnp.square(adv - mean)), axis_name)
        adv = (adv - mean) / (jnp.sqrt(var) + 1e-8)
    return jax.lax.stop_gradient(targets), jax.lax.stop_gradient(adv)


def make_policy_fns(networks, normalizer_params, observation, raw_action,
                    advantages, old_policy_params, entropy_cost: float = 0.0,
                    key: Optional[jax.Array] = None):
    """Local (this device's) surrogate and mean-KL functions of policy params.

    The old distribution / log-probs are evaluated at ``old_policy_params``
    with the same ``normalizer_params``, so ``kl_fn(old_policy_params) == 0``
    and the surrogate's gradient there is the policy gradient.
    """
    dist = networks.parametric_action_distribution
    apply = lambda p: networks.policy_network.apply(  # noqa: E731
        normalizer_params, p, observation)
    old_logits = jax.lax.stop_gradient(apply(old_policy_params))
    old = dist.create_dist(old_logits)
    old_loc, old_scale = old.loc, old.scale
    old_logp = dist.log_prob(old_logits, raw_action)

    def surrogate_fn(p):
        logits = apply(p)
        ratio = jnp.exp(dist.log_prob(logits, raw_action) - old_logp)
        surr = jnp.mean(ratio * advantages)
        if entropy_cost:
            surr = surr + entropy_cost * jnp.mean(dist.entropy(logits, key))
        return surr

    def kl_fn(p):
        new = dist.create_dist(apply(p))
        return jnp.mean(gaussian_kl(old_loc, old_scale, new.loc, new.scale))

    return surrogate_fn, kl_fn


def policy_step(config: TRPOConfig, networks, params, normalizer_params,
                data: types.Transition, advantages: jax.Array,
                key: Optional[jax.Array] = None,
                axis_name: Optional[str] = None,
                direction_fn: Optional[Callable[[Any], Any]] = None):
    """Natural-gradient step with line search; returns ``(params, metrics)``.

    ``params`` is a ``PPONetworkParams``; only ``params.policy`` may change
    (``params.value`` is passed through untouched).  ``direction_fn``
    (tests only) may transform the search direction, e.g. negate it.
    """
    surr_local, kl_local = make_policy_fns(
        networks, normalizer_params, data.observation,
        data.extras["policy_extras"]["raw_action"], advantages,
        params.policy, config.entropy_cost, key)
    surrogate_fn = lambda p: _pmean(surr_local(p), axis_name)  # noqa: E731
    kl_fn = lambda p: _pmean(kl_local(p), axis_name)  # noqa: E731

    theta = params.policy
    grad = _pmean(jax.grad(surr_local)(theta), axis_name)
    g_flat, unravel = ravel_pytree(grad)

    def fvp_flat(v):
        out = fisher_vector_product(kl_local, theta, unravel(v), config.damping)
        return ravel_pytree(_pmean(out, axis_name))[0]

    s = conjugate_gradient(fvp_flat, g_flat, config.cg_iters,
                           config.cg_residual_tol)
    if direction_fn is not None:
        s = ravel_pytree(direction_fn(unravel(s)))[0]
    shs = jnp.vdot(s, fvp_flat(s))
    scale = jnp.where(shs > 0, jnp.sqrt(2.0 * config.max_kl /
                                        jnp.where(shs > 0, shs, 1.0)), 0.0)
    full_step = unravel(scale * s)
    new_theta, info = backtracking_line_search(
        surrogate_fn, kl_fn, theta, full_step, config.max_kl,
        config.accept_kl_ratio, config.backtrack_coef, config.max_backtracks)
    info = dict(info, grad_norm=jnp.linalg.norm(g_flat), shs=shs)
    return params.replace(policy=new_theta), info


def fit_value(config: TRPOConfig, networks, params, vf_opt_state,
              normalizer_params, observation, targets, key: jax.Array,
              axis_name: Optional[str] = None):
    """Critic regression; only ``params.value`` changes. Leaves ``[N, ...]``."""
    optimizer = make_value_optimizer(config)
    nmb = config.vf_minibatches

    def loss(vp, obs, tgt):
        v = networks.value_network.apply(normalizer_params, vp, obs)
        return jnp.mean(jnp.square(v - tgt))

    def mb_step(carry, batch):
        vp, opt_state = carry
        l, g = jax.value_and_grad(loss)(vp, *batch)
        g = _pmean(g, axis_name)
        upd, opt_state = optimizer.update(g, opt_state, vp)
        return (optax.apply_updates(vp, upd), opt_state), l

    def epoch(carry, k):
        perm = jax.random.permutation(k, targets.shape[0])
        batches = jax.tree_util.tree_map(
            lambda x: jnp.reshape(x[perm], (nmb, -1) + x.shape[1:]),
            (observation, targets))
        return jax.lax.scan(mb_step, carry, batches)

    keys = jax.random.split(key, config.vf_epochs)
    (vp, vf_opt_state), losses = jax.lax.scan(
        epoch, (params.value, vf_opt_state), keys)
    return params.replace(value=vp), vf_opt_state, jnp.mean(losses)


def make_value_optimizer(config: TRPOConfig) -> optax.GradientTransformation:
    opt = optax.adam(config.vf_learning_rate)
    if config.vf_max_grad_norm is not None:
        opt = optax.chain(optax.clip_by_global_norm(config.vf_max_grad_norm), opt)
    return opt


def init_opt_state(config: TRPOConfig, params, normalizer_params=None):
    """Only the critic has optimiser state (the policy step is stateless)."""
    return make_value_optimizer(config).init(params.value)


def update(config: TRPOConfig, networks, params, opt_state, normalizer_params,
           data: types.Transition, key: jax.Array,
           axis_name: Optional[str] = None) -> Tuple[Any, Any, base.Metrics]:
    key_ent, key_vf = jax.random.split(key)
    targets, adv = compute_advantages(config, networks, params.value,
                                      normalizer_params, data, axis_name)
    params, info = policy_step(config, networks, params, normalizer_params,
                               data, adv, key_ent, axis_name)
    flat = lambda x: jnp.reshape(x, (-1,) + x.shape[2:])  # noqa: E731
    obs = jax.tree_util.tree_map(flat, data.observation)
    params, opt_state, v_loss = fit_value(
        config, networks, params, opt_state, normalizer_params, obs,
        flat(targets), key_vf, axis_name)
    metrics = {f"policy_{k}": v for k, v in info.items()}
    metrics["v_loss"] = v_loss
    return params, opt_state, metrics


def validate(config: TRPOConfig, envs_per_device: int, unroll_length: int):
    base.check_positive(max_kl=config.max_kl, cg_iters=config.cg_iters,
                        max_backtracks=config.max_backtracks,
                        accept_kl_ratio=config.accept_kl_ratio,
                        vf_learning_rate=config.vf_learning_rate,
                        vf_epochs=config.vf_epochs,
                        vf_minibatches=config.vf_minibatches,
                        unroll_length=config.unroll_length,
                        reward_scaling=config.reward_scaling)
    base.check_nonnegative(damping=config.damping,
                           entropy_cost=config.entropy_cost,
                           cg_residual_tol=config.cg_residual_tol)
    base.check_unit_interval(discounting=config.discounting,
                             gae_lambda=config.gae_lambda)
    if not 0.0 < config.backtrack_coef < 1.0:
        raise ValueError(f"backtrack_coef must be in (0, 1), got {config.backtrack_coef}")
    if config.vf_max_grad_norm is not None:
        base.check_positive(vf_max_grad_norm=config.vf_max_grad_norm)
    n = envs_per_device * unroll_length
    if n % config.vf_minibatches:
        raise ValueError(
            f"TRPO critic minibatches split the {n} transitions per device "
            f"(envs per device x unroll_length): must be divisible by "
            f"vf_minibatches={config.vf_minibatches}")


ALGORITHM = base.Algorithm(name="trpo", config_cls=TRPOConfig,
                           init_opt_state=init_opt_state, update=update,
                           validate=validate)
