"""Our PPO update is brax's PPO loss + optax with paper Table 2 settings."""

import functools

import numpy as np
import pytest
import jax
import jax.numpy as jnp
import optax
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import losses as ppo_losses
from brax.training.agents.ppo import networks as ppo_networks

from op3mjx.algos import ppo, probe, returns

OBS, ACT = 3, 2


@functools.lru_cache(maxsize=None)
def _setup():
    nets = ppo_networks.make_ppo_networks(
        OBS, ACT, preprocess_observations_fn=running_statistics.normalize,
        policy_hidden_layer_sizes=(6,), value_hidden_layer_sizes=(6,))
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    params = ppo_losses.PPONetworkParams(
        policy=jax.jit(nets.policy_network.init)(k1),
        value=jax.jit(nets.value_network.init)(k2))
    norm = running_statistics.init_state(specs.Array((OBS,), jnp.float32))
    data = jax.jit(lambda k: probe.random_batch(nets, params, norm, k, 8, 5, OBS))(
        jax.random.PRNGKey(1))
    # Non-trivial normaliser, as in training.
    norm = jax.jit(running_statistics.update)(norm, data.observation)
    return nets, params, norm, data


def _brax_reference_loss(nets):
    """brax's loss with the paper Table 2 numbers written out literally."""
    def loss(params, norm, data, key):
        return ppo_losses.compute_ppo_loss(
            params, norm, data, key, ppo_network=nets, entropy_cost=0.01,
            discounting=0.99, reward_scaling=1.0, gae_lambda=0.95,
            clipping_epsilon=0.2, normalize_advantage=True, vf_coefficient=0.5)[0]
    return loss


def _reference_tx():
    return optax.chain(optax.clip_by_global_norm(0.5), optax.adam(2.5e-4))


def _assert_trees_close(a, b):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(x, y, rtol=1e-6, atol=1e-9)


def test_defaults_are_paper_table_2():
    c = ppo.PPOConfig()
    assert (c.learning_rate, c.discounting, c.entropy_cost, c.vf_loss_coefficient,
            c.max_grad_norm, c.gae_lambda, c.num_minibatches,
            c.num_updates_per_batch, c.clipping_epsilon) == \
        (0.00025, 0.99, 0.01, 0.5, 0.5, 0.95, 4, 4, 0.2)


def test_minibatch_steps_equal_brax_loss_plus_optax():
    nets, params, norm, data = _setup()
    cfg = ppo.PPOConfig()
    ref_loss = _brax_reference_loss(nets)
    tx = _reference_tx()

    @jax.jit
    def both(p_ours, s_ours, p_ref, s_ref, key):
        p1, s1, _ = ppo.minibatch_step(cfg, nets, ppo.make_optimizer(cfg), p_ours,
                                       s_ours, norm, data, key)
        g = jax.grad(ref_loss)(p_ref, norm, data, key)
        upd, s2 = tx.update(g, s_ref)
        return p1, s1, optax.apply_updates(p_ref, upd), s2

    p_ours = p_ref = params
    s_ours, s_ref = ppo.init_opt_state(cfg, params), tx.init(params)
    for i in range(3):  # several steps: Adam moments must evolve identically
        p_ours, s_ours, p_ref, s_ref = both(p_ours, s_ours, p_ref, s_ref,
                                            jax.random.PRNGKey(10 + i))
        _assert_trees_close(p_ours, p_ref)
    assert not np.allclose(jax.tree_util.tree_leaves(p_ours)[0],
                           jax.tree_util.tree_leaves(params)[0])


