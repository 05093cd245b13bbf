"""Test-suite settings: fast XLA compiles on CPU and a compilation cache shared by all tests.

MJX programs take tens of seconds to compile on 2 CPU cores; the suite trades some run time for
compile time (`op3mjx.jax_setup.CPU_COMPILE_FLAGS`: LLVM optimisation level 0, XLA's older CPU fusion
emitters) and reuses identical programs across tests through JAX's persistent cache. Both are set before
jax is first imported.
"""

import os
import tempfile

import pytest

from op3mjx import jax_setup  # imports no jax

_CACHE = os.environ.get("OP3MJX_TEST_JAX_CACHE", os.path.join(tempfile.gettempdir(), "op3mjx_test_jax_cache"))
jax_setup.configure(_CACHE)  # the sweep's CPU compile flags, also for the subprocesses tests start

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", _CACHE)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


# modules by their single-process CPU time, longest first (session-8 cold run: 15, 15, 12, 12, 5, 3 min);
# the workers take modules in this order, so the long ones start at once and the short ones fill the end
_LONGEST_MODULES_FIRST = ("test_sweep.py", "test_env.py", "test_train_cli.py", "test_benchmarks.py",
                          "test_scenarios.py", "test_robustness.py")


def pytest_xdist_auto_num_workers(config):
    """`-n auto`: one worker per core, at most 4; one for GPU tests (each process would claim the card)."""
    if os.environ.get("OP3MJX_GPU_TESTS") == "1":
        return 1
    return max(1, min(4, len(os.sched_getaffinity(0))))


def pytest_collection_modifyitems(config, items):
    """Longest modules first (see above); GPU-scale tests run only with OP3MJX_GPU_TESTS=1 (CI has no GPU)."""
    rank = {name: i for i, name in enumerate(_LONGEST_MODULES_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: order within a module kept
    if os.environ.get("OP3MJX_GPU_TESTS") == "1":
        return
    skip = pytest.mark.skip(reason="GPU-scale test: set OP3MJX_GPU_TESTS=1 on a GPU machine")
    for item in items:
        if "gpu" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(autouse=True, scope="module")
def _drop_compiled_programs_after_each_module():
    """One pytest process compiles hundreds of MJX programs; on CPU each keeps its code mapped, and the
    kernel's map-count limit (65530) ends a long run with "LLVM compilation error: Cannot allocate memory"
    (seen in the sweep's worker processes). Modules rarely share programs, and the persistent cache
    reloads those they do."""
    yield
    jax.clear_caches()
