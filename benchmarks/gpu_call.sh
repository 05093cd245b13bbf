#!/usr/bin/env bash
# Runs benchmark / training commands one after another inside one device call, each under its own time
# limit, so one slow step cannot eat the rest; results land in $OUT (the device tool's folder) as one
# tarball (rewritten after every command) plus the log.  Usage (from the repo root, wheels installed as
# benchmarks/README.md says):
#   bash benchmarks/gpu_call.sh LIMIT_S "python -m benchmarks.env_throughput ... --out \$RES/env" [LIMIT_S CMD ...]
# $RES is a scratch results folder; the command strings are run with bash -c.  RESTORE=TARBALL (an earlier
# call's results.tar.gz, carried in an ignored folder) is unpacked into $RES first when $RES is empty, i.e.
# on a fresh machine; on the warm machine of the earlier call $RES is kept as it was (full checkpoints too).
set -u
OUT=${OUT:?set OUT to the folder whose files come back}
export RES=${RES:-/tmp/op3mjx_results}
mkdir -p "$RES"
if [ -n "${RESTORE:-}" ]; then
  if [ -n "$(ls -A "$RES")" ]; then
    echo "=== RESTORE=$RESTORE not used: $RES is not empty (a warm machine)"
  elif [ -f "$RESTORE" ]; then
    tar -xzf "$RESTORE" -C "$RES" || {  # $RES was empty: leave it so, not half unpacked
      find "$RES" -mindepth 1 -delete; echo "=== RESTORE=$RESTORE could not be unpacked" >&2; exit 2; }
    echo "=== unpacked RESTORE=$RESTORE into $RES"
  else
    echo "=== RESTORE=$RESTORE is not a file" >&2; exit 2
  fi
fi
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
  # (the learner state alone, a few MB) of runs that did not finish or were stopped by --time-budget, which a
  # later call resumes from;
  # without the weights of finished runs (params.msgpack, 1.2-1.5 MB each: the sweep exported them to
  # policy_export/) and TensorBoard files, both ignored by git
  excl=(--exclude=log.txt --exclude=checkpoints --exclude=tb)
  while IFS= read -r d; do
    # a run stopped by --time-budget wrote its summary too, but a later call resumes it: keep its state
    grep -q '"stopped_by_time_budget": true' "$d/summary.json" && continue
    excl+=("--exclude=./${d#"$RES"/}/checkpoints_portable")
    [ -d "$d/policy_export" ] && excl+=("--exclude=./${d#"$RES"/}/params.msgpack")
  done < <(find "$RES" -name summary.json -printf '%h\n')
  tar -czf "$OUT/results.tar.gz.tmp" -C "$RES" "${excl[@]}" . || continue
  if [ "$(stat -c %s "$OUT/results.tar.gz.tmp")" -le $((15 * 1024 * 1024)) ]; then
    mv "$OUT/results.tar.gz.tmp" "$OUT/results.tar.gz" && rm -f "$OUT"/results.tar.gz.part*
  # a file over 16 MiB does not come back: parts, joined by cat results.tar.gz.part* > results.tar.gz
  elif split -b 15M -d -a 2 "$OUT/results.tar.gz.tmp" "$OUT/results.tar.gz.new"; then
    rm -f "$OUT/results.tar.gz.tmp" "$OUT"/results.tar.gz "$OUT"/results.tar.gz.part*
    for f in "$OUT"/results.tar.gz.new*; do mv "$f" "${f/results.tar.gz.new/results.tar.gz.part}"; done
    echo "=== results.tar.gz in $(ls "$OUT"/results.tar.gz.part* | wc -l) parts: cat results.tar.gz.part* > results.tar.gz"
  fi
done 2>&1 | tee "$RES/log.txt" "$OUT/log.txt"
