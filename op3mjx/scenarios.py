"""Robustness scenarios: a vibrating floor, balls thrown at the robot, fixed-angle turning, and their mixes.

A scenario is a frozen `ScenarioConfig`; `SCENARIOS` holds the named ones and `get_scenario(name)` looks
them up (unknown names raise ValueError listing the valid ones). `EnvConfig.scenario` selects one by name
(default `staircase`: the training setup, no disturbance), so does `--scenario` of `op3mjx.evaluate`,
`experiments.sweep` and `experiments.robustness`. Every disturbance is real physics in MJX, drawn per env:

vibrating floor (`VibrationConfig`): the terrain (a 0.1 m thick floor box plus the staircase platforms on
  it) is one body on slide joints (z, and x/y when `amplitude_xy > 0`) whose position AND velocity are
  prescribed before every physics step from a band-limited random signal, so the contact solver sees the
  moving floor's velocity and pushes the soles for real (a mocap body would only push by penetration).
  Per axis the signal is a sum of `components` sinusoids with frequencies uniform in `band_hz` and
  uniform phases, drawn per env at reset (`info['vib_freq']`, `info['vib_phase']`), scaled so that its
  RMS displacement is `amplitude_*` (m), and faded in over the first `fade_in` s (smoothstep) so the
  robot's first contact is not a jolt. The body has gravity compensation and a large mass, so between
  prescriptions it barely moves.
impacts (`ImpactConfig`): `count` free-joint spheres parked 5 m up, far behind the course. At every gait
  step, with probability `launch_prob`, the next ball (round robin) is launched at a random physics step
  of that gait step from `launch_distance` (m, horizontal) around the trunk in a uniform random
  direction, at trunk height, on the ballistic path that reaches the trunk after distance / speed s
  (speed uniform in `speed`, m/s; the vertical component corrects for gravity). A ball is re-parked
  `flight_steps` gait steps after its launch (it flew past or fell and rolled away). Only ball-robot
  (trunk, head, knees) and ball-floor contact pairs exist, so MJX cost stays low; the env reports the
  impulse the balls deliver to the robot (`metrics['ball_impulse']`, N s).
turning (`turn_angle_deg`): the gait's `angle_move` is held at this value (deg, + = left) while the
  policy's six actions act as before (the paper's section 4.4); the observation is unchanged, so a policy
  trained on the staircase can be evaluated on every scenario.

Defaults: the material available to us describes the paper's robustness tests only qualitatively (a
vibrating floor; "many spheres with different speeds surrounded the robot"; turning left and right on
them, Figures 23-26), so the numbers are ours: 3 mm RMS vertical vibration in 1-5 Hz (~0.5-3 m/s^2 floor
acceleration), 0.1 kg balls of 3 cm radius at 1-3 m/s from 0.6 m, launched on half of the gait steps,
and a 5 deg turning amplitude (the ROBOTIS soccer demo turns by 5-15 deg). Scenarios without their own
terrain use the env's; the disturbance ones walk on the flat floor, as in the paper.
"""

from __future__ import annotations

import dataclasses
import math
import types
from typing import Mapping

import jax
import jax.numpy as jnp

from op3mjx import gait, scene


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise ValueError(what)


@dataclasses.dataclass(frozen=True)
class VibrationConfig:
    """The vibrating floor. Amplitudes are RMS displacements (m); band in Hz; fade_in in s."""

    amplitude_z: float = 0.003
    amplitude_xy: float = 0.0   # each of x and y; 0 = vertical only (no horizontal joints)
    band_hz: tuple[float, float] = (1.0, 5.0)
    components: int = 4         # sinusoids per axis
    fade_in: float = 0.3        # s: the reset (stance + march in place) lasts 0.3 s
    mass: float = 1000.0        # kg: a heavy platform, the robot's 3.1 kg hardly moves it

    def __post_init__(self):
        _check(self.amplitude_z >= 0 and self.amplitude_xy >= 0,
               f"vibration amplitudes must be >= 0 m, got z {self.amplitude_z}, xy {self.amplitude_xy}")
        _check(self.amplitude_z > 0 or self.amplitude_xy > 0, "vibration needs a positive amplitude (z or xy)")
        lo, hi = self.band_hz
        _check(0 < lo <= hi <= 50.0, f"vibration band_hz must satisfy 0 < low <= high <= 50 Hz, got {self.band_hz}")
        _check(self.components >= 1, f"vibration components must be >= 1, got {self.components}")
        _check(self.fade_in >= 0 and self.mass > 0, "vibration fade_in must be >= 0 s and mass > 0 kg")

    @property
    def axes(self) -> tuple[str, ...]:
        """Driven axes, in joint order."""
        return ("x", "y", "z") if self.amplitude_xy > 0 else ("z",)

    @property
    def amplitudes(self) -> tuple[float, ...]:
        """RMS amplitude (m) of each driven axis."""
        return tuple(self.amplitude_z if a == "z" else self.amplitude_xy for a in self.axes)


@dataclasses.dataclass(frozen=True)
class ImpactConfig:
    """Balls thrown at the robot. Mass kg, radius m, speed m/s, distance m, flight in gait steps."""

    count: int = 3
    mass: float = 0.1
    radius: float = 0.03
    speed: tuple[float, float] = (1.0, 3.0)
    launch_distance: float = 0.6
    launch_prob: float = 0.5     # per gait step
    flight_steps: int = 3        # gait steps (0.3 s each) from launch to re-parking

    def __post_init__(self):
        _check(self.count >= 1, f"impacts count must be >= 1, got {self.count}")
        _check(self.mass > 0, f"ball mass must be > 0 kg, got {self.mass}")
        _check(self.radius > 0, f"ball radius must be > 0 m, got {self.radius}")
        lo, hi = self.speed
        _check(0 < lo <= hi, f"ball speed range must satisfy 0 < low <= high (m/s), got {self.speed}")
        _check(self.launch_distance > self.radius + 0.2,
               f"launch_distance must clear the robot (> radius + 0.2 m), got {self.launch_distance}")
        _check(0 <= self.launch_prob <= 1, f"launch_prob must be in [0, 1], got {self.launch_prob}")
        _check(self.flight_steps >= 1, f"flight_steps must be >= 1, got {self.flight_steps}")


