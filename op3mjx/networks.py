"""The policy and value networks (brax's PPO networks, the same for every algorithm) and a run's saved params.

A finished run dir holds `params.msgpack` (the (normalizer, policy, value) params as a flax msgpack state
dict) and `policy.json` (what rebuilds the networks: observation/action size, `NetworkConfig`, EnvConfig);
`write_params` writes them, `read_run_policy` is the one reader of that policy.json and `load_run` (on it)
the one loader of a run (`load_policy`, `--init-from`, `op3mjx.export`, `op3mjx.robustness` use them).
An exported policy's policy.json (`op3mjx.deploy`, format "op3mjx-policy") shares the file name, not the
schema: `read_run_policy` refuses it with a pointer to `op3mjx.deploy.Policy.load`.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from op3mjx import env as env_lib
from op3mjx import deploy, gait, run_io
from op3mjx.typed_config import RunConfigError, from_dict

FORMAT = "op3mjx.train/1"  # of a run dir's JSON files (policy.json, config.json, summary.json)
PARAMS_FILE, POLICY_FILE = "params.msgpack", "policy.json"
ACTIVATIONS = ("swish", "relu", "tanh", "elu", "gelu", "silu")


@dataclasses.dataclass(frozen=True)
class NetworkConfig:
    """brax PPO networks (the same policy/value networks for every algorithm); brax's defaults."""

    policy_hidden_layer_sizes: tuple[int, ...] = (32, 32, 32, 32)
    value_hidden_layer_sizes: tuple[int, ...] = (256, 256, 256, 256, 256)
    activation: str = "swish"  # one of ACTIVATIONS (flax.linen functions)
    normalize_observations: bool = True  # running mean/std normaliser (part of the params)

    def __post_init__(self):
        for name in ("policy_hidden_layer_sizes", "value_hidden_layer_sizes"):
            sizes = getattr(self, name)
            if not sizes or any(int(s) < 1 for s in sizes):
                raise ValueError(f"net.{name} must be a non-empty list of positive ints, got {sizes!r}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"net.activation must be one of {', '.join(ACTIVATIONS)}, got {self.activation!r}")


def _activation(name: str):
    from flax import linen
    return getattr(linen, name)


def network_factory(network: NetworkConfig) -> Callable:
    """`(obs_size, action_size, preprocess_observations_fn) -> PPONetworks` for `network`."""
    from brax.training.agents.ppo import networks as ppo_networks
    return functools.partial(ppo_networks.make_ppo_networks,
                             policy_hidden_layer_sizes=tuple(network.policy_hidden_layer_sizes),
                             value_hidden_layer_sizes=tuple(network.value_hidden_layer_sizes),
                             activation=_activation(network.activation))


def build_networks(network: NetworkConfig, obs_size: int, action_size: int):
    """brax PPONetworks of `network` for (obs_size,) observations and action_size actions."""
    from brax.training.acme import running_statistics
    from brax.training import types as brax_types
    normalize = (running_statistics.normalize if network.normalize_observations
                 else brax_types.identity_observation_preprocessor)
    return network_factory(network)((obs_size,), action_size, preprocess_observations_fn=normalize)


def params_template(networks, obs_size: int):
    """Freshly initialised (normalizer, policy, value) params of `networks` (seed 0): the layout of params.msgpack."""
    import jax
    import jax.numpy as jnp
    from brax.training.acme import running_statistics, specs
    key = jax.random.PRNGKey(0)
    return (running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32"))),
            networks.policy_network.init(key), networks.value_network.init(key))


def serialize_params(params) -> bytes:
    import jax
    from flax import serialization
    return serialization.msgpack_serialize(serialization.to_state_dict(jax.device_get(params)))


def write_params(out: Path, params, algo: str, env_steps: int, network: NetworkConfig,
                 env_config: env_lib.EnvConfig, obs_size: int, action_size: int) -> None:
    """params.msgpack + policy.json in `out`: what `load_run` (and `--init-from`, `op3mjx.export`) read."""
    run_io.atomic_write_bytes(out / PARAMS_FILE, serialize_params(params))
    run_io.write_json(out / POLICY_FILE, {
        "format": FORMAT, "algo": algo, "env_steps": env_steps, "observation_size": obs_size,
        "action_size": action_size, "network": network, "env_config": env_config,
        "params_file": PARAMS_FILE, "params_layout": "(normalizer_params, policy_params, value_params) state dict",
    })


@functools.lru_cache(maxsize=None)
def deterministic_policy(make_policy: Callable) -> Callable:
    """`policy(params, obs, key)` of brax's `make_policy`; params: (normalizer_params, policy_params)."""
    return lambda params, obs, key: make_policy(params, deterministic=True)(obs, key)


def default_gait_policy(network: NetworkConfig, obs_size: int, action_size: int) -> tuple[Callable, Any]:
    """`(policy(params, obs, key), params)`: the policy network of `network` with its weights zeroed, so
    every action is exactly 0 (the default gait), evaluated by the same compiled program as a trained policy."""
    import jax
    from brax.training.agents.ppo import networks as ppo_networks
    networks = build_networks(network, obs_size, action_size)
    normalizer, policy_params, _ = params_template(networks, obs_size)
    zeros = jax.tree_util.tree_map(np.zeros_like, jax.device_get(policy_params))
    return deterministic_policy(ppo_networks.make_inference_fn(networks)), (jax.device_get(normalizer), zeros)


def policy_actions(inference_fn: Callable, obs: np.ndarray) -> np.ndarray:
    """Deterministic actions of `inference_fn` on a batch of observations (the reload check).

    Computed at full float32 matmul precision: on GPUs jax's default (TF32) moves actions by ~4e-3,
    which the exported float32 numpy policy would then fail to reproduce."""
    import jax
    with jax.default_matmul_precision("highest"):
        act = jax.jit(lambda o: inference_fn(o, jax.random.PRNGKey(0))[0])
        return np.asarray(act(np.asarray(obs, np.float32)))


def read_run_policy(run_dir: Path) -> dict:
    """The policy.json of the finished run dir `run_dir`. FileNotFoundError if it or params.msgpack is missing;
    ValueError if it is an exported policy's (format "op3mjx-policy") or of another format."""
    for name in (POLICY_FILE, PARAMS_FILE):
        if not (run_dir / name).is_file():
            raise FileNotFoundError(f"{run_dir / name} not found: not a finished op3mjx.train run dir "
                                    "(params are written when training ends)")
    info = run_io.read_json(run_dir / POLICY_FILE)
    found = info.get("format", FORMAT) if isinstance(info, dict) else None  # runs before the field: FORMAT
    if found != FORMAT:
        hint = ": an exported policy, read it with op3mjx.deploy.Policy.load" if found == deploy.FORMAT else ""
        raise ValueError(f"{run_dir / POLICY_FILE} has format {found!r}{hint}; a run dir's is {FORMAT!r}")
    return info


@dataclasses.dataclass(frozen=True)
class LoadedRun:
    make_policy: Callable  # brax make_policy(params, deterministic=False)
    params: Any  # (normalizer_params, policy_params, value_params)
    env_config: env_lib.EnvConfig
    network: NetworkConfig
    observation_size: int
    action_size: int
    info: dict  # policy.json


def load_run(run_dir: str | os.PathLike) -> LoadedRun:
    """Rebuilds the networks of a run dir and loads its trained params."""
    from brax.training.agents.ppo import networks as ppo_networks
    from flax import serialization

    run_dir = Path(run_dir)
    info = read_run_policy(run_dir)
    network = from_dict(NetworkConfig, info["network"], "net")
    env_config = from_dict(env_lib.EnvConfig, info["env_config"], "env")
    obs_size, action_size = int(info["observation_size"]), int(info["action_size"])
    networks = build_networks(network, obs_size, action_size)
    state = serialization.msgpack_restore((run_dir / PARAMS_FILE).read_bytes())
    params = serialization.from_state_dict(params_template(networks, obs_size), state)
    return LoadedRun(ppo_networks.make_inference_fn(networks), params, env_config, network, obs_size,
                     action_size, info)


def load_policy(run_dir: str | os.PathLike) -> tuple[Callable, env_lib.EnvConfig]:
    """(inference_fn, env_config) of a run dir: `inference_fn(obs, key) -> (action, {})`, deterministic,
    jitted; use with `op3mjx.rollout.evaluate(env_lib.OP3Env(env_config), inference_fn, ...)`."""
    import jax
    loaded = load_run(run_dir)
    return jax.jit(loaded.make_policy(loaded.params, deterministic=True)), loaded.env_config


def check_init_from(run_dir: Path, network: NetworkConfig, obs_size: int) -> None:
    """--init-from must name a finished run whose params fit this run's networks (checked on policy.json)."""
    try:
        info = read_run_policy(run_dir)
        theirs = from_dict(NetworkConfig, info["network"], "net")
        their_obs, their_act = int(info["observation_size"]), int(info["action_size"])
    except FileNotFoundError as e:
        raise RunConfigError(f"--init-from {run_dir}: {e}") from None
    except (ValueError, KeyError, TypeError) as e:
        raise RunConfigError(f"--init-from {run_dir}: unreadable {POLICY_FILE} ({e})") from e
    differ = [f"{k} {a!r} there, {b!r} here" for k, a, b in (
        ("network", theirs, network), ("observation size", their_obs, obs_size),
        ("action size", their_act, len(gait.POLICY_PARAM_NAMES))) if a != b]
    if differ:
        raise RunConfigError(f"--init-from {run_dir}: its params do not fit this run (" + "; ".join(differ) + ")")
