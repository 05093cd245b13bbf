"""op3mjx.jax_setup: the XLA flags and compile cache it sets, before or after jax's import, in fresh processes
(the test process's own jax is configured already, by conftest.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from op3mjx import jax_setup

REPO = Path(__file__).resolve().parent.parent

# configure(cache_dir) with jax imported before it or not, then a computation; prints what each ends up as
_PROBE = r"""
import json, os, sys
from op3mjx import jax_setup
if sys.argv[1] == "jax_first":
    import jax
returned = jax_setup.configure(sys.argv[2])
import jax
import jax.numpy as jnp
jnp.ones(1).block_until_ready()
print(json.dumps({"returned": returned, "XLA_FLAGS": os.environ.get("XLA_FLAGS"),
                  "env_cache": os.environ.get("JAX_COMPILATION_CACHE_DIR"),
                  "cache": jax.config.values["jax_compilation_cache_dir"],
                  "min_time": jax.config.values["jax_persistent_cache_min_compile_time_secs"]}))
"""


def _probe(order: str, cache_dir: str, **env: str) -> dict:
    clean = {k: v for k, v in os.environ.items()
             if k not in ("XLA_FLAGS", "JAX_COMPILATION_CACHE_DIR", "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS")}
    r = subprocess.run([sys.executable, "-c", _PROBE, order, cache_dir], capture_output=True, text=True,
                       cwd=REPO, env={**clean, "JAX_PLATFORMS": "cpu", **env}, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize("order", ["jax_first", "setup_first"])
def test_cpu_flags_and_cache_reach_jax_whether_or_not_it_was_imported_first(tmp_path, order):
    cache = tmp_path / "cache"
    got = _probe(order, str(cache), XLA_FLAGS="--xla_backend_optimization_level=2")
    flags = got["XLA_FLAGS"].split()
    assert flags.count("--xla_backend_optimization_level=2") == 1  # the user's own value is kept
    assert not any(f.startswith("--xla_backend_optimization_level=0") for f in flags)
    assert "--xla_cpu_use_fusion_emitters=false" in flags
    assert got["cache"] == got["env_cache"] == str(cache)
    assert got["min_time"] == float(jax_setup.MIN_COMPILE_TIME_S)
    assert got["returned"] == {"XLA_FLAGS": got["XLA_FLAGS"], "JAX_COMPILATION_CACHE_DIR": str(cache)}


def test_no_cache_and_a_users_cache_folder_wins(tmp_path):
    got = _probe("jax_first", "none")
    assert got["cache"] is None and got["env_cache"] is None
    assert got["XLA_FLAGS"] == " ".join(f"{flag}={value}" for flag, value in jax_setup.CPU_COMPILE_FLAGS)
    mine = str(tmp_path / "mine")
    got = _probe("setup_first", str(tmp_path / "other"), JAX_COMPILATION_CACHE_DIR=mine)
    assert got["cache"] == got["env_cache"] == mine
