"""128 held episodes (seed 20240601, 50 gait steps, MJX on CPU, deterministic) of the default gait, the
constant and the given run dirs; rows are appended to eval128.json (next to this file), skipping names it has.
Options before the runs: --seed=N (episodes from seed N instead) and --out=PATH (another JSON file). The
env, physics included, is the first run's: compare only rows of one file.

    python results/paper_target_cpu/narrow_start/eval128.py [--seed=0] [--out=x.json] O_256envs=/tmp/runs/N256 ...
"""
import json, sys, time
from pathlib import Path
import jax, jax.numpy as jnp, numpy as np
from op3mjx import env as env_lib, networks, rollout

opts = dict(a[2:].partition("=")[::2] for a in sys.argv[1:] if a.startswith("--"))
args = [a for a in sys.argv[1:] if not a.startswith("--")]
if set(opts) - {"seed", "out"} or "" in opts.values():
    sys.exit(f"options are --seed=N and --out=PATH, got {sorted(opts)}\n{__doc__}")
seed = int(opts.get("seed", 20240601))
path = Path(opts["out"]) if "out" in opts else Path(__file__).with_name("eval128.json")
out = json.loads(path.read_text()) if path.exists() else {
    "what": f"128 held episodes on `paper`, seed {seed}, 50 gait steps, MJX, deterministic policies",
    "device": f"cpu (this repo's 2-core machine), jax {jax.__version__}, mujoco-mjx 3.17.0, {time.strftime('%Y-%m-%d')}, "
              "chunked LAPACK (op3mjx.cpu_linalg)",
    "rows": []}
done = {r["policy"] for r in out["rows"]}
runs = dict(a.split("=", 1) for a in args)
if not runs:
    sys.exit(__doc__)
env = env_lib.OP3Env(networks.load_policy(next(iter(runs.values())))[1])

def constant(a):
    a = jnp.asarray(a, jnp.float32)
    return lambda obs, key: (jnp.broadcast_to(a, obs.shape[:-1] + (6,)), {})

cases = [("default gait (action 0)", lambda: constant([0.0] * 6)),
         ("constant [0.3, 0, 0, 0, -0.3, -0.3]", lambda: constant([0.3, 0, 0, 0, -0.3, -0.3]))]
cases += [(name, lambda d=d: networks.load_policy(d)[0]) for name, d in runs.items()]
for name, make in cases:
    if any(p.split(" (")[0] == name.split(" (")[0] for p in done):
        continue
    t = time.time()
    r = rollout.evaluate(env, make(), num_episodes=128, seed=seed)
    s = r.summary()
    row = {"policy": name, "seconds": round(time.time() - t, 1),
           **{k: s[k] for k in ("success_rate", "fall_rate", "mean_distance_m", "mean_length_steps",
                                "acc_std_x", "acc_std_y", "acc_std_z", "acc_std_avg")},
           "per_episode_acc_std_avg": [round(float(v), 5) for v in np.asarray(r.acc_std).mean(-1)],
           "per_episode_success": [bool(v) for v in np.asarray(r.success)]}
    out["rows"].append(row)
    print(json.dumps({k: v for k, v in row.items() if not k.startswith("per_")}), flush=True)
    path.write_text(json.dumps(out, indent=1))
