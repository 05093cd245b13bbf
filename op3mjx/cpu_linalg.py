"""Batched Cholesky and triangular solves on the CPU without jaxlib 0.10's deadlocking LAPACK fan-out.

MJX factorises the mass matrix (`smooth.factor_m`) and the Newton solver's Hessian with
`jax.scipy.linalg.cho_factor` / `cho_solve`. Under `vmap` each becomes one batched LAPACK call
(`lapack_spotrf_ffi`, `lapack_strsm_ffi`). In jaxlib 0.10 such a kernel runs the batch inline while
(batch x its cost per matrix) < 200000 and otherwise splits it into chunks on the XLA CPU thread pool and
blocks until they finish (`jax::ParallelBatchMap`). On a small CPU that wait can last for ever: every pool
thread sits in the same wait, the workers idle, no error. Seen with gdb on the 2-core dev machine (jax
0.10.2): 3 of 3 256-env PPO runs hung within 4 minutes; batches of <= 64 envs (26 x 26 matrices) run
inline and never hung. jaxlib 0.9 has no fan-out and open-source builds from 0.11.1 run the batch inline,
so only 0.10.x and 0.11.0 are patched.

`use_chunked_lapack_on_cpu()` registers CPU lowerings of the two primitives that cut a batch into static
slices small enough to stay on the inline path (cost bounded by k^3, k the largest matrix dimension) and
lower each slice with jax's own LAPACK rule. Each slice is the same kernel on the same matrices, so
results are bitwise those of one call; a batch that already fits is lowered exactly as before. Independent
slices may still run side by side on the pool, none waits on it. GPU lowerings are untouched. Set
`OP3MJX_CPU_LAPACK=1` to keep jax's lowering unchanged (to compare).
"""

from __future__ import annotations

import math
import os

import jax.numpy as jnp

AFFECTED_JAXLIB = ((0, 10, 0), (0, 11, 1))  # [first, end) of the jaxlib releases with the fan-out
INLINE_COST = 200_000  # jaxlib 0.10's kernels run a batch inline while batch x cost per matrix is below this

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


def chunk_size(*shapes: tuple[int, ...]) -> int:
    """Matrices per LAPACK call that keep the kernel inline: a conservative cost of k^3 per matrix, k the
    largest of the operands' two trailing dimensions."""
    k = max(max(s[-2:]) for s in shapes)
    return max(1, (INLINE_COST - 1) // k ** 3)


def _chunked(prim, lapack_rule):
    """A CPU lowering rule for `prim`: `lapack_rule` on static slices of at most `chunk_size` matrices."""
    from jax._src.interpreters import mlir

    def rule(ctx, *operands, **params):
        shapes = [a.shape for a in ctx.avals_in]
        batch_shape = shapes[0][:-2]
        batch, chunk = math.prod(batch_shape), chunk_size(*shapes)
        if batch <= chunk:
            return lapack_rule(ctx, *operands, **params)

        def sliced(*xs, **kw):  # lower_fun passes the primitive's parameters back as keywords
            flat = [x.reshape((batch,) + x.shape[-2:]) for x in xs]
            parts = [prim.bind(*(f[i:i + chunk] for f in flat), **kw) for i in range(0, batch, chunk)]
            out = jnp.concatenate(parts, axis=0)
            return out.reshape(batch_shape + out.shape[1:])
        return mlir.lower_fun(sliced, multiple_results=False)(ctx, *operands, **params)
    return rule


def use_chunked_lapack_on_cpu() -> bool:
    """Registers the chunked CPU lowerings of Cholesky and triangular solve, once.

    Idempotent; must run before the programs that use them are first compiled (importing `op3mjx.env`
    or `benchmarks.common` does it). Returns whether the lowering is in place."""
    if _state["applied"]:
        return True
    if os.environ.get("OP3MJX_CPU_LAPACK", "") == "1" or not needs_patch():
        return False
    # private jax names, imported only for the jaxlib releases this was written against
    from jax._src.interpreters import mlir
    from jax._src.lax import linalg as lax_linalg
    mlir.register_lowering(lax_linalg.cholesky_p,
                           _chunked(lax_linalg.cholesky_p, lax_linalg._cholesky_cpu_lowering), platform="cpu")
    mlir.register_lowering(lax_linalg.triangular_solve_p,
                           _chunked(lax_linalg.triangular_solve_p, lax_linalg._triangular_solve_cpu_lower),
                           platform="cpu")
    _state["applied"] = True
    return True
