"""Shared timing and reporting helpers for the benchmark scripts.

Timing rules: compile and warm-up runs are excluded, device work is synchronised with
`block_until_ready`, and each figure is the median of several repeats.
"""

from __future__ import annotations

import datetime
import gc
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any, Callable

import jax
import mujoco
import numpy as np

from op3mjx import cpu_linalg

cpu_linalg.use_chunked_lapack_on_cpu()  # before any MJX program compiles: jaxlib 0.10's batched LAPACK can hang

RESULTS_DIR = Path(__file__).resolve().parent / "results"
REFERENCE_DIRS = (
    Path(__file__).resolve().parent.parent / ".ref" / "playground_op3_feetonly",
    Path(__file__).resolve().parent.parent.parent / "shared" / "reference" / "playground_op3_feetonly",
)


def device_info() -> dict[str, Any]:
    """Names the hardware and versions a result was measured with."""
    dev = jax.devices()[0]
    return {
        "device": dev.device_kind,
        "platform": dev.platform,
        "device_count": jax.device_count(),
        "cpu_count": os.cpu_count(),
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        "python": platform.python_version(),
        "cpu_linalg": "chunked_lapack" if cpu_linalg.use_chunked_lapack_on_cpu() else "lapack",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def batch_sharding(devices: list[jax.Device]) -> jax.sharding.NamedSharding:
    """Splits the leading (env) axis of every array evenly over `devices`."""
    mesh = jax.sharding.Mesh(np.asarray(devices), ("envs",))
    return jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("envs"))


def time_scan(step: Callable[[Any], Any], carry: Any, length: int, repeats: int,
              sharding: jax.sharding.Sharding) -> tuple[dict[str, Any], Any]:
    """Compiles `jit(lax.scan(step, carry, length))` ahead of time, then times it.

    Returns ({compile_s: lowering + XLA compile (s), seconds: median wall time of one call over
    `repeats` calls after one warm-up call (s), compiled_bytes: the program's argument + output +
    temporary bytes per device, None where the backend does not say}, the last call's carry).
    """
    def run(c):
        return jax.lax.scan(lambda c, _: (step(c), None), c, None, length=length)[0]

    t0 = time.perf_counter()
    compiled = jax.jit(run, out_shardings=sharding).lower(carry).compile()
    compile_s = time.perf_counter() - t0
    final = jax.block_until_ready(compiled(carry))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        final = jax.block_until_ready(compiled(carry))
        times.append(time.perf_counter() - t0)
    memory = compiled.memory_analysis()
    compiled_bytes = None if memory is None else int(
        memory.argument_size_in_bytes + memory.output_size_in_bytes
        - memory.alias_size_in_bytes + memory.temp_size_in_bytes)
    return {"compile_s": compile_s, "seconds": statistics.median(times), "compiled_bytes": compiled_bytes}, final


def unless_out_of_memory(measure: Callable[[], dict[str, Any]]) -> dict[str, Any]:
    """`{"status": "ok", **measure()}`, or `{"status": "oom", "error": ...}` when the device ran out
    of memory (any other error propagates). Collects garbage either way, so the next size starts clean."""
    try:
        row = {"status": "ok", **measure()}
    except Exception as err:  # XLA reports OOM as JaxRuntimeError (RESOURCE_EXHAUSTED), at compile or run
        if "RESOURCE_EXHAUSTED" not in str(err) and "out of memory" not in str(err).lower():
            raise
        row = {"status": "oom", "error": str(err).strip().splitlines()[0][:300]}
    gc.collect()
    return row


def free_device_memory() -> None:
    """Drops unreachable device buffers and all compiled programs (call between problem sizes)."""
    gc.collect()
    jax.clear_caches()


def target(name: str, value: float, threshold: float) -> dict[str, Any]:
    """One target check: met when value >= threshold."""
    return {"target": name, "value": value, "threshold": threshold, "met": bool(value >= threshold)}


def peak_memory_bytes() -> int | None:
    """Peak device memory in use so far (None where the backend does not report it)."""
    stats = jax.devices()[0].memory_stats() or {}
    return stats.get("peak_bytes_in_use")


def reference_scene() -> Path | None:
    """The public OP3 feet-only scene, if a copy is present (never shipped with the project)."""
    for folder in REFERENCE_DIRS:
        if (folder / "scene.xml").is_file():
            return folder / "scene.xml"
    return None


def card_slug(info: dict[str, Any]) -> str:
    return info["device"].replace(" ", "_").replace("/", "_").lower()


def write_results(name: str, info: dict[str, Any], rows: list[dict[str, Any]], columns: list[str],
                  out_dir: Path = RESULTS_DIR, extra: dict[str, Any] | None = None,
                  notes: list[str] | None = None, complete: bool = True) -> Path:
    """Writes `<date>_<card>_<name>.json` and `.md` (a table of `columns`, then `notes`, one a line);
    returns the JSON path. `complete=False`: the rows so far of a run still going (scripts write after
    every row, so a run cut short keeps what it measured), marked in both files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    stem = f"{info['date'][:10]}_{card_slug(info)}_{name}"
    notes = list(notes or []) + ([] if complete else ["PARTIAL: the run stopped early"])
    payload = {"benchmark": name, "info": info, "rows": rows, **(extra or {}), "complete": complete}
    json_path = out_dir / f"{stem}.json"
    tmp = json_path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    tmp.replace(json_path)
    lines = [f"# {name} on {info['device']} ({info['date']}, jax {info['jax']}, mujoco {info['mujoco']})", "",
             "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(c)) for c in columns) + " |")
    if notes:
        lines += [""] + [f"- {note}" for note in notes]
    (out_dir / f"{stem}.md").write_text("\n".join(lines) + "\n")
    return json_path


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:,.0f}" if abs(value) >= 100 else f"{value:.3g}"
    return "" if value is None else str(value)


def summary_notes(ratios: dict[str, float], targets: list[dict[str, Any]]) -> list[str]:
    """Markdown lines for the ratios and target checks of a run."""
    lines = [f"ratio {name}: {value:.3f}" for name, value in ratios.items()]
    for t in targets:
        value = "" if t["value"] is None else f"{t['value']:.3g} "
        lines.append(f"target {t['target']} (>= {t['threshold']:g}): {value}{'met' if t['met'] else 'NOT met'}")
    return lines
