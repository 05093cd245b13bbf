"""Tests of the walking-pattern generator against OP3_FACTS sections 8-9 and forward kinematics."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from op3mjx import gait, robot, scene

T, DSP = 0.6, 0.2
L_SSP = (DSP * T / 4, (2 - DSP) * T / 4)  # 0.03 .. 0.27 s
R_SSP = ((2 + DSP) * T / 4, (4 - DSP) * T / 4)  # 0.33 .. 0.57 s
TIMES = np.linspace(0.0, T, 1201)[:-1]  # 0.5 ms grid, includes 0.03, 0.15, 0.27, ...


def params(**fields):
    return gait.GaitParams.default().replace(**{k: jnp.float32(v) for k, v in fields.items()})


def feet(p, t=TIMES):
    f = gait.foot_trajectories(p, jnp.asarray(t, jnp.float32))
    return {k: np.asarray(getattr(f, k), np.float64) for k in ("left_pos", "left_rpy", "right_pos", "right_rpy")}


def joints(p, t):
    q = np.asarray(gait.joint_targets(p, jnp.float32(t)), np.float64)
    return {name: q[..., i] for i, name in enumerate(robot.JOINT_NAMES)}


# ----- worked numbers (section 8.9) -----

def test_worked_numbers_at_defaults():
    f = feet(gait.GaitParams.default(), 0.0)
    np.testing.assert_allclose(f["right_pos"], [-0.020, -0.0075, -0.21865], atol=1e-6)
    np.testing.assert_allclose(f["left_pos"], [-0.020, 0.0075, -0.21865], atol=1e-6)
    q = {k: math.degrees(v) for k, v in joints(gait.GaitParams.default(), 0.0).items()}
    expected_right = {"hip_yaw": 0.0, "hip_roll": 2.28, "hip_pitch": 31.49, "knee": -61.27,
                      "ank_pitch": -36.78, "ank_roll": 2.28}
    for joint, value in expected_right.items():
        assert q["r_" + joint] == pytest.approx(value, abs=0.05), joint
        assert q["l_" + joint] == pytest.approx(-value, abs=0.05), joint


# ----- trajectories (section 9) -----

def test_swing_foot_height_and_stance_level():
    f = feet(params(foot_height=0.06, swing_top_down=0.0, z_offset=0.0))
    lift_l = f["left_pos"][:, 2] + robot.LEG_LENGTH
    lift_r = f["right_pos"][:, 2] + robot.LEG_LENGTH
    assert lift_l.max() == pytest.approx(0.045, abs=1e-6)
    assert lift_l.min() == pytest.approx(-0.015, abs=1e-6)
    assert lift_l[np.argmin(np.abs(TIMES - T / 4))] == pytest.approx(0.045, abs=1e-6)  # apex at P1
    assert lift_r[np.argmin(np.abs(TIMES - 3 * T / 4))] == pytest.approx(0.045, abs=1e-6)  # apex at P3
    outside_l = (TIMES <= L_SSP[0]) | (TIMES >= L_SSP[1])
    outside_r = (TIMES <= R_SSP[0]) | (TIMES >= R_SSP[1])
    np.testing.assert_allclose(lift_l[outside_l], -0.015, atol=1e-6)
    np.testing.assert_allclose(lift_r[outside_r], -0.015, atol=1e-6)
    assert np.all(lift_l[~outside_l] > -0.015) and np.all(lift_r[~outside_r] > -0.015)


def test_step_x_goes_minus_x_to_plus_x_and_is_held():
    x_move = 0.04
    f = feet(params(x_move=x_move, step_fb_ratio=0.0, x_offset=0.0))
    x_l = f["left_pos"][:, 0]
    assert x_l.min() == pytest.approx(-x_move, abs=1e-6) and x_l.max() == pytest.approx(x_move, abs=1e-6)
    swing_l = (TIMES >= L_SSP[0]) & (TIMES <= L_SSP[1])
    swing_r = (TIMES >= R_SSP[0]) & (TIMES <= R_SSP[1])
    assert np.all(np.diff(x_l[swing_l]) > 0)  # left foot swings forward during L-SSP
    assert np.all(np.diff(x_l[swing_r]) < 0)  # and slides back while it supports
    np.testing.assert_allclose(x_l[(TIMES >= L_SSP[1]) & (TIMES <= R_SSP[0])], x_move, atol=1e-6)
    np.testing.assert_allclose(x_l[(TIMES <= L_SSP[0]) | (TIMES >= R_SSP[1])], -x_move, atol=1e-6)
    assert x_l[np.argmin(np.abs(TIMES - T / 4))] == pytest.approx(0.0, abs=1e-6)  # x = 0 at the apex


def test_body_sway_lateral_and_vertical():
    f = feet(params(swing_right_left=0.028, swing_top_down=0.006, foot_height=0.0, z_offset=0.0, y_offset=0.0))
    for side in ("left_pos", "right_pos"):
        np.testing.assert_allclose(f[side][:, 1], 0.028 * np.sin(2 * np.pi * TIMES / T), atol=1e-6)
        z_sway = f[side][:, 2] + robot.LEG_LENGTH
        assert z_sway.min() == pytest.approx(0.0, abs=1e-6) and z_sway.max() == pytest.approx(0.012, abs=1e-6)
        assert z_sway[0] == pytest.approx(0.012, abs=1e-6)
        assert z_sway[np.argmin(np.abs(TIMES - T / 4))] == pytest.approx(0.0, abs=1e-6)
    assert f["left_pos"][np.argmin(np.abs(TIMES - T / 4)), 1] == pytest.approx(0.028, abs=1e-6)


def test_sideways_step_never_crosses_inward():
    f = feet(params(y_move=0.02, y_offset=0.0))
    step_l = (f["left_pos"][:, 1] - f["right_pos"][:, 1]) / 2  # removes the common sway
    assert step_l.min() == pytest.approx(0.0, abs=1e-6) and step_l.max() == pytest.approx(0.02, abs=1e-6)
    assert step_l[0] == pytest.approx(0.0, abs=1e-6)
    assert step_l[np.argmin(np.abs(TIMES - T / 2))] == pytest.approx(0.02, abs=1e-6)


def test_right_foot_mirrors_left_around_the_common_sway():
    rng = np.random.default_rng(0)
    for _ in range(5):
        p = params(x_move=rng.uniform(-0.02, 0.06), y_move=rng.uniform(-0.04, 0.04),
                   angle_move=rng.uniform(-0.3, 0.3), step_fb_ratio=rng.uniform(0, 1),
                   swing_right_left=rng.uniform(0, 0.05), x_offset=rng.uniform(-0.05, 0.05),
                   y_offset=rng.uniform(0, 0.04), roll_offset=0.1, yaw_offset=0.1, pitch_offset=0.05)
        f = feet(p)
        x_sway = -float(p.x_move * p.step_fb_ratio) * np.sin(4 * np.pi * TIMES / T)
        y_sway = (float(p.swing_right_left) + 0.02 * abs(float(p.y_move))) * np.sin(2 * np.pi * TIMES / T)
        np.testing.assert_allclose(f["left_pos"][:, 0] + f["right_pos"][:, 0], 2 * (x_sway + float(p.x_offset)), atol=1e-6)
        np.testing.assert_allclose(f["left_pos"][:, 1] + f["right_pos"][:, 1], 2 * y_sway, atol=1e-6)
        np.testing.assert_allclose(f["left_rpy"][:, 2] + f["right_rpy"][:, 2], 0.0, atol=1e-6)
        np.testing.assert_allclose(f["left_rpy"][:, 0], 0.05, atol=1e-6)
        np.testing.assert_allclose(f["right_rpy"][:, 0], -0.05, atol=1e-6)
        np.testing.assert_allclose(f["right_rpy"][:, 1], 0.05, atol=1e-6)


def test_phase_marks():
    m = gait.phase_marks(gait.GaitParams.default())
    got = [float(getattr(m, k)) for k in ("p1", "p2", "p3", "l_ssp_start", "l_ssp_end", "r_ssp_start", "r_ssp_end")]
    np.testing.assert_allclose(got, [0.15, 0.3, 0.45, *L_SSP, *R_SSP], atol=1e-6)


# ----- leg IK against forward kinematics of the canonical chain (KD link offsets) -----

def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def leg_fk(q):
    """Sole position (relative to the hip centre) and rotation for canonical angles q (6,)."""
    hip = _rz(q[0]) @ _rx(q[1])
    pitch_joint = hip @ np.array([0.0001, 0.0, 0.0])
    thigh = hip @ _ry(q[2])
    knee = pitch_joint + thigh @ np.array([robot.THIGH_OFFSET_X, 0.0, -robot.THIGH_LENGTH])
    calf = thigh @ _ry(q[3])
    ankle = knee + calf @ np.array([0.0, 0.0, -robot.CALF_LENGTH])
    foot = calf @ _ry(q[4]) @ _rx(q[5])
    return ankle + foot @ np.array([0.0, 0.0, -robot.ANKLE_TO_SOLE]), foot


def matrix_to_rpy(m):
    return np.array([math.atan2(m[2, 1], m[2, 2]), math.asin(-m[2, 0]), math.atan2(m[1, 0], m[0, 0])])


def rotation_angle(a, b):
    return math.acos(np.clip((np.trace(a.T @ b) - 1) / 2, -1.0, 1.0))


def random_leg_angles(rng, n):
    """Canonical angles of random walking-like leg poses: knee bent 0.3-2 rad, calf within 1.2 rad of
    vertical, foot pitch within +-0.6 rad (the foot stays well below the hip)."""
    q = rng.uniform([-0.5, -0.4, -1.2, 0.3, 0.0, -0.4], [0.5, 0.4, 0.3, 2.0, 0.0, 0.4], size=(10 * n, 6))
    q = q[np.abs(q[:, 2] + q[:, 3]) < 1.2][:n]
    assert len(q) == n
    q[:, 4] = rng.uniform(-0.6, 0.6, size=n) - q[:, 2] - q[:, 3]
    return q


def test_leg_ik_round_trips_through_forward_kinematics():
    q_true = random_leg_angles(np.random.default_rng(1), 200)
    poses = [leg_fk(q) for q in q_true]
    pos = np.array([p for p, _ in poses])
    rpy = np.array([matrix_to_rpy(r) for _, r in poses])
    q_ik = np.asarray(jax.jit(gait.leg_ik)(pos, rpy), np.float64)
    assert q_ik.shape == (200, 6)
    for q, (p_target, r_target) in zip(q_ik, poses):
        p_got, r_got = leg_fk(q)
        assert np.linalg.norm(p_got - p_target) < 1e-4
        assert rotation_angle(r_got, r_target) < 1e-3
    np.testing.assert_allclose(q_ik, q_true, atol=1e-3)  # the knee-forward branch is the one sampled


def test_leg_ik_unreachable_targets_stay_finite():
    pos = np.array([[0.0, 0.0, -0.40], [0.2, 0.1, -0.2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0305]])
    q = np.asarray(gait.leg_ik(pos, np.zeros_like(pos)))
    assert np.all(np.isfinite(q))
    # Straight down and out of reach: the leg stretches straight (knee ~ 0) toward the target.
    np.testing.assert_allclose(q[0], 0.0, atol=1e-2)
    p_got, _ = leg_fk(q[0])
    assert p_got[2] == pytest.approx(-robot.LEG_LENGTH, abs=1e-4)


# ----- joint targets (section 8.7) -----

def test_hip_pitch_offset_leans_both_legs():
    base = joints(params(hip_pitch_offset=0.0), 0.1)
    lean = joints(params(hip_pitch_offset=0.2), 0.1)
    for name in robot.JOINT_NAMES:
        expected = {"r_hip_pitch": 0.2, "l_hip_pitch": -0.2}.get(name, 0.0)
        assert lean[name] - base[name] == pytest.approx(expected, abs=1e-5), name


def test_pelvis_offset_boosts_hip_roll_only_in_single_support():
    p_off, p_on = params(pelvis_offset=0.0), params(pelvis_offset=0.05)
    apex_l = {k: joints(p_on, T / 4)[k] - joints(p_off, T / 4)[k] for k in ("r_hip_roll", "l_hip_roll")}
    apex_r = {k: joints(p_on, 3 * T / 4)[k] - joints(p_off, 3 * T / 4)[k] for k in ("r_hip_roll", "l_hip_roll")}
    # MuJoCo hip_roll + moves the foot toward -y: legs spread with + on the right, - on the left.
    assert apex_l["r_hip_roll"] == pytest.approx(0.05, abs=1e-5)
    assert apex_l["l_hip_roll"] == pytest.approx(-0.35 * 0.05, abs=1e-5)
    assert apex_r["l_hip_roll"] == pytest.approx(-0.05, abs=1e-5)
    assert apex_r["r_hip_roll"] == pytest.approx(0.35 * 0.05, abs=1e-5)
    for t in (0.0, 0.01, T / 2, R_SSP[1] + 0.01):
        assert joints(p_on, t)["r_hip_roll"] == pytest.approx(joints(p_off, t)["r_hip_roll"], abs=1e-6)


def test_arm_swing_and_fixed_arm_pose():
    p = params(x_move=0.04)  # gain 0.2 deg/mm -> 8 deg of swing
    at_0, at_half = joints(p, 0.0), joints(p, T / 2)
    assert math.degrees(at_0["r_sho_pitch"]) == pytest.approx(13.0, abs=1e-3)
    assert math.degrees(at_0["l_sho_pitch"]) == pytest.approx(3.0, abs=1e-3)
    assert math.degrees(at_half["r_sho_pitch"]) == pytest.approx(-3.0, abs=1e-3)
    assert math.degrees(at_half["l_sho_pitch"]) == pytest.approx(-13.0, abs=1e-3)
    for name, value in gait.UPPER_BODY_POSE.items():
        assert at_0[name] == pytest.approx(value) and at_half[name] == pytest.approx(value)


def test_standing_targets_ignore_move_amplitudes():
    standing = np.asarray(gait.standing_targets())
    np.testing.assert_allclose(standing, np.asarray(gait.joint_targets(gait.GaitParams.default(), 0.0)))
    np.testing.assert_allclose(np.asarray(gait.standing_targets(params(x_move=0.05, y_move=0.02))), standing, atol=1e-6)


@pytest.mark.parametrize("x_move", [-0.02, 0.0, 0.04, 0.06])
def test_default_gait_stays_inside_joint_ranges(x_move):
    q = np.asarray(gait.joint_targets(params(x_move=x_move), jnp.asarray(TIMES, jnp.float32)))
    low = np.array([robot.JOINT_RANGE[n][0] for n in robot.JOINT_NAMES])
    high = np.array([robot.JOINT_RANGE[n][1] for n in robot.JOINT_NAMES])
    assert q.shape == (len(TIMES), robot.NUM_JOINTS)
    assert np.all((q >= low) & (q <= high))


# ----- batching and validation -----

def random_params(rng, n):
    fields = {name: rng.uniform(*gait.GAIT_PARAM_LIMITS[name], size=n) for name in gait.GAIT_PARAM_NAMES}
    return gait.GaitParams(**{k: jnp.asarray(v, jnp.float32) for k, v in fields.items()})


def test_jit_vmap_over_a_batch_of_random_params():
    rng = np.random.default_rng(2)
    p = random_params(rng, 1024)
    gait.validate_gait_params(p)
    t = jnp.asarray(rng.uniform(0.0, 1.0, 1024) * np.asarray(p.period_time), jnp.float32)
    q = jax.jit(jax.vmap(gait.joint_targets))(p, t)
    assert q.shape == (1024, robot.NUM_JOINTS) and q.dtype == jnp.float32
    assert bool(jnp.all(jnp.isfinite(q)))
    np.testing.assert_allclose(np.asarray(gait.joint_targets(p, t)), np.asarray(q), atol=1e-5)


def test_policy_params_round_trip():
    values = np.array([[0.01, 0.05, 0.04, 0.03, 0.02, 0.1]] * 3, np.float32)
    p = gait.replace_policy_params(gait.GaitParams.default((3,)), values)
    np.testing.assert_allclose(np.asarray(gait.policy_params(p)), values)
    assert float(p.x_move[0]) == pytest.approx(0.03)
    for name in gait.POLICY_PARAM_NAMES:
        low, high = gait.POLICY_PARAM_BOUNDS[name]
        assert low < high and low <= gait._DEFAULTS[name] <= high


def test_validate_accepts_defaults_and_names_the_bad_parameter():
    gait.validate_gait_params(gait.GaitParams.default((4,)))
    for name, value in [("period_time", 0.0), ("dsp_ratio", 1.0), ("foot_height", 0.2),
                        ("x_move", -0.1), ("z_offset", float("nan"))]:
        low, high = gait.GAIT_PARAM_LIMITS[name]
        with pytest.raises(ValueError, match=rf"{name} = .* \[{low}, {high}\]"):
            gait.validate_gait_params(params(**{name: value}))
    batch = gait.GaitParams.default((8,))
    with pytest.raises(ValueError, match="hip_pitch_offset"):
        gait.validate_gait_params(batch.replace(hip_pitch_offset=batch.hip_pitch_offset.at[5].set(0.5)))


# ----- against MuJoCo forward kinematics of our model -----

def test_ik_matches_mujoco_model_kinematics():
    mujoco = pytest.importorskip("mujoco")
    model = mujoco.MjModel.from_xml_path(str(scene.ROBOT_XML))
    data = mujoco.MjData(model)
    names = [model.joint(j).name for j in range(1, model.njnt)]
    assert tuple(names) == robot.JOINT_NAMES
    site = {s: model.site(s).id for s in ("torso", "l_sole", "r_sole")}
    hip_centre = {"l_sole": robot.HIP_CENTRE_LEFT, "r_sole": robot.HIP_CENTRE_RIGHT}

    def sole_poses(qpos_joints):
        data.qpos[:] = 0.0
        data.qpos[3] = 1.0
        data.qpos[7:] = qpos_joints
        mujoco.mj_kinematics(model, data)
        r_torso = data.site_xmat[site["torso"]].reshape(3, 3)
        out = {}
        for s in ("l_sole", "r_sole"):
            pos = r_torso.T @ (data.site_xpos[site[s]] - data.site_xpos[site["torso"]]) - hip_centre[s]
            out[s] = (pos, r_torso.T @ data.site_xmat[site[s]].reshape(3, 3))
        return out

    # Random reachable foot poses through leg_ik and the section 6 signs.
    rng = np.random.default_rng(3)
    q_l, q_r = random_leg_angles(rng, 50), random_leg_angles(rng, 50)
    for ql, qr in zip(q_l, q_r):
        targets = {"l_sole": leg_fk(ql), "r_sole": leg_fk(qr)}
        qpos = np.zeros(robot.NUM_JOINTS)
        for s, idx, sign in (("l_sole", robot.LEFT_LEG, robot.LEG_SIGN_LEFT),
                             ("r_sole", robot.RIGHT_LEG, robot.LEG_SIGN_RIGHT)):
            pos, rot = targets[s]
            qpos[list(idx)] = np.asarray(gait.leg_ik(pos, matrix_to_rpy(rot))) * sign
        got = sole_poses(qpos)
        for s in targets:
            assert np.linalg.norm(got[s][0] - targets[s][0]) < 1e-3, s
            assert rotation_angle(got[s][1], targets[s][1]) < math.radians(1.0), s

    # joint_targets along a walking cycle (no post-IK lean or pelvis terms) land on foot_trajectories.
    for x_move, y_move, angle in [(0.0, 0.0, 0.0), (0.04, 0.0, 0.0), (0.02, 0.02, 0.2)]:
        p = params(x_move=x_move, y_move=y_move, angle_move=angle, hip_pitch_offset=0.0, pelvis_offset=0.0)
        for t in np.linspace(0.0, T, 13)[:-1]:
            got = sole_poses(np.asarray(gait.joint_targets(p, t), np.float64))
            f = feet(p, t)
            for s, side in (("l_sole", "left"), ("r_sole", "right")):
                assert np.linalg.norm(got[s][0] - f[side + "_pos"]) < 1e-3, (s, t)
                rot = _rz(f[side + "_rpy"][2]) @ _ry(f[side + "_rpy"][1]) @ _rx(f[side + "_rpy"][0])
                assert rotation_angle(got[s][1], rot) < math.radians(1.0), (s, t)
