"""The process-wide jax settings of the sweep and of the test suite: XLA flags and the compilation cache.

`configure(cache_dir)` puts them in the environment, so that every child process inherits them, and into
this process's jax. It imports no jax, so it can run before jax's import (tests/conftest.py does). It can
also run after it (the sweep parses --jax-cache first), but not after jax's backend has started: XLA reads
XLA_FLAGS once, at the first computation (which is why the CPU flags still apply then), while jax reads its
JAX_* variables at its import (which is why `configure` also sets a jax already imported through its config).
"""

from __future__ import annotations

import importlib.metadata
import importlib.util
import os
import sys

# XLA flags for CPU-only runs, which are compile bound at small sizes: LLVM optimisation level 0 and XLA's
# older CPU fusion emitters. Together they halve an MJX env-step compile (paper terrain, 4 envs, 2 cores:
# 30 s -> 16 s, bit-identical results); level 0 runs slower (a gait step of 4 envs 1.6 s instead of 0.35 s).
CPU_COMPILE_FLAGS = (("--xla_backend_optimization_level", "0"), ("--xla_cpu_use_fusion_emitters", "false"))
MIN_COMPILE_TIME_S = "1.0"  # programs that compile faster than this (seconds) are not cached


def gpu_plugin_installed() -> bool:
    """Whether a jax GPU plugin is installed (decided without importing jax)."""
    for dist in importlib.metadata.distributions():
        name = (dist.metadata.get("Name") or "").lower().replace("_", "-")
        if name.startswith(("jax-cuda", "jax-rocm", "jaxlib-cuda")) or name in ("jax-tpu", "libtpu"):
            return True
    return any(importlib.util.find_spec(m) is not None for m in ("jax_cuda12_plugin", "jax_cuda13_plugin"))


def cpu_only() -> bool:
    """Whether jax can only run on the CPU here: JAX_PLATFORMS=cpu, or no GPU plugin installed."""
    return os.environ.get("JAX_PLATFORMS", "").strip().lower() == "cpu" or not gpu_plugin_installed()


def configure(cache_dir: str | None) -> dict:
    """Sets the XLA flags and compile cache of this process and of every process it starts.

    Without a GPU (`cpu_only`): CPU_COMPILE_FLAGS, each unless XLA_FLAGS already sets it. Unless cache_dir
    is None or 'none': JAX's persistent compilation cache in cache_dir ('~' expanded), so a rerun or a
    resumed run does not compile again and runs with the same env share identical programs (the env
    reset); JAX_COMPILATION_CACHE_DIR and JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS, where set already,
    take precedence. Returns XLA_FLAGS and JAX_COMPILATION_CACHE_DIR as set (what the sweep records)."""
    for flag, value in CPU_COMPILE_FLAGS if cpu_only() else ():
        if flag not in os.environ.get("XLA_FLAGS", ""):
            os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {flag}={value}".strip()
    if cache_dir and cache_dir.lower() != "none":
        os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.abspath(os.path.expanduser(cache_dir)))
        os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", MIN_COMPILE_TIME_S)
    jax = sys.modules.get("jax")  # imported already: it read the JAX_* variables before they were set
    if jax is not None:
        if os.environ.get("JAX_COMPILATION_CACHE_DIR") and not jax.config.values.get("jax_compilation_cache_dir"):
            jax.config.update("jax_compilation_cache_dir", os.environ["JAX_COMPILATION_CACHE_DIR"])
        if os.environ.get("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"):
            jax.config.update("jax_persistent_cache_min_compile_time_secs",
                              float(os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"]))
    return {"XLA_FLAGS": os.environ.get("XLA_FLAGS", ""),
            "JAX_COMPILATION_CACHE_DIR": os.environ.get("JAX_COMPILATION_CACHE_DIR")}
