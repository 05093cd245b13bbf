"""The statistics of a sweep's tables and the verdicts on the study's claims (no jax; `experiments.tables`
uses them).

Statistics. A cell (algorithm x preprocessing) has one row per seed; each metric is shown as the mean
over seeds +- the half-width of its 95% confidence interval from the t-distribution
(t_{0.975, n-1} * sd / sqrt(n)); with one seed, the value alone. Two cells are compared on the Average
acc std with Welch's t-test at the 5% level (the 95% CI of the difference of means, Welch-Satterthwaite
degrees of freedom): "lower" or "higher" when the CI excludes 0, "unresolved" otherwise or when a cell
has fewer than 2 seeds. Exact numbers (the paper's tables, `Estimate.exact`) compare by their sign.
No multiple-comparison correction (each claim is a handful of comparisons; the evidence column shows
every one).

Claim verdicts (claims listed in `experiments.paper_results.CLAIMS`): a claim is a set of comparisons
each with an expected direction. "reproduced": every comparison significant in the expected direction;
"not reproduced": at least one significant in the opposite direction; "inconclusive": otherwise (or a
needed cell is missing from the sweep). "TRPO + fuzzy B is among the best" means in the best quarter
(top k = ceil(cells/4) = 3 of 12): reproduced when fewer than k other cells are not significantly
higher (it is surely in the top k), not reproduced when at least k cells are significantly lower.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Mapping, Sequence

from experiments import paper_results as paper

CONFIDENCE = 0.95


def t_quantile(p: float, dof: float) -> float:
    """Quantile of Student's t with `dof` degrees of freedom (scipy, a jax dependency)."""
    from scipy import stats
    return float(stats.t.ppf(p, dof))


@dataclasses.dataclass(frozen=True)
class Estimate:
    """Mean over n seeds with its standard error; `exact` for a number without sampling error."""

    mean: float
    n: int
    sd: float | None = None
    exact: bool = False

    @property
    def se(self) -> float | None:
        if self.exact:
            return 0.0
        if self.n < 2 or self.sd is None:
            return None
        return self.sd / math.sqrt(self.n)

    @property
    def halfwidth(self) -> float | None:
        """Half-width of the 95% CI of the mean (None with fewer than 2 seeds)."""
        if self.exact:
            return 0.0
        if self.se is None:
            return None
        return t_quantile(0.5 + CONFIDENCE / 2, self.n - 1) * self.se

    @classmethod
    def of(cls, values: Sequence[float | None]) -> "Estimate | None":
        vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
        if not vals:
            return None
        n = len(vals)
        mean = sum(vals) / n
        sd = math.sqrt(sum((v - mean) ** 2 for v in vals) / (n - 1)) if n > 1 else None
        return cls(mean, n, sd)


def fmt(est: Estimate | None, digits: int) -> str:
    if est is None:
        return "–"
    if est.exact or est.halfwidth is None:
        return f"{est.mean:.{digits}f}"
    return f"{est.mean:.{digits}f} ± {est.halfwidth:.{digits}f}"


def compare(a: Estimate | None, b: Estimate | None) -> tuple[str, str]:
    """Is a lower or higher than b? -> (outcome, evidence); outcome in lower/higher/unresolved/missing."""
    if a is None or b is None:
        return "missing", "cell missing"
    diff = a.mean - b.mean
    if a.exact and b.exact:
        out = "lower" if diff < 0 else "higher" if diff > 0 else "unresolved"
        return out, f"{diff:+.4f}"
    if a.se is None or b.se is None:
        return "unresolved", f"{diff:+.4f} (no CI: fewer than 2 seeds)"
    va, vb = a.se ** 2, b.se ** 2
    if va + vb == 0.0:  # both spread-free: the difference is what it is
        out = "lower" if diff < 0 else "higher" if diff > 0 else "unresolved"
        return out, f"{diff:+.4f} (no spread over seeds)"
    denom = (va ** 2 / (a.n - 1) if va else 0.0) + (vb ** 2 / (b.n - 1) if vb else 0.0)
    dof = (va + vb) ** 2 / denom
    hw = t_quantile(0.5 + CONFIDENCE / 2, dof) * math.sqrt(va + vb)
    out = "lower" if diff < -hw else "higher" if diff > hw else "unresolved"
    return out, f"{diff:+.4f} ± {hw:.4f}"