@dataclasses.dataclass(frozen=True)
class ScenarioConfig:
    """One scenario. terrain: a terrain preset name, None = the env's terrain."""

    name: str
    description: str = ""
    terrain: str | None = None
    vibration: VibrationConfig | None = None
    impacts: ImpactConfig | None = None
    turn_angle_deg: float | None = None  # fixed angle_move (deg, + = left); None = the gait's default (0)

    def __post_init__(self):
        _check(bool(self.name), "a scenario needs a name")
        if self.terrain is not None:
            scene.get_terrain(self.terrain)
        if self.turn_angle_deg is not None:
            lo, hi = (math.degrees(v) for v in gait.GAIT_PARAM_LIMITS["angle_move"])
            _check(lo <= self.turn_angle_deg <= hi,
                   f"scenario {self.name!r}: turn_angle_deg {self.turn_angle_deg} outside [{lo:g}, {hi:g}] deg")


def _scenarios() -> dict[str, ScenarioConfig]:
    vib, imp = VibrationConfig(), ImpactConfig()
    out = [
        ScenarioConfig("staircase", "the training setup: the env's terrain, no disturbance"),
        ScenarioConfig("flat", "flat floor, no disturbance", terrain="flat"),
        ScenarioConfig("vibrating", "flat floor vibrating vertically (3 mm RMS, 1-5 Hz)", "flat", vibration=vib),
        ScenarioConfig("vibrating_xyz", "flat floor vibrating in x, y (2 mm RMS) and z (3 mm RMS), 1-5 Hz", "flat",
                       vibration=VibrationConfig(amplitude_xy=0.002)),
        ScenarioConfig("staircase_vibrating", "the env's staircase on the vibrating platform", vibration=vib),
        ScenarioConfig("impacts", "flat floor, 0.1 kg balls at 1-3 m/s thrown from all sides", "flat", impacts=imp),
    ]
    for side, angle in (("left", 5.0), ("right", -5.0)):
        out += [
            ScenarioConfig(f"turn_{side}", f"flat floor, turning {side} (angle_move {angle:+g} deg)", "flat",
                           turn_angle_deg=angle),
            ScenarioConfig(f"turn_{side}_vibrating", f"turning {side} on the vibrating floor", "flat",
                           vibration=vib, turn_angle_deg=angle),
            ScenarioConfig(f"turn_{side}_impacts", f"turning {side} among thrown balls", "flat",
                           impacts=imp, turn_angle_deg=angle),
        ]
    return {s.name: s for s in out}


SCENARIOS: Mapping[str, ScenarioConfig] = types.MappingProxyType(_scenarios())
DEFAULT_SCENARIO = "staircase"


def get_scenario(scenario: str | ScenarioConfig) -> ScenarioConfig:
    """The registered scenario of that name (or the config itself); unknown names raise ValueError."""
    if isinstance(scenario, ScenarioConfig):
        return scenario
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; valid scenarios: {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario]


# ----- the vibration signal -----
def draw_vibration(config: VibrationConfig, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-env random spectrum: frequencies (Hz) and phases (rad), each (len(axes), components)."""
    shape = (len(config.axes), config.components)
    k_freq, k_phase = jax.random.split(key)
    freq = jax.random.uniform(k_freq, shape, minval=config.band_hz[0], maxval=config.band_hz[1])
    phase = jax.random.uniform(k_phase, shape, maxval=2 * jnp.pi)
    return freq, phase


def vibration_state(config: VibrationConfig, freq: jax.Array, phase: jax.Array,
                    t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Platform displacement (m) and velocity (m/s) per driven axis at time t (s): two (len(axes),) arrays."""
    scale = jnp.asarray(config.amplitudes, jnp.float32) * math.sqrt(2.0 / config.components)
    omega = 2 * jnp.pi * freq
    arg = omega * t + phase
    raw = scale * jnp.sum(jnp.sin(arg), -1)
    raw_dot = scale * jnp.sum(omega * jnp.cos(arg), -1)
    if config.fade_in <= 0:
        return raw, raw_dot
    u = jnp.clip(t / config.fade_in, 0.0, 1.0)
    fade, fade_dot = u * u * (3 - 2 * u), 6 * u * (1 - u) / config.fade_in
    return fade * raw, fade * raw_dot + fade_dot * raw


# ----- ball launches -----
def aim_ball(target: jax.Array, direction: jax.Array, speed: jax.Array, distance: float,
             gravity: float = 9.81) -> tuple[jax.Array, jax.Array]:
    """Launch position (3,) m and velocity (3,) m/s of a ball that starts `distance` m from `target`
    (3,) horizontally, in the direction `direction` (rad, about z, from the target), at the target's
    height, and reaches the target after distance / speed s under gravity (m/s^2)."""
    offset = distance * jnp.stack([jnp.cos(direction), jnp.sin(direction), jnp.zeros_like(direction)])
    flight = distance / speed
    velocity = -offset / flight + jnp.stack([0.0 * speed, 0.0 * speed, 0.5 * gravity * flight])
    return target + offset, velocity
