#!/usr/bin/env bash
# Data-parallel throughput on this machine (issue 27): the same training work as
#   A: 1 process × 2 threads, B: 2 MPI processes × 1 thread each, C: 1 process × 1 thread,
# each `--iterations N` of a preset (default model/stac.toml), from the logs' rollout and
# update times (the first iteration left out as warm-up) and rank 0's share of time in MPI
# collective calls. Needs a binary built with `--features mpi`; run on a quiet machine.
#   scripts/bench-mpi.sh [MODEL] [ITERATIONS]
set -euo pipefail
cd "$(dirname "$0")/.."
model=${1:-model/stac.toml}
iters=${2:-3}
bin=target/release/stac
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
run() { # label, command...
  local label=$1; shift
  local log="$out/$label.log"
  "$@" train --model "$model" --iterations "$iters" --out "$out/$label" >"$log" 2>&1 || { cat "$log"; exit 1; }
  python3 - "$label" "$out/$label/metrics.jsonl" "$log" <<'PY'
import json, re, sys
label, path, log = sys.argv[1:]
m = [json.loads(l) for l in open(path)][1:]
samples = None
text = open(log).read()
envs = re.search(r"(\d+) envs × (\d+) steps, (\d+) epochs", text)
n = int(envs.group(1)) * int(envs.group(2)); epochs = int(envs.group(3))
r = sum(x["rollout_s"] for x in m) / len(m); u = sum(x["update_s"] for x in m) / len(m)
share = re.search(r"spent ([0-9.]+) s of ([0-9.]+) s \(([0-9.]+) %\) in collective calls.*giving ([0-9.]+) MB", text)
coll = f"{share.group(3)} % of {share.group(2)} s ({share.group(4)} MB)" if share else "—"
print(f"| {label} | {r:.2f} s ({n / r:.0f} steps/s) | {u:.2f} s ({n * epochs / u:.0f} samples/s) | {r + u:.2f} s | {coll} |")
PY
}
echo "| $model, $iters iterations (first left out) | rollout | update | iteration | rank 0 in collectives |"
echo "| --- | --- | --- | --- | --- |"
run "1 process × 2 threads" "$bin"
run "2 processes × 1 thread" mpirun --allow-run-as-root --bind-to core --mca btl self,vader -n 2 -x RAYON_NUM_THREADS=1 "$bin"
RAYON_NUM_THREADS=1 run "1 process × 1 thread" "$bin"
