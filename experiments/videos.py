"""Native-MuJoCo films of exported policies crossing a terrain: one per policy folder, or (`sweep_videos`) one
per algorithm of a sweep, of its best cell.

    python -m experiments.videos POLICY_DIR [POLICY_DIR ...] --terrain paper_x4 --out DIR [--tries 8]

Each film is one episode from the tracking camera with the gait parameters overlaid (`op3mjx.video`). The
episodes start at the evaluation's start offsets of `--seed` (`op3mjx.evaluate.start_offsets`), filmed one
at a time until one crosses the finish line or `--tries` are spent; the last one filmed is kept, and
`videos.json` says whether it crossed. Rendering needs an OpenGL backend (EGL or osmesa, see `op3mjx.video`).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from op3mjx import deploy, evaluate, run_io, video

VIDEOS_FILE = "videos.json"
FPS, WIDTH, HEIGHT = 30, 480, 360  # a 5 s crossing is ~0.2 MB of MP4


def film_crossing(policy_dir: str | Path, terrain: str, path: str | Path, seed: int = 0, tries: int = 8,
                  num_steps: int | None = None) -> dict[str, Any]:
    """Films native episodes of the policy in `policy_dir` on `terrain` (start offsets of `seed`, one at a
    time) until one crosses or `tries` are spent, and writes the last film to `path` (.mp4 or .gif).
    `num_steps`: gait steps per episode (default the policy's episode limit). Returns what was filmed:
    {'video', 'policy_dir', 'terrain', 'crossed', 'tries', 'start_x_m', 'distance_m', 'length_steps'}."""
    if tries < 1:
        raise ValueError(f"tries must be >= 1, got {tries}")
    if Path(path).suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{path}: the file name must end in .mp4 or .gif")
    run_io.check_writable_file(path, "video")
    policy = deploy.Policy.load(policy_dir)
    config = evaluate.env_config_for(policy, terrain)
    for k, start_x in enumerate(evaluate.start_offsets(config, tries, seed), 1):
        recorder = video.Recorder(FPS, WIDTH, HEIGHT)
        result = evaluate.evaluate_mujoco(policy, terrain, 1, num_steps=num_steps, recorder=recorder, config=config,
                                          offsets=np.array([start_x]))
        if bool(result.success[0]):
            break
    recorder.save(path)
    return {"video": str(path), "policy_dir": str(policy_dir), "terrain": terrain,
            "crossed": bool(result.success[0]), "tries": k, "start_x_m": float(start_x),
            "distance_m": float(result.distance[0]), "length_steps": int(result.length[0])}


def best_cell_per_algo(rows: Sequence[Mapping[str, Any]]) -> dict[str, Mapping[str, Any]]:
    """For each algorithm of the sweep's summary rows (the default-gait baseline left out), its row with the
    highest held success rate, ties broken by mean distance."""
    def rank(r):
        return (r.get("success_rate") or 0.0, r.get("mean_distance_m") or 0.0)

    best: dict[str, Mapping[str, Any]] = {}
    for r in rows:
        if r.get("seed") is not None and (r["algo"] not in best or rank(r) > rank(best[r["algo"]])):
            best[r["algo"]] = r  # seed None: the baseline row
    return best


def sweep_videos(out: Path, rows: Sequence[Mapping[str, Any]], figures_dir: Path, policy_subdir: str,
                 tries: int = 8, num_steps: int | None = None) -> list[dict[str, Any]]:
    """One film per algorithm of the best cell (`best_cell_per_algo`) of a sweep in `out`, on the cell's own
    terrain, from its exported policy (`out / run_dir / policy_subdir`): `figures_dir/video_<algo>.mp4`,
    listed with the cell in `figures_dir/videos.json`. A cell without an exported policy is skipped; one whose
    film fails (no OpenGL backend) is listed with its 'error'."""
    films = []
    for algo, row in best_cell_per_algo(rows).items():
        policy_dir = out / row["run_dir"] / policy_subdir
        if not (policy_dir / "policy.json").is_file():
            print(f"videos: {algo}: {policy_dir} holds no exported policy; not filmed", file=sys.stderr)
            continue
        cell = {"algo": algo, "preprocess": row["preprocess"], "seed": row["seed"],
                "held_success_rate": row.get("success_rate"), "policy_dir": str(policy_dir.relative_to(out))}
        try:  # the report is written already: a renderer that cannot start loses only the film
            film = film_crossing(policy_dir, row["terrain"], figures_dir / f"video_{algo}.mp4", tries=tries,
                                 num_steps=num_steps)
        except Exception as e:  # noqa: BLE001 (mujoco.FatalError and the GL backends' errors share no base)
            print(f"videos: {algo}: not filmed: {type(e).__name__}: {e}", file=sys.stderr)
            films.append({**cell, "error": f"{type(e).__name__}: {e}"})
            continue
        films.append({**film, **cell, "video": str(Path(film["video"]).relative_to(out))})
    run_io.write_json(figures_dir / VIDEOS_FILE, films)
    return films


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("policies", nargs="+", help="exported policy folders (op3mjx.export)")
    p.add_argument("--terrain", default="paper_x4", help="terrain preset (default %(default)s)")
    p.add_argument("--out", required=True, help="folder for <policy folder name>.mp4 and videos.json")
    p.add_argument("--tries", type=int, default=8, help="episodes to film at most, per policy, until one crosses")
    p.add_argument("--seed", type=int, default=0, help="seed of the start offsets (as op3mjx.evaluate's)")
    args = p.parse_args(argv)
    out = Path(args.out)
    films = []
    try:
        for policy_dir in args.policies:
            film = film_crossing(policy_dir, args.terrain, out / f"{Path(policy_dir).name}.mp4", args.seed, args.tries)
            print(f"{film['video']}: {'crossed' if film['crossed'] else 'did not cross'} at try {film['tries']} "
                  f"(start x {film['start_x_m']:+.3f} m, {film['distance_m']:.2f} m)")
            films.append(film)
    except (OSError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if films:
            run_io.write_json(out / VIDEOS_FILE, films)
    return 0


if __name__ == "__main__":
    sys.exit(main())
