"""op3mjx.cpu_linalg: on the CPU a batched Cholesky / triangular solve is cut into LAPACK calls small enough
for jaxlib 0.10's kernels to run inline (a larger one can deadlock), with bitwise the same results."""

import math
import os
import re

import jax
import numpy as np
import pytest

from op3mjx import cpu_linalg
from op3mjx import env as env_lib  # applies the lowering on import


@pytest.mark.parametrize("version, affected", [
    ("0.9.2", False), ("0.10.0", True), ("0.10.2", True), ("0.11.0", True), ("0.11.1", False),
    ("0.11.2", False), ("0.10.2.dev20261201", True), ("1.0.0", False)])
def test_only_the_jaxlib_releases_with_the_batched_fan_out_are_patched(version, affected):
    assert cpu_linalg.needs_patch(version) is affected


def test_importing_the_env_applies_the_lowering_on_affected_jaxlibs():
    expected = cpu_linalg.needs_patch() and os.environ.get("OP3MJX_CPU_LAPACK", "") != "1"
    assert env_lib.cpu_linalg._state["applied"] is expected


def test_chunks_stay_below_the_inline_cost():
    n = 26  # the OP3's nv
    chunk = cpu_linalg.chunk_size((n, n))
    assert chunk * n ** 3 < cpu_linalg.INLINE_COST <= (chunk + 1) * n ** 3
    assert cpu_linalg.chunk_size((n, n), (n, 300)) < chunk  # a wide right-hand side costs more
    assert cpu_linalg.chunk_size((200, 200)) == 1


def _factor_and_solve(a, b):
    factor = jax.scipy.linalg.cho_factor(a, lower=True)
    return jax.numpy.tril(factor[0]), jax.scipy.linalg.cho_solve(factor, b)


def test_batched_cholesky_is_split_into_inline_lapack_calls_with_identical_results():
    rng = np.random.default_rng(0)
    n, batch = 26, 256  # a batch of envs for which one LAPACK call would fan out
    x = rng.standard_normal((batch, n, n)).astype(np.float32)
    a = x @ x.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)
    b = rng.standard_normal((batch, n)).astype(np.float32)
    fn = jax.jit(jax.vmap(_factor_and_solve))
    hlo = fn.lower(a, b).as_text()
    chunk = cpu_linalg.chunk_size((n, n))
    if cpu_linalg.needs_patch():
        assert cpu_linalg.use_chunked_lapack_on_cpu()
        potrf = re.findall(r"lapack_spotrf_ffi.*?\(tensor<(\d+)x26x26xf32>", hlo)
        assert len(potrf) == math.ceil(batch / chunk), "one LAPACK call per slice"
        assert max(int(s) for s in potrf) <= chunk
        trsm_batches = [int(s) for s in re.findall(r"lapack_strsm_ffi.*?\(tensor<(\d+)x26x26xf32>", hlo)]
        assert trsm_batches and max(trsm_batches) <= chunk
    chol, sol = jax.device_get(fn(a, b))
    np.testing.assert_allclose(chol, np.linalg.cholesky(a.astype(np.float64)), rtol=0, atol=1e-5)
    np.testing.assert_allclose(sol, np.linalg.solve(a.astype(np.float64), b[..., None])[..., 0],
                               rtol=0, atol=1e-5)
    # a slice that fits one inline call is lowered as before: the split batch gives bitwise its results
    for start in (0, chunk * 5 + 3, batch - chunk):
        part = jax.device_get(fn(a[start:start + chunk], b[start:start + chunk]))
        np.testing.assert_array_equal(part[0], chol[start:start + chunk])
        np.testing.assert_array_equal(part[1], sol[start:start + chunk])
