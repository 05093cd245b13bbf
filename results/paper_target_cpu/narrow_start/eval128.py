"""128 held episodes (seed 20240601, 50 gait steps, MJX on CPU): default gait, the constant, runs N and O."""
import json, sys, time
import jax, jax.numpy as jnp, numpy as np
from op3mjx import env as env_lib, rollout, train
out = {"what": "128 held episodes on `paper`, seed 20240601, 50 gait steps, MJX, deterministic policies",
       "device": "cpu (this repo's 2-core machine), jax 0.10.2, mujoco-mjx 3.17.0, 2026-12-18, chunked LAPACK (op3mjx.cpu_linalg)",
       "rows": []}
fn_o, cfg = train.load_policy("/tmp/runs/N256")
env = env_lib.OP3Env(cfg)
def constant(a):
    a = jnp.asarray(a, jnp.float32)
    return lambda obs, key: (jnp.broadcast_to(a, obs.shape[:-1] + (6,)) if obs.ndim > 1 else a, {})
cases = [("default gait (action 0)", constant([0.0] * 6)),
         ("constant [0.3, 0, 0, 0, -0.3, -0.3]", constant([0.3, 0, 0, 0, -0.3, -0.3])),
         ("O_256envs (PPO, 256 envs x unroll 10, 20 updates)", fn_o),
         ("N_unroll40 (PPO, 64 envs x unroll 40, 20 updates)", train.load_policy("/tmp/runs/N")[0])]
for name, fn in cases:
    t = time.time()
    r = rollout.evaluate(env, fn, num_episodes=128, seed=20240601)
    s = r.summary()
    row = {"policy": name, "seconds": round(time.time() - t, 1),
           **{k: s[k] for k in ("success_rate", "fall_rate", "mean_distance_m", "mean_length_steps", "acc_std_x", "acc_std_y", "acc_std_z", "acc_std_avg")},
           "per_episode_acc_std_avg": [round(float(v), 5) for v in np.asarray(r.acc_std).mean(-1)],
           "per_episode_success": [bool(v) for v in np.asarray(r.success)]}
    out["rows"].append(row); print(json.dumps(row), flush=True)
    json.dump(out, open("/tmp/s21/eval128/eval128.json", "w"), indent=1)
