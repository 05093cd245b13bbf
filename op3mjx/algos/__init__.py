"""On-policy RL algorithms (PPO, A2C, TRPO, brax PPO) for op3mjx.

``ALGORITHMS[name]`` gives an ``AlgorithmEntry(train, config_cls)``; a CLI
picks by name and overrides any hyperparameter::

    entry = ALGORITHMS["trpo"]
    cfg = dataclasses.replace(entry.config_cls(), max_kl=0.02)
    make_policy, params, metrics = entry.train(env, num_timesteps, config=cfg,
                                               num_envs=..., episode_length=...)

``ppo``/``a2c``/``trpo`` run the shared resumable loop (``loop.py``), whose
``loop.train(env, LoopConfig(...), network_factory=...)`` takes every setting
as one checked ``LoopConfig`` (the keyword call above makes one);
``ppo_brax`` calls brax's own ``ppo.train`` (no exact resume).  Importing the
package installs the jax compat shim brax needs (``compat.py``).
"""

from typing import Callable, NamedTuple

from op3mjx.algos.compat import ensure_brax_compat

ensure_brax_compat()

from op3mjx.algos.a2c import A2CConfig  # noqa: E402
from op3mjx.algos.checkpoint import CheckpointError, CheckpointMismatchError  # noqa: E402
from op3mjx.algos.loop import train, train_a2c, train_ppo, train_trpo  # noqa: E402
from op3mjx.algos.loop_config import LoopConfig  # noqa: E402
from op3mjx.algos.ppo import PPOConfig  # noqa: E402
from op3mjx.algos.ppo_brax import PPOBraxConfig, train_ppo_brax  # noqa: E402
from op3mjx.algos.trpo import TRPOConfig  # noqa: E402


class AlgorithmEntry(NamedTuple):
    train: Callable
    config_cls: type


ALGORITHMS = {
    "ppo": AlgorithmEntry(train_ppo, PPOConfig),
    "a2c": AlgorithmEntry(train_a2c, A2CConfig),
    "trpo": AlgorithmEntry(train_trpo, TRPOConfig),
    "ppo_brax": AlgorithmEntry(train_ppo_brax, PPOBraxConfig),
}

__all__ = ["ALGORITHMS", "AlgorithmEntry", "A2CConfig", "PPOConfig",
           "PPOBraxConfig", "TRPOConfig", "CheckpointError",
           "CheckpointMismatchError", "LoopConfig", "ensure_brax_compat", "train",
           "train_a2c", "train_ppo", "train_trpo", "train_ppo_brax"]
