"""Scan-based returns (op3mjx.algos.returns) vs plain Python loops."""

import numpy as np
import pytest
import jax.numpy as jnp

from op3mjx.algos import returns


def _episode_data(seed=0, T=12, B=3):
    rng = np.random.default_rng(seed)
    rewards = rng.normal(size=(T, B)).astype(np.float32)
    values = rng.normal(size=(T, B)).astype(np.float32)
    next_values = rng.normal(size=(T, B)).astype(np.float32)
    term = np.zeros((T, B), np.float32)
    trunc = np.zeros((T, B), np.float32)
    term[3, 0] = 1.0      # termination mid-unroll
    trunc[7, 0] = 1.0     # time limit later in the same env
    trunc[T - 1, 1] = 1.0  # truncation on the last step
    term[T - 1, 2] = 1.0   # termination on the last step
    trunc[5, 2] = 1.0
    return rewards, values, next_values, term, trunc


def _gae_loop(r, v, nv, term, trunc, gamma, lam):
    T, B = r.shape
    adv = np.zeros((T, B), np.float64)
    for b in range(B):
        acc = 0.0
        for t in reversed(range(T)):
            done = max(term[t, b], trunc[t, b])
            if done:
                acc = 0.0  # nothing flows back across an episode boundary
            # bootstrap from V(s') unless the episode terminated
            boot = 0.0 if term[t, b] else gamma * nv[t, b]
            delta = r[t, b] + boot - v[t, b]
            acc = delta + gamma * lam * acc
            adv[t, b] = acc
    return adv + v, adv


def _nstep_loop(r, nv, term, trunc, gamma):
    T, B = r.shape
    ret = np.zeros((T, B), np.float64)
    for b in range(B):
        for t in range(T):
            g, disc = 0.0, 1.0
            for k in range(t, T):
                g += disc * r[k, b]
                if term[k, b]:
                    break
                if trunc[k, b] or k == T - 1:
                    g += disc * gamma * nv[k, b]
                    break
                disc *= gamma
            ret[t, b] = g
    return ret


@pytest.mark.parametrize("lam", [0.0, 0.95, 1.0])
def test_gae_matches_python_loop(lam):
    r, v, nv, term, trunc = _episode_data()
    gamma = 0.9
    targets, adv = returns.compute_gae(jnp.array(r), jnp.array(v), jnp.array(nv),
                                       jnp.array(term), jnp.array(trunc),
                                       gamma, lam)
    t_ref, a_ref = _gae_loop(r, v, nv, term, trunc, gamma, lam)
    np.testing.assert_allclose(adv, a_ref, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(targets, t_ref, rtol=1e-5, atol=1e-5)


def test_nstep_returns_match_loop_and_gae_lambda_one():
    r, v, nv, term, trunc = _episode_data(seed=1)
    gamma = 0.97
    ret = returns.compute_nstep_returns(jnp.array(r), jnp.array(nv),
                                        jnp.array(term), jnp.array(trunc), gamma)
    np.testing.assert_allclose(ret, _nstep_loop(r, nv, term, trunc, gamma),
                               rtol=1e-5, atol=1e-5)
    # GAE(lambda=1) telescopes to the same targets when the value data is
    # consistent: V(s'_t) = V(s_{t+1}) inside an episode.
    done = np.maximum(term, trunc)
    nv_c = nv.copy()
    nv_c[:-1] = np.where(done[:-1] > 0, nv[:-1], v[1:])
    ret_c = returns.compute_nstep_returns(jnp.array(r), jnp.array(nv_c),
                                          jnp.array(term), jnp.array(trunc), gamma)
    targets, _ = returns.compute_gae(jnp.array(r), jnp.array(v), jnp.array(nv_c),
                                     jnp.array(term), jnp.array(trunc), gamma, 1.0)
    np.testing.assert_allclose(ret_c, targets, rtol=1e-5, atol=1e-5)


def test_truncation_bootstraps_and_termination_does_not():
    # One env, T=2. Step 0 ends the episode; step 1 is a new episode.
    r = jnp.array([[1.0], [0.0]])
    nv = jnp.array([[10.0], [0.0]])  # V(final obs of step 0) = 10
    gamma = 0.5
    none = jnp.zeros((2, 1))
    step0 = jnp.array([[1.0], [0.0]])
    ret_trunc = returns.compute_nstep_returns(r, nv, none, step0, gamma)
    ret_term = returns.compute_nstep_returns(r, nv, step0, none, gamma)
    assert float(ret_trunc[0, 0]) == pytest.approx(1.0 + 0.5 * 10.0)
    assert float(ret_term[0, 0]) == pytest.approx(1.0)
    # The next episode's reward never leaks back across the boundary.
    r2 = r.at[1, 0].set(100.0)
    assert float(returns.compute_nstep_returns(r2, nv, step0, none, gamma)[0, 0]) \
        == pytest.approx(1.0)
