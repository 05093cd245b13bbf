"""Scenes: our OP3 model on a flat floor or in front of the study's five-level staircase.

Built with MuJoCo's `MjSpec` from typed configs. Level 1 is the floor (height 0) where the robot
starts with its torso at x = 0; levels 2-5 are four platforms fixed to the floor, back to back,
starting `gap` metres ahead; the finish line lies `finish_margin` metres after the last one.

Collisions are explicit `<pair>`s only: the eight sole spheres against the floor and each platform
(sphere-plane and sphere-box are MJX's cheapest colliders, one contact each), plus, when
`SimConfig.body_contacts` is on, the trunk, head and knees against the floor so a fall lands.

Scenarios (`op3mjx.scenarios`) add to this: with a `VibrationConfig` the terrain becomes the body
`shaker` (a 0.1 m thick floor box `shaker_floor`, top at z = 0, with the platforms on it) on slide
joints `shaker_x`/`shaker_y`/`shaker_z` (no damping, friction loss or armature: the env prescribes
their position and velocity) and the floor plane drops 0.2 m out of the way, visual only; with an
`ImpactConfig`, free-joint spheres `ball<i>` paired with the trunk, head and knees and the terrain.
Their joints come after the robot's in qpos/qvel (the robot's free joint stays at qpos[0:7]), and the
`stand` keyframe is extended with the platform at rest and the balls parked (`park_position`). This module
reads those configs through the `Shaker` and `Balls` protocols; it does not import `op3mjx.scenarios`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import ClassVar, Protocol

import mujoco
import numpy as np

ASSET_DIR = Path(__file__).resolve().parent / "assets"  # package data (pyproject package-data)
ROBOT_XML = ASSET_DIR / "op3.xml"

SHAKER_BODY, SHAKER_FLOOR = "shaker", "shaker_floor"
SHAKER_FLOOR_HALF = (2.5, 1.5, 0.05)  # m: x in [-1.5, 3.5], y in [-1.5, 1.5]
SOLE_GEOMS = tuple(f"{side}_sole_{corner}" for side in "lr" for corner in ("fo", "fi", "bo", "bi"))
BODY_GEOMS = ("trunk_collision", "head_collision", "l_knee_collision", "r_knee_collision")

# The study's Figure 8 colours for levels 2-5: green, red, blue, purple.
PAPER_COLOURS = ((0.20, 0.65, 0.25, 1.0), (0.80, 0.20, 0.20, 1.0),
                 (0.20, 0.35, 0.85, 1.0), (0.55, 0.25, 0.70, 1.0))
PAPER_HEIGHTS = (0.005, 0.0035, 0.0025, 0.0045)  # m, levels 2-5 (0.5, 0.35, 0.25, 0.45 cm)
MIN_PLATFORM = 1e-4  # m: a platform box's least thickness; its top is at its height (0 = level with the floor)


@dataclasses.dataclass(frozen=True)
class TerrainConfig:
    """The staircase. Lengths in m; heights are absolute platform-top heights before scaling."""

    name: str = "paper"
    platform_heights: tuple[float, ...] = PAPER_HEIGHTS
    height_scale: float = 1.0
    gap: float = 0.25            # robot start (torso x = 0) to the first platform's near edge
    platform_depth: float = 0.25  # along x, each platform (unless platform_depths gives them one by one)
    platform_depths: tuple[float, ...] = ()  # along x, platform by platform (one per height); () = platform_depth
    platform_width: float = 1.0   # along y
    finish_margin: float = 0.10   # last platform's far edge to the finish line
    colours: tuple[tuple[float, float, float, float], ...] = PAPER_COLOURS
    friction: float = 1.0         # sliding friction of every sole-terrain contact

    def __post_init__(self):
        if self.height_scale < 0 or any(h < 0 for h in self.platform_heights):
            raise ValueError(f"terrain {self.name!r}: heights and height_scale must be >= 0")
        for field in ("gap", "platform_depth", "platform_width", "finish_margin", "friction"):
            if not getattr(self, field) > 0:
                raise ValueError(f"terrain {self.name!r}: {field} must be > 0, got {getattr(self, field)}")
        if self.platform_depths and (len(self.platform_depths) != len(self.platform_heights)
                                     or not all(d > 0 for d in self.platform_depths)):
            raise ValueError(f"terrain {self.name!r}: platform_depths needs one depth > 0 per platform, "
                             f"got {self.platform_depths} for {len(self.platform_heights)} platforms")
        if self.platform_heights and len(self.colours) < len(self.platform_heights):
            raise ValueError(f"terrain {self.name!r}: need a colour for each of the "
                             f"{len(self.platform_heights)} platforms")

    @property
    def heights(self) -> tuple[float, ...]:
        """Scaled platform-top heights (m)."""
        return tuple(h * self.height_scale for h in self.platform_heights)

    @property
    def depths(self) -> tuple[float, ...]:
        """Each platform's depth along x (m)."""
        return tuple(self.platform_depths) or (self.platform_depth,) * len(self.platform_heights)

    @property
    def platform_edges(self) -> tuple[float, ...]:
        """x of each platform's near edge, then the last one's far edge (m)."""
        return tuple(float(e) for e in self.gap + np.concatenate([[0.0], np.cumsum(self.depths)]))

    @property
    def finish_x(self) -> float:
        """x of the finish line (m): `finish_margin` after the last platform; for the flat floor, the
        same distance as the paper course."""
        if not self.platform_heights:
            return self.gap + 4 * self.platform_depth + self.finish_margin
        return self.platform_edges[-1] + self.finish_margin

    def height_at(self, x, xp=np):
        """Ground height (m) at course position x (m, any shape), with array namespace xp (numpy or jax.numpy)."""
        return height_at(xp.asarray(self.platform_edges), xp.asarray(self.heights), x, xp)


