"""The RL environment: the policy adjusts six gait parameters once per gait step, the state is the
trunk accelerometer window, and the reward follows the study (sections 2-3).

One RL step = one gait step = half the 0.6 s gait period = 128 physics steps of 2.34375 ms. The
gait generator's joint targets for those 128 steps are computed in one vectorised call, then one
`lax.scan` steps MJX and samples the accelerometer (the `imu_acc` sensor at the trunk's IMU site)
after every physics step: the study's 128 (x, y, z) values per step.

Steps begin at the swing apexes P1 = T/4 and P3 = 3T/4, where ROBOTIS's walking module latches new
amplitudes (both feet's x are 0 there, so a new step length causes no jump). `reset` puts the
robot in its stance, holds it for 64 physics steps, then marches in place up to P1 (128 steps in
all), so the first observation is a real window too.

Action mapping: a in [-1, 1]^6 sets each policy parameter as an absolute value, piecewise linear
around the default gait: a = 0 gives the default (so an untrained policy starts from the walking
gait that already works), a = +1 the upper and a = -1 the lower bound of `gait.POLICY_PARAM_BOUNDS`.
Absolute rather than incremental, so the gait parameters are a function of the current action alone
(no hidden integrator state), while still being in the observation, as in the study.

Observation: preprocess(window) ++ the action in force during the window ++ a swing flag (+1 if the next
step starts at P1, -1 at P3), clipped to [-obs_clip, obs_clip]. This is the study's state and it carries
no position or time: the same window can come from any point of the course. `observe_gait_step=True`
appends the episode clock (`gait_step_feature`), which lets a policy time its climb steps on a fixed
course (experiments/oracle_gait_search.py: timed climb steps cross paper_x4, a constant gait does not).
`memory_windows=K` (beyond the paper: a memory, as blind stair climbing needed in Siekmann et al. 2021) puts
the features of the K-1 earlier windows, newest first, after the current ones (zeros before the first).
`proprio=True` (beyond the paper: proprioception at the gait step's end) appends, last, the 20 values of
`op3mjx.proprio`: the gravity direction in the trunk frame (3), the gyro (3, rad/s), the 12 leg joint angles
(rad) and the two feet's contact flags (a sole site within 1 cm of the ground under it). So the order is
features [++ feature_history] ++ previous action ++ swing flag [++ gait step] [++ proprio].

Scenarios (`EnvConfig.scenario`, see `op3mjx.scenarios`; their MJX side in `op3mjx.disturbances`): the
vibrating platform's position and velocity are prescribed before every physics step; balls are parked at the
start of a gait step when their flight is over and launched at a random physics step of it; a turn scenario fixes angle_move (the march in
place of `reset` does not turn). Ground height for fall detection is read from the model (platform geoms
plus the platform's displacement), so randomised platform heights (`op3mjx.randomize`) are followed.
Random draws use `info['rng']`, split once per step when the scenario or IMU noise needs it.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from mujoco import mjx

from op3mjx import course, cpu_linalg, disturbances, gait, preprocess, proprio, scenarios, scene, step_terms
from op3mjx.randomize import RandomizationConfig

cpu_linalg.use_chunked_lapack_on_cpu()  # before any MJX program compiles: jaxlib 0.10's batched LAPACK can hang

ACC_SENSOR = "imu_acc"
WINDOW = 128  # accelerometer samples per gait step
MAX_MEMORY_WINDOWS = 16  # EnvConfig.memory_windows' limit


@dataclasses.dataclass(frozen=True)
class RewardConfig:
    """Scales of the named reward terms (the study's Figure 10: crossing everything scores > 50).

    forward: per m of forward progress of the trunk (the course is 1.35 m: ~54 for all of it).
    lateral: per m of |y| deviation of the trunk from the course's centre line, every step.
    descent: per m the trunk sits below its walking height above the ground under it, every step
      (the study's "descending" penalty, from position).
    acc_std: per m/s^2 of the step window's mean per-axis std of trunk acceleration, every step
      (the study's stability measure, from the accelerometer).
    acc_std_per_m: the same std, per m/s^2 and per m of forward progress that step (0 for a step back), so
      the total over the course does not fall with fewer, faster steps (off by default).
    fall_remaining: once, on failure (fall, non-finite physics or time limit), per m still to go to
      the finish line (the study: "when the robot failed, it obtained the distance ... to the finish").
    success: once, on crossing the finish line (the study's success signal).
    """

    forward: float = 40.0
    lateral: float = 1.0
    descent: float = 20.0
    acc_std: float = 0.02
    acc_std_per_m: float = 0.0
    fall_remaining: float = 40.0
    success: float = 10.0


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Environment settings. Lengths m, angles deg, times in gait steps (0.3 s each)."""

    terrain: str = "paper"
    preprocess: str = "wavelet"
    preprocess_params: tuple[tuple[str, Any], ...] = ()
    step_length: float = 0.03       # x_move at a = 0: the open-loop gait that crosses `paper`
    episode_steps: int = 50         # time limit (15 s), counted as a failure
    start_x_noise: float = 0.05     # start offset uniform in [-noise, noise] along the course
    walking_height: float = 0.235   # trunk origin above the ground while walking
    fall_height: float = 0.15       # trunk origin above the ground under which it has fallen
    fall_tilt_deg: float = 45.0     # trunk tilt beyond which it has fallen
    obs_clip: float = 5.0           # observations are clipped to [-obs_clip, obs_clip]
    observe_gait_step: bool = False  # append the episode clock (see `gait_step_feature`) to the observation
    memory_windows: int = 1         # windows whose features the observation holds (1: the paper's; K: + K-1 earlier)
    proprio: bool = False           # append proprioception at the gait step's end (`op3mjx.proprio`, 20 values)
    reward: RewardConfig = RewardConfig()
    sim: scene.SimConfig = scene.SimConfig()
    scenario: str | scenarios.ScenarioConfig = scenarios.DEFAULT_SCENARIO  # a name in scenarios.SCENARIOS
    randomization: RandomizationConfig | None = None  # IMU noise/bias here; model fields via op3mjx.train
    course: course.CourseConfig | None = None  # a new course every episode (op3mjx.course); None: `terrain`

    def __post_init__(self):
        scene.get_terrain(self.terrain)
        scenario = scenarios.get_scenario(self.scenario)
        if self.course is not None and (scenario.terrain is not None or scenario.vibration is not None
                                        or not scene.get_terrain(self.terrain).platform_heights):
            raise ValueError("course randomisation needs a staircase terrain (its width, margin and friction) and a "
                             f"scenario without its own terrain or vibration, got {self.terrain!r} / {scenario.name!r}")
        if self.preprocess not in preprocess.PREPROCESSINGS:
            raise ValueError(f"unknown preprocessing {self.preprocess!r}; valid: {', '.join(preprocess.PREPROCESSINGS)}")
        if (self.episode_steps < 1 or self.obs_clip <= 0 or not 0 < self.fall_height < self.walking_height
                or not isinstance(self.observe_gait_step, bool) or not isinstance(self.proprio, bool)
                or not (isinstance(self.memory_windows, int) and 1 <= self.memory_windows <= MAX_MEMORY_WINDOWS)):
            raise ValueError(f"invalid EnvConfig: {self}")
        lo, hi = gait.POLICY_PARAM_BOUNDS["x_move"]
        if not lo <= self.step_length <= hi:
            raise ValueError(f"step_length {self.step_length} outside the x_move limits [{lo}, {hi}]")


REWARD_TERMS = ("forward", "lateral", "descent", "acc_std", "fall_remaining", "success_bonus")
METRIC_NAMES = REWARD_TERMS + (
                "distance", "success", "fell", "timeout", "nonfinite",
                "acc_sum_x", "acc_sum_y", "acc_sum_z", "acc_sq_sum_x", "acc_sq_sum_y", "acc_sq_sum_z", "acc_count")
IMPACT_METRIC = "ball_impulse"  # N s of normal contact impulse from balls on the robot (impact scenarios only)


class OP3Env(Env):
    """OP3 gait-parameter control on one terrain (un-batched; wrap with brax's training wrappers)."""

    def __init__(self, config: EnvConfig = EnvConfig()):
        self.config = config
        self.scenario = scenarios.get_scenario(config.scenario)
        self.terrain = scene.get_terrain(self.scenario.terrain or config.terrain)
        if config.course is not None:
            self.terrain = config.course.template(self.terrain)
        self.mj_model = scene.build_model(self.terrain, config.sim, self.scenario.vibration, self.scenario.impacts)
        # on this process's device: mjx's default, jax.devices()[0], is process 0's in a multi-process run
        self.sys = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
        self.preprocessor = preprocess.make_preprocessor(config.preprocess, **dict(config.preprocess_params))
        self.dt = float(self.mj_model.opt.timestep)
        self.default_gait = gait.GaitParams.default().replace(x_move=jnp.float32(config.step_length))
        if self.scenario.turn_angle_deg is not None:
            self.default_gait = self.default_gait.replace(angle_move=jnp.float32(np.deg2rad(self.scenario.turn_angle_deg)))
        if abs(float(self.default_gait.period_time) / 2 - WINDOW * self.dt) > 1e-6:
            raise ValueError("the physics timestep must make one gait step exactly 128 physics steps")
        self._lower, self._upper = (b.astype(np.float32) for b in gait.policy_param_bounds())
        self._default = np.asarray(gait.policy_params(self.default_gait), np.float32)
        key = self.mj_model.key("stand")
        self._stand_qpos = jnp.asarray(key.qpos, jnp.float32)
        self._acc_adr = int(self.mj_model.sensor(ACC_SENSOR).adr[0])
        self._proprio_adr = proprio.StateAddresses.of(self.mj_model)
        m = self.mj_model
        self._platforms = np.array([m.geom(f"platform{i + 2}").id for i in range(len(self.terrain.heights))], np.int32)
        self._slot_half_height = np.asarray(self.mj_model.geom_size[self._platforms, 2], np.float32)
        self.shaker = disturbances.Shaker.of(m, self.scenario.vibration)
        self._imu = config.randomization is not None and (config.randomization.imu_noise_std > 0
                                                          or config.randomization.imu_bias_std > 0)
        self.balls = disturbances.Balls.of(m, self.scenario.impacts, WINDOW) if self.scenario.impacts else None

    # ----- sizes -----
    @property
    def observation_size(self) -> int:
        return observation_size(self.config)

    @property
    def action_size(self) -> int:
        return len(gait.POLICY_PARAM_NAMES)

    @property
    def backend(self) -> str:
        return "mjx"

    # ----- pieces -----
    def action_to_params(self, action: jax.Array) -> gait.GaitParams:
        """(6,) action in [-1, 1] -> GaitParams (absolute, piecewise linear around the defaults)."""
        a = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        values = jnp.where(a >= 0, self._default + a * (self._upper - self._default),
                           self._default + a * (self._default - self._lower))
        return gait.replace_policy_params(self.default_gait, values)

    def ground_height(self, x: jax.Array, qpos: jax.Array | None = None, sys: mjx.Model | None = None) -> jax.Array:
        """Terrain height (m) under the point at course position x (m), from the platform geoms of `sys` (default
        the env's model; so randomised heights and drawn courses count) and, on the vibrating platform, its
        displacement in `qpos`."""
        if qpos is not None:
            x = x - self.shaker.offset("x", qpos)
        edges, tops = self._platform_profile(self.sys if sys is None else sys)
        ground = scene.height_at(edges, tops, x, jnp)
        return ground if qpos is None else ground + self.shaker.offset("z", qpos)

    def _platform_profile(self, sys: mjx.Model) -> tuple[jax.Array, jax.Array]:
        """(edges (n + 1,), tops (n,)) in m of the model's back-to-back platform boxes."""
        pos, size = sys.geom_pos[self._platforms], sys.geom_size[self._platforms]
        edges = jnp.concatenate([pos[:, 0] - size[:, 0], pos[-1:, 0] + size[-1:, 0]])
        return edges, pos[:, 2] + size[:, 2]

    def finish_x(self, sys: mjx.Model | None = None) -> jax.Array:
        """x (m) of the finish line: the terrain's margin after the last platform of `sys` (flat: the terrain's)."""
        if not len(self._platforms):
            return jnp.float32(self.terrain.finish_x)
        return self._platform_profile(self.sys if sys is None else sys)[0][-1] + self.terrain.finish_margin

    def course_model(self, sys: mjx.Model, edges: jax.Array, heights: jax.Array) -> mjx.Model:
        """`sys` with its platforms moved and resized to the course (edges (slots + 1,), heights (slots,), m). A
        randomised platform height scale of `sys` (`op3mjx.randomize`) multiplies the course's heights."""
        p = self._platforms
        heights = heights * sys.geom_size[p, 2] / self._slot_half_height
        half = jnp.maximum(heights, scene.MIN_PLATFORM) / 2
        size = sys.geom_size.at[p, 0].set((edges[1:] - edges[:-1]) / 2).at[p, 2].set(half)
        pos = sys.geom_pos.at[p, 0].set((edges[1:] + edges[:-1]) / 2).at[p, 2].set(heights - half)
        return sys.replace(geom_pos=pos, geom_size=size)

    def _episode_model(self, info: dict) -> mjx.Model:
        """The model this episode runs in: the env's, with the episode's course when courses are drawn."""
        if self.config.course is None:
            return self.sys
        return self.course_model(self.sys, info["course_edges"], info["course_heights"])

    def draw_course(self, info: dict, key: jax.Array) -> dict:
        """info with a new course (`op3mjx.course.draw`) at the env's curriculum level."""
        edges, heights = course.draw(key, self.config.course, info.get("course_level"))
        return {**info, "course_edges": edges, "course_heights": heights}

    @property
    def lifelong_info(self) -> tuple[str, ...]:
        """info keys an auto-reset must not restore from the env's first reset: drawn per episode or kept
        across episodes (`op3mjx.brax_env.training_env`)."""
        if self.config.course is None:
            return ()
        return ("course_edges", "course_heights") + (("course_level",) if self.config.course.levels else ())

    def _simulate(self, sys: mjx.Model, data: mjx.Data, ctrl: jax.Array, vibration: tuple | None = None,
                  launch: tuple | None = None) -> tuple[mjx.Data, jax.Array, jax.Array]:
        """`disturbances.simulate` of MJX model `sys` with this env's sensor, platform and balls: the final data,
        the (128, 3) acc window and the balls' impulse on the robot (N s)."""
        return disturbances.simulate(sys, data, ctrl, self._acc_adr, self.shaker, vibration, self.balls, launch)

    def _sensed(self, window: jax.Array, info: dict, key: jax.Array) -> jax.Array:
        """The accelerometer window as observed: with IMU noise (per sample) and bias (info, drawn at reset)."""
        if not self._imu:
            return window
        noise = self.config.randomization.imu_noise_std * jax.random.normal(key, window.shape)
        return window + info["imu_bias"] + noise

    def proprioception(self, data: mjx.Data, sys: mjx.Model) -> jax.Array:
        """(20,) proprioception of `data` (`op3mjx.proprio`), the ground under the soles from `sys`."""
        return proprio.observe(jnp, self._proprio_adr, data, lambda x: self.ground_height(x, data.qpos, sys))

    def _observe(self, window: jax.Array, action: jax.Array, phase: jax.Array, gait_step: jax.Array,
                 history: jax.Array | None = None, proprioception: jax.Array | None = None) -> jax.Array:
        """preprocess(window) [++ history: the K-1 earlier windows' observed features, (K-1, features), newest
        first] ++ clip(action) ++ swing flag (+1 at P1, -1 at P3) [++ gait_step_feature] [++ proprioception
        (20,)], clipped."""
        swing_flag = jnp.where(phase < 0.5 * self.default_gait.period_time, 1.0, -1.0)
        parts = [self.preprocessor(window)]
        if self.config.memory_windows > 1:
            parts.append(history.reshape(-1))
        parts += [jnp.clip(action, -1.0, 1.0), swing_flag[None]]
        if self.config.observe_gait_step:
            parts.append(gait_step_feature(gait_step, self.config.episode_steps)[None])
        if self.config.proprio:
            parts.append(proprioception)
        obs = jnp.concatenate(parts)
        obs = jnp.where(jnp.isfinite(obs), obs, 0.0)
        return jnp.clip(obs, -self.config.obs_clip, self.config.obs_clip)

    def _observe_into(self, info: dict, window: jax.Array, action: jax.Array, data: mjx.Data,
                      sys: mjx.Model) -> jax.Array:
        """The observation after `window` (sensed first when the IMU is randomised) with `data` at its end in model
        `sys`, and, with memory, info's `feature_history` moved on by it: the features as observed (clipped), as
        `op3mjx.deploy` keeps them."""
        proprioception = self.proprioception(data, sys) if self.config.proprio else None
        obs = self._observe(window, action, info["phase"], info["gait_step"], info.get("feature_history"),
                            proprioception)
        if self.config.memory_windows > 1:
            size = self.preprocessor.output_size
            info["feature_history"] = obs[:size * self.config.memory_windows].reshape(-1, size)[:-1]
        return obs

    # ----- the env API -----
    def reset(self, rng: jax.Array) -> State:
        rng, start_key = jax.random.split(rng)
        start_x = jax.random.uniform(start_key, (), minval=-self.config.start_x_noise, maxval=self.config.start_x_noise)
        qpos = self._stand_qpos.at[0].add(start_x)
        data = mjx.make_data(self.sys).replace(qpos=qpos)
        in_place = self.default_gait.replace(x_move=jnp.float32(0.0), angle_move=jnp.float32(0.0))
        settle = WINDOW // 2
        times = jnp.maximum(jnp.arange(WINDOW) - settle, 0) * self.dt
        extra, vibration = {}, None
        if self.config.course is not None:
            rng, k_course, k_level = jax.random.split(rng, 3)
            levels = self.config.course.levels
            level = {"course_level": jax.random.randint(k_level, (), 0, levels)} if levels else {}
            extra.update(self.draw_course(level, k_course))
        if self.scenario.vibration is not None or self._imu:
            rng, k_vib, k_bias, k_noise = jax.random.split(rng, 4)
        if self.scenario.vibration is not None:
            vibration = scenarios.draw_vibration(self.scenario.vibration, k_vib)
            extra.update(vib_freq=vibration[0], vib_phase=vibration[1])
        if self.balls is not None:
            extra.update(self.balls.initial_info())
        if self._imu:
            extra["imu_bias"] = self.config.randomization.imu_bias_std * jax.random.normal(k_bias, (3,))
        # no mjx.forward first: mjx.step starts with one (a separate forward doubled the reset's compile time)
        sys = self._episode_model(extra)
        data, window, _ = self._simulate(sys, data, gait.joint_targets(in_place, times), vibration)
        phase = jnp.float32(gait.phase_marks(self.default_gait).p1)
        action = jnp.zeros(self.action_size)
        metrics = {name: jnp.zeros(()) for name in self.metric_names}
        info = {"rng": rng, "phase": phase, "gait_step": jnp.zeros((), jnp.int32),
                "gait": gait.policy_params(self.default_gait), "start_x": start_x, "last_x": data.qpos[0],
                "acc_window": window, **extra}
        if earlier := self.config.memory_windows - 1:  # no earlier windows at the start: zeros
            info["feature_history"] = jnp.zeros((earlier, self.preprocessor.output_size))
        obs = self._observe_into(info, self._sensed(window, info, k_noise) if self._imu else window, action, data, sys)
        return State(data, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

    @property
    def metric_names(self) -> tuple[str, ...]:
        """Keys of `state.metrics` (METRIC_NAMES, plus IMPACT_METRIC with balls)."""
        return METRIC_NAMES + ((IMPACT_METRIC,) if self.scenario.impacts is not None else ())

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        params = self.action_to_params(action)
        period = self.default_gait.period_time
        # The episode clock comes from the physics time, which brax's AutoResetWrapper restores with
        # the pipeline state (it leaves `info` as the finished episode left it).
        done_steps = jnp.round((state.pipeline_state.time - WINDOW * self.dt) / (WINDOW * self.dt))
        phase0 = jnp.mod(gait.phase_marks(self.default_gait).p1 + done_steps * 0.5 * period, period)
        last_x = jnp.where(done_steps < 0.5, state.pipeline_state.qpos[0], state.info["last_x"])
        times = jnp.mod(phase0 + jnp.arange(WINDOW) * self.dt, period)
        info, data = dict(state.info), state.pipeline_state
        sys = self._episode_model(info)
        vibration, launch = None, None
        if self.scenario.impacts is not None or self._imu or (cfg.course is not None and cfg.course.levels):
            info["rng"], k_launch, k_noise = jax.random.split(info["rng"], 3)
        if self.scenario.vibration is not None:
            vibration = (info["vib_freq"], info["vib_phase"])
        if self.scenario.impacts is not None:
            data, balls, launch = self.balls.plan_launch(data, info, k_launch)
            info.update(balls)
        data, window, impulse = self._simulate(sys, data, gait.joint_targets(params, times), vibration, launch)

        nonfinite = ~(jnp.isfinite(data.qpos).all() & jnp.isfinite(data.qvel).all() & jnp.isfinite(window).all())
        data = jax.tree.map(lambda new, old: jnp.where(nonfinite, old, new), data, state.pipeline_state)
        window = jnp.where(nonfinite, 0.0, window)

        x, y, z = data.qpos[0], data.qpos[1], data.qpos[2]
        qx, qy = data.qpos[4], data.qpos[5]
        cos_tilt = 1.0 - 2.0 * (qx * qx + qy * qy)
        height = z - self.ground_height(x, data.qpos, sys)
        finish_x = self.finish_x(sys)
        gait_step = done_steps.astype(jnp.int32) + 1
        progress = x - last_x
        flags, terms = step_terms.outcome(jnp, cfg, x=x, y=y, height=height, cos_tilt=cos_tilt, progress=progress,
                                          acc_std_mean=jnp.mean(jnp.std(window, axis=0)), finish_x=finish_x,
                                          nonfinite=nonfinite, gait_step=gait_step)
        fell, success, timeout, failed = (flags[k] for k in ("fell", "success", "timeout", "failed"))
        reward = sum(terms.values())
        done = (failed | success).astype(jnp.float32)
        metrics = {
            **state.metrics,  # keeps keys wrappers added (brax's evaluator adds 'reward')
            **{k: v.astype(jnp.float32) for k, v in terms.items()},
            "distance": progress, "success": success.astype(jnp.float32), "fell": fell.astype(jnp.float32),
            "timeout": timeout.astype(jnp.float32), "nonfinite": nonfinite.astype(jnp.float32),
            "acc_sum_x": window[:, 0].sum(), "acc_sum_y": window[:, 1].sum(), "acc_sum_z": window[:, 2].sum(),
            "acc_sq_sum_x": (window[:, 0] ** 2).sum(), "acc_sq_sum_y": (window[:, 1] ** 2).sum(),
            "acc_sq_sum_z": (window[:, 2] ** 2).sum(),
            "acc_count": jnp.where(nonfinite, 0.0, jnp.float32(WINDOW)),  # a discarded window adds no samples
        }
        if self.scenario.impacts is not None:
            metrics[IMPACT_METRIC] = jnp.where(nonfinite, 0.0, impulse)
        phase = jnp.mod(phase0 + 0.5 * period, period)
        clipped = jnp.clip(jnp.nan_to_num(action), -1.0, 1.0)
        info = {**info, "phase": phase, "gait_step": gait_step, "gait": gait.policy_params(params), "last_x": x,
                "acc_window": window}
        if cfg.course is not None and cfg.course.levels:  # the curriculum moves at the episode's end
            fell_early = failed & (x - info["start_x"] < 0.5 * (finish_x - info["start_x"]))
            level = course.next_level(info["course_level"], success, fell_early, cfg.course.levels,
                                      jax.random.fold_in(k_launch, 1))
            info["course_level"] = jnp.where(done > 0, level, info["course_level"])
        obs = self._observe_into(info, self._sensed(window, info, k_noise) if self._imu else window, clipped,
                                 data, sys)
        return state.replace(pipeline_state=data, obs=obs, reward=jnp.where(jnp.isfinite(reward), reward, 0.0),
                             done=done, metrics=metrics, info=info)


def observation_size(config: EnvConfig) -> int:
    """Length of the observation: K windows' features + previous action (6) + swing flag [+ gait step]
    [+ proprio (20)]."""
    features = preprocess.make_preprocessor(config.preprocess, **dict(config.preprocess_params)).output_size
    return (config.memory_windows * features + len(gait.POLICY_PARAM_NAMES) + 1 + int(config.observe_gait_step)
            + proprio.PROPRIO_SIZE * config.proprio)


def gait_step_feature(gait_step, episode_steps: int):
    """The episode clock as observed with `EnvConfig.observe_gait_step`: 2 k / episode_steps - 1 for the
    k-th gait step about to start (k = 0 right after reset), so -1 at the start and < 1 before the time
    limit. `op3mjx.deploy.Policy` (NumPy only) computes the same from the exported episode_steps."""
    return 2.0 * gait_step / episode_steps - 1.0


def episode_acc_std(metrics: dict[str, jax.Array]) -> jax.Array:
    """(..., 3) std of trunk acceleration (m/s^2) over whole episodes, from their summed metrics."""
    count = jnp.maximum(metrics["acc_count"], 1.0)
    mean = jnp.stack([metrics[f"acc_sum_{a}"] for a in "xyz"], -1) / count[..., None]
    mean_sq = jnp.stack([metrics[f"acc_sq_sum_{a}"] for a in "xyz"], -1) / count[..., None]
    return jnp.sqrt(jnp.maximum(mean_sq - mean ** 2, 0.0))


def make_env(terrain: str = "paper", preprocess_name: str = "wavelet", **overrides: Any) -> OP3Env:
    """OP3Env with the named terrain and preprocessing; other EnvConfig fields as keywords."""
    return OP3Env(EnvConfig(terrain=terrain, preprocess=preprocess_name, **overrides))
