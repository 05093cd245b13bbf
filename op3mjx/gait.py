"""Walking-pattern generator in the style of ROBOTIS op3_walking_module (OP3_FACTS sections 7, 8).

Pure `jax.numpy`: every function jits and vmaps, with per-robot parameters as a batched `GaitParams`.

Pipeline: `foot_trajectories` (phase time -> sole targets of both feet, section 8.1-8.5), `leg_ik`
(analytic leg IK, section 8.6), `joint_targets` (both legs + the post-IK terms of section 8.7 + a fixed
arm/head pose -> 20 MuJoCo joint targets in `robot.JOINT_NAMES` order).

Differences from the walking module, on purpose:
  * No latching (section 8.8): amplitudes are used as given at every instant. The caller is expected
    to change parameters only at the swing apexes P1 = T/4 and P3 = 3T/4 (`phase_marks`), as the
    module does; the halving of x_move in the first period after a standstill is not modelled.
  * An unreachable foot target does not fail: the hip-ankle distance is clamped just below
    L_t + L_c (see `leg_ik`), so the leg stretches toward the target and the angles stay finite.
  * The module leaves shoulder roll and elbow alone; here they hold `UPPER_BODY_POSE` (arms hanging).
  * No gyro balance feedback and no move_aim_on.
"""

import math
import types

import jax.numpy as jnp
import numpy as np
from flax import struct

from op3mjx import robot

_DEG = math.pi / 180.0

# Defaults: param.yaml of op3_walking_module (OP3_FACTS section 7), converted to SI (m, rad, s).
# The runtime amplitudes x_move, y_move, angle_move default to 0 (standing in place).
_DEFAULTS = types.MappingProxyType({
    "period_time": 0.6,
    "dsp_ratio": 0.2,
    "step_fb_ratio": 0.28,
    "x_move": 0.0,
    "y_move": 0.0,
    "angle_move": 0.0,
    "foot_height": 0.06,
    "swing_right_left": 0.028,
    "swing_top_down": 0.006,
    "x_offset": -0.020,
    "y_offset": 0.015,
    "z_offset": 0.035,
    "roll_offset": 0.0,
    "pitch_offset": 0.0,
    "yaw_offset": 0.0,
    "hip_pitch_offset": 7.0 * _DEG,
    "pelvis_offset": 0.5 * _DEG,
    "arm_swing_gain": 0.2 * _DEG / 1e-3,  # 0.2 deg/mm = 3.49 rad/m
})


@struct.dataclass
class GaitParams:
    """Walking-generator parameters, SI units. Every field is a float32 array of the same batch shape.

    period_time       s    one full cycle = two steps (left swing, then right swing)
    dsp_ratio         -    share of the period in double support
    step_fb_ratio     -    fore-aft body sway amplitude / x_move
    x_move            m    step amplitude forward (body moves 4 x_move per period)
    y_move            m    sideways step amplitude, + = left (2 y_move per period)
    angle_move        rad  turning amplitude, + = left (2 angle_move per period)
    foot_height       m    swing-foot lift above the stance foot (stance foot sits at -H/4)
    swing_right_left  m    lateral body sway amplitude
    swing_top_down    m    vertical body bob amplitude (peak-to-peak 2x)
    x_offset          m    both feet shifted forward (+) of the hip centres
    y_offset          m    extra spacing between the feet (each foot moves out by y_offset/2)
    z_offset          m    feet raised toward the hips, i.e. crouch depth / knee bend
    roll_offset       rad  foot roll, -1/2 on the right foot, +1/2 on the left
    pitch_offset      rad  foot pitch, both feet
    yaw_offset        rad  foot yaw, -1/2 on the right foot, +1/2 on the left
    hip_pitch_offset  rad  forward torso lean, added to the hip-pitch joints after the IK
    pelvis_offset     rad  hip-roll boost of the support leg during single support
    arm_swing_gain    rad/m  shoulder-pitch swing amplitude per m of x_move (negative flips the swing)
    """

    period_time: jnp.ndarray
    dsp_ratio: jnp.ndarray
    step_fb_ratio: jnp.ndarray
    x_move: jnp.ndarray
    y_move: jnp.ndarray
    angle_move: jnp.ndarray
    foot_height: jnp.ndarray
    swing_right_left: jnp.ndarray
    swing_top_down: jnp.ndarray
    x_offset: jnp.ndarray
    y_offset: jnp.ndarray
    z_offset: jnp.ndarray
    roll_offset: jnp.ndarray
    pitch_offset: jnp.ndarray
    yaw_offset: jnp.ndarray
    hip_pitch_offset: jnp.ndarray
    pelvis_offset: jnp.ndarray
    arm_swing_gain: jnp.ndarray

    @classmethod
    def default(cls, batch_shape=()):
        """The yaml defaults, every field of shape `batch_shape`."""
        return cls(**{k: jnp.full(batch_shape, v, jnp.float32) for k, v in _DEFAULTS.items()})


