"""Robustness evaluation: a trained policy and the untrained default gait on every scenario and on held-out
terrains, as tables (markdown + JSON) and bar charts. `experiments.robustness` is its CLI.

Subjects: an exported policy folder (`op3mjx.export`: policy.json + weights.npz) or a finished
`op3mjx.train` run directory (policy.json + params.msgpack). The default gait is the same network with its
output layer zeroed, so its action is exactly 0 (every gait parameter at its default): in MJX both share one
compiled program per scenario (`rollout.evaluate` with traced weights).

Held-out terrains: the training staircase with its platform heights permuted (seeded, never the identity)
and scaled by each of `HELDOUT_SCALES`, none of which the policy saw in training; in MJX they share one
compile (`rollout.evaluate(sys=...)`). A flat training terrain has none.

Per case: success rate (crossed the finish line), no-fall rate (no fall, no non-finite physics: a timeout
counts as no fall, which is what the turn scenarios measure), mean distance walked along the course (m),
trunk acceleration std per axis over the episode (m/s^2), and for the ball scenarios the mean impulse the
balls delivered (N s).

Randomised robot (`randomization`): every case runs each episode in its own robot, terrain and IMU drawn by
`op3mjx.randomize` (the training-time domain randomisation), the same draws for the policy and the default
gait (same seed; on both backends the same robots, `op3mjx.native_episode.native_randomization`); without it the
robot is the nominal one.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from op3mjx import provenance, run_io, scenarios, scene

HELDOUT_PERMUTATIONS = 2
HELDOUT_SCALES = (0.5, 1.5)
BACKENDS = ("mjx", "mujoco")


@dataclasses.dataclass
class Subject:
    """What is evaluated. act(params, obs, key) -> action (policy folders) or brax's (action, extras) (run dirs),
    as `rollout.evaluate` takes either; default_params give action 0."""

    path: str
    kind: str                 # "policy_dir" | "run_dir"
    env_config: Any           # op3mjx.env.EnvConfig of training
    act: Callable
    params: Any
    default_params: Any
    deploy_policy: Any = None  # op3mjx.deploy.Policy (policy folders: the native backend)
    trained_randomization: Any = None  # op3mjx.randomize.RandomizationConfig it trained with, or None


def _zero_last_layer(layers):
    return layers[:-1] + [tuple(np.zeros_like(np.asarray(a)) for a in layers[-1])]


def load_subject(path: str | Path) -> Subject:
    """The policy or run in `path`; FileNotFoundError / ValueError with a clear message otherwise."""
    path = Path(path)
    if not path.is_dir():
        raise FileNotFoundError(f"{path} is not a folder (expected an exported policy folder or a train run dir)")
    if (path / "weights.npz").exists() or not (path / "params.msgpack").exists():
        return _policy_dir_subject(path)
    return _run_dir_subject(path)


def _policy_dir_subject(path: Path) -> Subject:
    from op3mjx import deploy, evaluate
    policy = deploy.Policy.load(path)  # FileNotFoundError / PolicyFormatError (a ValueError)
    apply, params = evaluate.jax_policy_apply(policy)
    default = (params[0], params[1], _zero_last_layer(params[2]))
    return Subject(str(path), "policy_dir", evaluate.env_config_for(policy), apply, params, default, policy,
                   evaluate.trained_randomization(policy))


def _run_dir_subject(path: Path) -> Subject:
    import jax
    from op3mjx import evaluate, networks
    try:
        loaded = networks.load_run(path)
    except (ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path} is not a readable op3mjx.train run dir: {err}") from None
    normalizer, policy_params, value = loaded.params
    zeros = jax.tree_util.tree_map(np.zeros_like, policy_params)
    return Subject(str(path), "run_dir", evaluate.nominal(loaded.env_config),
                   networks.deterministic_policy(loaded.make_policy), loaded.params, (normalizer, zeros, value),
                   trained_randomization=loaded.env_config.randomization)


def heldout_terrains(terrain: str | scene.TerrainConfig, permutations: int = HELDOUT_PERMUTATIONS,
                     scales: Sequence[float] = HELDOUT_SCALES, seed: int = 0) -> list[scene.TerrainConfig]:
    """Platform heights of `terrain` permuted (seeded, no identity) x scaled; [] for a flat terrain."""
    base = scene.get_terrain(terrain)
    n = len(base.platform_heights)
    if n < 2 or permutations < 1:
        return []
    rng = np.random.default_rng(seed)
    perms: list[tuple[int, ...]] = []
    while len(perms) < min(permutations, math.factorial(n) - 1):
        p = tuple(int(i) for i in rng.permutation(n))
        if p != tuple(range(n)) and p not in perms:
            perms.append(p)
    out = []
    for k, p in enumerate(perms):
        for scale in scales:
            if scale <= 0:
                raise ValueError(f"held-out height scales must be > 0, got {scale}")
            out.append(dataclasses.replace(
                base, name=f"{base.name}_perm{k + 1}_x{scale:g}", height_scale=base.height_scale * scale,
                platform_heights=tuple(base.platform_heights[i] for i in p),
                colours=tuple(base.colours[i] for i in p)))
    return out


def _summary(result) -> dict:
    s = result.summary()
    s["no_fall_rate"] = float(np.mean(~(np.asarray(result.fell) | np.asarray(result.nonfinite))))
    return s


def paired_acc_std_diff(policy, default) -> dict:
    """Policy minus default gait of the per-episode trunk-acc std (mean of x, y, z; m/s^2) over the same
    episodes (same seed: same terrain draws, vibrations and throws): {"mean", "ci95" (normal 95% half-width;
    None below 2 episodes), "episodes" (those finite in both)}."""
    d = np.asarray(policy.acc_std, np.float64).mean(-1) - np.asarray(default.acc_std, np.float64).mean(-1)
    d = d[np.isfinite(d)]
    ci = float(1.96 * d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else None
    return {"mean": float(d.mean()) if d.size else None, "ci95": ci, "episodes": int(d.size)}


def _compare(policy, default) -> tuple[dict, dict, dict]:
    return _summary(policy), _summary(default), paired_acc_std_diff(policy, default)


def _mjx_case(subject: Subject, config, episodes: int, seed: int, steps: int | None,
              systems: Sequence[Any] = (None,)) -> list[tuple[dict, dict, dict]]:
    """[(policy summary, default summary, `paired_acc_std_diff`)] for each model in `systems` (None: the env's
    own), each episode in its own randomised model if `config.randomization` randomises the model."""
    from op3mjx import brax_env, rollout
    from op3mjx.env import OP3Env
    env = OP3Env(config)
    randomize = brax_env.randomization_fn(env)
    out = []
    for sys in systems:
        out.append(_compare(*(rollout.evaluate(env, subject.act, episodes, seed, num_steps=steps, params=p, sys=sys,
                                               randomization_fn=randomize)
                               for p in (subject.params, subject.default_params))))
    return out


def _mujoco_case(subject: Subject, config, episodes: int, seed: int, steps: int | None) -> tuple[dict, dict, dict]:
    """(policy summary, default summary, `paired_acc_std_diff`) in native MuJoCo, in randomised robots if
    `config.randomization`."""
    from op3mjx import evaluate
    if subject.deploy_policy is None:
        raise ValueError("--backend mujoco needs an exported policy folder (python -m op3mjx.export RUN_DIR)")
    default = copy.copy(subject.deploy_policy)
    default.layers = _zero_last_layer(list(subject.deploy_policy.layers))
    return _compare(*(evaluate.evaluate_mujoco(p, config.terrain, episodes, seed, steps, config=config,
                                               randomization=config.randomization)
                      for p in (subject.deploy_policy, default)))


RESUME_KEYS = ("format", "subject", "training_terrain", "backend", "episodes", "seed", "steps", "randomization")


def resumable_rows(previous: dict, report_head: dict) -> list[dict]:
    """The rows of an earlier (partial) report that a run with `report_head`'s settings may reuse.

    Raises ValueError when the earlier report was made with other settings (subject, backend, episodes,
    seed, steps, randomisation): its rows would not be comparable."""
    differ = [f"{k}: {previous.get(k)!r} there, {report_head[k]!r} now" for k in RESUME_KEYS
              if previous.get(k) != report_head[k]]
    if differ:
        raise ValueError("the existing report was made with other settings (" + "; ".join(differ) +
                         "): use another --out or the same settings")
    return [dict(r) for r in previous.get("rows", [])]


def run(subject: Subject, scenario_names: Sequence[str], episodes: int = 128, seed: int = 0,
        steps: int | None = None, heldout: int = HELDOUT_PERMUTATIONS, scales: Sequence[float] = HELDOUT_SCALES,
        backend: str = "mjx", log: Callable[[str], None] = print,
        on_row: Callable[[dict], None] | None = None, previous: dict | None = None,
        randomization: Any = None, courses: dict[str, Sequence[scene.TerrainConfig]] | None = None) -> dict:
    """Evaluates `subject` and its default gait on each scenario and the held-out terrains; returns the report.

    `on_row(report)`, if given, gets the report so far (``complete`` False) after every finished case, so a
    caller can save it before a long run ends (or is cut off). `previous`: an earlier report of the same
    settings (`resumable_rows`); its cases are kept, not evaluated again, so a long report can be finished
    over several (possibly different) machines; each row names the device it ran on. `randomization`: an
    `op3mjx.randomize.RandomizationConfig`, every case in randomised robots (module docstring). `courses`:
    {family: [TerrainConfig]}, e.g. `op3mjx.course.heldout_suite()`, each course a case of kind "course"."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if episodes < 1 or (steps is not None and steps < 1):
        raise ValueError("episodes and steps must be >= 1")
    chosen = [scenarios.get_scenario(n) for n in scenario_names]
    base = dataclasses.replace(subject.env_config, randomization=randomization)
    training_terrain = scene.get_terrain(base.terrain)
    terrains = heldout_terrains(training_terrain, heldout, scales)
    course_cases = [(family, t) for family, ts in (courses or {}).items() for t in ts]
    wanted = ([sc.name for sc in chosen] + [t.name for t in terrains]
              + [course_case_name(family, t) for family, t in course_cases])
    import jax
    device = jax.devices()[0]
    device_name = (device.platform if device.device_kind == device.platform
                   else f"{device.platform}: {device.device_kind}")
    head = {"format": "op3mjx.robustness/1", "subject": subject.path, "subject_kind": subject.kind,
            "training_terrain": training_terrain.name, "backend": backend, "episodes": episodes, "seed": seed,
            "steps": steps or base.episode_steps,
            "randomization": None if randomization is None else run_io.jsonable(randomization)}
    rows = [] if previous is None else [r for r in resumable_rows(previous, head) if r["case"] in wanted]
    for r in rows:
        r.setdefault("device", previous.get("device"))
    versions = provenance.package_versions()  # of this run (a resumed report's earlier rows may differ)
    earlier_wall_s = 0.0 if previous is None else float(previous.get("wall_s", 0.0))
    t_start = time.time()
    if rows:
        log(f"kept {len(rows)} case(s) of the earlier report: {', '.join(r['case'] for r in rows)}")

    def report(complete: bool) -> dict:
        devices = sorted({r.get("device", device_name) for r in rows} | {device_name})
        return dict(head, device=", ".join(devices), versions=versions,
                    created_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                    wall_s=round(earlier_wall_s + time.time() - t_start, 1), complete=complete,
                    rows=sorted(rows, key=lambda r: wanted.index(r["case"])))

    def finished_case():
        if on_row is not None:
            on_row(report(False))

    done = {r["case"] for r in rows}
    for sc in chosen:
        if sc.name in done:
            continue
        t0 = time.time()
        config = dataclasses.replace(base, scenario=sc.name, terrain=sc.terrain or base.terrain)
        if backend == "mujoco" and (sc.vibration is not None or sc.impacts is not None):
            log(f"{sc.name}: skipped (vibrating floor / balls exist in MJX only)")
            rows.append({"case": sc.name, "kind": "scenario", "description": sc.description,
                         "terrain": config.terrain, "skipped": "MJX only", "device": device_name})
            continue
        pol, dft, diff = (_mjx_case(subject, config, episodes, seed, steps)[0] if backend == "mjx"
                          else _mujoco_case(subject, config, episodes, seed, steps))
        rows.append({"case": sc.name, "kind": "scenario", "description": sc.description, "terrain": config.terrain,
                     "policy": pol, "default": dft, "acc_std_diff": diff, "wall_s": round(time.time() - t0, 1),
                     "device": device_name})
        log(f"{sc.name}: policy success {pol['success_rate']:.2f} no-fall {pol['no_fall_rate']:.2f}; default "
            f"success {dft['success_rate']:.2f} no-fall {dft['no_fall_rate']:.2f} ({time.time() - t0:.0f} s)")
        finished_case()
    terrains = [t for t in terrains if t.name not in done]
    if terrains:
        t0 = time.time()
        config = dataclasses.replace(base, scenario=scenarios.DEFAULT_SCENARIO)
        if backend == "mjx":
            from mujoco import mjx
            systems = [mjx.put_model(scene.build_model(t, config.sim)) for t in terrains]
            pairs = _mjx_case(subject, config, episodes, seed, steps, systems)
        else:
            pairs = [_mujoco_case(subject, dataclasses.replace(config, terrain=t), episodes, seed, steps)
                     for t in terrains]
        for t, (pol, dft, diff) in zip(terrains, pairs):
            rows.append({"case": t.name, "kind": "heldout", "terrain": t.name,
                         "description": f"platform heights {', '.join(f'{h * 100:.2f}' for h in t.heights)} cm",
                         "policy": pol, "default": dft, "acc_std_diff": diff, "device": device_name})
            log(f"{t.name}: policy success {pol['success_rate']:.2f}; default success {dft['success_rate']:.2f}")
        log(f"held-out terrains: {time.time() - t0:.0f} s")
        finished_case()
    todo = [(f, t) for f, t in course_cases if course_case_name(f, t) not in done]
    for staircase in (True, False):  # the staircases share one MJX program; a flat floor has no platforms
        group = [(f, t) for f, t in todo if bool(t.platform_heights) == staircase]
        if not group:
            continue
        t0 = time.time()
        config = dataclasses.replace(base, scenario=scenarios.DEFAULT_SCENARIO,
                                     terrain=group[0][1] if backend == "mjx" else base.terrain)
        if backend == "mjx":
            from mujoco import mjx
            systems = [mjx.put_model(scene.build_model(t, config.sim)) for _, t in group]
            results = _mjx_case(subject, config, episodes, seed, steps, systems)
        else:
            results = [_mujoco_case(subject, dataclasses.replace(config, terrain=t), episodes, seed, steps)
                       for _, t in group]
        for (family, t), (pol, dft, diff) in zip(group, results):
            rows.append({"case": course_case_name(family, t), "kind": "course", "family": family, "terrain": t.name,
                         "description": course_description(t), "policy": pol, "default": dft, "acc_std_diff": diff,
                         "device": device_name})
            log(f"{family}/{t.name}: policy success {pol['success_rate']:.2f}; default {dft['success_rate']:.2f}")
        log(f"held-out courses ({len(group)}): {time.time() - t0:.0f} s")
        finished_case()
    return report(True)


def course_case_name(family: str, terrain: scene.TerrainConfig) -> str:
    """The report's case name of a held-out course: 'family/terrain'."""
    return f"{family}/{terrain.name}"


def course_description(t: scene.TerrainConfig) -> str:
    """'edge 0.263 m; depths 0.25, ...; heights 2.0, ... cm'."""
    if not t.platform_heights:
        return f"flat floor, finish at {t.finish_x:.3f} m"
    return (f"first edge {t.gap:.4f} m; depths {', '.join(f'{d:.4f}' for d in t.depths)} m; heights "
            f"{', '.join(f'{h * 100:.2f}' for h in t.heights)} cm")
