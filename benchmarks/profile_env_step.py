"""Where one env step spends its time: the full `env.step` against each of its parts, batched.

Per env count, each part is timed the `env_throughput` way (one jitted `lax.scan` of `--env-steps`
calls, compile and a warm-up call excluded, median of `--repeats`), vmapped over the envs:

* `env_step`: `OP3Env.step` (random actions), the whole thing.
* `physics`: 128 raw `mjx.step`s with fixed controls (what `env_step` cannot avoid).
* `physics_sensor`: the same 128 steps as `OP3Env._simulate` runs them, controls per step and the
  accelerometer window collected (adds the per-step control feed and the sensor readout).
* `gait`: `gait.joint_targets` for the 128 control times (walking pattern + leg IK).
* `preprocess`: the preprocessing of a (128, 3) window, plus the observation's clipping.

Rows give seconds per env step (all envs together) and the share of `env_step`; the parts overlap
(`physics_sensor` includes `physics`), so the shares are not meant to add up. The remainder
`env_step - physics_sensor - gait - preprocess` is the reward, termination and bookkeeping.

    python -m benchmarks.profile_env_step --num-envs 8192 --preprocess wavelet
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import jax.numpy as jnp
from mujoco import mjx

from benchmarks import common, env_throughput
from op3mjx import env as env_lib
from op3mjx import gait, preprocess, scene

PARTS = ("env_step", "physics", "physics_sensor", "gait", "preprocess")
COLUMNS = ["part", "num_envs", "status", "seconds_per_env_step", "share_of_env_step", "compile_s"]


def part_steps(env: env_lib.OP3Env) -> dict:
    """name -> (carry -> carry) for each part; the carry is (env states, PRNG keys)."""
    window_len = env_lib.WINDOW
    times = jnp.arange(window_len) * env.dt

    def env_step(carry):
        states, keys = carry
        split = jax.vmap(jax.random.split)(keys)
        actions = jax.vmap(lambda k: jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0))(split[:, 1])
        return jax.vmap(env.step)(states, actions), split[:, 0]

    def physics(carry):
        states, keys = carry

        def one(data):
            return jax.lax.fori_loop(0, window_len, lambda _, d: mjx.step(env.sys, d), data)
        return states.replace(pipeline_state=jax.vmap(one)(states.pipeline_state)), keys

    def physics_sensor(carry):
        states, keys = carry
        ctrl = jnp.broadcast_to(states.pipeline_state.ctrl[:, None], (states.obs.shape[0], window_len, env.sys.nu))
        data, window = jax.vmap(env._simulate, in_axes=(None, 0, 0))(env.sys, states.pipeline_state, ctrl)[:2]
        # Feed the window back (a tiny time shift) so XLA cannot drop the sensor readout.
        data = data.replace(time=data.time + 1e-12 * window.sum(axis=(1, 2)))
        return states.replace(pipeline_state=data), keys

    last_action = slice(env.preprocessor.output_size, env.preprocessor.output_size + env.action_size)

    def gait_targets(carry):
        states, keys = carry
        params = jax.vmap(env.action_to_params)(states.obs[:, last_action])  # the obs holds the last action
        targets = jax.vmap(lambda p: gait.joint_targets(p, times))(params)
        data = states.pipeline_state.replace(ctrl=targets.mean(axis=1))  # every row used: nothing dropped
        return states.replace(pipeline_state=data), keys

    def preprocess_obs(carry):
        states, keys = carry
        obs = jax.vmap(env._observe)(states.info["acc_window"], states.obs[:, last_action], states.info["phase"],
                                     states.info["gait_step"])
        window = states.info["acc_window"] + 1e-3 * obs[:, :1, None]
        return states.replace(obs=obs, info={**states.info, "acc_window": window}), keys

    return {"env_step": env_step, "physics": physics, "physics_sensor": physics_sensor,
            "gait": gait_targets, "preprocess": preprocess_obs}


def profile(env: env_lib.OP3Env, num_envs: int, env_steps: int, repeats: int,
            parts: tuple[str, ...] = PARTS) -> list[dict]:
    """One row per part at `num_envs` envs on the first device (share_of_env_step when env_step ran)."""
    devices = jax.local_devices()[:1]
    sharding = common.batch_sharding(devices)
    states = env_throughput.batched_reset(env, devices)(num_envs)
    keys = jax.device_put(jax.random.split(jax.random.PRNGKey(1), num_envs), sharding)
    rows = []
    for name, step in part_steps(env).items():
        if name not in parts:
            continue
        def measure(step=step):
            timing, _ = common.time_scan(step, (states, keys), env_steps, repeats, sharding)
            return {"seconds_per_env_step": timing["seconds"] / env_steps, "compile_s": timing["compile_s"]}
        rows.append({"part": name, "num_envs": num_envs, **common.unless_out_of_memory(measure)})
        common.free_device_memory()
    full = rows[0].get("seconds_per_env_step") if rows and rows[0]["part"] == "env_step" else None
    for row in rows:
        if full and row.get("seconds_per_env_step") is not None:
            row["share_of_env_step"] = row["seconds_per_env_step"] / full
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--terrain", default="paper", choices=list(scene.TERRAIN_PRESETS))
    parser.add_argument("--preprocess", default="wavelet", choices=list(preprocess.PREPROCESSINGS))
    parser.add_argument("--num-envs", type=int, nargs="+", default=None,
                        help="default: 8192 on GPU, 8 on CPU")
    parser.add_argument("--env-steps", type=int, default=2, help="env steps (x 128 physics steps) per timed call")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS)
    parser.add_argument("--out", type=Path, default=common.RESULTS_DIR)
    args = parser.parse_args(argv)
    if args.env_steps < 1 or args.repeats < 1:
        parser.error("--env-steps and --repeats must be positive")
    gpu = jax.devices()[0].platform == "gpu"
    counts = args.num_envs or ([8192] if gpu else [8])
    if any(n < 1 for n in counts):
        parser.error("--num-envs must be positive")
    env = env_lib.make_env(args.terrain, args.preprocess)
    info = common.device_info()
    rows = []
    for n in counts:
        new = profile(env, n, args.env_steps, args.repeats, tuple(args.parts))
        rows += new
        for row in new:
            print({k: row.get(k) for k in COLUMNS}, flush=True)
    notes = [f"terrain {args.terrain}, preprocessing {args.preprocess}; parts overlap (physics_sensor includes "
             "physics); env_step - physics_sensor - gait - preprocess = reward, termination, bookkeeping"]
    path = common.write_results("profile_env_step", info, rows, COLUMNS, args.out,
                                extra={"terrain": args.terrain, "preprocess": args.preprocess}, notes=notes)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