GAIT_PARAM_NAMES = tuple(_DEFAULTS)

# Allowed range of every field, (low, high) inclusive, SI units. The six policy parameters' ranges are
# also the policy's action bounds (POLICY_PARAM_BOUNDS, reasons there).
GAIT_PARAM_LIMITS = types.MappingProxyType({
    "period_time": (0.2, 2.0),  # > 0; a 0.2 s period is already ~25 control cycles and fast for the servos
    "dsp_ratio": (0.0, 0.9),  # 0 <= dsp < 1; each single support lasts (1 - dsp) T / 2 and must not vanish
    "step_fb_ratio": (0.0, 1.0),
    "x_move": (-0.02, 0.06),
    "y_move": (-0.04, 0.04),
    "angle_move": (-20.0 * _DEG, 20.0 * _DEG),  # the soccer demo turns by 5-15 deg
    "foot_height": (0.02, 0.09),
    "swing_right_left": (0.0, 0.05),
    "swing_top_down": (0.0, 0.02),
    "x_offset": (-0.05, 0.05),
    "y_offset": (0.0, 0.04),
    "z_offset": (0.03, 0.06),
    "roll_offset": (-10.0 * _DEG, 10.0 * _DEG),
    "pitch_offset": (-10.0 * _DEG, 10.0 * _DEG),
    "yaw_offset": (-10.0 * _DEG, 10.0 * _DEG),
    "hip_pitch_offset": (0.0, 15.0 * _DEG),
    "pelvis_offset": (0.0, 5.0 * _DEG),  # the code fallback is 3 deg, the yaml 0.5 deg
    "arm_swing_gain": (-30.0, 30.0),  # rad/m; 26.2 rad/m (1.5 deg/mm) is the code fallback
})

POLICY_PARAM_NAMES = (
    "swing_right_left", "foot_height", "z_offset", "x_move", "y_offset", "hip_pitch_offset",
)
"""The six parameters the policy sets (the paper's Table 1), in action order:

swing scale  swing_right_left  [0, 0.05] m       lateral sway; 0 = none, at 0.05 the support sole's
                                                 centre comes under the pelvis midline
step scale   foot_height       [0.02, 0.09] m    swing lift (apex 3H/4 above the z_offset level);
                                                 >= 2 cm to clear small obstacles, 0.09 for steps
step offset  z_offset          [0.03, 0.06] m    crouch. The stance foot drops by H/4, so the low
                                                 end keeps z_offset - H/4 >= 7.5 mm and the stance
                                                 knee bent >= ~25 deg even at H = 0.09; 0.06 is a
                                                 deep crouch (knee ~110 deg at the swing apex)
Vx scale     x_move            [-0.02, 0.06] m   step length; small backward steps for recovery, up
                                                 to 0.06 (0.4 m/s at T = 0.6 s, ~1.5x the demo's max)
Vy scale     y_offset          [0, 0.04] m       extra foot spacing; < 0 makes the inner sole edges
                                                 (0.017 m apart at 0) collide, 0.04 is a wide stance
torso lean   hip_pitch_offset  [0, 15 deg] rad   leaning moves the CoM forward over the leading foot
                                                 (stepping up/down platforms) without changing the
                                                 step timing that the RL step and the 128-sample
                                                 window are locked to (period_time would)

Each bound alone keeps the default gait reachable and inside robot.JOINT_RANGE. Some corners of the
box do not: x_move 0.06 with foot_height 0.09 and z_offset 0.06 asks for ~-75 deg of hip pitch at the
swing apex (KD limit 72 deg; MuJoCo clips ctrl), and maximal sway + step + y_offset at the minimum
crouch stretches the stance leg onto the reach clamp of `leg_ik`.
"""
POLICY_PARAM_BOUNDS = types.MappingProxyType({n: GAIT_PARAM_LIMITS[n] for n in POLICY_PARAM_NAMES})