def test_full_update_replays_brax_sgd_schedule():
    """2 epochs x 2 minibatches with brax's key splits and segment shuffling."""
    nets, params, norm, data = _setup()
    cfg = ppo.PPOConfig(num_minibatches=2, num_updates_per_batch=2,
                        bootstrap_on_truncation=False)
    ref_loss, tx = _brax_reference_loss(nets), _reference_tx()

    @jax.jit
    def ref_step(params, opt_state, mb, key_loss):  # brax's minibatch_step
        g = jax.grad(ref_loss)(params, norm, mb, key_loss)
        upd, opt_state = tx.update(g, opt_state)
        return optax.apply_updates(params, upd), opt_state

    def reference(params, key):
        opt_state = tx.init(params)
        for _ in range(cfg.num_updates_per_batch):  # brax's sgd_step
            key, key_perm, key_grad = jax.random.split(key, 3)
            shuffled = jax.tree_util.tree_map(
                lambda x: jax.random.permutation(key_perm, x).reshape(
                    (2, -1) + x.shape[1:]), data)
            for m in range(cfg.num_minibatches):
                key_grad, key_loss = jax.random.split(key_grad)
                mb = jax.tree_util.tree_map(lambda x: x[m], shuffled)
                params, opt_state = ref_step(params, opt_state, mb, key_loss)
        return params

    key = jax.random.PRNGKey(5)
    ours, _, metrics = jax.jit(lambda p, k: ppo.update(
        cfg, nets, p, ppo.init_opt_state(cfg, p), norm, data, k))(params, key)
    _assert_trees_close(ours, reference(params, key))
    assert np.isfinite(float(metrics["total_loss"]))


def test_truncation_bootstrap_gives_the_bootstrapped_td_target():
    """brax's GAE on the transformed batch == our GAE with V(final obs)."""
    nets, params, norm, data = _setup()
    out = jax.jit(functools.partial(_truncation_targets, nets))(params, norm, data)
    trunc, term, new_trunc, ours_vs, brax_vs, plain_vs = out
    assert float(jnp.sum(trunc)) > 0 and float(jnp.sum(term)) > 0
    assert float(jnp.sum(new_trunc)) == 0.0
    np.testing.assert_allclose(brax_vs, ours_vs, rtol=1e-5, atol=1e-5)
    # Without the transform brax drops truncated steps (their target = V).
    mask = np.asarray(jnp.swapaxes(trunc, 0, 1)) > 0
    assert not np.allclose(np.asarray(plain_vs)[mask], np.asarray(ours_vs)[mask])


def _truncation_targets(nets, params, norm, data):
    # Consistent trajectories: next_obs[t] = obs[t+1] inside an episode, and
    # a distinct final observation where the step ended the episode.
    done = 1.0 - data.discount
    rolled = jnp.concatenate([data.observation[:, 1:], data.next_observation[:, -1:]], 1)
    next_obs = jnp.where(done[..., None] > 0, data.next_observation, rolled)
    data = data._replace(next_observation=next_obs)
    cfg = ppo.PPOConfig()
    v = lambda o: nets.value_network.apply(norm, params.value, o)  # noqa: E731
    tm = lambda x: jnp.swapaxes(x, 0, 1)  # noqa: E731
    trunc = data.extras["state_extras"]["truncation"]
    term = done * (1.0 - trunc)
    ours_vs, _ = returns.compute_gae(tm(data.reward), tm(v(data.observation)),
                                     tm(v(data.next_observation)), tm(term), tm(trunc),
                                     0.99, 0.95)
    new = ppo.bootstrap_truncation(cfg, nets, params.value, norm, data)
    new_trunc = new.extras["state_extras"]["truncation"]
    brax_vs, _ = ppo_losses.compute_gae(
        truncation=tm(new_trunc), termination=tm((1.0 - new.discount) * (1.0 - new_trunc)),
        rewards=tm(new.reward), values=tm(v(new.observation)),
        bootstrap_value=v(new.next_observation[:, -1]), lambda_=0.95, discount=0.99)
    plain_vs, _ = ppo_losses.compute_gae(
        truncation=tm(trunc), termination=tm(term), rewards=tm(data.reward),
        values=tm(v(data.observation)), bootstrap_value=v(data.next_observation[:, -1]),
        lambda_=0.95, discount=0.99)
    return trunc, term, new_trunc, ours_vs, brax_vs, plain_vs


def _policy_moments(nets, norm, policy, obs):
    d = nets.parametric_action_distribution.create_dist(nets.policy_network.apply(norm, policy, obs))
    return np.asarray(d.loc, np.float64), np.asarray(d.scale, np.float64)


