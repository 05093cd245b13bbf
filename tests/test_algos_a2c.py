"""A2C: policy gradient vs closed forms on a Gaussian bandit; optimiser wiring."""

import numpy as np
import pytest
import jax
import jax.numpy as jnp
import optax
from brax.training import distribution, networks as brax_networks, types
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks

from op3mjx.algos import a2c

A = 2


def _bandit_networks(tanh: bool):
    """Policy with free parameters mu, s (sigma = softplus(s) [+ min_std])."""
    def p_apply(norm, p, obs):
        shape = obs.shape[:-1] + (A,)
        mu = jnp.broadcast_to(p["mu"], shape)
        s = jnp.broadcast_to(p["s"], shape)
        if tanh:
            return jnp.concatenate([mu, s], -1)
        return (mu, jax.nn.softplus(s))

    def v_apply(norm, p, obs):
        return jnp.broadcast_to(p["b"], obs.shape[:-1])

    dist = (distribution.NormalTanhDistribution(A) if tanh
            else distribution.NormalDistribution(A))
    return ppo_networks.PPONetworks(
        policy_network=brax_networks.FeedForwardNetwork(init=None, apply=p_apply),
        value_network=brax_networks.FeedForwardNetwork(init=None, apply=v_apply),
        parametric_action_distribution=dist)


def _bandit_batch(mu, sigma, reward_fn, n, key):
    u = mu + sigma * jax.random.normal(key, (n, 1, A))  # [B, T=1, A] pre-tanh
    r = reward_fn(u)  # [B, 1]
    zeros = jnp.zeros((n, 1))
    return types.Transition(
        observation=jnp.zeros((n, 1, 1)), action=u, reward=r,
        discount=zeros,  # every step terminates (one-step episodes)
        next_observation=jnp.zeros((n, 1, 1)),
        extras={"policy_extras": {"raw_action": u},
                "state_extras": {"truncation": zeros}}), u


PARAMS = ppo_losses.PPONetworkParams(
    policy={"mu": jnp.array([0.2, -0.3]), "s": jnp.array([0.1, -0.4])},
    value={"b": jnp.array(-0.7)})


