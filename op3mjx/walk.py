"""Open-loop walking demo: the default ROBOTIS gait in native MuJoCo, no learning.

    python -m op3mjx.walk --terrain flat --seconds 10 --step-length 0.03 --json [--video out.mp4]

The robot holds its stance for a quarter period, marches in place up to the first swing apex
(P1, where both feet's x are 0, as the walking module latches new amplitudes there), then walks
with the given step length. It prints distance, drift, heading change, max tilt and whether it fell.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from op3mjx import gait, run_io, scene, step_terms
from op3mjx.env import EnvConfig
from op3mjx.typed_config import finite_float

FALL_RULES = EnvConfig()  # the env's fall thresholds (fall_height m, fall_tilt_deg deg), judged as the env does


@dataclasses.dataclass(frozen=True)
class WalkResult:
    """Outcome of one open-loop walk (lengths m, angles deg, time s)."""

    distance_m: float
    drift_m: float
    heading_change_deg: float
    max_tilt_deg: float
    fell: bool
    crossed_finish: bool
    time_to_finish_s: float | None
    seconds: float
    trajectory: np.ndarray = dataclasses.field(repr=False)  # (steps, 7) torso qpos, one row per physics step

    def summary(self) -> dict:
        out = dataclasses.asdict(self)
        out.pop("trajectory")
        return out


def open_loop_schedule(params: gait.GaitParams, num_steps: int, dt: float, settle_steps: int) -> np.ndarray:
    """(num_steps, 20) joint targets: stand for `settle_steps`, march in place until P1, then walk."""
    marks = gait.phase_marks(params)
    times = np.maximum(np.arange(num_steps) - settle_steps, 0) * dt
    walking = times >= float(marks.p1)
    in_place = params.replace(x_move=jnp.zeros_like(params.x_move))

    @jax.jit
    def targets(t, walk):
        return jnp.where(walk[:, None], gait.joint_targets(params, t), gait.joint_targets(in_place, t))

    return np.asarray(targets(jnp.asarray(times, jnp.float32), jnp.asarray(walking)))


def tilt_deg(quat: np.ndarray) -> np.ndarray:
    """Angle (deg) between the trunk's z axis and the world's z axis, for (..., 4) wxyz quaternions."""
    w, x, y, _ = np.moveaxis(quat, -1, 0)
    cos_tilt = 1.0 - 2.0 * (x * x + y * y)
    return np.degrees(np.arccos(np.clip(cos_tilt, -1.0, 1.0)))


def yaw_deg(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = np.moveaxis(quat, -1, 0)
    return np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))




def walk(terrain: str | scene.TerrainConfig = "flat", seconds: float = 10.0, step_length: float = 0.03,
         params: gait.GaitParams | None = None, sim: scene.SimConfig = scene.SimConfig(),
         start_x: float = 0.0, kick: np.ndarray | None = None, kick_time: float = 2.0,
         frame_callback=None) -> WalkResult:
    """Runs the open-loop gait in native MuJoCo and measures the walk.

    kick: optional (3,) trunk velocity change (m/s) applied once at `kick_time` seconds.
    frame_callback(model, data, step): called every physics step (for video capture).
    """
    if seconds <= 0:
        raise ValueError(f"seconds must be > 0, got {seconds}")
    terrain = scene.get_terrain(terrain)
    params = (params or gait.GaitParams.default()).replace(x_move=jnp.float32(step_length))
    gait.validate_gait_params(params)
    model = scene.build_model(terrain, sim)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("stand").id)
    data.qpos[0] += start_x
    mujoco.mj_forward(model, data)

    dt = model.opt.timestep
    settle = int(round(float(params.period_time) / 4 / dt))
    num_steps = int(round(seconds / dt))
    schedule = open_loop_schedule(params, num_steps, dt, settle)
    trajectory = np.empty((num_steps, 7))
    kick_step = int(round(kick_time / dt)) if kick is not None else -1
    for i in range(num_steps):
        data.ctrl[:] = schedule[i]
        if i == kick_step:
            data.qvel[:3] += kick
        mujoco.mj_step(model, data)
        trajectory[i] = data.qpos[:7]
        if frame_callback is not None:
            frame_callback(model, data, i)

    pos, quat = trajectory[:, :3], trajectory[:, 3:7]
    tilts = tilt_deg(quat)
    above_ground = pos[:, 2] - terrain.height_at(pos[:, 0])
    nonfinite = ~np.isfinite(pos).all(axis=1)
    fallen = step_terms.termination(np, FALL_RULES, x=pos[:, 0], height=above_ground, cos_tilt=np.cos(np.radians(tilts)),
                                    finish_x=terrain.finish_x, nonfinite=nonfinite, gait_step=0)["fell"] | nonfinite
    crossed = pos[:, 0] >= terrain.finish_x
    first_cross = int(np.argmax(crossed)) if crossed.any() else None
    fell_before = fallen[: first_cross + 1].any() if first_cross is not None else fallen.any()
    yaw = np.unwrap(np.radians(yaw_deg(quat)))
    return WalkResult(
        distance_m=float(pos[-1, 0] - start_x),
        drift_m=float(np.abs(pos[:, 1]).max()),
        heading_change_deg=float(np.degrees(np.abs(yaw - yaw[0]).max())),
        max_tilt_deg=float(tilts.max()),
        fell=bool(fell_before),
        crossed_finish=first_cross is not None and not fell_before,
        time_to_finish_s=None if first_cross is None else (first_cross + 1) * dt,
        seconds=seconds,
        trajectory=trajectory,
    )


def check_start_x(terrain: scene.TerrainConfig, start_x: float) -> None:
    """ValueError unless the trunk starts on the course's start floor: within `terrain.gap` (m) behind x = 0
    and before the first platform's near edge (the finish line on the flat floor)."""
    end = terrain.platform_edges[0] if terrain.platform_heights else terrain.finish_x
    if not -terrain.gap <= start_x < end:
        raise ValueError(f"--start-x {start_x:g} m is off the course's start: the {terrain.name} course starts "
                         f"in [{-terrain.gap:g}, {end:g}) m")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--terrain", default="flat", help=f"one of: {', '.join(scene.TERRAIN_PRESETS)}")
    parser.add_argument("--seconds", type=finite_float, default=10.0)
    parser.add_argument("--step-length", type=finite_float, default=0.03, help="x_move (m), the ROBOTIS step size")
    parser.add_argument("--start-x", type=finite_float, default=0.0,
                        help="start offset along the course (m), on the start floor before the first platform")
    parser.add_argument("--json", action="store_true", help="print one JSON object on the last line")
    parser.add_argument("--video", default=None, help="save an offscreen-rendered MP4 here")
    args = parser.parse_args(argv)
    try:
        terrain = scene.get_terrain(args.terrain)
        check_start_x(terrain, args.start_x)
        if args.seconds <= 0:
            raise ValueError(f"--seconds must be > 0, got {args.seconds:g}")
        if args.video:
            run_io.check_writable_file(args.video, "--video")
        recorder = None
        if args.video:
            from op3mjx import video
            recorder = video.Recorder(fps=30)
        result = walk(terrain, args.seconds, args.step_length, start_x=args.start_x,
                      sim=scene.SimConfig(body_contacts=True),
                      frame_callback=recorder.callback if recorder else None)
        if recorder:
            recorder.save(args.video)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    summary = result.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:20s} {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
