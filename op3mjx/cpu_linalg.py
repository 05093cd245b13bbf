"""Batched Cholesky and triangular solves on the CPU without jaxlib 0.10's deadlocking LAPACK kernels.

MJX factorises the mass matrix (`smooth.factor_m`) and the Newton solver's Hessian with
`jax.scipy.linalg.cho_factor` / `cho_solve`. Under `vmap` these become one batched LAPACK call
(`lapack_spotrf_ffi`, `lapack_strsm_ffi`) whose jaxlib 0.10 kernel splits the batch into chunks on the
XLA CPU thread pool and blocks until they finish. On a small CPU (2 cores) a program with 128 or more
envs then stops for good: the calling pool threads sit in `jax::ParallelBatchMap` ->
`BlockingCounter::Wait`, the workers idle, no error (seen with gdb on the 2-core dev machine, jax 0.10.2:
3 of 3 256-env PPO runs hung within 4 minutes). jaxlib 0.9 has no such fan-out and open-source builds
from 0.11.1 run the batch inline, so only 0.10.x and 0.11.0 are affected.

`use_xla_linalg_on_cpu()` lowers the two primitives on the CPU platform to XLA's own `cholesky` and
`triangular_solve` HLO ops (the lowerings jax already uses on TPU; XLA:CPU expands them into plain
loops), which never touch that thread pool. Results agree with LAPACK to float32 rounding. GPU
lowerings are untouched. Set `OP3MJX_CPU_LAPACK=1` to keep jax's LAPACK lowering (to compare).
"""

from __future__ import annotations

import os

from jax._src.interpreters import mlir
from jax._src.lax import linalg as lax_linalg

AFFECTED_JAXLIB = ((0, 10, 0), (0, 11, 1))  # [first, end) of the jaxlib releases with the fan-out

_state = {"applied": False}


def _version(text: str) -> tuple[int, ...]:
    parts = []
    for p in text.split(".")[:3]:
        digits = "".join(c for c in p if c.isdigit())
        parts.append(int(digits or 0))
    return tuple(parts)


def needs_patch(jaxlib_version: str | None = None) -> bool:
    """Whether this jaxlib (default: the installed one) has the deadlocking batched LAPACK kernels."""
    if jaxlib_version is None:
        import jaxlib
        jaxlib_version = jaxlib.__version__
    first, end = AFFECTED_JAXLIB
    return first <= _version(jaxlib_version) < end


def use_xla_linalg_on_cpu() -> bool:
    """Registers the HLO lowerings of Cholesky and triangular solve for the CPU platform, once.

    Idempotent; must run before the programs that use them are first compiled (importing
    `op3mjx.env` does it). Returns whether the lowering is now in place."""
    if _state["applied"]:
        return True
    if os.environ.get("OP3MJX_CPU_LAPACK", "") == "1" or not needs_patch():
        return False
    mlir.register_lowering(lax_linalg.cholesky_p, lax_linalg._cholesky_lowering, platform="cpu")
    mlir.register_lowering(lax_linalg.triangular_solve_p, lax_linalg._triangular_solve_lowering,
                           platform="cpu")
    _state["applied"] = True
    return True