def test_policy_gradient_equals_score_function_closed_form():
    """dL/dmu = -E[(u - mu)/sigma^2 A], dL/ds = -E[((u-mu)^2/sigma^3 - 1/sigma) A] s'."""
    nets = _bandit_networks(tanh=True)
    cfg = a2c.A2CConfig(entropy_cost=0.0)
    mu, s = PARAMS.policy["mu"], PARAMS.policy["s"]
    sigma = jax.nn.softplus(s) + 0.001  # brax NormalTanhDistribution min_std
    reward_fn = lambda u: -jnp.sum(jnp.square(jnp.tanh(u) - 0.5), -1)  # noqa: E731
    data, u = _bandit_batch(mu, sigma, reward_fn, 512, jax.random.PRNGKey(0))
    grads = jax.jit(jax.grad(lambda p: a2c.a2c_loss(
        p, None, data, jax.random.PRNGKey(1), nets, cfg)[0]))(PARAMS)
    u = u[:, 0]
    adv = data.reward[:, 0] - PARAMS.value["b"]  # terminal: A = r - V(s)
    g_mu = -jnp.mean((u - mu) / sigma**2 * adv[:, None], 0)
    g_s = -jnp.mean(((u - mu) ** 2 / sigma**3 - 1.0 / sigma) * adv[:, None], 0) \
        * jax.nn.sigmoid(s)
    g_b = cfg.vf_loss_coefficient * jnp.mean(-2.0 * adv)
    np.testing.assert_allclose(grads.policy["mu"], g_mu, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(grads.policy["s"], g_s, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(grads.value["b"], g_b, rtol=1e-4, atol=1e-6)


def test_policy_gradient_is_unbiased_for_expected_reward():
    """Normal policy, r = -|u - c|^2: -dL/dmu -> dE[r]/dmu = -2 (mu - c)."""
    nets = _bandit_networks(tanh=False)
    cfg = a2c.A2CConfig(entropy_cost=0.0)
    c = jnp.array([0.5, 0.5])
    mu, sigma = PARAMS.policy["mu"], jax.nn.softplus(PARAMS.policy["s"])
    reward_fn = lambda u: -jnp.sum(jnp.square(u - c), -1)  # noqa: E731

    @jax.jit
    def grad_mu(key):
        data, _ = _bandit_batch(mu, sigma, reward_fn, 200_000, key)
        g = jax.grad(lambda p: a2c.a2c_loss(p, None, data, key, nets, cfg)[0])(PARAMS)
        return -g.policy["mu"]

    np.testing.assert_allclose(grad_mu(jax.random.PRNGKey(2)), -2.0 * (mu - c),
                               atol=0.03)


def test_update_is_clipped_rmsprop_with_defaults():
    cfg = a2c.A2CConfig()
    assert (cfg.learning_rate, cfg.rms_decay, cfg.rms_eps, cfg.vf_loss_coefficient,
            cfg.entropy_cost, cfg.max_grad_norm, cfg.gae_lambda) == \
        (7e-4, 0.99, 1e-5, 0.5, 0.01, 0.5, 1.0)
    nets = _bandit_networks(tanh=True)
    data, _ = _bandit_batch(PARAMS.policy["mu"], 1.0,
                            lambda u: -jnp.sum(u**2, -1), 64, jax.random.PRNGKey(3))
    key = jax.random.PRNGKey(4)
    opt_state = a2c.init_opt_state(cfg, PARAMS)

    @jax.jit
    def both(params, opt_state):
        ours, ours_state, _ = a2c.update(cfg, nets, params, opt_state, None, data, key)
        grads = jax.grad(lambda p: a2c.a2c_loss(p, None, data, key, nets, cfg)[0])(params)
        tx = optax.chain(optax.clip_by_global_norm(0.5),
                         optax.rmsprop(7e-4, decay=0.99, eps=1e-5))
        upd, ref_state = tx.update(grads, opt_state, params)
        return ours, optax.apply_updates(params, upd), ours_state, ref_state

    params = PARAMS
    for _ in range(3):
        ours, ref, opt_state, _ = both(params, opt_state)
        for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)
        assert not np.allclose(ours.policy["mu"], params.policy["mu"])
        params = ours


@pytest.mark.parametrize("initial_scale", [0.0, 1.0])
def test_first_rmsprop_step_follows_the_initial_mean_square(initial_scale):
    """step_1 = -lr g / sqrt(s decay + (1 - decay) g^2 + eps): s = 0 moves every parameter whose gradient
    is well above sqrt(eps / (1 - decay)) ~ 0.03 by about lr / sqrt(1 - decay) = 10 lr, s = 1 (TF1 /
    baselines) by at most lr g / sqrt(decay)."""
    cfg = a2c.A2CConfig(rms_initial_scale=initial_scale, max_grad_norm=None)
    g = jnp.array([1e-3, 0.1, 1.0])
    tx = a2c.make_optimizer(cfg)
    step, _ = tx.update(g, tx.init(jnp.zeros(3)))
    expected = -7e-4 * g / np.sqrt(initial_scale * 0.99 + 0.01 * np.asarray(g) ** 2 + 1e-5)
    np.testing.assert_allclose(step, expected, rtol=1e-5)
    if initial_scale == 0.0:
        assert np.all(np.abs(step[1:]) > 6e-3)
    else:
        assert np.all(np.abs(step) <= 7e-4 * np.asarray(g) / np.sqrt(0.99))


def test_a2c_config_validation():
    from op3mjx.algos import base
    with pytest.raises(TypeError, match="unknown"):
        base.make_config(a2c.A2CConfig, learnin_rate=1.0)
    with pytest.raises(ValueError, match="gae_lambda"):
        a2c.validate(a2c.A2CConfig(gae_lambda=1.5), 4, 5)
    with pytest.raises(ValueError, match="learning_rate"):
        a2c.validate(a2c.A2CConfig(learning_rate=0.0), 4, 5)
    with pytest.raises(ValueError, match="rms_initial_scale"):
        a2c.validate(a2c.A2CConfig(rms_initial_scale=-1.0), 4, 5)
