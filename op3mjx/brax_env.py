"""OP3Env adapted for brax's training wrappers: what `loop.train` and `ppo_brax` train on."""

from __future__ import annotations

from typing import Callable

import numpy as np

FIRST_INFO_KEY = "op3mjx_first_info"


class PackedState:
    """A pytree (e.g. mjx.Data) stored without its zero-size leaves; their shapes/dtypes are static aux data.

    mjx.Data of the OP3 has 16 zero-size arrays (act, mocap_pos, eq_active, ten_* ...): orbax refuses to
    save zero-size arrays ("Cannot save arrays with zero size") and the loop's host reshape
    `reshape((-1,) + shape[2:])` cannot infer -1 for them, so the training loop could not start or
    checkpoint an OP3 run. Packing drops them from the env state the loop sees; `unpack` rebuilds them (zeros:
    they hold no data, so it is exact).
    """

    def __init__(self, leaves, treedef, empty):
        self.leaves, self.treedef, self.empty = list(leaves), treedef, empty

    @classmethod
    def pack(cls, tree) -> "PackedState":
        import jax
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        empty = tuple((i, tuple(x.shape), np.dtype(x.dtype).name) for i, x in enumerate(leaves) if x.size == 0)
        drop = {i for i, _, _ in empty}
        return cls([x for i, x in enumerate(leaves) if i not in drop], treedef, empty)

    def unpack(self):
        import jax
        import jax.numpy as jnp
        kept, empty = iter(self.leaves), {i: (shape, dtype) for i, shape, dtype in self.empty}
        leaves = [jnp.zeros(*empty[i]) if i in empty else next(kept) for i in range(self.treedef.num_leaves)]
        return jax.tree_util.tree_unflatten(self.treedef, leaves)

    def tree_flatten(self):
        return tuple(self.leaves), (self.treedef, self.empty)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        return cls(leaves, *aux)


def _register_packed_state():
    import jax
    try:
        jax.tree_util.register_pytree_node_class(PackedState)
    except ValueError:  # already registered (module reloaded)
        pass


_register_packed_state()


def randomization_fn(environment) -> Callable | None:
    """brax-style `randomization_fn` for the env's `EnvConfig.randomization` (None: no model randomisation)."""
    from op3mjx import randomize
    config = environment.config.randomization
    if config is None or not config.randomizes_model:
        return None
    return randomize.make_randomization_fn(environment.mj_model, config)


def training_env(environment):
    """`environment` adapted for brax's training wrappers (what loop.train / ppo_brax get).

    Four workarounds, all in this innermost wrapper around the un-batched env:

    1. Episode info on auto-reset: brax's AutoResetWrapper (used by loop.train and brax's ppo.train)
       restores only `pipeline_state` and `obs` of the first state when an episode ends, but OP3Env keeps
       episode state in `state.info` (phase, gait_step, last_x, start_x, gait, acc_window, the balls'
       launch state), which would otherwise carry over from the finished episode (OP3Env.step takes its
       clock and progress origin from the restored physics state; the balls' ages and next ball would
       still be the old episode's). The wrapper stores the reset info and restores it at the first step of every episode,
       recognised by EpisodeWrapper's step counter being 0 (AutoReset zeroes it for envs that were done; on
       the very first step this restores the same values). Assumes action_repeat = 1 (what `op3mjx.train.run` uses).
       So, as in brax generally, every episode of an env replays that env's first reset: its start offset,
       IMU bias and vibration signal are drawn once per env (num_envs distinct draws per run), not per
       episode.
    2. `pipeline_state` is a PackedState (no zero-size arrays; see there).
    3. Metrics added by outer wrappers: OP3Env.step returns a new metrics dict, dropping keys a wrapper put in
       (brax's EvalWrapper adds 'reward' at reset), so brax's Evaluator (ppo_brax, train evals) fails with
       "scan body function carry input and carry output must have the same pytree structure". The wrapper
       keeps the incoming keys (the env's own values win; EvalWrapper then overwrites 'reward').
    4. Domain randomisation: brax's DomainRandomizationVmapWrapper swaps in each env's model on
       `env.unwrapped` and calls ITS reset/step, which would skip this wrapper; so this wrapper is its own
       `unwrapped` and forwards `sys` to the env. The info rng is not restored at an episode start, so
       per-step random draws (ball launches, IMU noise) differ between an env's episodes.
    5. Per-episode courses: with `EnvConfig.course` the env's `lifelong_info` (the course, the curriculum level)
       is not restored; instead a new course is drawn from the info rng at every episode's first step, at the
       env's current curriculum level, so every episode of every env walks its own course.
    """
    import jax
    import jax.numpy as jnp
    from brax.envs.base import Wrapper

    class TrainingEnv(Wrapper):
        @property
        def unwrapped(self):
            return self

        @property
        def sys(self):
            return self.env.sys

        @sys.setter
        def sys(self, value):
            self.env.sys = value

        def reset(self, rng):
            state = self.env.reset(rng)
            state.info[FIRST_INFO_KEY] = dict(state.info)
            return state.replace(pipeline_state=PackedState.pack(state.pipeline_state))

        def step(self, state, action):
            info = dict(state.info)
            steps = info.get("steps")
            if steps is not None:
                new_episode = steps == 0
                lifelong = set(getattr(self.env, "lifelong_info", ()))
                info.update({k: jnp.where(new_episode, v, info[k]) for k, v in info[FIRST_INFO_KEY].items()
                             if k != "rng" and k not in lifelong})
                if "course_edges" in lifelong:  # a new course for every episode (see 5.)
                    info["rng"], key = jax.random.split(info["rng"])
                    drawn = self.env.draw_course(info, key)
                    info.update({k: jnp.where(new_episode, drawn[k], info[k]) for k in ("course_edges", "course_heights")})
            state = state.replace(pipeline_state=state.pipeline_state.unpack(), info=info)
            out = self.env.step(state, action)
            metrics = {**state.metrics, **out.metrics}  # keep metrics added by outer wrappers (see 3.)
            return out.replace(pipeline_state=PackedState.pack(out.pipeline_state), metrics=metrics)

    return TrainingEnv(environment)
