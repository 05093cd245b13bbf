"""Orbax checkpoints of the full training state, with strict validation.

Layout (``orbax.checkpoint.CheckpointManager``; one directory per saved
update count)::

    <checkpoint_dir>/<update_step>/
        state/   StandardSave of {"00000": array, "00001": array, ...}: the
                 leaves of {"train_state": TrainState, "env_state": State}
                 in ``jax.tree_util`` flatten order (env leaves with the
                 device axis merged: shape [num_envs, ...]).
        meta/    JsonSave: format tag, algorithm name + config, obs/action
                 sizes, num_envs, unroll_length, episode_length,
                 update_step, env_steps, and the path/shape/dtype of every
                 leaf.

A portable checkpoint (``loop.train``'s ``portable_checkpoint_dir``) has the
same layout with the ``TrainState`` alone (leaves of {"train_state": ...})
and ``env_state: "reset on restore"`` in its meta.

Orbax writes each step into ``<step>.orbax-checkpoint-tmp-*`` and renames it
into place when complete (atomic rename on POSIX), so a process killed
mid-save leaves only a tmp directory, which ``latest_step`` ignores.  Saving
is synchronous (no async thread) so that a returned ``save`` means "on disk".

Restoring never silently falls back: an unreadable checkpoint raises
``CheckpointError``; one written by another algorithm / env / network /
env count raises ``CheckpointMismatchError`` (a ``ValueError``) naming the
differing field or leaf.
"""

from __future__ import annotations

import json
import logging
import os
from typing import Any, Dict, List, Optional, Tuple

import jax
import numpy as np
import orbax.checkpoint as ocp

FORMAT = "op3mjx.algos.checkpoint/1"

# Meta fields that must match exactly on resume (the seed too: the randomised env models and the
# evaluation are rebuilt from it, not restored; the device count sets how envs and keys are split).
STRICT_META = ("format", "algorithm", "observation_size", "action_size",
               "num_envs", "num_devices", "unroll_length", "episode_length",
               "action_repeat", "normalize_observations", "seed")


class CheckpointError(RuntimeError):
    """A checkpoint exists but cannot be read (corrupt / truncated)."""


class CheckpointMismatchError(ValueError):
    """A checkpoint is readable but belongs to a different setup."""


def describe(tree: Any) -> List[Tuple[str, List[int], str]]:
    """``[(path, shape, dtype)]`` of the leaves of ``tree`` (flatten order)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return [(jax.tree_util.keystr(p), list(np.shape(x)), str(np.asarray(x).dtype)
             if not hasattr(x, "dtype") else str(x.dtype)) for p, x in leaves]


def _named(leaves: List[Any]) -> Dict[str, Any]:
    return {f"{i:05d}": leaf for i, leaf in enumerate(leaves)}


class Checkpointer:
    """Thin wrapper over ``ocp.CheckpointManager`` (see module docstring)."""

    def __init__(self, directory: str, max_to_keep: Optional[int] = 3):
        self.directory = os.path.abspath(os.fspath(directory))
        # this process alone: in a multi-process run one process (loop.train: process 0) reads and writes
        # checkpoints, so orbax must not wait at barriers for the others
        me = jax.process_index()
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, enable_async_checkpointing=False,
            create=True, multiprocessing_options=ocp.options.MultiprocessingOptions(
                primary_host=me, active_processes={me}))
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    def close(self) -> None:
        self._manager.close()

    def all_steps(self) -> List[int]:
        self._manager.reload()
        return list(self._manager.all_steps())

    def latest_step(self) -> Optional[int]:
        self._manager.reload()
        return self._manager.latest_step()

    def save(self, step: int, tree: Any, meta: Dict[str, Any]) -> None:
        """Save host pytree ``tree`` (numpy leaves) and JSON ``meta``."""
        leaves = [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]
        meta = dict(meta, format=FORMAT, leaves=describe(tree))
        json.dumps(meta)  # fail early (before writing) if not serialisable
        self._manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(_named(leaves)),
            meta=ocp.args.JsonSave(meta)), force=True)
        self._manager.wait_until_finished()

    def read_meta(self, step: int) -> Dict[str, Any]:
        path = os.path.join(self.directory, str(step))
        try:
            out = self._manager.restore(int(step), args=ocp.args.Composite(
                meta=ocp.args.JsonRestore()))
            meta = out["meta"]
        except Exception as e:  # orbax raises many types
            raise CheckpointError(
                f"checkpoint {path} is unreadable (metadata): "
                f"{type(e).__name__}: {e}") from e
        if not isinstance(meta, dict) or meta.get("format") != FORMAT:
            raise CheckpointError(
                f"checkpoint {path} has no valid op3mjx metadata "
                f"(format={meta.get('format') if isinstance(meta, dict) else None!r})")
        return meta

    def restore(self, step: int, target: Any,
                expected_meta: Dict[str, Any]) -> Tuple[Any, Dict[str, Any]]:
        """Restore into the structure of ``target`` after validating.

        ``target`` is a freshly initialised host pytree of the same run
        setup; its leaves give the expected paths/shapes/dtypes.
        """
        path = os.path.join(self.directory, str(step))
        meta = self.read_meta(step)
        for k in STRICT_META:
            want = FORMAT if k == "format" else expected_meta.get(k)
            got = meta.get(k)
            if _norm(got) != _norm(want):
                raise CheckpointMismatchError(
                    f"checkpoint {path} does not match this run: {k} is "
                    f"{got!r} in the checkpoint but {want!r} now")
        if meta.get("config") != expected_meta.get("config"):
            logging.warning("resuming %s with a changed config: %s -> %s",
                            path, meta.get("config"), expected_meta.get("config"))
        want_desc = describe(target)
        got_desc = [tuple(x) for x in meta.get("leaves", [])]
        want_desc = [tuple(x) for x in want_desc]
        if len(got_desc) != len(want_desc):
            raise CheckpointMismatchError(
                f"checkpoint {path} holds {len(got_desc)} arrays but this run's "
                f"state has {len(want_desc)} (different network or env state?)")
        for g, w in zip(got_desc, want_desc):
            if (g[0], list(g[1]), g[2]) != (w[0], list(w[1]), w[2]):
                raise CheckpointMismatchError(
                    f"checkpoint {path} does not match this run's state: leaf "
                    f"{g[0]} shape {g[1]} {g[2]} in the checkpoint vs "
                    f"{w[0]} shape {w[1]} {w[2]} now (network/obs size changed?)")
        t_leaves, treedef = jax.tree_util.tree_flatten(target)
        abstract = _named([np.zeros(np.shape(x), np.asarray(x).dtype)
                           for x in t_leaves])
        try:
            out = self._manager.restore(int(step), args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract)))
            restored = out["state"]
        except Exception as e:
            raise CheckpointError(
                f"checkpoint {path} is corrupt or unreadable: "
                f"{type(e).__name__}: {e}") from e
        leaves = []
        for name, w in zip(sorted(abstract), t_leaves):
            x = np.asarray(restored[name])
            wx = np.asarray(w)
            if x.shape != wx.shape or x.dtype != wx.dtype:
                raise CheckpointError(
                    f"checkpoint {path}: array {name} restored as {x.shape} "
                    f"{x.dtype}, expected {wx.shape} {wx.dtype}")
            leaves.append(x)
        return jax.tree_util.tree_unflatten(treedef, leaves), meta


def _norm(x: Any) -> Any:
    """JSON round trip so tuples/lists and ints compare equal."""
    return json.loads(json.dumps(x))