def _opposite(direction: str) -> str:
    return {"lower": "higher", "higher": "lower"}[direction]


def cell_label(cell: tuple[str, str]) -> str:
    algo, prep = cell
    return f"{algo.upper()} + {paper.METHOD_LABELS.get(prep, prep)}"


def _directional(parts: list[tuple[tuple[str, str], tuple[str, str], str]], est) -> dict:
    """parts: (cell a, cell b, expected direction of a vs b)."""
    cells = list(dict.fromkeys(c for a, b, _ in parts for c in (a, b)))
    missing = sorted(c for c in cells if c not in est)
    if missing:
        return {"verdict": "inconclusive", "cells": cells,
                "evidence": "cells not in this sweep: " + ", ".join(cell_label(c) for c in missing)}
    lines, outcomes = [], []
    for a, b, want in parts:
        out, ev = compare(est[a], est[b])
        outcomes.append((out, want))
        lines.append(f"{cell_label(a)} − {cell_label(b)} = {ev} ({out})")
    if all(o == w for o, w in outcomes):
        verdict = "reproduced"
    elif any(o == _opposite(w) for o, w in outcomes):
        verdict = "not reproduced"
    else:
        verdict = "inconclusive"
    return {"verdict": verdict, "cells": cells, "evidence": "; ".join(lines)}


def _among_best(target: tuple[str, str], est) -> dict:
    grid = [(a, p) for a in paper.ALGOS for p in paper.PREPROCESSINGS]
    missing = [c for c in grid if c not in est]
    if missing:
        return {"verdict": "inconclusive", "cells": grid,
                "evidence": "needs the full 3 x 4 grid; not in this sweep: " + ", ".join(cell_label(c) for c in missing)}
    k = math.ceil(len(grid) / 4)
    others = [c for c in grid if c != target]
    results = {c: compare(est[c], est[target]) for c in others}
    by_outcome = {o: [c for c, (out, _) in results.items() if out == o] for o in ("lower", "unresolved", "higher")}
    lower, not_higher = by_outcome["lower"], by_outcome["lower"] + by_outcome["unresolved"]
    rank = 1 + sum(est[c].mean < est[target].mean for c in others)
    groups = "; ".join(f"{name}: {', '.join(cell_label(c) for c in by_outcome[o]) or 'none'}" for o, name in
                       (("lower", "significantly lower"), ("unresolved", "unresolved"),
                        ("higher", "significantly higher")))
    evidence = f"rank {rank} of {len(grid)} by mean; {groups} (best quarter = top {k})"
    if len(not_higher) <= k - 1:
        verdict = "reproduced"
    elif len(lower) >= k:
        verdict = "not reproduced"
    else:
        verdict = "inconclusive"
    return {"verdict": verdict, "cells": grid, "evidence": evidence}


def claim_verdicts(est: Mapping[tuple[str, str], Estimate]) -> list[dict]:
    """Verdicts of the paper's claims from Average-acc-std estimates per (algo, preprocess) cell: one dict per
    claim with its key, words, verdict, evidence and the cells it compares."""
    cells = [(a, p) for a in paper.ALGOS for p in paper.PREPROCESSINGS]
    rules = {
        "wavelet_lowers_all": lambda: _directional([((a, "wavelet"), (a, "raw"), "lower") for a in paper.ALGOS], est),
        "fuzzy_raises_ppo": lambda: _directional([(("ppo", f), ("ppo", "raw"), "higher")
                                                  for f in ("fuzzy_a", "fuzzy_b")], est),
        "fuzzy_lowers_trpo_a2c": lambda: _directional([((a, f), (a, "raw"), "lower") for a in ("trpo", "a2c")
                                                       for f in ("fuzzy_a", "fuzzy_b")], est),
        "ppo_wavelet_lowest": lambda: _directional([(("ppo", "wavelet"), c, "lower") for c in cells
                                                    if c != ("ppo", "wavelet")], est),
        "trpo_fuzzy_b_among_best": lambda: _among_best(("trpo", "fuzzy_b"), est),
    }
    out = []
    for key, claim, words, tested in paper.CLAIMS:
        out.append({"key": key, "claim": claim, "paper_words": words, "tested_as": tested, **rules[key]()})
    return out
