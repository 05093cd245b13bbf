#!/usr/bin/env bash
# Runs benchmark / training commands one after another inside one device call, each under its own time
# limit, so one slow step cannot eat the rest; results land in $OUT (the device tool's folder) as one
# tarball (rewritten after every command) plus the log.  Usage (from the repo root, wheels installed as
# benchmarks/README.md says):
#   bash benchmarks/gpu_call.sh LIMIT_S "python -m benchmarks.env_throughput ... --out \$RES/env" [LIMIT_S CMD ...]
# $RES is a scratch results folder; the command strings are run with bash -c.
set -u
OUT=${OUT:?set OUT to the folder whose files come back}
export RES=${RES:-/tmp/op3mjx_results}
mkdir -p "$RES"
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$RES/gpu.txt"
while [ $# -ge 2 ]; do
  limit=$1; cmd=$2; shift 2
  echo "=== [$(date +%T)] (limit ${limit}s) $cmd"
  t0=$(date +%s)
  timeout --signal=INT --kill-after=10 "$limit" bash -c "$cmd" 2>&1 | grep -v -e "import warp" -e "mujoco_warp" -e "JAXopt" -e "warnings.warn"
  echo "=== rc=${PIPESTATUS[0]} after $(( $(date +%s) - t0 )) s"
  # after every command, so a call cut off by its own limit still brings back what was done; without
  # full training checkpoints (~0.9 GB at 8192 envs: that does not come back) but with the portable ones
  # (the learner state alone, a few MB) of runs that did not finish, which a later call resumes from
  excl=(--exclude=log.txt --exclude=checkpoints)
  while IFS= read -r d; do excl+=("--exclude=./${d#"$RES"/}/checkpoints_portable"); done \
    < <(find "$RES" -name summary.json -printf '%h\n')
  tar -czf "$OUT/results.tar.gz.tmp" -C "$RES" "${excl[@]}" . && mv "$OUT/results.tar.gz.tmp" "$OUT/results.tar.gz"
done 2>&1 | tee "$RES/log.txt" "$OUT/log.txt"
