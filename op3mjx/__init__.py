"""op3mjx: a JAX/MJX training stack in which a simulated ROBOTIS OP3 learns, by deep RL, to adjust a
classic walking-pattern generator on uneven terrain."""

import contextlib
import importlib.abc
import importlib.machinery
import os
import sys

# Offscreen rendering backend; must be chosen before mujoco is first imported.
os.environ.setdefault("MUJOCO_GL", "egl")


class _StderrImportFinder(importlib.abc.MetaPathFinder):
    """Runs one module's import with its prints sent to stderr.

    `mujoco.mjx.warp` prints "Failed to import warp ..." on stdout when NVIDIA Warp is absent (we use
    MJX's JAX backend), which would corrupt the JSON our CLIs write to stdout. Lazy: nothing is imported
    here, so `op3mjx.deploy` stays numpy-only.
    """

    def __init__(self, name: str):
        self.name = name

    def find_spec(self, fullname, path, target=None):
        if fullname != self.name:
            return None
        spec = importlib.machinery.PathFinder.find_spec(fullname, path, target)
        if spec is not None and spec.loader is not None:
            exec_module = spec.loader.exec_module

            def exec_to_stderr(module):
                with contextlib.redirect_stdout(sys.stderr):
                    exec_module(module)

            spec.loader.exec_module = exec_to_stderr
        return spec


if not any(isinstance(f, _StderrImportFinder) for f in sys.meta_path):
    sys.meta_path.insert(0, _StderrImportFinder("mujoco.mjx.warp"))