def policy_param_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lower (6,), upper (6,)) of the policy parameters in POLICY_PARAM_NAMES order, SI, float64."""
    bounds = np.array([POLICY_PARAM_BOUNDS[n] for n in POLICY_PARAM_NAMES])
    return bounds[:, 0], bounds[:, 1]


def validate_gait_params(params):
    """Raise ValueError if any field of `params` (concrete values, any batch shape) is out of range."""
    for name in GAIT_PARAM_NAMES:
        value = np.asarray(getattr(params, name), dtype=np.float64)
        low, high = GAIT_PARAM_LIMITS[name]
        bad = ~((value >= low) & (value <= high))
        if np.any(bad):
            where = f" ({np.count_nonzero(bad)} of {value.size} values)" if value.size > 1 else ""
            raise ValueError(
                f"gait parameter {name} = {float(value[bad].ravel()[0]):.6g}{where} "
                f"is outside its limits [{low}, {high}]"
            )


def policy_params(params):
    """The six policy parameters of `params`, stacked in POLICY_PARAM_NAMES order: (..., 6)."""
    return jnp.stack([getattr(params, n) for n in POLICY_PARAM_NAMES], axis=-1)


def replace_policy_params(params, values):
    """`params` with the six policy parameters set from `values` (..., 6), POLICY_PARAM_NAMES order."""
    values = jnp.asarray(values, jnp.float32)
    return params.replace(**{n: values[..., i] for i, n in enumerate(POLICY_PARAM_NAMES)})


@struct.dataclass
class PhaseMarks:
    """Times (s) within the period [0, T): swing apexes P1 (left) and P3 (right), mid-DSP P2, and the
    single-support windows [l_ssp_start, l_ssp_end] (left foot swings), [r_ssp_start, r_ssp_end]."""

    p1: jnp.ndarray
    p2: jnp.ndarray
    p3: jnp.ndarray
    l_ssp_start: jnp.ndarray
    l_ssp_end: jnp.ndarray
    r_ssp_start: jnp.ndarray
    r_ssp_end: jnp.ndarray


def phase_marks(params):
    """Phase marks of section 8.1 for `params` (same batch shape as its fields)."""
    quarter = params.period_time / 4.0
    dsp = params.dsp_ratio
    return PhaseMarks(
        p1=quarter, p2=2.0 * quarter, p3=3.0 * quarter,
        l_ssp_start=dsp * quarter, l_ssp_end=(2.0 - dsp) * quarter,
        r_ssp_start=(2.0 + dsp) * quarter, r_ssp_end=(4.0 - dsp) * quarter,
    )


def _swing_fractions(params, t):
    """Wrapped phase time, and the fractions tau_l, tau_r in [0, 1] of each foot's single support
    that have passed (0 before the window, 1 after)."""
    t = jnp.mod(t, params.period_time)
    marks = phase_marks(params)
    ssp_time = marks.l_ssp_end - marks.l_ssp_start
    tau_l = jnp.clip((t - marks.l_ssp_start) / ssp_time, 0.0, 1.0)
    tau_r = jnp.clip((t - marks.r_ssp_start) / ssp_time, 0.0, 1.0)
    return t, tau_l, tau_r


@struct.dataclass
class FootTargets:
    """Sole-point targets of both feet relative to each leg's hip centre, torso frame.

    *_pos (..., 3) m; *_rpy (..., 3) rad, roll/pitch/yaw with R = Rz(yaw) Ry(pitch) Rx(roll).
    """

    left_pos: jnp.ndarray
    left_rpy: jnp.ndarray
    right_pos: jnp.ndarray
    right_rpy: jnp.ndarray


def foot_trajectories(params, t):
    """Foot targets at phase time `t` (s; wrapped into [0, T)), sections 8.2-8.5.

    `t` broadcasts against the fields of `params`; the result has their common batch shape.
    """
    t, tau_l, tau_r = _swing_fractions(params, t)
    first_half = t < params.period_time / 2.0
    omega = 2.0 * jnp.pi / params.period_time

    def stepping(amplitude):
        """Left-foot value of a stepping pattern (x, y or yaw), held outside the swing windows.
        First half: -A cos(pi tau_l) (left swings -A -> +A); second half: +A cos(pi tau_r)."""
        return jnp.where(first_half, -amplitude * jnp.cos(jnp.pi * tau_l), amplitude * jnp.cos(jnp.pi * tau_r))

    # Section 8.2 amplitudes and 8.3 body sway (the same offset on both feet).
    y_move_half = params.y_move / 2.0
    angle_move_half = params.angle_move / 2.0
    sway_x = -params.x_move * params.step_fb_ratio * jnp.sin(2.0 * omega * t)
    sway_y = (params.swing_right_left + 0.04 * jnp.abs(y_move_half)) * jnp.sin(omega * t)
    sway_z = params.swing_top_down * (1.0 + jnp.cos(2.0 * omega * t))

    # Section 8.4 stepping of the left foot; the right foot is its negative in x, y and yaw.
    step_x = stepping(params.x_move)
    step_y = stepping(y_move_half) + jnp.abs(y_move_half)
    step_yaw = stepping(angle_move_half) + jnp.abs(angle_move_half)
    quarter_height = params.foot_height / 4.0
    lift_l = quarter_height - 2.0 * quarter_height * jnp.cos(2.0 * jnp.pi * tau_l)
    lift_r = quarter_height - 2.0 * quarter_height * jnp.cos(2.0 * jnp.pi * tau_r)

    # Section 8.5.
    base_x = sway_x + params.x_offset
    base_z = sway_z + params.z_offset - robot.LEG_LENGTH
    half_y_offset = params.y_offset / 2.0
    left_pos = (base_x + step_x, sway_y + step_y + half_y_offset, base_z + lift_l)
    right_pos = (base_x - step_x, sway_y - step_y - half_y_offset, base_z + lift_r)
    half_roll = params.roll_offset / 2.0
    half_yaw = params.yaw_offset / 2.0
    left_rpy = (half_roll, params.pitch_offset, step_yaw + half_yaw)
    right_rpy = (-half_roll, params.pitch_offset, -step_yaw - half_yaw)

    def stack(components):
        return jnp.stack(jnp.broadcast_arrays(*components), axis=-1)

    return FootTargets(
        left_pos=stack(left_pos), left_rpy=stack(left_rpy),
        right_pos=stack(right_pos), right_rpy=stack(right_rpy),
    )


# Leg IK geometry of op3_kinematics_dynamics: the hip-pitch joint sits 0.1 mm ahead of the hip centre
# (where the yaw and roll axes meet), and the knee 0.1 mm ahead of the hip-pitch joint.
_HIP_PITCH_OFFSET_X = 0.0001
_THIGH = math.hypot(robot.THIGH_OFFSET_X, robot.THIGH_LENGTH)
_THIGH_ANGLE = math.atan2(robot.THIGH_OFFSET_X, robot.THIGH_LENGTH)  # delta of section 8.6 step 7
_MAX_REACH = _THIGH + robot.CALF_LENGTH - 1e-6  # hip-pitch joint to ankle centre, clamped (m)
_MIN_REACH = abs(_THIGH - robot.CALF_LENGTH) + 1e-6


def _rot_x(angle):
    c, s, one, zero = jnp.cos(angle), jnp.sin(angle), jnp.ones_like(angle), jnp.zeros_like(angle)
    return jnp.stack([jnp.stack([one, zero, zero], -1), jnp.stack([zero, c, -s], -1),
                      jnp.stack([zero, s, c], -1)], -2)


def _rot_y(angle):
    c, s, one, zero = jnp.cos(angle), jnp.sin(angle), jnp.ones_like(angle), jnp.zeros_like(angle)
    return jnp.stack([jnp.stack([c, zero, s], -1), jnp.stack([zero, one, zero], -1),
                      jnp.stack([-s, zero, c], -1)], -2)


def _rot_z(angle):
    c, s, one, zero = jnp.cos(angle), jnp.sin(angle), jnp.ones_like(angle), jnp.zeros_like(angle)
    return jnp.stack([jnp.stack([c, -s, zero], -1), jnp.stack([s, c, zero], -1),
                      jnp.stack([zero, zero, one], -1)], -2)


def rpy_to_matrix(rpy):
    """Rotation matrices Rz(yaw) Ry(pitch) Rx(roll) for rpy (..., 3) rad -> (..., 3, 3)."""
    return _rot_z(rpy[..., 2]) @ _rot_y(rpy[..., 1]) @ _rot_x(rpy[..., 0])


def _apply(matrix, vector):
    return jnp.einsum("...ij,...j->...i", matrix, vector)


def _apply_transposed(matrix, vector):
    return jnp.einsum("...ji,...j->...i", matrix, vector)


def leg_ik(pos, rpy):
    """Analytic leg IK of op3_kinematics_dynamics (section 8.6), for either leg.

    pos: (..., 3) sole point relative to the hip centre, torso frame (m). rpy: (..., 3) foot
    orientation, R = Rz(yaw) Ry(pitch) Rx(roll) (rad). Returns (..., 6) canonical angles
    (hip yaw, hip roll, hip pitch, knee, ankle pitch, ankle roll), chain
    R = Rz(q1) Rx(q2) Ry(q3 + q4 + q5) Rx(q6); multiply by robot.LEG_SIGN_* for MuJoCo angles.
    The solution is exact for the KD link offsets (hip-pitch joint and knee each 0.1 mm forward) and
    takes the knee-forward branch (q4 >= 0, up to the delta correction). An unreachable target has its
    hip-pitch-to-ankle distance clamped into [|L_t - L_c|, L_t + L_c] minus 1 um, so the leg points
    at the target, fully stretched (or folded), and the angles stay finite.
    """
    pos = jnp.asarray(pos, jnp.float32)
    rot = rpy_to_matrix(jnp.asarray(rpy, jnp.float32))
    ankle = pos + robot.ANKLE_TO_SOLE * rot[..., :, 2]

    hip_from_ankle = -_apply_transposed(rot, ankle)
    ankle_roll = jnp.arctan2(hip_from_ankle[..., 1], hip_from_ankle[..., 2])
    rot_no_roll = rot @ _rot_x(-ankle_roll)
    hip_yaw = jnp.arctan2(-rot_no_roll[..., 0, 1], rot_no_roll[..., 1, 1])

    zero = jnp.zeros_like(hip_yaw)
    pitch_joint = _apply(_rot_z(hip_yaw), jnp.stack([zero + _HIP_PITCH_OFFSET_X, zero, zero], -1))
    reach_vec = ankle - pitch_joint
    reach = jnp.sqrt(jnp.sum(reach_vec**2, axis=-1))
    clamped = jnp.clip(reach, _MIN_REACH, _MAX_REACH)
    reach_vec = reach_vec * (clamped / jnp.maximum(reach, 1e-9))[..., None]
    cos_inner = (_THIGH**2 + robot.CALF_LENGTH**2 - clamped**2) / (2.0 * _THIGH * robot.CALF_LENGTH)
    knee = jnp.pi - jnp.arccos(jnp.clip(cos_inner, -1.0, 1.0))

    w = -_apply_transposed(rot, reach_vec)
    alpha = jnp.arcsin(jnp.clip(_THIGH * jnp.sin(knee) / clamped, -1.0, 1.0))
    sign_z = jnp.where(w[..., 2] >= 0.0, 1.0, -1.0)
    ankle_pitch = -jnp.arctan2(w[..., 0], sign_z * jnp.sqrt(w[..., 1] ** 2 + w[..., 2] ** 2)) - alpha

    hip_rot = _rot_z(-hip_yaw) @ rot_no_roll @ _rot_y(-(knee + ankle_pitch))
    hip_roll = jnp.arctan2(hip_rot[..., 2, 1], hip_rot[..., 1, 1])
    hip_pitch = jnp.arctan2(hip_rot[..., 0, 2], hip_rot[..., 0, 0])

    return jnp.stack([hip_yaw, hip_roll, hip_pitch + _THIGH_ANGLE, knee - _THIGH_ANGLE,
                      ankle_pitch, ankle_roll], axis=-1)


# Fixed arm/head pose (MuJoCo sign, rad): arms lowered ~69 deg from the T-pose so they hang by the
# body, elbows bent 0.3 rad further in the same (frontal) plane, head straight. Shoulder pitch gets
# the module's +-5 deg bias and swing on top (joint_targets).
UPPER_BODY_POSE = types.MappingProxyType({
    "head_pan": 0.0, "head_tilt": 0.0,
    "l_sho_roll": 1.2, "l_el": -0.3,
    "r_sho_roll": -1.2, "r_el": 0.3,
})
_SHOULDER_PITCH_BIAS = 5.0 * _DEG  # r_sho_pitch +5 deg, l_sho_pitch -5 deg: both arms slightly forward


def joint_targets(params, t):
    """MuJoCo joint targets (..., 20) in robot.JOINT_NAMES order at phase time `t` (s).

    Leg IK of `foot_trajectories` with the section 6 signs, then section 8.7: hip_pitch_offset lean,
    pelvis hip-roll boost during single support, shoulder-pitch swing (same-side arm forward for a
    positive arm_swing_gain, as on the real robot; OP3_FACTS 10.6), and the fixed UPPER_BODY_POSE.
    """
    feet = foot_trajectories(params, t)
    left = leg_ik(feet.left_pos, feet.left_rpy)
    right = leg_ik(feet.right_pos, feet.right_rpy)
    t, tau_l, tau_r = _swing_fractions(params, t)

    # Canonical hip-roll boost: full on the support leg, 0.35 of it on the swing leg, legs spread out.
    bump_l = (1.0 - jnp.cos(2.0 * jnp.pi * tau_l)) / 2.0
    bump_r = (1.0 - jnp.cos(2.0 * jnp.pi * tau_r)) / 2.0
    pelvis = params.pelvis_offset
    left_roll_boost = 0.35 * pelvis * bump_l + pelvis * bump_r
    right_roll_boost = -(pelvis * bump_l + 0.35 * pelvis * bump_r)
    # Columns of the canonical leg angles: 1 = hip roll, 2 = hip pitch.
    left = left.at[..., 1].add(left_roll_boost).at[..., 2].add(-params.hip_pitch_offset)
    right = right.at[..., 1].add(right_roll_boost).at[..., 2].add(-params.hip_pitch_offset)
    left = left * robot.LEG_SIGN_LEFT.astype(np.float32)
    right = right * robot.LEG_SIGN_RIGHT.astype(np.float32)

    arm_swing = params.arm_swing_gain * params.x_move * jnp.cos(2.0 * jnp.pi * t / params.period_time)
    batch_shape = left.shape[:-1]
    joints = {name: jnp.full(batch_shape, value, jnp.float32) for name, value in UPPER_BODY_POSE.items()}
    joints["r_sho_pitch"] = jnp.broadcast_to(_SHOULDER_PITCH_BIAS + arm_swing, batch_shape)
    joints["l_sho_pitch"] = jnp.broadcast_to(-_SHOULDER_PITCH_BIAS + arm_swing, batch_shape)
    for i, joint in enumerate(robot.LEG_JOINTS):
        joints["l_" + joint] = left[..., i]
        joints["r_" + joint] = right[..., i]
    return jnp.stack([joints[name] for name in robot.JOINT_NAMES], axis=-1)


def standing_targets(params=None):
    """Joint targets (..., 20) of the walking stance: `params` (default: yaml defaults) with zero
    x/y/angle move, at t = 0 (mid double support). Use it to build a standing keyframe."""
    params = GaitParams.default() if params is None else params
    zero = jnp.zeros_like(params.x_move)
    return joint_targets(params.replace(x_move=zero, y_move=zero, angle_move=zero), zero)
