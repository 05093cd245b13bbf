"""``LoopConfig``: every setting of one ``op3mjx.algos.loop.train`` call, checked once when it is made.

The settings are plain values (sizes, seeds, paths, switches); what ``train`` is given as objects (the env,
the network factory, the randomisation function, callbacks, warm-start params) stays an argument of
``train``.  A new setting is a field here (with its check in ``__post_init__``) and its use in the loop.

Units: ``num_timesteps`` and ``episode_length`` in env steps, ``checkpoint_every`` in updates,
``time_budget_s`` in seconds of wall-clock.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Dict, Optional, Tuple

import numpy as np

from op3mjx.algos import a2c as a2c_lib
from op3mjx.algos import base
from op3mjx.algos import ppo as ppo_lib
from op3mjx.algos import trpo as trpo_lib

ALGORITHM_SPECS: Dict[str, base.Algorithm] = {
    "ppo": ppo_lib.ALGORITHM,
    "a2c": a2c_lib.ALGORITHM,
    "trpo": trpo_lib.ALGORITHM,
}


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


@dataclasses.dataclass(frozen=True)
class LoopConfig:
    """One training run of the shared loop (``op3mjx.algos.loop``; its module docstring has the details).

    num_timesteps: env steps to train for (rounded up to whole updates).
    num_envs: parallel envs in all (divisible by the number of devices, checked by ``train``).
    episode_length: time limit (env steps) for ``EpisodeWrapper``.
    seed: PRNG seed (networks, env resets, rollouts, minibatches).
    algorithm: ``'ppo' | 'a2c' | 'trpo'`` (a key of ``ALGORITHM_SPECS``).
    algo_config: the algorithm's config dataclass; None: its defaults (the made config holds them).
    normalize_observations: brax's running mean/std normaliser in front of both networks.
    freeze_normalizer: keep the starting normaliser (a warm start's statistics) instead of updating it on
      every rollout.
    action_repeat: env steps per action (brax's ``EpisodeWrapper``).
    max_devices_per_host: use at most this many local devices (None: all).
    num_evals / num_eval_envs / deterministic_eval / run_evals: brax's ``acting.Evaluator`` at progress
      points; ``num_evals`` counts the eval at step 0 when > 1.
    checkpoint_dir / checkpoint_every / resume / max_to_keep: orbax checkpoints of the whole state;
      ``checkpoint_every`` None: at eval points and at the end; ``max_to_keep`` None keeps all.
    portable_checkpoint_dir: also save the learner state alone here at every checkpoint; needs
      ``checkpoint_dir``.
    time_budget_s: stop at the first chunk boundary this many seconds after ``train`` began (compiles
      included), with a checkpoint there; None: run all updates.
    init_std: pre-tanh exploration std the starting policy has in every state
      (``base.with_exploration_std``); None: the network's own.
    init_mean_action: (A,) values in (-1, 1): the fresh policy's constant mean action
      (``base.with_constant_mean``); not with ``train``'s ``init_params``.
    """

    num_timesteps: int
    num_envs: int
    episode_length: int
    seed: int = 0
    algorithm: str = "ppo"
    algo_config: Any = None
    normalize_observations: bool = True
    freeze_normalizer: bool = False
    action_repeat: int = 1
    max_devices_per_host: Optional[int] = None
    num_evals: int = 1
    num_eval_envs: int = 128
    deterministic_eval: bool = False
    run_evals: bool = True
    checkpoint_dir: Optional[str] = None
    checkpoint_every: Optional[int] = None
    resume: bool = False
    portable_checkpoint_dir: Optional[str] = None
    max_to_keep: Optional[int] = 3
    time_budget_s: Optional[float] = None
    init_std: Optional[float] = None
    init_mean_action: Optional[Tuple[float, ...]] = None

    def __post_init__(self):
        """Raises ValueError for a bad setting, TypeError for an algo_config of another algorithm."""
        if self.algorithm not in ALGORITHM_SPECS:
            raise ValueError(f"unknown algorithm {self.algorithm!r}; choose from {sorted(ALGORITHM_SPECS)}")
        # the made config holds the defaults, so every reader sees the config that runs
        object.__setattr__(self, "algo_config",
                           base.make_config(self.spec.config_cls, self.algo_config))
        for name in ("num_envs", "episode_length", "action_repeat"):
            value = getattr(self, name)
            if not _is_int(value) or value <= 0:
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if not _is_int(self.num_timesteps) or self.num_timesteps < 0:
            raise ValueError(f"num_timesteps must be an int >= 0, got {self.num_timesteps!r}")
        if self.num_evals < 0:
            raise ValueError(f"num_evals must be >= 0, got {self.num_evals}")
        if self.num_eval_envs <= 0:
            raise ValueError(f"num_eval_envs must be positive, got {self.num_eval_envs}")
        if self.checkpoint_every is not None and (not _is_int(self.checkpoint_every)
                                                  or self.checkpoint_every <= 0):
            raise ValueError(
                f"checkpoint_every must be a positive int (updates), got {self.checkpoint_every!r}")
        if self.resume and self.checkpoint_dir is None:
            raise ValueError("resume=True needs a checkpoint_dir")
        if self.portable_checkpoint_dir is not None and self.checkpoint_dir is None:
            raise ValueError("portable_checkpoint_dir needs a checkpoint_dir")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be > 0 seconds, got {self.time_budget_s}")
        if self.init_std is not None and not self.init_std > base.MIN_STD:
            raise ValueError(f"init_std must be > {base.MIN_STD}, got {self.init_std!r}")

    @property
    def spec(self) -> base.Algorithm:
        """The algorithm's functions (``ALGORITHM_SPECS[algorithm]``, looked up at each use)."""
        return ALGORITHM_SPECS[self.algorithm]

    @property
    def steps_per_update(self) -> int:
        """Env steps of one update: ``num_envs * unroll_length * action_repeat``."""
        return self.num_envs * self.algo_config.unroll_length * self.action_repeat

    @property
    def total_updates(self) -> int:
        """Updates of the whole run: ``ceil(num_timesteps / steps_per_update)``."""
        return math.ceil(self.num_timesteps / self.steps_per_update)

    @property
    def updates_normalizer(self) -> bool:
        """Whether every rollout's observations update the normaliser."""
        return self.normalize_observations and not self.freeze_normalizer

    @classmethod
    def from_keywords(cls, algorithm: str, num_timesteps: int, config: Any = None,
                      **settings: Any) -> "LoopConfig":
        """The LoopConfig of the registry's keyword call (``op3mjx.algos.ALGORITHMS[name].train``):
        ``settings`` are LoopConfig fields and ``algorithm``'s hyperparameters, which override ``config``'s
        fields (TypeError for a name that is neither)."""
        if algorithm not in ALGORITHM_SPECS:
            raise ValueError(f"unknown algorithm {algorithm!r}; choose from {sorted(ALGORITHM_SPECS)}")
        fields = {f.name for f in dataclasses.fields(cls)}
        hyperparams = {k: v for k, v in settings.items() if k not in fields}
        algo_config = base.make_config(ALGORITHM_SPECS[algorithm].config_cls, config, **hyperparams)
        return cls(num_timesteps=num_timesteps, algorithm=algorithm, algo_config=algo_config,
                   **{k: v for k, v in settings.items() if k in fields})
