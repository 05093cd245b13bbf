"""The scenarios' disturbances in MJX and the simulation of one gait step with them.

`Shaker`: the vibrating platform's joints; before every physics step its position and velocity are set to the
scenario's signal (`scenarios.vibration_state`). `Balls`: the thrown balls' free joints; at the start of a gait
step the balls whose flight is over are parked (`scene.park_position`) and a launch is drawn, injected at a
random physics step of it; their normal contact force on the robot's body geoms is summed into an impulse.
`simulate` steps MJX 128 times with either, sampling the accelerometer after every step. The scenario
configs are `op3mjx.scenarios`', the bodies `op3mjx.scene`'s; `op3mjx.env` holds one of each per env.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import support as mjx_support  # contact_force_dim: no public MJX equivalent

from op3mjx import scenarios, scene


# MJX physics as a module-level jitted function of the model: every env on the same model (any episode
# length, preprocessing or wrapper) then shares one trace of MJX, which costs seconds on a CPU (a second
# env's vmapped step traces in 0.3 s instead of 4-6 s). XLA inlines the call: the compiled env step has
# the same ops as with the model closed over.
@functools.partial(jax.jit, static_argnames="acc_adr")
def step_and_sample(sys: mjx.Model, data: mjx.Data, ctrl: jax.Array, acc_adr: int) -> tuple[mjx.Data, jax.Array]:
    """One MJX step per row of ctrl (N, nu); returns the final data and the (N, 3) accelerometer samples."""

    def physics_step(d, c):
        d = mjx.step(sys, d.replace(ctrl=c))
        return d, d.sensordata[acc_adr:acc_adr + 3]

    return jax.lax.scan(physics_step, data, ctrl)


@dataclasses.dataclass(frozen=True)
class Shaker:
    """The vibrating platform's slide joints: {axis: (qpos address, dof address)}."""

    joints: dict
    vibration: scenarios.VibrationConfig | None = None

    @classmethod
    def of(cls, model: mujoco.MjModel, vibration: scenarios.VibrationConfig | None) -> "Shaker":
        joints = {a: (int(model.jnt_qposadr[model.joint(f"shaker_{a}").id]),
                      int(model.jnt_dofadr[model.joint(f"shaker_{a}").id]))
                  for a in (vibration.axes if vibration else ())}
        return cls(joints, vibration)

    def offset(self, axis: str, qpos: jax.Array) -> jax.Array:
        """The platform's displacement (m) along `axis` ('x' or 'z') in `qpos`; 0 if it does not move so."""
        return qpos[self.joints[axis][0]] if axis in self.joints else jnp.zeros(())

    def prescribe(self, d: mjx.Data, freq: jax.Array, phase: jax.Array) -> mjx.Data:
        """d with the platform's position and velocity at d.time (`scenarios.vibration_state`)."""
        pos, vel = scenarios.vibration_state(self.vibration, freq, phase, d.time)
        qadr = np.array([q for q, _ in self.joints.values()])
        vadr = np.array([v for _, v in self.joints.values()])
        return d.replace(qpos=d.qpos.at[qadr].set(pos), qvel=d.qvel.at[vadr].set(vel))


