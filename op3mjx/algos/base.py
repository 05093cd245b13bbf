"""Shared types for the ``op3mjx.algos`` training stack.

``Algorithm`` is the small interface every algorithm module (``ppo``, ``a2c``,
``trpo``) exports as ``ALGORITHM``; ``op3mjx.algos.loop.train`` drives any of
them.  The data an update receives is a ``brax.training.types.Transition``
with leaves shaped ``[B, T, ...]`` (B = envs on this device, T =
``unroll_length``) and these fields:

* ``observation``       s_t (raw, un-normalised; networks normalise it with
  the ``normalizer_params`` they are given),
* ``action``            tanh-squashed action in [-1, 1]^A,
* ``reward``            r_t (env units, before ``reward_scaling``),
* ``discount``          1 - done_t (done = termination OR truncation),
* ``next_observation``  the TRUE successor s'_t (pre-auto-reset final obs for
  steps that ended an episode; see ``op3mjx.algos.returns``),
* ``extras['state_extras']['truncation']``  1 where the time limit cut the
  episode (termination = (1 - discount) * (1 - truncation)),
* ``extras['policy_extras']``  ``raw_action`` (pre-tanh sample), ``log_prob``
  and ``distribution_params`` of the behaviour policy (brax's inference fn).

``update`` is called inside ``jax.pmap`` (``axis_name``); it must average
gradients (or Fisher-vector products) over that axis so the replicated
parameters stay identical on all devices.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Dict, NamedTuple, Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

Metrics = Dict[str, jax.Array]

MIN_STD = 0.001  # brax NormalTanhDistribution: std = softplus(raw) + MIN_STD


class Algorithm(NamedTuple):
    """Interface of one on-policy algorithm for ``loop.train``.

    Attributes:
      name: registry name (``'ppo'``, ``'a2c'``, ``'trpo'``); stored in
        checkpoints and checked on resume.
      config_cls: frozen dataclass of hyperparameters (paper defaults); must
        have ``unroll_length``, ``discounting`` and ``reward_scaling`` fields.
      init_opt_state: ``(config, params: PPONetworkParams, normalizer_params)
        -> opt_state``; the params are those training starts from.
      update: ``(config, networks, params, opt_state, normalizer_params,
        data, key, axis_name) -> (params, opt_state, metrics)``.
      validate: ``(config, envs_per_device, unroll_length) -> None``; raises
        ``ValueError`` for sizes the update cannot handle.
    """

    name: str
    config_cls: type
    init_opt_state: Callable[[Any, Any, Any], Any]
    update: Callable[..., Tuple[Any, Any, Metrics]]
    validate: Callable[[Any, int, int], None]


def make_config(config_cls: type, config: Optional[Any] = None,
                **overrides: Any) -> Any:
    """``config`` (or the defaults) with ``overrides`` applied.

    Raises ``TypeError`` for names that are not fields of ``config_cls`` and
    for a ``config`` of the wrong class.
    """
    if config is None:
        config = config_cls()
    elif not isinstance(config, config_cls):
        raise TypeError(
            f"config must be a {config_cls.__name__}, got {type(config).__name__}")
    names = {f.name for f in dataclasses.fields(config_cls)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise TypeError(
            f"unknown {config_cls.__name__} hyperparameter(s) {unknown}; "
            f"valid: {sorted(names)}")
    return dataclasses.replace(config, **overrides)


def check_positive(**values: Any) -> None:
    for name, v in values.items():
        if v is None or v <= 0:
            raise ValueError(f"{name} must be positive, got {v!r}")


def check_unit_interval(**values: Any) -> None:
    for name, v in values.items():
        if not (0.0 <= v <= 1.0):
            raise ValueError(f"{name} must be in [0, 1], got {v!r}")


def check_nonnegative(**values: Any) -> None:
    for name, v in values.items():
        if v is None or v < 0:
            raise ValueError(f"{name} must be >= 0, got {v!r}")


def raw_scale(std: float) -> float:
    """The pre-softplus network output that gives pre-tanh std `std` (floored just above MIN_STD)."""
    return float(np.log(np.expm1(max(std - MIN_STD, 1e-6))))


def _with_policy_head(params: tuple, edit: Callable[[jax.Array, jax.Array, int], tuple]) -> tuple:
    """(normalizer, policy, value) params with the policy network's last layer replaced by
    `edit(kernel, bias, A)` -> (kernel, bias); its outputs 0..A are the means (loc), A..2A the raw scales."""
    normalizer, policy, value = params
    layers = policy["params"]
    last = max(layers, key=lambda name: int(name.rsplit("_", 1)[1]))
    bias = jnp.asarray(layers[last]["bias"])
    kernel, bias = edit(jnp.asarray(layers[last]["kernel"]), bias, bias.shape[0] // 2)
    return normalizer, {**policy, "params": {**layers, last: {"kernel": kernel, "bias": bias}}}, value


def with_exploration_std(params: tuple, std: float) -> tuple:
    """(normalizer, policy, value) params whose tanh-normal policy has pre-tanh std `std` in every state:
    the last layer's scale half (outputs A..2A) gets zero weights and the bias `raw_scale(std)`; the means
    (loc) and the value network are unchanged."""
    return _with_policy_head(params, lambda kernel, bias, a: (kernel.at[:, a:].set(0.0),
                                                              bias.at[a:].set(raw_scale(std))))


def with_constant_mean(params: tuple, action: Sequence[float]) -> tuple:
    """(normalizer, policy, value) params whose policy's mean action (after the tanh) is exactly `action`
    (A,), each in (-1, 1), in every state (for the gait env, zeros are the untrained default gait): the last
    layer's mean half (outputs 0..A) gets zero weights and the bias arctanh(action); the hidden layers, the
    scales and the value network are unchanged, so gradients still flow."""
    action = np.asarray(action, np.float64)
    if action.ndim != 1 or not np.all(np.abs(action) < 1):
        raise ValueError(f"a constant mean action is a vector of values in (-1, 1), got {action.tolist()!r}")

    def edit(kernel, bias, a):
        if action.shape[0] != a:
            raise ValueError(f"a constant mean action needs {a} values (the action size), got {action.shape[0]}")
        return kernel.at[:, :a].set(0.0), bias.at[:a].set(jnp.asarray(np.arctanh(action), bias.dtype))
    return _with_policy_head(params, edit)
