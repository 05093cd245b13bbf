"""Open-loop walking of our model with the default ROBOTIS gait (native MuJoCo, and MJX)."""

import json

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from op3mjx import gait, scene, walk

TEN_S = int(round(10.0 / scene.SimConfig().timestep))


def _window(result: walk.WalkResult, steps: int) -> dict:
    """Distance, drift, heading change and tilt over the first `steps` physics steps."""
    traj = result.trajectory[:steps]
    yaw = np.unwrap(np.radians(walk.yaw_deg(traj[:, 3:7])))
    return {
        "distance": traj[-1, 0] - traj[0, 0],
        "drift": np.abs(traj[:, 1]).max(),
        "heading": np.degrees(np.abs(yaw - yaw[0]).max()),
        "tilt": walk.tilt_deg(traj[:, 3:7]).max(),
    }


@pytest.fixture(scope="module")
def minute_walks():
    return {x: walk.walk("flat", 60.0, x) for x in (0.0, 0.01, 0.02, 0.03, 0.04)}


@pytest.mark.parametrize("step_length", [0.0, 0.01, 0.02, 0.03, 0.04])
def test_no_fall_in_a_minute(minute_walks, step_length):
    result = minute_walks[step_length]
    assert not result.fell
    assert result.max_tilt_deg < 15.0


@pytest.mark.parametrize("step_length,min_distance,max_drift", [(0.02, 1.2, 0.15), (0.04, 2.4, 0.5)])
def test_ten_seconds_forward(minute_walks, step_length, min_distance, max_drift):
    w = _window(minute_walks[step_length], TEN_S)
    assert w["distance"] >= min_distance
    assert w["drift"] <= max_drift
    assert w["heading"] <= 10.0
    assert w["tilt"] <= 15.0


def test_zero_step_length_marks_time_in_place(minute_walks):
    w = _window(minute_walks[0.0], TEN_S)
    assert abs(w["distance"]) < 0.2 and w["drift"] < 0.1
    # It really steps: each foot leaves the ground (the sole-site height rises above 2 cm).
    model = scene.build_model("flat")
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    schedule = walk.open_loop_schedule(gait.GaitParams.default(), 1000, model.opt.timestep, 64)
    lift = 0.0
    for ctrl in schedule:
        data.ctrl[:] = ctrl
        mujoco.mj_step(model, data)
        lift = max(lift, data.site("l_sole").xpos[2])
    assert lift > 0.02


def test_walks_at_the_xm430_torque_limit():
    result = walk.walk("flat", 10.0, 0.03, sim=scene.SimConfig(force_limit=4.1))
    assert not result.fell and result.distance_m > 1.5


def test_one_iteration_walks_like_the_converged_solver_with_eulerdamp_off():
    """With explicit damping (eulerdamp off) one Newton iteration walks as straight as 4 / 8 iterations do (10 s
    walks at 0.02, 0.03, 0.04 m steps: one walk's heading is chaotic, their mean is not); with implicit damping
    it veers (18 walks: 7.2 deg mean against 3.1 converged)."""
    def mean_walk(iterations, ls_iterations, eulerdamp):
        sim = scene.SimConfig(iterations=iterations, ls_iterations=ls_iterations, eulerdamp=eulerdamp)
        assert bool(scene.build_model("flat", sim).opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP) != eulerdamp
        walks = [walk.walk("flat", 10.0, length, sim=sim) for length in (0.02, 0.03, 0.04)]
        assert not any(w.fell for w in walks)
        return (np.mean([w.heading_change_deg for w in walks]), np.mean([w.drift_m for w in walks]),
                np.array([w.distance_m for w in walks]))

    (h1, d1, x1), (h4, d4, x4) = mean_walk(1, 4, False), mean_walk(4, 8, False)
    assert h1 <= h4 + 1.5 and d1 <= d4 + 0.03
    np.testing.assert_allclose(x1, x4, atol=0.1)
    assert mean_walk(1, 4, True)[0] > h4 + 1.5


def test_conjugate_gradient_solver_walks_straight_with_three_iterations():
    """SimConfig.solver reaches the model, and CG at 3 iterations keeps the 10 s walk on course."""
    sim = scene.SimConfig(solver="cg", iterations=3)
    assert scene.build_model(scene.get_terrain("flat"), sim).opt.solver == mujoco.mjtSolver.mjSOL_CG
    assert scene.build_model(scene.get_terrain("flat")).opt.solver == mujoco.mjtSolver.mjSOL_NEWTON
    result = walk.walk("flat", 10.0, 0.02, sim=sim)
    assert not result.fell and result.distance_m > 1.2
    assert result.drift_m <= 0.15 and result.heading_change_deg <= 10.0
    with pytest.raises(ValueError, match="newton, cg"):
        scene.SimConfig(solver="pgs")


