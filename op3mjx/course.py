"""Course randomisation: a new staircase for every training episode, a curriculum over its heights, and the
held-out course suite that training never sees.

A course is `slots` platforms back to back after a flat gap: the robot starts on the floor (torso at x = 0),
the first platform's near edge lies `gap` m ahead, platform i is `depth_i` m deep with its top `height_i` m
above the floor, and the finish line lies `finish_margin` m after the last slot. Fewer platforms than slots
means the last slots are level with the floor (height 0), so the number of platforms, where each edge is,
each depth and each height are all drawn while the MJX model keeps one fixed set of `slots` box geoms.

Training draws come from a lattice (`CourseConfig`): gap, depths and heights are multiples of their
`*_step` inside their ranges, heights drawn independently per platform, so a course has ups and downs in
any order. The held-out suite (`heldout_suite`) lies off that lattice by construction (edges, depths and
heights at odd half-steps), so no held-out course can be drawn in training; `on_lattice` checks it.

Curriculum (`CourseConfig.levels` > 0, after legged_gym's terrain curriculum): each env has a level in
[0, levels); at level k the heights are drawn up to `height[0] + (k + 1) / levels * (height[1] - height[0])`.
An episode that crosses the course promotes its env one level (past the top it returns to a random level,
so the top does not collect every env); one that falls before half the course demotes it.

Everything here is jnp and pure, so `OP3Env` draws a course in `reset` and, through
`op3mjx.brax_env.training_env`, again at every auto-reset, per env and per episode.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from op3mjx import scene


def _lattice(lo: float, hi: float, step: float) -> np.ndarray:
    """lo, lo + step, ... <= hi (float64)."""
    return lo + step * np.arange(int(math.floor((hi - lo) / step + 1e-9)) + 1)


@dataclasses.dataclass(frozen=True)
class CourseConfig:
    """The training distribution of courses (module docstring). Lengths in m.

    platforms: (fewest, most) platforms; most = the model's platform slots.
    gap, depth, height: (low, high) of the first edge's distance, each depth and each top height, on the
      lattice of `gap_step`, `depth_step`, `height_step` starting at low.
    levels: curriculum levels over the height range (0: no curriculum, every height range open at once).
    """

    platforms: tuple[int, int] = (1, 4)
    gap: tuple[float, float] = (0.15, 0.35)
    depth: tuple[float, float] = (0.20, 0.30)
    height: tuple[float, float] = (0.0, 0.024)
    gap_step: float = 0.025
    depth_step: float = 0.025
    height_step: float = 0.002
    levels: int = 0

    def __post_init__(self):
        lo, hi = self.platforms
        if not (isinstance(lo, int) and isinstance(hi, int) and 1 <= lo <= hi <= len(scene.PAPER_COLOURS)):
            raise ValueError(f"course platforms must be integers 1 <= fewest <= most <= {len(scene.PAPER_COLOURS)}, "
                             f"got {self.platforms}")
        for name in ("gap", "depth", "height", "gap_step", "depth_step", "height_step"):
            values = np.atleast_1d(np.asarray(getattr(self, name), np.float64))
            if not np.isfinite(values).all():
                raise ValueError(f"course {name} must be finite, got {getattr(self, name)}")
        for name, positive in (("gap", True), ("depth", True), ("height", False)):
            lo, hi = getattr(self, name)
            if not (lo <= hi and (lo > 0 if positive else lo >= 0)):
                raise ValueError(f"course {name} must be (low, high) with {'0 <' if positive else '0 <='} low <= high, "
                                 f"got {getattr(self, name)}")
            if not getattr(self, f"{name}_step") > 0:
                raise ValueError(f"course {name}_step must be > 0, got {getattr(self, f'{name}_step')}")
        if not (isinstance(self.levels, int) and self.levels >= 0):
            raise ValueError(f"course levels must be an integer >= 0, got {self.levels}")

    @property
    def slots(self) -> int:
        """Platform geoms the model has."""
        return self.platforms[1]

    def values(self, name: str) -> np.ndarray:
        """The lattice of 'gap', 'depth' or 'height' (m)."""
        return _lattice(*getattr(self, name), getattr(self, f"{name}_step"))

    def template(self, base: scene.TerrainConfig) -> scene.TerrainConfig:
        """The terrain the env's model is built from: `slots` platforms at the ranges' top, with the base
        terrain's width, finish margin and friction (the env moves and resizes the platforms per episode)."""
        colours = tuple(scene.PAPER_COLOURS[i % len(scene.PAPER_COLOURS)] for i in range(self.slots))
        return dataclasses.replace(base, name="course", platform_heights=(self.height[1],) * self.slots,
                                   height_scale=1.0, gap=self.gap[1], platform_depth=self.depth[1],
                                   platform_depths=(), colours=colours)