def test_anchor_kl_is_the_exact_gaussian_kl_with_each_policys_own_normaliser():
    nets, params, norm, data = _setup()
    obs = data.observation
    moved = jax.tree_util.tree_map(lambda x: x + 0.3, params.policy)
    fresh_norm = running_statistics.init_state(specs.Array((OBS,), jnp.float32))
    kl = float(jax.jit(functools.partial(ppo.anchor_kl, nets))(moved, norm, params.policy, fresh_norm, obs))
    loc_p, sc_p = _policy_moments(nets, fresh_norm, params.policy, obs)  # anchor, its own normaliser
    loc_q, sc_q = _policy_moments(nets, norm, moved, obs)
    want = np.mean(np.sum(np.log(sc_q / sc_p) + (sc_p ** 2 + (loc_p - loc_q) ** 2) / (2 * sc_q ** 2) - 0.5, -1))
    np.testing.assert_allclose(kl, want, rtol=1e-4)
    assert kl > 1e-3
    same = float(ppo.anchor_kl(nets, params.policy, norm, params.policy, norm, obs))
    assert abs(same) < 1e-6


def test_anchor_off_by_default_keeps_adams_state_and_rejects_bad_costs():
    nets, params, norm, _ = _setup()
    assert ppo.PPOConfig().anchor_kl_cost == 0.0
    plain = ppo.init_opt_state(ppo.PPOConfig(), params, norm)
    assert not isinstance(plain, ppo.AnchoredOptState)
    anchored = ppo.init_opt_state(ppo.PPOConfig(anchor_kl_cost=1.0), params, norm)
    assert isinstance(anchored, ppo.AnchoredOptState)
    _assert_trees_close(anchored.anchor_policy, params.policy)
    with pytest.raises(ValueError, match="normalizer"):
        ppo.init_opt_state(ppo.PPOConfig(anchor_kl_cost=1.0), params)
    with pytest.raises(ValueError, match="anchor_kl_cost"):
        ppo.validate(ppo.PPOConfig(anchor_kl_cost=-1.0), 8, 5)


def test_anchor_term_keeps_updates_near_the_start_policy():
    """At the anchor the KL's gradient is zero, so the first step equals plain PPO's; over many updates a
    strong anchor keeps the policy much closer to where it started than plain PPO does."""
    nets, params, norm, data = _setup()
    big_lr = dict(learning_rate=3e-2, max_grad_norm=None, num_minibatches=2, num_updates_per_batch=2)
    key = jax.random.PRNGKey(3)

    def step(cfg):
        opt = ppo.make_optimizer(cfg)
        return jax.jit(lambda p, s, k: ppo.minibatch_step(cfg, nets, opt, p, s, norm, data, k))

    cfg_plain, cfg_anchor = ppo.PPOConfig(**big_lr), ppo.PPOConfig(anchor_kl_cost=1.0, **big_lr)
    p1, _, _ = step(cfg_plain)(params, ppo.init_opt_state(cfg_plain, params, norm), key)
    p2, s2, m2 = step(cfg_anchor)(params, ppo.init_opt_state(cfg_anchor, params, norm), key)
    _assert_trees_close(p1, p2)
    assert abs(float(m2["anchor_kl"])) < 1e-6 and isinstance(s2, ppo.AnchoredOptState)

    def drift(cfg):
        upd = jax.jit(lambda p, s, k: ppo.update(cfg, nets, p, s, norm, data, k))
        p, s = params, ppo.init_opt_state(cfg, params, norm)
        for i in range(15):
            p, s, metrics = upd(p, s, jax.random.PRNGKey(100 + i))
        return float(ppo.anchor_kl(nets, p.policy, norm, params.policy, norm, data.observation)), s, metrics

    kl_plain, _, _ = drift(cfg_plain)
    kl_anchor, state, metrics = drift(ppo.PPOConfig(anchor_kl_cost=10.0, **big_lr))
    _assert_trees_close(state.anchor_policy, params.policy)  # the anchor stays frozen while the policy moves
    assert kl_plain > 0.05, kl_plain
    assert kl_anchor < 0.3 * kl_plain, (kl_anchor, kl_plain)
    assert "anchor_kl" in metrics and np.isfinite(float(metrics["total_loss"]))
