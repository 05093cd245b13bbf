"""Per-env domain randomisation (beyond the paper), in brax's `randomization_fn` form.

`make_randomization_fn(mj_model, config)` returns `fn(sys, rng) -> (sys_batched, in_axes)`: `rng` is a
(num_envs, 2) batch of keys (what brax's and our training loops pass), `sys_batched` the mjx.Model with the
randomised fields stacked along a leading env axis and `in_axes` the matching tree (0 for those fields,
None elsewhere), as brax's `DomainRandomizationVmapWrapper` and mujoco_playground's randomisers use them.
It works with every algorithm of `op3mjx.train` (`--randomize`).

What is drawn, independently per env and per element, uniformly in the config's (low, high) ranges:
  friction        the sliding friction (both tangential coefficients) of every sole-terrain contact pair
                  (the scene's contacts are explicit pairs, so `pair_friction`, not `geom_friction`)
  mass_scale      every robot link's mass AND inertia, scaled together (a uniformly denser link)
  kp_scale        every servo's position gain: actuator_gainprm[:, 0] and actuator_biasprm[:, 1] (= -kp)
  damping_scale   every servo joint's damping (dof_damping; the free joint has none)
  platform_height_scale  every staircase platform's height (geom_size z and geom_pos z, so it stays on the
                  floor); `OP3Env.ground_height` reads them from the model, so fall detection follows
A range of (1, 1) (friction: None) leaves that field alone. IMU noise (per sample) and bias (drawn at
reset), in m/s^2, are not model fields: `OP3Env` adds them to the accelerometer window it observes (rewards
and metrics keep the true signal), drawn from the env's info rng. Like the start offset and the vibration
signal, the bias is drawn by `OP3Env.reset`: once per episode in evaluation, but once per env in training,
where brax's auto-reset replays each env's first reset for all its episodes (`op3mjx.brax_env.training_env`).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from typing import Callable

import jax
import mujoco
import numpy as np


def _check_range(name: str, value, positive: bool = True) -> None:
    if value is None:
        return
    if len(value) != 2 or not value[0] <= value[1] or (positive and value[0] <= 0):
        raise ValueError(f"randomization {name} must be a (low, high) pair with 0 < low <= high, got {value}")


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    """Randomisation ranges (module docstring); friction absolute, the others scale factors; stds m/s^2."""

    friction: tuple[float, float] | None = (0.6, 1.2)
    mass_scale: tuple[float, float] = (0.9, 1.1)
    kp_scale: tuple[float, float] = (0.85, 1.15)
    damping_scale: tuple[float, float] = (0.8, 1.2)
    platform_height_scale: tuple[float, float] = (0.75, 1.25)
    imu_noise_std: float = 0.1
    imu_bias_std: float = 0.2

    def __post_init__(self):
        for name in ("friction", "mass_scale", "kp_scale", "damping_scale", "platform_height_scale"):
            _check_range(name, getattr(self, name))
        if self.imu_noise_std < 0 or self.imu_bias_std < 0:
            raise ValueError(f"randomization IMU stds must be >= 0 m/s^2, got noise {self.imu_noise_std}, "
                             f"bias {self.imu_bias_std}")

    @property
    def randomizes_model(self) -> bool:
        """True if any model field is drawn (else no batched model is needed)."""
        scales = (self.mass_scale, self.kp_scale, self.damping_scale, self.platform_height_scale)
        return self.friction is not None or any(tuple(s) != (1.0, 1.0) for s in scales)


@dataclasses.dataclass(frozen=True)
class Targets:
    """Model indices the randomiser touches (numpy int arrays)."""

    sole_pairs: np.ndarray     # pair ids of sole-terrain pairs
    robot_bodies: np.ndarray   # body ids of the robot's links
    actuators: np.ndarray      # position-servo actuator ids
    servo_dofs: np.ndarray     # dof ids of the servo joints
    platforms: np.ndarray      # geom ids of the staircase platforms


def targets(mj_model: mujoco.MjModel) -> Targets:
    """The indices of `mj_model` (an `op3mjx.scene` model) that `randomize_model` changes."""
    from op3mjx import scene
    names = lambda kind, ids: [mujoco.mj_id2name(mj_model, kind, int(i)) or "" for i in ids]  # noqa: E731
    pair_names = zip(names(mujoco.mjtObj.mjOBJ_GEOM, mj_model.pair_geom1), names(mujoco.mjtObj.mjOBJ_GEOM, mj_model.pair_geom2))
    sole_pairs = np.array([i for i, pair in enumerate(pair_names) if set(pair) & set(scene.SOLE_GEOMS)], np.int32)
    root = mj_model.body("body_link").id
    robot = np.array([b for b in range(mj_model.nbody) if mj_model.body_rootid[b] == root], np.int32)
    actuators = np.array([a for a in range(mj_model.nu) if mj_model.actuator_biastype[a]
                          == mujoco.mjtBias.mjBIAS_AFFINE], np.int32)
    dofs = np.array([mj_model.jnt_dofadr[mj_model.actuator_trnid[a, 0]] for a in actuators], np.int32)
    geoms = names(mujoco.mjtObj.mjOBJ_GEOM, range(mj_model.ngeom))
    platforms = np.array([i for i, g in enumerate(geoms) if g.startswith("platform")], np.int32)
    return Targets(sole_pairs, robot, actuators, dofs, platforms)


def _uniform(key: jax.Array, shape: tuple[int, ...], bounds: tuple[float, float]) -> jax.Array:
    return jax.random.uniform(key, shape, minval=bounds[0], maxval=bounds[1])


# Folded into every env key before the draws: brax's PPO and our loops hand env i the same key for its
# model and its resets, and with jax's partitionable threefry `split(key, 5)[1]` (the mass scales) equals
# `split(key)[1]` (OP3Env.reset's start offset), so without it the two draws would be the same numbers.
MODEL_STREAM = 0x0D0A


def randomize_model(sys, rng: jax.Array, config: RandomizationConfig, where: Targets):
    """(sys_batched, in_axes) for the (num_envs, 2) keys `rng` (module docstring)."""
    def one(key):
        k_f, k_m, k_kp, k_d, k_h = jax.random.split(jax.random.fold_in(key, MODEL_STREAM), 5)
        out = {}
        if config.friction is not None:
            mu = _uniform(k_f, (len(where.sole_pairs), 1), config.friction)
            out["pair_friction"] = sys.pair_friction.at[where.sole_pairs, :2].set(mu)
        if tuple(config.mass_scale) != (1.0, 1.0):
            s = _uniform(k_m, (len(where.robot_bodies),), config.mass_scale)
            out["body_mass"] = sys.body_mass.at[where.robot_bodies].multiply(s)
            out["body_inertia"] = sys.body_inertia.at[where.robot_bodies].multiply(s[:, None])
        if tuple(config.kp_scale) != (1.0, 1.0):
            s = _uniform(k_kp, (len(where.actuators),), config.kp_scale)
            out["actuator_gainprm"] = sys.actuator_gainprm.at[where.actuators, 0].multiply(s)
            out["actuator_biasprm"] = sys.actuator_biasprm.at[where.actuators, 1].multiply(s)
        if tuple(config.damping_scale) != (1.0, 1.0):
            s = _uniform(k_d, (len(where.servo_dofs),), config.damping_scale)
            out["dof_damping"] = sys.dof_damping.at[where.servo_dofs].multiply(s)
        if tuple(config.platform_height_scale) != (1.0, 1.0) and len(where.platforms):
            s = _uniform(k_h, (len(where.platforms),), config.platform_height_scale)
            out["geom_size"] = sys.geom_size.at[where.platforms, 2].multiply(s)
            out["geom_pos"] = sys.geom_pos.at[where.platforms, 2].multiply(s)
        return out

    fields = jax.vmap(one)(rng)
    in_axes = jax.tree_util.tree_map(lambda _: None, sys).tree_replace({k: 0 for k in fields})
    return sys.tree_replace(fields), in_axes


def make_randomization_fn(mj_model: mujoco.MjModel, config: RandomizationConfig) -> Callable:
    """`fn(sys, rng) -> (sys_batched, in_axes)` for brax's / our loops' `randomization_fn` argument."""
    return functools.partial(randomize_model, config=config, where=targets(mj_model))


NATIVE_FIELDS = ("pair_friction", "body_mass", "body_inertia", "actuator_gainprm", "actuator_biasprm", "dof_damping")


def native_episodes(terrain, sim, config: RandomizationConfig, rng: jax.Array) -> list[tuple]:
    """[(TerrainConfig, mujoco.MjModel)] for native MuJoCo, one per key of the (n, 2) batch `rng`, with the
    draws `randomize_model` makes in MJX for those keys: the robot fields copied into the model, and the
    platform heights as a TerrainConfig (its model built again), so that native fall detection and the
    finish follow them. `terrain`: an `op3mjx.scene` terrain (name or config), `sim` its SimConfig. IMU noise
    and bias are not model fields (`op3mjx.evaluate.evaluate_mujoco` adds them to the observation)."""
    from mujoco import mjx
    from op3mjx import scene
    terrain = scene.get_terrain(terrain)
    base = scene.build_model(terrain, sim)
    where = targets(base)
    batched, in_axes = randomize_model(mjx.put_model(base), rng, config, where)
    drawn = [f for f in NATIVE_FIELDS if getattr(in_axes, f) == 0]
    values = {f: np.asarray(getattr(batched, f)) for f in drawn}
    heights = None
    if in_axes.geom_size == 0:  # platform i's height scale, from the drawn box sizes
        heights = np.asarray(batched.geom_size)[:, where.platforms, 2] / base.geom_size[where.platforms, 2]
    out = []
    for i in range(len(rng)):
        episode_terrain, model = terrain, copy.copy(base)  # copy.copy of an MjModel is a deep copy
        if heights is not None:
            episode_terrain = dataclasses.replace(terrain, platform_heights=tuple(
                float(h * s) for h, s in zip(terrain.platform_heights, heights[i])))
            model = scene.build_model(episode_terrain, sim)
        for f in drawn:
            getattr(model, f)[:] = values[f][i]
        out.append((episode_terrain, model))
    return out
