"""Where two evaluations of one policy disagree, episode by episode: MJX against native MuJoCo, say.

Two `python -m op3mjx.evaluate POLICY --json` outputs with the same terrain, seed and episode count walk the same
start offsets, so their episodes pair up. This prints the 2 x 2 table of crossings (both, only A, only B,
neither) and the exact two-sided McNemar test of the discordant pairs: a small p says one backend is harder
for this policy; a large p with many discordant pairs says the episodes flip both ways, as chaotic outcomes
of a policy with little margin do.

    python -m op3mjx.evaluate POLICY --backend mujoco --terrain paper_x4 --episodes 128 --json > native.json
    python -m op3mjx.evaluate POLICY --backend mjx --terrain paper_x4 --episodes 128 --json > mjx.json
    python -m experiments.backend_agreement native.json mjx.json [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p: the binomial(only_a + only_b, 1/2) probability of a split at least this
    uneven (1.0 with no discordant pair)."""
    n, k = only_a + only_b, min(only_a, only_b)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def agreement(a: dict, b: dict) -> dict:
    """The paired comparison of two `op3mjx.evaluate --json` outputs (module docstring). Raises ValueError
    when their episodes do not pair up (other terrain, episode count or start offsets)."""
    for key in ("terrain", "episodes"):
        if a.get(key) != b.get(key):
            raise ValueError(f"the two evaluations differ in {key}: {a.get(key)!r} against {b.get(key)!r}")
    pa, pb = a["per_episode"], b["per_episode"]
    if not np.allclose(pa["start_x_m"], pb["start_x_m"], atol=1e-9):
        raise ValueError("the two evaluations walked other start offsets (give both the same --seed)")
    sa, sb = np.asarray(pa["success"], bool), np.asarray(pb["success"], bool)
    da, db = np.asarray(pa["distance_m"], float), np.asarray(pb["distance_m"], float)
    only_a, only_b = int((sa & ~sb).sum()), int((~sa & sb).sum())
    fall_distance = lambda d, s: float(np.mean(d[~s])) if (~s).any() else None  # noqa: E731
    return {"terrain": a["terrain"], "episodes": int(len(sa)),
            "backends": [a.get("backend"), b.get("backend")],
            "success_rate": [float(sa.mean()), float(sb.mean())],
            "both": int((sa & sb).sum()), "only_a": only_a, "only_b": only_b, "neither": int((~sa & ~sb).sum()),
            "discordant_rate": (only_a + only_b) / len(sa), "mcnemar_p": mcnemar_exact_p(only_a, only_b),
            "mean_fall_distance_m": [fall_distance(da, sa), fall_distance(db, sb)]}


def _load(path: str) -> dict:
    try:
        out = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not the JSON of `op3mjx.evaluate --json`: {err}") from None
    if not isinstance(out, dict) or "per_episode" not in out:
        raise ValueError(f"{path} has no per_episode record: write it with `python -m op3mjx.evaluate ... --json`")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="the first evaluation's JSON (op3mjx.evaluate --json)")
    p.add_argument("b", help="the second evaluation's JSON")
    p.add_argument("--json", action="store_true", help="print the comparison as one JSON object")
    args = p.parse_args(argv)
    try:
        result = agreement(_load(args.a), _load(args.b))
    except (OSError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
        return 0
    (na, nb), (ra, rb) = result["backends"], result["success_rate"]
    fa, fb = result["mean_fall_distance_m"]
    fmt = lambda d: "-" if d is None else f"{d:.2f} m"  # noqa: E731
    print(f"{result['terrain']}, {result['episodes']} paired episodes: A = {na} ({ra:.3f}), B = {nb} ({rb:.3f})")
    print(f"  crossed in both {result['both']}, only A {result['only_a']}, only B {result['only_b']}, "
          f"neither {result['neither']}")
    print(f"  discordant {result['discordant_rate']:.3f}; exact McNemar p = {result['mcnemar_p']:.3g}; "
          f"mean distance of the falls: A {fmt(fa)}, B {fmt(fb)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
