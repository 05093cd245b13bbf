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

Restoring one step never silently falls back: an unreadable checkpoint
raises ``CheckpointError``; one written by another algorithm / env /
network / env count raises ``CheckpointMismatchError`` (a ``ValueError``)
naming the differing field or leaf.  A resume (``restore_newest_readable``)
tries the candidates newest first and continues from the first readable
one, with a warning naming the unreadable ones and the updates lost; those
are set aside as ``<step>.unreadable`` so that the run can save that step
again.  The log noise of orbax's failed reads (asyncio tasks, each with a
traceback) is silenced; the first failure is the error.
"""

from __future__ import annotations

import contextlib
import gc
import json
import logging
import os
import shutil
import sys
from typing import Any, Callable, Dict, Iterator, List, Optional, Sequence, Tuple, TypeVar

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


UNREADABLE_SUFFIX = ".unreadable"  # an unreadable step set aside by a resume: <step>.unreadable
_T = TypeVar("_T")


def _reason(e: Exception) -> str:
    """``Type: message`` of an orbax/tensorstore error, without the tensorstore spec it appends (one line)."""
    text = str(e).split(" [tensorstore_spec")[0].splitlines()[0] if str(e) else ""
    return f"{type(e).__name__}: {text[:200]}"


@contextlib.contextmanager
def _quiet_failed_reads() -> Iterator[None]:
    """Silences what orbax's concurrent reads print when one fails: the sibling asyncio tasks' failures
    (``asyncio`` / ``absl`` log records with tracebacks, and exceptions reaching ``sys.unraisablehook``
    when the failed futures are collected, done here before the hook is put back)."""
    loggers = [logging.getLogger(name) for name in ("asyncio", "absl")]
    levels, hook = [lg.level for lg in loggers], sys.unraisablehook
    for lg in loggers:
        lg.setLevel(logging.CRITICAL)
    sys.unraisablehook = lambda unraisable: None
    try:
        yield
    except Exception:
        gc.collect()
        raise
    finally:
        sys.unraisablehook = hook
        for lg, level in zip(loggers, levels):
            lg.setLevel(level)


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
        os.makedirs(self.directory, exist_ok=True)  # orbax 0.12.4 refuses create=True with active_processes
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep, enable_async_checkpointing=False,
            create=False, multiprocessing_options=ocp.options.MultiprocessingOptions(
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
            with _quiet_failed_reads():
                out = self._manager.restore(int(step), args=ocp.args.Composite(
                    meta=ocp.args.JsonRestore()))
            meta = out["meta"]
        except Exception as e:  # orbax raises many types
            raise CheckpointError(
                f"checkpoint {path} is unreadable (metadata): {_reason(e)}") from e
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
        restored = self._read_state(step, abstract)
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

    def _read_state(self, step: int, abstract: Dict[str, np.ndarray]) -> Dict[str, Any]:
        """The arrays of ``step`` restored into ``abstract``'s shapes and dtypes; CheckpointError if unreadable."""
        try:
            with _quiet_failed_reads():
                out = self._manager.restore(int(step), args=ocp.args.Composite(
                    state=ocp.args.StandardRestore(abstract)))
            return out["state"]
        except Exception as e:
            raise CheckpointError(
                f"checkpoint {os.path.join(self.directory, str(step))} is corrupt or "
                f"unreadable: {_reason(e)}") from e

    def check_readable(self, step: int) -> Dict[str, Any]:
        """The meta of ``step`` after reading every array it lists (what a restore reads; nothing is kept);
        CheckpointError if any part is unreadable."""
        meta = self.read_meta(step)
        abstract = _named([np.zeros(shape, dtype) for _, shape, dtype in meta.get("leaves", [])])
        self._read_state(step, abstract)
        return meta

    def set_aside(self, step: int) -> str:
        """Renames the (unreadable) ``step`` to ``<step>.unreadable`` (replacing an older one); returns the new path."""
        path = os.path.join(self.directory, str(step))
        aside = path + UNREADABLE_SUFFIX
        if os.path.isdir(aside):
            shutil.rmtree(aside)
        os.replace(path, aside)
        self._manager.reload()
        return aside


def resume_candidates(*checkpointers: Optional[Checkpointer]) -> List[Tuple[Checkpointer, int]]:
    """Every (checkpointer, step) a resume may continue from, in the order it tries them: newest step
    first, on a tie the checkpointer given first (the full one before the portable one: an exact
    resume); None entries are skipped."""
    found = [(i, c, s) for i, c in enumerate(checkpointers) if c is not None for s in c.all_steps()]
    return [(c, s) for _, c, s in sorted(found, key=lambda ics: (-ics[2], ics[0]))]


def restore_newest_readable(candidates: Sequence[Tuple[Checkpointer, int]],
                            read: Callable[[Checkpointer, int], _T], set_aside: bool,
                            warn: Callable[[str], None] = logging.warning
                            ) -> Tuple[Checkpointer, int, _T]:
    """``(checkpointer, step, read(checkpointer, step))`` of the first candidate (newest first,
    ``resume_candidates``) that ``read`` gets without a CheckpointError. When newer ones were unreadable,
    ``warn`` says which, why, which one the run continues from and which updates are lost (redone), and
    with ``set_aside`` they are renamed ``<step>.unreadable``. CheckpointError if none is readable;
    a CheckpointMismatchError (a readable checkpoint of another setup) is raised at once."""
    failures = []
    for checkpointer, step in candidates:
        try:
            value = read(checkpointer, step)
        except CheckpointError as e:
            failures.append((checkpointer, step, e))
            continue
        if failures:
            newest = max(s for _, s, _ in failures)
            if newest == step:  # a portable checkpoint of the same update
                lost = "no update is lost"
            elif newest == step + 1:
                lost = f"the work of update {newest} is lost and done again"
            else:
                lost = f"the work of updates {step + 1}-{newest} is lost and done again"
            warn(f"unreadable checkpoint(s) skipped: {'; '.join(str(e) for _, _, e in failures)}. Resuming "
                 f"from {os.path.join(checkpointer.directory, str(step))} (update {step}) instead: {lost}")
            if set_aside:
                for c, s, _ in failures:
                    c.set_aside(s)
        return checkpointer, step, value
    raise CheckpointError("no readable checkpoint: " + "; ".join(str(e) for _, _, e in failures))


def _norm(x: Any) -> Any:
    """JSON round trip so tuples/lists and ints compare equal."""
    return json.loads(json.dumps(x))