def draw(key: jax.Array, config: CourseConfig, level: jax.Array | int | None = None) -> tuple[jax.Array, jax.Array]:
    """One course: (edges (slots + 1,), heights (slots,)) in m, float32. `level`: the curriculum level
    (None or with `config.levels == 0`: the whole height range)."""
    k_n, k_gap, k_depth, k_height = jax.random.split(key, 4)
    n = jax.random.randint(k_n, (), config.platforms[0], config.platforms[1] + 1)
    gaps, depths, heights = (jnp.asarray(config.values(name), jnp.float32) for name in ("gap", "depth", "height"))
    gap = gaps[jax.random.randint(k_gap, (), 0, len(gaps))]
    depth = depths[jax.random.randint(k_depth, (config.slots,), 0, len(depths))]
    top = len(heights)
    if config.levels and level is not None:  # heights up to the level's share of the range
        top = jnp.maximum(1, jnp.ceil((jnp.asarray(level) + 1) / config.levels * len(heights))).astype(jnp.int32)
    height = heights[jax.random.randint(k_height, (config.slots,), 0, top)]
    height = jnp.where(jnp.arange(config.slots) < n, height, 0.0)
    edges = gap + jnp.concatenate([jnp.zeros(1), jnp.cumsum(depth)])
    return edges.astype(jnp.float32), height.astype(jnp.float32)


def next_level(level: jax.Array, crossed: jax.Array, fell_early: jax.Array, levels: int, key: jax.Array) -> jax.Array:
    """The curriculum level after an episode: +1 on crossing (past the top: a random level), -1 on a fall before
    half the course, else unchanged (module docstring)."""
    up = jnp.where(level + 1 >= levels, jax.random.randint(key, (), 0, levels), level + 1)
    return jnp.where(crossed, up, jnp.where(fell_early, jnp.maximum(level - 1, 0), level)).astype(jnp.int32)


def on_lattice(value: float, lo: float, step: float) -> bool:
    """True if value = lo + k step for an integer k >= 0 (to 1e-6 m)."""
    k = (value - lo) / step
    return value - lo > -1e-6 and abs(k - round(k)) * step < 1e-6


def terrain(edges, heights, base: scene.TerrainConfig, name: str = "course") -> scene.TerrainConfig:
    """The TerrainConfig of one course (native MuJoCo builds its model from it), margin and width from `base`."""
    edges = [float(e) for e in edges]
    depths = tuple(round(b - a, 6) for a, b in zip(edges[:-1], edges[1:]))
    heights = tuple(float(h) for h in heights)
    colours = tuple(scene.PAPER_COLOURS[i % len(scene.PAPER_COLOURS)] for i in range(len(heights)))
    return dataclasses.replace(base, name=name, platform_heights=heights, height_scale=1.0, gap=edges[0],
                               platform_depth=depths[0], platform_depths=depths, colours=colours)


# ----- the held-out suite -----
HELDOUT_FAMILIES = ("paper_x4", "moved_edges", "other_depths", "other_heights", "more_platforms", "flat")


