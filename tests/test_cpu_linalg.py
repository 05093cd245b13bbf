"""op3mjx.cpu_linalg: batched Cholesky / triangular solves on the CPU lower to XLA's own ops, not jaxlib
0.10's LAPACK kernels (which can deadlock at 128+ envs), and still give the right answer."""

import jax
import numpy as np
import pytest

import op3mjx.env  # noqa: F401  (applies the lowering on import)
from op3mjx import cpu_linalg


@pytest.mark.parametrize("version, affected", [
    ("0.9.2", False), ("0.10.0", True), ("0.10.2", True), ("0.11.0", True), ("0.11.1", False),
    ("0.11.2", False), ("0.10.2.dev20261201", True), ("1.0.0", False)])
def test_only_the_jaxlib_releases_with_the_batched_fan_out_are_patched(version, affected):
    assert cpu_linalg.needs_patch(version) is affected


def _cho_solve_batch(a, b):
    def one(a, b):
        factor = jax.scipy.linalg.cho_factor(a, lower=True)
        return jax.numpy.tril(factor[0]), jax.scipy.linalg.cho_solve(factor, b)
    return jax.jit(jax.vmap(one))


def test_batched_cholesky_on_cpu_uses_no_lapack_and_is_exact():
    rng = np.random.default_rng(0)
    n, batch = 26, 256  # the OP3's nv, a batch of envs where the LAPACK kernel fans out
    x = rng.standard_normal((batch, n, n)).astype(np.float32)
    a = x @ x.transpose(0, 2, 1) + n * np.eye(n, dtype=np.float32)
    b = rng.standard_normal((batch, n)).astype(np.float32)
    fn = _cho_solve_batch(a, b)
    hlo = fn.lower(a, b).as_text()
    if cpu_linalg.needs_patch():
        assert cpu_linalg.use_xla_linalg_on_cpu()
        assert "lapack" not in hlo, "the CPU lowering still calls jaxlib's LAPACK kernels"
        assert "cholesky" in hlo and "triangular_solve" in hlo
    chol, sol = jax.device_get(fn(a, b))
    np.testing.assert_allclose(chol, np.linalg.cholesky(a.astype(np.float64)), rtol=0, atol=1e-5)
    np.testing.assert_allclose(sol, np.linalg.solve(a.astype(np.float64), b[..., None])[..., 0],
                               rtol=0, atol=1e-5)
