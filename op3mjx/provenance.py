"""Where a result came from: op3mjx's git commit, the stack's package versions and the jax devices
(written into run dirs' config.json and exported policies' policy.json)."""

from __future__ import annotations

import importlib.metadata
import platform
import socket
import subprocess
from pathlib import Path
from typing import Iterable

STACK = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint", "numpy",
         "tensorboardX", "jax-cuda12-plugin")


def git_commit() -> dict:
    """{"commit": HEAD of the op3mjx checkout, "dirty": tracked files changed}; None for both outside git."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(dirty) if commit else None}


def package_versions(names: Iterable[str] = STACK) -> dict[str, str | None]:
    """{"python": version, name: installed version or None} for each distribution name."""
    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def environment_info() -> dict:
    """Versions of the stack, the device(s) jax uses, the host and the git commit."""
    import jax

    devices = jax.local_devices()
    return {
        "versions": package_versions(),
        "device": {"platform": devices[0].platform, "kind": devices[0].device_kind, "count": len(devices),
                   "backend": jax.default_backend()},
        "host": socket.gethostname(),
        "git": git_commit(),
    }
