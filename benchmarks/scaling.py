"""How env throughput grows with the number of envs and with the number of devices.

Two sweeps of `env_throughput.measure_env` (a jitted scan of `jax.vmap(env.step)`, random actions,
median of `--repeats` calls, compile excluded):

* `num_envs`: one device, each of `--num-envs`; `speedup` is over the smallest count.
* `devices`: the first N of `jax.local_devices()` for each N in `--devices`, `--envs-per-device`
  envs on each (weak scaling); the env axis is split over the devices with a `NamedSharding` and
  XLA runs one shard per device (the envs never talk to each other). `speedup` is over the smallest
  N; `efficiency` = speedup x N_smallest / N (1.0: perfectly linear).

Per-device and total env steps/s and physics steps/s (= env steps/s x 128) are reported.

Without several accelerators, simulate N host (CPU) devices with `--simulate-host-devices`: each N
that this CPU process lacks (N > 1, usually) runs in a subprocess with `JAX_PLATFORMS=cpu` and
`XLA_FLAGS=--xla_force_host_platform_device_count=N` (set by hand for a single run). Simulated
devices share the same CPU cores, so this checks that the sharded path runs, not how fast it is.

    python -m benchmarks.scaling --num-envs 1024 4096 8192 16384 32768 --devices 1 2 4 8
    python -m benchmarks.scaling --num-envs 4 --devices 1 2 --envs-per-device 4 --simulate-host-devices
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import jax

from benchmarks import common, env_throughput
from op3mjx import env as env_lib
from op3mjx import preprocess, scene

COLUMNS = ["sweep", "num_devices", "num_envs", "envs_per_device", "status", "env_steps_per_s",
           "physics_steps_per_s", "physics_steps_per_s_per_device", "speedup", "efficiency", "compiled_bytes"]


def measure(env: env_lib.OP3Env, sweep: str, devices: list[jax.Device], num_envs: int, env_steps: int,
            repeats: int) -> dict[str, Any]:
    """One row: total and per-device throughput of `num_envs` envs split over `devices`."""
    reset = env_throughput.batched_reset(env, devices)
    row = common.unless_out_of_memory(lambda: env_throughput.measure_env(env, reset(num_envs), env_steps, repeats))
    common.free_device_memory()
    row = {"sweep": sweep, "num_devices": len(devices), "num_envs": num_envs,
           "envs_per_device": num_envs // len(devices), "device": devices[0].device_kind, **row}
    if row["status"] == "ok":
        row["env_steps_per_s_per_device"] = row["env_steps_per_s"] / len(devices)
        row["physics_steps_per_s_per_device"] = row["physics_steps_per_s"] / len(devices)
        print(f"{sweep:8s} {len(devices)} devices x {row['envs_per_device']:6d} envs: "
              f"{row['physics_steps_per_s']:>14,.0f} physics steps/s", flush=True)
    else:
        print(f"{sweep:8s} {len(devices)} devices x {row['envs_per_device']:6d} envs: {row['status']}", flush=True)
    return row


def device_sweep_row(env: env_lib.OP3Env, args: argparse.Namespace, num_devices: int) -> dict[str, Any]:
    """The `devices` row for num_devices, run here on the local devices."""
    local = jax.local_devices()
    if num_devices > len(local):
        return {"sweep": "devices", "num_devices": num_devices, "num_envs": num_devices * args.envs_per_device,
                "envs_per_device": args.envs_per_device, "status": "unavailable",
                "error": f"only {len(local)} local devices"}
    return measure(env, "devices", local[:num_devices], num_devices * args.envs_per_device,
                   args.env_steps, args.repeats)


def simulated_device_row(args: argparse.Namespace, num_devices: int) -> dict[str, Any]:
    """The `devices` row for num_devices, run in a subprocess with that many simulated host devices."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={num_devices}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "row.json"
        cmd = [sys.executable, "-m", "benchmarks.scaling", "--terrain", args.terrain, "--preprocess", args.preprocess,
               "--envs-per-device", str(args.envs_per_device), "--env-steps", str(args.env_steps),
               "--repeats", str(args.repeats), "--devices", str(num_devices), "--child-out", str(out)]
        subprocess.run(cmd, env=env, check=True)
        return json.loads(out.read_text())