def heldout_suite(config: CourseConfig = CourseConfig(), seed: int = 0,
                  per_family: int = 4) -> dict[str, list[scene.TerrainConfig]]:
    """{family: [TerrainConfig]} of courses the training lattice of `config` never draws (module docstring).

    paper_x4: the study's staircase at 4x height (its heights may be on the lattice: it is the reference).
    moved_edges: paper_x4's platforms with the first edge at odd half-steps of `gap_step`, nearer and further.
    other_depths: paper_x4's heights on platforms of off-lattice depths (each its own), first edge off-lattice.
    other_heights: random orders of off-lattice heights (odd half-steps of `height_step`, ups and downs),
      on the paper depths, first edge off-lattice; seeded by `seed`.
    more_platforms: longer courses than training draws (`slots` + 1 and + 2 platforms, half of the family
      each), off-lattice heights on the paper depths, first edge off-lattice; seeded by `seed` (drawn after
      the other families, so adding it left their courses as they were). Native MuJoCo builds any number of
      platforms; an MJX env of a course run has `slots` of them.
    flat: the flat floor over the paper course's length.
    """
    base = scene.get_terrain("paper_x4")
    rng = np.random.default_rng(seed)
    half = lambda name, count: getattr(config, name)[0] + (np.arange(count) + 0.5) * getattr(config, f"{name}_step")  # noqa: E731
    gaps = half("gap", len(config.values("gap")) - 1)
    gap_choice = gaps[np.linspace(0, len(gaps) - 1, per_family).round().astype(int)]
    depths = half("depth", len(config.values("depth")) - 1)
    heights = half("height", len(config.values("height")) - 1)
    n = len(base.platform_heights)
    suite = {"paper_x4": [base], "flat": [scene.get_terrain("flat")]}
    suite["moved_edges"] = [dataclasses.replace(base, name=f"moved_edge_{g:.4f}", gap=float(g)) for g in gap_choice]
    suite["other_depths"] = []
    suite["other_heights"] = []
    for k in range(per_family):
        g = float(gaps[rng.integers(len(gaps))])
        d = tuple(float(v) for v in rng.choice(depths, n))
        suite["other_depths"].append(dataclasses.replace(
            base, name=f"depths_{k}", gap=g, platform_depths=d, platform_depth=d[0]))
        h = tuple(float(v) for v in rng.choice(heights, n))
        suite["other_heights"].append(dataclasses.replace(
            base, name=f"heights_{k}", gap=float(gaps[rng.integers(len(gaps))]), height_scale=1.0,
            platform_heights=h))
    suite["more_platforms"] = []
    for k in range(per_family):
        count = config.slots + 1 + (2 * k) // per_family
        h = tuple(float(v) for v in rng.choice(heights, count))
        suite["more_platforms"].append(dataclasses.replace(
            base, name=f"platforms{count}_{k}", gap=float(gaps[rng.integers(len(gaps))]), height_scale=1.0,
            platform_heights=h, platform_depths=(base.platform_depth,) * count,
            colours=tuple(scene.PAPER_COLOURS[i % len(scene.PAPER_COLOURS)] for i in range(count))))
    return suite


def overlaps_training(terrain_config: scene.TerrainConfig, config: CourseConfig) -> bool:
    """True if the training lattice of `config` can draw this course exactly (ignoring the finish margin)."""
    t = terrain_config
    n = len(t.platform_heights)
    if not t.platform_heights:  # flat: every course whose heights are all 0, when 0 is on the lattice
        return config.height[0] == 0
    return (config.platforms[0] <= n <= config.platforms[1]
            and on_lattice(t.gap, config.gap[0], config.gap_step) and config.gap[0] - 1e-9 <= t.gap <= config.gap[1] + 1e-9
            and all(on_lattice(d, config.depth[0], config.depth_step) and config.depth[0] - 1e-9 <= d <= config.depth[1] + 1e-9
                    for d in t.depths)
            and all(on_lattice(h, config.height[0], config.height_step) and h <= config.height[1] + 1e-9
                    for h in t.heights))
