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


def _reference_step(grads, opt_state, params, clip_per_network: bool):
    """optax by hand: the gradient clipped to norm 0.5 (each network's part on its own, or jointly),
    then RMSprop(7e-4, decay 0.99, eps 1e-5)."""
    if clip_per_network:
        clip = optax.clip_by_global_norm(0.5)
        grads = grads.replace(policy=clip.update(grads.policy, optax.EmptyState())[0],
                              value=clip.update(grads.value, optax.EmptyState())[0])
    else:
        grads = optax.clip_by_global_norm(0.5).update(grads, optax.EmptyState())[0]
    upd, state = optax.rmsprop(7e-4, decay=0.99, eps=1e-5).update(grads, opt_state[1], params)
    return optax.apply_updates(params, upd), state


@pytest.mark.parametrize("clip_per_network", [True, False])
def test_update_is_clipped_rmsprop_with_defaults(clip_per_network):
    cfg = a2c.A2CConfig(clip_per_network=clip_per_network)
    assert (cfg.learning_rate, cfg.rms_decay, cfg.rms_eps, cfg.vf_loss_coefficient,
            cfg.entropy_cost, cfg.max_grad_norm, cfg.gae_lambda) == \
        (7e-4, 0.99, 1e-5, 0.5, 0.01, 0.5, 1.0)
    assert a2c.A2CConfig().clip_per_network
    nets = _bandit_networks(tanh=True)
    data, _ = _bandit_batch(PARAMS.policy["mu"], 1.0,
                            lambda u: -jnp.sum(u**2, -1), 64, jax.random.PRNGKey(3))
    key = jax.random.PRNGKey(4)
    opt_state = a2c.init_opt_state(cfg, PARAMS)

    @jax.jit
    def both(params, opt_state):
        ours, ours_state, metrics = a2c.update(cfg, nets, params, opt_state, None, data, key)
        grads = jax.grad(lambda p: a2c.a2c_loss(p, None, data, key, nets, cfg)[0])(params)
        ref, _ = _reference_step(grads, opt_state, params, clip_per_network)
        return ours, ref, ours_state, metrics, grads

    params = PARAMS
    for _ in range(3):
        ours, ref, opt_state, metrics, grads = both(params, opt_state)
        for a, b in zip(jax.tree_util.tree_leaves(ours), jax.tree_util.tree_leaves(ref)):
            np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-8)
        assert not np.allclose(ours.policy["mu"], params.policy["mu"])
        np.testing.assert_allclose(metrics["policy_grad_norm"], optax.tree_utils.tree_norm(grads.policy), rtol=1e-6)
        np.testing.assert_allclose(metrics["value_grad_norm"], optax.tree_utils.tree_norm(grads.value), rtol=1e-6)
        sigma = lambda p: jax.nn.softplus(p["s"]) + 0.001  # noqa: E731
        np.testing.assert_allclose(metrics["policy_kl"], jnp.sum(  # exact KL of two diagonal Gaussians
            jnp.log(sigma(ours.policy) / sigma(params.policy))
            + (sigma(params.policy) ** 2 + (params.policy["mu"] - ours.policy["mu"]) ** 2)
            / (2 * sigma(ours.policy) ** 2) - 0.5), rtol=1e-3, atol=1e-6)
        params = ours


def test_the_policy_step_does_not_depend_on_the_size_of_the_value_loss():
    """The critic's gradient must not set the actor's step: one update's policy change is the same whether the
    value loss's gradient is small or 1000 x larger (its coefficient), while the value step follows its own."""
    nets = _bandit_networks(tanh=True)
    data, _ = _bandit_batch(PARAMS.policy["mu"], 1.0, lambda u: -jnp.sum(u**2, -1), 64, jax.random.PRNGKey(5))
    key = jax.random.PRNGKey(6)

    def step(vf_loss_coefficient):
        cfg = a2c.A2CConfig(vf_loss_coefficient=vf_loss_coefficient)
        new, _, _ = a2c.update(cfg, nets, PARAMS, a2c.init_opt_state(cfg, PARAMS), None, data, key)
        return jax.tree_util.tree_map(lambda a, b: a - b, new, PARAMS)

    small, large = step(0.5), step(500.0)
    for a, b in zip(jax.tree_util.tree_leaves(small.policy), jax.tree_util.tree_leaves(large.policy)):
        np.testing.assert_allclose(a, b, rtol=1e-6)
    assert float(optax.tree_utils.tree_norm(small.policy)) > 1e-4


def test_a2c_learns_the_probe_with_large_rewards_and_op3_sized_networks():
    """Returns of hundreds (rewards x 50, like OP3's fall penalty) and the OP3 networks (~350k parameters, so
    the clipped gradients are in RMSprop's eps regime): A2C with its defaults still learns the probe task.
    With one joint clip the value loss's gradient took the clip's whole norm and the policy stayed random."""
    from op3mjx import networks
    from op3mjx.algos import probe
    random_return = probe.random_policy_return(episode_length=20)
    _, _, history = probe.train_probe("a2c", 48_000, num_evals=5, learning_rate=7e-4, reward_scaling=50.0,
                                      network_factory=networks.network_factory(networks.NetworkConfig()))
    final = history[-1][2]
    assert final > 0.5 * random_return, (final, random_return, history)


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