@dataclasses.dataclass(frozen=True)
class Balls:
    """The balls' free joints (the model's last ones: `qpos_adr`, `dof_adr`), geoms and parking poses."""

    impacts: scenarios.ImpactConfig
    qpos_adr: int
    dof_adr: int
    ball_geoms: np.ndarray
    body_geoms: np.ndarray
    trunk_geom: int
    park: np.ndarray  # (count, 7) parked qpos
    gravity: float  # m/s^2, positive
    steps: int  # physics steps per gait step (a launch happens at one of them)

    @classmethod
    def of(cls, model: mujoco.MjModel, impacts: scenarios.ImpactConfig, steps: int) -> "Balls":
        qpos_adr = int(model.jnt_qposadr[model.joint("ball0_free").id])
        dof_adr = int(model.jnt_dofadr[model.joint("ball0_free").id])
        if qpos_adr + 7 * impacts.count != model.nq or dof_adr + 6 * impacts.count != model.nv:
            raise ValueError("the balls' free joints must be the model's last joints")
        return cls(impacts, qpos_adr, dof_adr,
                   np.array([model.geom(f"ball{i}").id for i in range(impacts.count)]),
                   np.array([model.geom(g).id for g in scene.BODY_GEOMS]), model.geom("trunk_collision").id,
                   np.array([list(scene.park_position(i)) + [1.0, 0, 0, 0] for i in range(impacts.count)],
                            np.float32),
                   -float(model.opt.gravity[2]), steps)

    def initial_info(self) -> dict:
        """The balls' info at an episode's start: every ball parked, ball 0 next."""
        cfg = self.impacts
        return {"ball_age": jnp.full(cfg.count, cfg.flight_steps, jnp.int32), "ball_next": jnp.zeros((), jnp.int32)}

    def plan_launch(self, data: mjx.Data, info: dict, key: jax.Array) -> tuple[mjx.Data, dict, tuple]:
        """Parks the balls whose flight is over and draws this gait step's launch.

        Returns data, the ball info at the step's end, and the launch: (flag, physics-step index, ball qpos
        (7,) at its address, ball qvel (6,), ball index)."""
        cfg = self.impacts
        n = cfg.count
        parked = info["ball_age"] >= cfg.flight_steps
        qpos = data.qpos[self.qpos_adr:].reshape(n, 7)
        qvel = data.qvel[self.dof_adr:].reshape(n, 6)
        qpos = jnp.where(parked[:, None], self.park, qpos)
        qvel = jnp.where(parked[:, None], 0.0, qvel)
        data = data.replace(qpos=data.qpos.at[self.qpos_adr:].set(qpos.reshape(-1)),
                            qvel=data.qvel.at[self.dof_adr:].set(qvel.reshape(-1)))
        k_go, k_sub, k_dir, k_speed = jax.random.split(key, 4)
        go = jax.random.uniform(k_go) < cfg.launch_prob
        sub = jax.random.randint(k_sub, (), 0, self.steps)
        direction = jax.random.uniform(k_dir, (), maxval=2 * jnp.pi)
        speed = jax.random.uniform(k_speed, (), minval=cfg.speed[0], maxval=cfg.speed[1])
        pos, vel = scenarios.aim_ball(data.geom_xpos[self.trunk_geom], direction, speed, cfg.launch_distance,
                                      self.gravity)
        ball = info["ball_next"]
        age = jnp.where(go & (jnp.arange(n) == ball), 0, info["ball_age"])
        info = {"ball_age": jnp.minimum(age + 1, cfg.flight_steps), "ball_next": jnp.where(go, (ball + 1) % n, ball)}
        ball_qpos = jnp.concatenate([pos, jnp.array([1.0, 0.0, 0.0, 0.0])])
        ball_qvel = jnp.concatenate([vel, jnp.zeros(3)])
        return data, info, (go, sub, ball_qpos, ball_qvel, ball)

    def inject(self, d: mjx.Data, launch: tuple, i: jax.Array) -> mjx.Data:
        """d with the launched ball placed and thrown if physics step `i` is the launch's."""
        go, sub, ball_qpos, ball_qvel, ball = launch
        now = go & (i == sub)
        qpos = jax.lax.dynamic_update_slice(d.qpos, ball_qpos, (self.qpos_adr + 7 * ball,))
        qvel = jax.lax.dynamic_update_slice(d.qvel, ball_qvel, (self.dof_adr + 6 * ball,))
        return d.replace(qpos=jnp.where(now, qpos, d.qpos), qvel=jnp.where(now, qvel, d.qvel))

    def force_on_robot(self, sys: mjx.Model, d: mjx.Data) -> jax.Array:
        """Total normal contact force (N) of the balls on the robot's body geoms."""
        contact = d._impl.contact
        force, idx = mjx_support.contact_force_dim(sys, d, 3)
        g1, g2 = contact.geom[idx, 0], contact.geom[idx, 1]  # MJX may swap a pair's geoms
        hit = ((jnp.isin(g1, self.ball_geoms) & jnp.isin(g2, self.body_geoms))
               | (jnp.isin(g2, self.ball_geoms) & jnp.isin(g1, self.body_geoms)))
        return jnp.sum(jnp.where(hit, force[:, 0], 0.0))


def simulate(sys: mjx.Model, data: mjx.Data, ctrl: jax.Array, acc_adr: int, shaker: Shaker | None = None,
             vibration: tuple | None = None, balls: Balls | None = None,
             launch: tuple | None = None) -> tuple[mjx.Data, jax.Array, jax.Array]:
    """Steps `sys` once per row of ctrl (N, nu); returns the final data, the (N, 3) accelerometer window and the
    balls' impulse on the robot (N s; 0 without a launch). vibration: (freq, phase) of `shaker`'s signal;
    launch: `balls.plan_launch`'s."""
    if vibration is None and launch is None:
        data, window = step_and_sample(sys, data, ctrl, acc_adr)
        return data, window, jnp.zeros(())

    def disturbed_step(d, xs):
        c, i = xs
        if vibration is not None:
            d = shaker.prescribe(d, *vibration)
        if launch is not None:
            d = balls.inject(d, launch, i)
        d = mjx.step(sys, d.replace(ctrl=c))
        force = balls.force_on_robot(sys, d) if launch is not None else jnp.zeros(())
        return d, (d.sensordata[acc_adr:acc_adr + 3], force)

    data, (window, force) = jax.lax.scan(disturbed_step, data, (ctrl, jnp.arange(len(ctrl))))
    return data, window, jnp.sum(force) * sys.opt.timestep