def add_speedups(rows: list[dict[str, Any]]) -> None:
    """Adds `speedup` (over the sweep's first ok row) and, for the device sweep, `efficiency`."""
    for sweep in ("num_envs", "devices"):
        ok = [r for r in rows if r["sweep"] == sweep and r["status"] == "ok"]
        for row in ok:
            row["speedup"] = row["physics_steps_per_s"] / ok[0]["physics_steps_per_s"]
            if sweep == "devices":
                row["efficiency"] = row["speedup"] * ok[0]["num_devices"] / row["num_devices"]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--terrain", default="paper", choices=list(scene.TERRAIN_PRESETS))
    parser.add_argument("--preprocess", default="wavelet", choices=list(preprocess.PREPROCESSINGS))
    parser.add_argument("--num-envs", nargs="*", type=int, default=None,
                        help="one-device sweep (default: 1024..32768 on GPU, 4 16 on CPU; none: skip)")
    parser.add_argument("--devices", nargs="*", type=int, default=None,
                        help="device counts (default: 1 2 4 .. up to the local devices; 1 2 when simulating; none: skip)")
    parser.add_argument("--envs-per-device", type=int, default=None, help="default: 8192 on GPU, 4 on CPU")
    parser.add_argument("--env-steps", type=int, default=2, help="env steps (x 128 physics steps) per timed call")
    parser.add_argument("--repeats", type=int, default=3, help="timed calls per figure (median)")
    parser.add_argument("--simulate-host-devices", action="store_true",
                        help="run each device count in a subprocess with that many simulated CPU devices")
    parser.add_argument("--out", default=str(common.RESULTS_DIR), help="results folder")
    parser.add_argument("--child-out", help=argparse.SUPPRESS)  # internal: a subprocess writes its one row here
    args = parser.parse_args(argv)
    info = common.device_info()
    gpu = info["platform"] == "gpu"
    if args.envs_per_device is None:
        args.envs_per_device = 8192 if gpu else 4
    if args.num_envs is None:
        args.num_envs = env_throughput.GPU_ENV_COUNTS if gpu else env_throughput.CPU_ENV_COUNTS
    if args.devices is None:
        args.devices = [1, 2] if args.simulate_host_devices else [
            2 ** i for i in range(jax.local_device_count().bit_length())]
    if any(n <= 0 for n in args.num_envs + args.devices) or min(args.envs_per_device, args.env_steps, args.repeats) <= 0:
        parser.error("--num-envs, --devices, --envs-per-device, --env-steps and --repeats must be positive")
    if not args.num_envs and not args.devices:
        parser.error("nothing to measure: --num-envs and --devices are both empty")
    env = env_lib.make_env(args.terrain, args.preprocess)

    if args.child_out:
        if len(args.devices) != 1:
            parser.error("--child-out runs exactly one device count")
        row = device_sweep_row(env, args, args.devices[0])
        Path(args.child_out).write_text(json.dumps({**row, "info": info}))
        return

    config = {"terrain": args.terrain, "preprocess": args.preprocess, "env_steps": args.env_steps,
              "physics_steps_per_env_step": env_throughput.PHYSICS_STEPS_PER_ENV_STEP, "repeats": args.repeats,
              "envs_per_device": args.envs_per_device, "simulated_host_devices": args.simulate_host_devices}

    def write(rows: list[dict[str, Any]], complete: bool) -> Path:
        add_speedups(rows)
        return common.write_results("scaling", info, rows, COLUMNS, out_dir=Path(args.out),
                                    extra={"config": config}, complete=complete)

    plan = [("num_envs", n) for n in sorted(set(args.num_envs))] + [("devices", n) for n in sorted(set(args.devices))]
    rows: list[dict[str, Any]] = []
    for i, (sweep, n) in enumerate(plan):
        if sweep == "num_envs":
            rows.append(measure(env, "num_envs", jax.devices()[:1], n, args.env_steps, args.repeats))
        else:
            # simulating: a count this CPU process already has runs here (same programs as the num_envs rows)
            here = not args.simulate_host_devices or (info["platform"] == "cpu" and n <= jax.local_device_count())
            rows.append(device_sweep_row(env, args, n) if here else simulated_device_row(args, n))
        path = write(rows, complete=i == len(plan) - 1)  # after every row: a run cut short keeps its rows
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