@pytest.mark.parametrize("angle_deg", [0, 45, 90, 135, 180, 225, 270, 315])
def test_survives_a_velocity_kick(angle_deg):
    """0.3 m/s trunk kick in double support (2.25 s = settle + 3.5 periods: mid-DSP, phase T/2).

    Open loop, a lateral 0.3 m/s kick during single support toward the swing side can topple it
    (measured: 0.2 m/s survives all 8 directions x 12 phases, 0.25 m/s fails 4 of 96)."""
    a = np.radians(angle_deg)
    result = walk.walk("flat", 8.0, 0.02, kick=0.3 * np.array([np.cos(a), np.sin(a), 0.0]), kick_time=2.25)
    assert not result.fell


def test_survives_smaller_kicks_at_any_phase():
    phases = np.linspace(1.95, 2.5, 6)
    falls = [walk.walk("flat", 4.5, 0.02, kick=0.2 * np.array([np.cos(a), np.sin(a), 0.0]), kick_time=t).fell
             for t in phases for a in np.radians([0, 90, 180, 270])]
    assert not any(falls)


def test_crosses_the_paper_staircase_open_loop():
    outcomes = [walk.walk("paper", 15.0, x, start_x=s)
                for x in (0.03, 0.04) for s in (-0.05, 0.0, 0.05, 0.1)]
    crossed = [r.crossed_finish for r in outcomes]
    assert sum(crossed) >= 0.75 * len(crossed), [r.summary() for r in outcomes]
    assert all(r.time_to_finish_s <= 15.0 for r in outcomes if r.crossed_finish)


def test_mjx_matches_native_mujoco():
    """Same gait in MJX: torso trajectories agree over the first second and the walk has the same outcome."""
    model = scene.build_model("flat")
    params = gait.GaitParams.default().replace(x_move=jnp.float32(0.03))
    seconds = 4.0
    steps = int(round(seconds / model.opt.timestep))
    schedule = walk.open_loop_schedule(params, steps, model.opt.timestep, 64)
    native = walk.walk("flat", seconds, 0.03)

    mx = mjx.put_model(model)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    dx = mjx.put_data(model, data)

    @jax.jit
    def rollout(dx, ctrl):
        def body(d, c):
            d = mjx.step(mx, d.replace(ctrl=c))
            return d, d.qpos[:7]
        return jax.lax.scan(body, dx, ctrl)[1]

    traj = np.asarray(rollout(dx, jnp.asarray(schedule)))
    one_s = int(round(1.0 / model.opt.timestep))
    assert np.isfinite(traj).all()
    assert np.abs(traj[:one_s, :3] - native.trajectory[:one_s, :3]).max() < 0.01
    mjx_distance = traj[-1, 0] - traj[0, 0]
    assert traj[:, 2].min() > walk.FALL_RULES.fall_height
    assert abs(mjx_distance - native.distance_m) < 0.25 * native.distance_m


def test_unknown_terrain_names_the_choices():
    with pytest.raises(ValueError, match="flat, paper, paper_x4, paper_x6"):
        walk.walk("stairs", 1.0)


def test_out_of_range_gait_parameter_names_its_limits():
    with pytest.raises(ValueError, match=r"x_move.*limits"):
        walk.walk("flat", 1.0, step_length=0.5)


def test_missing_asset_file_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(scene, "ROBOT_XML", tmp_path / "op3.xml")
    with pytest.raises(FileNotFoundError, match="robot model not found"):
        scene.build_model("flat")


def test_walk_cli_json(capsys):
    assert walk.main(["--terrain", "flat", "--seconds", "2", "--step-length", "0.02", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert {"distance_m", "drift_m", "fell", "max_tilt_deg"} <= summary.keys()
    assert summary["fell"] is False and summary["distance_m"] > 0.1


def test_walk_cli_rejects_unknown_terrain(capsys):
    assert walk.main(["--terrain", "moon", "--seconds", "1"]) == 2
    assert "valid choices" in capsys.readouterr().err


def test_keyframe_is_the_gait_stance():
    model = scene.build_model("flat")
    np.testing.assert_allclose(model.key("stand").ctrl, np.asarray(gait.standing_targets()), atol=1e-4)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    mujoco.mj_kinematics(model, data)
    soles = [data.geom(g).xpos[2] - model.geom(g).size[0] for g in scene.SOLE_GEOMS]
    assert np.abs(soles).max() < 1e-3  # soles flat on the floor
