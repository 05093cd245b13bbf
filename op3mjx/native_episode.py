"""One closed-loop episode of an exported policy in native MuJoCo (the C engine), run as `OP3Env` runs it.

The policy is the NumPy runtime (`op3mjx.deploy.Policy.act`, or anything with its `act`), in exactly the env's
timing: stance keyframe, 64 settle physics steps, march in place (x_move 0) up to P1, then per gait step: act
on the last 128-sample window, compute the step's 128 per-physics-step joint targets from the gait generator
(`op3mjx.gait`, jax, once per gait step; only the target computation uses jax), step MuJoCo 128 times sampling
the `imu_acc` sensor after each (a policy that observes proprioception gets `op3mjx.proprio.observe` of the
data at the step's end), and score the step and detect fall / success / timeout / non-finite physics with
`op3mjx.step_terms`, as `OP3Env.step` does (MuJoCo's own reset after a diverged step, its BADQACC warning,
counts as non-finite). The gait values come from policy.json, as on the robot. An episode whose policy action
is NaN or infinite ends there as a failure, flagged `NONFINITE_ACTION`.

`native_randomization` gives episode i the robot and platforms MJX draws for it; `episodes_result` turns
episodes into the `rollout.EvalResult` the MJX backend returns. `op3mjx.evaluate` runs batches of these.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable

import jax
import mujoco
import numpy as np

from op3mjx import deploy, gait, proprio, randomize, scenarios, scene, step_terms
from op3mjx.env import ACC_SENSOR, REWARD_TERMS, WINDOW, EnvConfig
from op3mjx.rollout import EvalResult

NONFINITE_ACTION = "nonfinite_action"  # EvalResult.extra: 1 for an episode ended by a NaN or infinite action

_joint_targets = jax.jit(gait.joint_targets)


def _gait_params(values: dict[str, float]) -> gait.GaitParams:
    return gait.GaitParams(**{n: np.float32(values[n]) for n in gait.GAIT_PARAM_NAMES})


@dataclasses.dataclass
class Episode:
    """One native episode's outcome, sums and per-step records (`run_episode`)."""

    ret: float = 0.0
    success: bool = False
    fell: bool = False
    timeout: bool = False
    nonfinite: bool = False
    nonfinite_action: bool = False  # the policy's action was NaN/inf: the episode ended there, a failure
    distance: float = 0.0
    length: int = 0
    terms: dict = dataclasses.field(default_factory=lambda: {k: 0.0 for k in REWARD_TERMS})
    acc_sum: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    acc_sq_sum: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    acc_count: float = 0.0
    records: dict = dataclasses.field(default_factory=lambda: {"acc": [], "gait": [], "x": [], "active": []})


def run_episode(policy: deploy.Policy, model: mujoco.MjModel, config: EnvConfig, start_x: float,
                num_steps: int | None = None, frame_callback=None, on_step=None,
                sense: Callable[[np.ndarray], np.ndarray] | None = None) -> Episode:
    """One closed-loop episode in native MuJoCo (see module docstring). `on_step(gait_step, command, data)`
    is called when each gait step starts; `sense(window) -> window` (e.g. IMU noise) changes what the policy
    observes, not the rewards or metrics."""
    terrain = scene.get_terrain(config.terrain)
    num_steps = num_steps or config.episode_steps
    turn = scenarios.get_scenario(config.scenario).turn_angle_deg
    data = mujoco.MjData(model)
    data.qpos[:] = model.key("stand").qpos
    data.qpos[0] += start_x
    mujoco.mj_forward(model, data)
    adr = int(model.sensor(ACC_SENSOR).adr[0])
    proprio_adr = proprio.StateAddresses.of(model) if policy.observes_proprio else None
    dt = np.float32(model.opt.timestep)
    period = np.float32(policy.period_time)
    counter = [0]

    def simulate(ctrl: np.ndarray) -> tuple[np.ndarray, bool]:
        window = np.empty((len(ctrl), 3))
        bad_before = data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number
        for i, c in enumerate(ctrl):
            data.ctrl[:] = c
            mujoco.mj_step(model, data)
            window[i] = data.sensordata[adr:adr + 3]
            if frame_callback is not None:
                frame_callback(model, data, counter[0])
            counter[0] += 1
        diverged = data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > bad_before
        finite = np.isfinite(data.qpos).all() and np.isfinite(data.qvel).all() and np.isfinite(window).all()
        return window, diverged or not finite

    # Reset: stance, settle, march in place to P1 (OP3Env.reset).
    in_place = dict(policy.base_gait, x_move=0.0)
    settle = WINDOW // 2
    times = np.maximum(np.arange(WINDOW) - settle, 0).astype(np.float32) * dt
    window, _ = simulate(np.asarray(_joint_targets(_gait_params(in_place), times), np.float64))
    phase = np.float32(period / 4)
    last_x = float(data.qpos[0])
    command = None
    ep = Episode()
    for step in range(num_steps):
        swing = 1.0 if phase < 0.5 * period else -1.0
        proprioception = None if proprio_adr is None else proprio.observe(np, proprio_adr, data, terrain.height_at)
        command = policy.act(window if sense is None else sense(window), current_gait=command, swing_flag=swing,
                             gait_step=step if policy.observes_gait_step else None, proprio=proprioception)
        # a network's non-finite action (act zeroes it: the default gait's walk); a schedule's are finite
        if isinstance(policy, deploy.Policy) and not np.isfinite(policy.action(command.observation)).all():
            ep.nonfinite_action = True
            break
        if on_step is not None:
            on_step(step, command, data)
        times = np.mod(phase + np.arange(WINDOW, dtype=np.float32) * dt, period)
        saved = (data.qpos.copy(), data.qvel.copy())
        values = command.gait if turn is None else dict(command.gait, angle_move=math.radians(turn))
        window, nonfinite = simulate(np.asarray(_joint_targets(_gait_params(values), times), np.float64))
        if nonfinite:  # as the env: keep the previous state, zero window, end as a failure
            data.qpos[:], data.qvel[:] = saved
            window = np.zeros_like(window)
        x, y, z = (float(v) for v in data.qpos[:3])
        qx, qy = float(data.qpos[4]), float(data.qpos[5])
        height = z - float(terrain.height_at(x))
        progress = x - last_x
        flags, terms = step_terms.outcome(
            np, config, x=np.float64(x), y=np.float64(y), height=np.float64(height),
            cos_tilt=np.float64(1.0 - 2.0 * (qx * qx + qy * qy)), progress=np.float64(progress),
            acc_std_mean=float(np.mean(np.std(window, axis=0))), finish_x=terrain.finish_x,
            nonfinite=np.bool_(nonfinite), gait_step=step + 1)
        fell, success, timeout, failed = (bool(flags[k]) for k in ("fell", "success", "timeout", "failed"))
        terms = {k: float(v) for k, v in terms.items()}
        reward = sum(terms.values())
        ep.ret += reward if math.isfinite(reward) else 0.0
        for k, v in terms.items():
            ep.terms[k] += v
        ep.distance += progress
        ep.length += 1
        ep.acc_sum += window.sum(axis=0)
        ep.acc_sq_sum += (window ** 2).sum(axis=0)
        ep.acc_count += WINDOW
        ep.records["acc"].append(window.astype(np.float32))
        ep.records["gait"].append(command.values.astype(np.float32))
        ep.records["x"].append(x)
        ep.records["active"].append(1.0)
        ep.success |= success
        ep.fell |= fell
        ep.timeout |= timeout
        ep.nonfinite |= nonfinite
        last_x = x
        phase = np.float32(np.mod(phase + 0.5 * period, period))
        if success or failed:
            break
    return ep


