"""Proprioception at a gait step's end (`EnvConfig.proprio`, beyond the paper), written once for both backends.

`OP3Env` (MJX, jax.numpy), `op3mjx.native_episode.run_episode` (native MuJoCo, NumPy) and a robot build the same
PROPRIO_SIZE = 20 vector; `xp` is the array namespace (numpy or jax.numpy). Layout (PROPRIO_NAMES):

  gravity_x/y/z   3   the gravity direction in the trunk (IMU site) frame, a unit vector: (0, 0, -1) upright,
                      from the trunk orientation quaternion (w, x, y, z; trunk to world)
  gyro_x/y/z      3   rad/s, the IMU gyro (`imu_gyro`, IMU site frame)
  <leg joint>    12   rad, the leg joint angles in LEG_JOINT_NAMES order (left hip yaw .. ankle roll, then
                      right), in the model's joint axes and signs (`op3mjx.robot`)
  contact_l/r     2   1 if the sole site (`l_sole` / `r_sole`, the sole's bottom) is less than CONTACT_HEIGHT
                      above the ground under it (`scene.height_at`), else 0

NumPy only (no jax or mujoco imports): `op3mjx.deploy` imports it for the layout.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from op3mjx import robot

LEG_JOINT_NAMES = tuple(robot.JOINT_NAMES[i] for i in robot.LEFT_LEG + robot.RIGHT_LEG)
SOLE_SITES = ("l_sole", "r_sole")
IMU_SITE, GYRO_SENSOR, ROOT_JOINT = "imu", "imu_gyro", "root"
CONTACT_HEIGHT = 0.01  # m: a sole site closer than this to the ground under it is in contact
PROPRIO_NAMES = (("gravity_x", "gravity_y", "gravity_z", "gyro_x", "gyro_y", "gyro_z") + LEG_JOINT_NAMES
                 + ("contact_l", "contact_r"))
PROPRIO_SIZE = len(PROPRIO_NAMES)


def gravity_in_trunk(xp, quat_wxyz):
    """(3,) unit gravity direction in the trunk frame for the trunk's (4,) orientation quaternion (w, x, y, z,
    trunk to world; need not be normalised): R^T (0, 0, -1), the negated last row of R."""
    w, x, y, z = (quat_wxyz[i] for i in range(4))
    down = -xp.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), w * w - x * x - y * y + z * z])
    return down / xp.linalg.norm(down)


def foot_contact(xp, sole_heights_above_ground):
    """(2,) 0/1 contact of the left and right foot from their sole sites' heights above the ground (m)."""
    return (xp.asarray(sole_heights_above_ground) < CONTACT_HEIGHT).astype(xp.float32)


def proprio_features(xp, quat_wxyz, gyro, leg_qpos, sole_heights_above_ground):
    """The (20,) proprio vector (module docstring) from the trunk quaternion (4,), the gyro (3,) rad/s, the leg
    joint angles (12,) rad in LEG_JOINT_NAMES order and the two sole sites' heights above the ground (2,) m."""
    return xp.concatenate([gravity_in_trunk(xp, quat_wxyz), xp.asarray(gyro), xp.asarray(leg_qpos),
                           foot_contact(xp, sole_heights_above_ground)]).astype(xp.float32)


@dataclasses.dataclass(frozen=True)
class StateAddresses:
    """Where the proprio quantities sit in a model's data (mujoco.MjData or mjx.Data; the same model layout)."""

    quat: int                # qpos address of the trunk free joint's quaternion (w, x, y, z)
    gyro: int                # sensordata address of the gyro's 3 values
    legs: np.ndarray         # (12,) qpos addresses of the leg joints, LEG_JOINT_NAMES order
    soles: np.ndarray        # (2,) site ids of SOLE_SITES

    @classmethod
    def of(cls, model) -> "StateAddresses":
        """The addresses in a mujoco.MjModel; ValueError if the IMU site is turned against the trunk (the gravity
        direction and the gyro are then in different frames)."""
        imu = model.site(IMU_SITE)
        root = model.joint(ROOT_JOINT)
        if not np.allclose(imu.quat, [1.0, 0.0, 0.0, 0.0]) or int(imu.bodyid[0]) != int(root.bodyid[0]):
            raise ValueError(f"the {IMU_SITE!r} site must sit unrotated on the trunk body")
        return cls(quat=int(root.qposadr[0]) + 3, gyro=int(model.sensor(GYRO_SENSOR).adr[0]),
                   legs=np.array([model.jnt_qposadr[model.joint(n).id] for n in LEG_JOINT_NAMES], np.int32),
                   soles=np.array([model.site(n).id for n in SOLE_SITES], np.int32))


def observe(xp, addresses: StateAddresses, data, ground_height):
    """The (20,) proprio vector of `data` (mujoco.MjData or mjx.Data after a step); `ground_height(x) -> z` (m)
    is the ground under course positions x (m, shape (2,)), e.g. `scene.height_at` of the course. The gyro and the
    sole sites are as the last physics step's forward pass left them (MuJoCo's and MJX's sensors and kinematics are
    one physics step behind qpos after a step), the orientation and the joint angles from qpos."""
    soles = data.site_xpos[addresses.soles]
    heights = soles[:, 2] - ground_height(soles[:, 0])
    return proprio_features(xp, data.qpos[addresses.quat:addresses.quat + 4],
                            data.sensordata[addresses.gyro:addresses.gyro + 3], data.qpos[addresses.legs], heights)