def height_at(edges, heights, x, xp=np):
    """Ground height (m) at course positions x (m, any shape) over platforms with near/far edges
    `edges` (..., n + 1) and top heights `heights` (..., n), floor 0 elsewhere; xp: numpy or jax.numpy.
    The one definition of the ground under the robot, for the MJX env, native MuJoCo and the walk demo."""
    x = xp.asarray(x)[..., None]
    inside = (x >= edges[..., :-1]) & (x < edges[..., 1:])
    return xp.sum(xp.where(inside, heights, 0.0), axis=-1)


TERRAIN_PRESETS: dict[str, TerrainConfig] = {
    "flat": TerrainConfig(name="flat", platform_heights=()),
    "paper": TerrainConfig(name="paper"),
    "paper_x4": TerrainConfig(name="paper_x4", height_scale=4.0),
    "paper_x6": TerrainConfig(name="paper_x6", height_scale=6.0),
}


def get_terrain(terrain: str | TerrainConfig) -> TerrainConfig:
    """Returns the preset of that name (or the config itself); unknown names raise ValueError."""
    if isinstance(terrain, TerrainConfig):
        return terrain
    if terrain not in TERRAIN_PRESETS:
        raise ValueError(f"unknown terrain {terrain!r}; valid choices: {', '.join(TERRAIN_PRESETS)}")
    return TERRAIN_PRESETS[terrain]


