"""What one env step means, written once for both backends: termination and the named reward terms.

`OP3Env.step` (MJX, jax.numpy) and `op3mjx.native_episode.run_episode` (native MuJoCo, NumPy) both call `outcome`
with the state at the end of a gait step; `xp` is the array namespace (numpy or jax.numpy). The terms are
computed unscaled (`unscaled_terms`, units below) and scaled by name from `env.RewardConfig` (`scale`), so a
new term or a changed scale lives in one place.

Unscaled terms, per gait step:
  forward         m of forward progress of the trunk
  lateral         -m of |y| off the course's centre line
  descent         -m the trunk sits below its walking height above the ground under it
  acc_std         -m/s^2: the step window's mean per-axis std of trunk acceleration
  acc_std_per_m   -m/s^2 x m: the same times the forward progress (0 for a step back); logged within acc_std
  fall_remaining  -m still to go to the finish line, on failure (fall, non-finite physics, time limit)
  success_bonus   1 on crossing the finish line
"""

from __future__ import annotations

import math
from typing import Any

# the RewardConfig field that scales each unscaled term
SCALE_OF = {"forward": "forward", "lateral": "lateral", "descent": "descent", "acc_std": "acc_std",
            "acc_std_per_m": "acc_std_per_m", "fall_remaining": "fall_remaining", "success_bonus": "success"}
# the logged terms (`env.REWARD_TERMS`): each unscaled term's share, acc_std_per_m within acc_std
LOGGED_AS = {"acc_std_per_m": "acc_std"}


def termination(xp, config, *, x, height, cos_tilt, finish_x, nonfinite, gait_step) -> dict[str, Any]:
    """{fell, success, timeout, failed} (booleans) after gait step number `gait_step` (1 = the first), for
    `config` (an `env.EnvConfig`): the trunk `height` (m) above the ground under it, the cosine of its tilt,
    its x (m) against the finish line, and whether the physics went non-finite."""
    fell = (height < config.fall_height) | (cos_tilt < math.cos(math.radians(config.fall_tilt_deg)))
    success = (x >= finish_x) & ~fell & ~nonfinite
    timeout = (gait_step >= config.episode_steps) & ~success & ~fell & ~nonfinite
    failed = (fell | timeout | nonfinite) & ~success
    return {"fell": fell, "success": success, "timeout": timeout, "failed": failed}


def unscaled_terms(xp, config, *, progress, y, height, acc_std_mean, x, finish_x, failed, success) -> dict[str, Any]:
    """The unscaled terms (module docstring) for `config` (an `env.EnvConfig`)."""
    forward = xp.maximum(progress, 0.0)
    return {
        "forward": progress,
        "lateral": -xp.abs(y),
        "descent": -xp.maximum(config.walking_height - height, 0.0),
        "acc_std": -acc_std_mean,
        "acc_std_per_m": -acc_std_mean * forward,
        "fall_remaining": -xp.maximum(finish_x - x, 0.0) * failed,
        "success_bonus": 1.0 * success,
    }


def scale(terms: dict[str, Any], reward) -> dict[str, Any]:
    """The logged reward terms (`env.REWARD_TERMS`): each unscaled term times its `RewardConfig` scale, shares
    summed by `LOGGED_AS`."""
    out: dict[str, Any] = {}
    for name, value in terms.items():
        logged = LOGGED_AS.get(name, name)
        scaled = getattr(reward, SCALE_OF[name]) * value
        out[logged] = out[logged] + scaled if logged in out else scaled
    return out


def outcome(xp, config, *, x, y, height, cos_tilt, progress, acc_std_mean, finish_x, nonfinite,
            gait_step) -> tuple[dict[str, Any], dict[str, Any]]:
    """(flags of `termination`, logged reward terms) of one gait step; the step's reward is the terms' sum."""
    flags = termination(xp, config, x=x, height=height, cos_tilt=cos_tilt, finish_x=finish_x,
                        nonfinite=nonfinite, gait_step=gait_step)
    terms = unscaled_terms(xp, config, progress=progress, y=y, height=height, acc_std_mean=acc_std_mean, x=x,
                           finish_x=finish_x, failed=flags["failed"], success=flags["success"])
    return flags, scale(terms, config.reward)