def native_randomization(config: EnvConfig, randomization: randomize.RandomizationConfig, episodes: int,
                         seed: int) -> list[tuple[EnvConfig, mujoco.MjModel, Callable | None]]:
    """[(episode config, model, sense)] for `episodes` randomised native episodes: the robot and platforms
    that `rollout.evaluate` draws for episode i of `seed` in MJX (`randomize.native_episodes` with the same
    keys), and `sense` adding IMU bias (per episode) and noise (per sample), m/s^2, drawn from the seed."""
    reset_key, _ = jax.random.split(jax.random.PRNGKey(seed))  # as rollout.evaluate splits its seed
    keys = jax.random.split(jax.random.fold_in(reset_key, 1), episodes)
    rng = np.random.default_rng(seed)
    out = []
    for terrain, model in randomize.native_episodes(config.terrain, config.sim, randomization, keys):
        bias = randomization.imu_bias_std * rng.normal(size=3)
        sense = None
        if randomization.imu_noise_std > 0 or randomization.imu_bias_std > 0:
            sense = functools.partial(_imu, bias=bias, std=randomization.imu_noise_std,
                                      rng=np.random.default_rng(rng.integers(2 ** 32)))
        out.append((dataclasses.replace(config, terrain=terrain), model, sense))
    return out


def _imu(window: np.ndarray, bias: np.ndarray, std: float, rng: np.random.Generator) -> np.ndarray:
    return window + bias + std * rng.normal(size=window.shape)


def episodes_result(episodes: list[Episode]) -> EvalResult:
    """The episodes as `rollout.evaluate`'s EvalResult (records (steps, episodes, ...), padded with the last)."""
    count = np.array([max(e.acc_count, 1.0) for e in episodes])[:, None]
    mean = np.stack([e.acc_sum for e in episodes]) / count
    mean_sq = np.stack([e.acc_sq_sum for e in episodes]) / count
    steps = max(e.length for e in episodes)
    records = {}
    for key in ("acc", "gait", "x", "active"):
        rows = []
        for e in episodes:
            r = np.asarray(e.records[key], np.float32)
            pad = np.zeros((steps - len(r),) + r.shape[1:], np.float32)
            if key in ("acc", "gait", "x") and len(r):
                pad[...] = r[-1]
            rows.append(np.concatenate([r, pad]))
        records[key] = np.stack(rows, axis=1)  # (steps, episodes, ...) as rollout.evaluate
    return EvalResult(
        returns=np.array([e.ret for e in episodes]), success=np.array([e.success for e in episodes]),
        fell=np.array([e.fell for e in episodes]), nonfinite=np.array([e.nonfinite for e in episodes]),
        distance=np.array([e.distance for e in episodes]), length=np.array([float(e.length) for e in episodes]),
        acc_std=np.sqrt(np.maximum(mean_sq - mean ** 2, 0.0)),
        terms={k: np.array([e.terms[k] for e in episodes]) for k in REWARD_TERMS}, records=records,
        extra={NONFINITE_ACTION: np.array([float(e.nonfinite_action) for e in episodes])})