SOLVERS = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}  # SimConfig.solver


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Physics settings.

    timestep: 0.3 s / 128 = 2.34375 ms, so one gait step (half of the 0.6 s period) is exactly 128
      physics steps and the accelerometer is sampled once per physics step (the study's 128 values
      per step).
    iterations / ls_iterations: Newton solver budget; small budgets are what make MJX fast (measured rates
      per budget: docs/log.md). The default is 1 / 4 with eulerdamp off; results made in the earlier default
      (2 / 4 with eulerdamp on) record it in their stored configs.
    eulerdamp: integrate joint damping implicitly (MuJoCo's default). On, MJX factorises and solves the
      mass matrix a second time every step, with the constraint forces the solver found against M alone, and
      one solver iteration is then loose: the open-loop walk veers off course about three times as much.
      Off (as in the public MJX OP3 model) damping is explicit, stable here since timestep x damping /
      armature = 0.06, and one iteration walks as straight as the converged 4 / 8 solver (docs/design.md,
      "Solver"). Stored configs that predate the field ran with it on (LEGACY_FIELDS).
    body_contacts: trunk, head and knees collide with the floor, so a fall lands visibly (demos and
      videos). Off for training: falls end the episode by height/tilt thresholds anyway, and the
      seven extra contacts cost MJX time.
    force_limit: servo torque limit (N m); 5.0 is the public model's fit, the XM430 stalls at ~4.1.
    solver: constraint solver, one of SOLVERS: "newton" (MuJoCo's default) or "cg" (conjugate gradient:
      cheaper iterations, so it needs more of them; see docs/design.md for the measured trade-off).
    """

    timestep: float = 0.3 / 128
    iterations: int = 1
    ls_iterations: int = 4
    body_contacts: bool = False
    force_limit: float = 5.0
    solver: str = "newton"
    eulerdamp: bool = False

    # the value a stored config (policy.json, config.json) that predates a field ran with
    LEGACY_FIELDS: ClassVar[dict] = {"eulerdamp": True}

    def __post_init__(self):
        if self.timestep <= 0 or self.iterations < 1 or self.ls_iterations < 1 or self.force_limit <= 0:
            raise ValueError(f"invalid SimConfig: {self}")
        if self.solver not in SOLVERS:
            raise ValueError(f"unknown solver {self.solver!r}; valid: {', '.join(SOLVERS)}")


def sim_config_from_overrides(overrides: str) -> SimConfig:
    """'iterations=1,eulerdamp=0' -> the default SimConfig with those fields changed (booleans as 0 / 1)."""
    defaults, changes = SimConfig(), {}
    names = [f.name for f in dataclasses.fields(SimConfig)]
    for item in filter(None, overrides.split(",")):
        key, _, value = item.partition("=")
        if key not in names:
            raise ValueError(f"unknown SimConfig field {key!r}; valid: {', '.join(names)}")
        default = getattr(defaults, key)
        try:
            changes[key] = bool(int(value)) if isinstance(default, bool) else type(default)(value)
        except ValueError:
            raise ValueError(f"SimConfig {key}={value!r}: not a {'0 / 1' if isinstance(default, bool) else type(default).__name__}") from None
    return SimConfig(**changes)


def _load_robot_spec() -> mujoco.MjSpec:
    if not ROBOT_XML.is_file():
        raise FileNotFoundError(f"robot model not found: {ROBOT_XML} (the op3mjx assets folder is incomplete)")
    return mujoco.MjSpec.from_file(str(ROBOT_XML))


def _add_pair(spec: mujoco.MjSpec, geom1: str, geom2: str, friction: float) -> None:
    pair = spec.add_pair()
    pair.geomname1, pair.geomname2 = geom1, geom2
    pair.condim = 3
    pair.friction = [friction, friction, 0.005, 0.0001, 0.0001]


def _zero_joint(joint) -> None:
    joint.damping, joint.armature, joint.frictionloss = [0.0, 0.0, 0.0], 0.0, 0.0


class Shaker(Protocol):
    """What the scene needs of a vibrating floor (`op3mjx.scenarios.VibrationConfig`)."""

    @property
    def mass(self) -> float: ...  # kg

    @property
    def axes(self) -> tuple[str, ...]: ...  # driven axes, in joint order: ("z",) or ("x", "y", "z")


class Balls(Protocol):
    """What the scene needs of the thrown balls (`op3mjx.scenarios.ImpactConfig`)."""

    @property
    def count(self) -> int: ...

    @property
    def mass(self) -> float: ...  # kg, each

    @property
    def radius(self) -> float: ...  # m


PARK_HEIGHT = 5.0    # m, parked balls' z
PARK_X = -20.0       # m, parked balls' x (ball i at y = 2 i)


def park_position(index: int) -> tuple[float, float, float]:
    """Where ball `index` waits (m): high up and far behind the course."""
    return (PARK_X, 2.0 * index, PARK_HEIGHT)


def _add_shaker(spec: mujoco.MjSpec, vibration: Shaker) -> mujoco.MjsBody:
    """The vibrating platform body with its slide joints (see module docstring)."""
    body = spec.worldbody.add_body(name=SHAKER_BODY, gravcomp=1.0, mass=vibration.mass,
                                   inertia=[vibration.mass * 10.0] * 3, ipos=[0, 0, 0], explicitinertial=True)
    for axis in vibration.axes:
        joint = body.add_joint(name=f"shaker_{axis}", type=mujoco.mjtJoint.mjJNT_SLIDE,
                               axis=[float(axis == a) for a in "xyz"])
        _zero_joint(joint)
    half = list(SHAKER_FLOOR_HALF)
    body.add_geom(name=SHAKER_FLOOR, type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                  pos=[half[0] - 1.5, 0, -half[2]], material="floor")
    return body


def _add_balls(spec: mujoco.MjSpec, impacts: Balls) -> list[str]:
    names = []
    inertia = 0.4 * impacts.mass * impacts.radius ** 2
    for i in range(impacts.count):
        name = f"ball{i}"
        body = spec.worldbody.add_body(name=name, pos=list(park_position(i)), mass=impacts.mass,
                                       inertia=[inertia] * 3, ipos=[0, 0, 0], explicitinertial=True)
        _zero_joint(body.add_freejoint(name=f"{name}_free"))
        body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[impacts.radius, 0, 0],
                      rgba=[0.95, 0.55, 0.1, 1])
        names.append(name)
    return names


def _extend_keyframes(spec: mujoco.MjSpec, robot_nq: int, impacts: Balls | None, shaker_dofs: int) -> None:
    extra = [0.0] * shaker_dofs
    for i in range(impacts.count if impacts else 0):
        extra += list(park_position(i)) + [1.0, 0.0, 0.0, 0.0]
    for key in spec.keys:
        key.qpos = list(np.asarray(key.qpos)[:robot_nq]) + extra


def build_spec(terrain: str | TerrainConfig = "flat", sim: SimConfig = SimConfig(),
               vibration: Shaker | None = None, impacts: Balls | None = None) -> mujoco.MjSpec:
    """MjSpec of the OP3 in the given terrain (a preset name or a TerrainConfig), optionally on the
    vibrating platform and with balls (module docstring)."""
    terrain = get_terrain(terrain)
    spec = _load_robot_spec()
    robot_nq = len(spec.keys[0].qpos) if spec.keys else None
    spec.modelname = f"op3_{terrain.name}"
    spec.option.timestep = sim.timestep
    spec.option.iterations = sim.iterations
    spec.option.solver = SOLVERS[sim.solver]
    spec.option.ls_iterations = sim.ls_iterations
    if not sim.eulerdamp:
        spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_EULERDAMP
    for actuator in spec.actuators:
        actuator.forcerange = [-sim.force_limit, sim.force_limit]

    spec.add_texture(name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
                     rgb1=[0.82, 0.82, 0.80], rgb2=[0.70, 0.70, 0.68], width=256, height=256)
    spec.add_material(name="floor", textures=["", "grid"], texrepeat=[8, 8], reflectance=0.05)
    world = spec.worldbody
    world.add_light(name="sun", pos=[0, 0, 3], dir=[0, 0.3, -1], diffuse=[0.8, 0.8, 0.8])
    world.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="floor",
                   pos=[0, 0, -0.2 if vibration else 0.0])
    ground = _add_shaker(spec, vibration) if vibration else world
    terrain_geoms = [SHAKER_FLOOR if vibration else "floor"]
    edges = terrain.platform_edges
    for i, height in enumerate(terrain.heights):
        name = f"platform{i + 2}"
        half = [(edges[i + 1] - edges[i]) / 2, terrain.platform_width / 2, max(height, MIN_PLATFORM) / 2]
        ground.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=half,
                        pos=[(edges[i] + edges[i + 1]) / 2, 0, height - half[2]], rgba=list(terrain.colours[i]))
        terrain_geoms.append(name)
    world.add_geom(name="finish_line", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.01, terrain.platform_width / 2, 0.0005],
                   pos=[terrain.finish_x, 0, 0.0005], rgba=[1, 1, 1, 1], group=2)

    for sole in SOLE_GEOMS:
        for geom in terrain_geoms:
            _add_pair(spec, sole, geom, terrain.friction)
    if sim.body_contacts:
        for geom in BODY_GEOMS:
            _add_pair(spec, geom, terrain_geoms[0], 1.0)
    if impacts:
        for ball in _add_balls(spec, impacts):
            for geom in BODY_GEOMS:
                _add_pair(spec, ball, geom, 0.5)
            for geom in terrain_geoms:
                _add_pair(spec, ball, geom, terrain.friction)
    if (vibration or impacts) and robot_nq is not None:
        _extend_keyframes(spec, robot_nq, impacts, len(vibration.axes) if vibration else 0)
    return spec


def build_model(terrain: str | TerrainConfig = "flat", sim: SimConfig = SimConfig(),
                vibration: Shaker | None = None, impacts: Balls | None = None) -> mujoco.MjModel:
    """Compiled MjModel of the OP3 in the given terrain (and scenario additions, see build_spec)."""
    return build_spec(terrain, sim, vibration, impacts).compile()
