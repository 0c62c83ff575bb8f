#!/usr/bin/env bash
# Issue 24's regime sweep: where is PPO healthy (approx-KL in ~0.005-0.05) with authority
# over the MPC? Short vanilla runs on `obstacle` (CPU size, 25 minibatches: 100 Adam steps
# per iteration) over the cost map x learning rate x exploration sigma, two at a time on
# one core each. Plot with scripts/plot-sweep.py. Usage:
#   scripts/sweep-regime.sh [OUT=runs/sweep] [ITERATIONS=12] [MODEL=model/vanilla-obstacle.toml]
# MAPS="ours metres" restricts the cost maps (default: ours metres authors).
set -euo pipefail
out=${1:-runs/sweep}
iters=${2:-12}
model=${3:-model/vanilla-obstacle.toml}
stac=${STAC:-target/release/stac}
mkdir -p "$out"
declare -A maps=(
  [ours]=""
  [metres]="--set mpc.p_form=target-offset --set mpc.target_offset_max=[3,3,3,1,1,1,0.5,0.5,0.5,1,1,1,5,0.5,0.5,0.2]"
  [authors]="--set mpc.cost_map=authors --set mpc.terminal_cost=diagonal"
)
jobs=()
for map in ${MAPS:-ours metres authors}; do
  for lr in 1e-4 3e-4 1e-3; do
    for ls in -3.0 -2.0; do
      jobs+=("$map lr$lr logstd$ls|${maps[$map]} --set ppo.learning_rate=$lr --set net.log_std_init=$ls")
    done
  done
done
run() {
  local name=${1%%|*} sets=${1#*|}
  local dir="$out/${name// /_}"
  if [ -f "$dir/metrics.jsonl" ] && [ "$(wc -l < "$dir/metrics.jsonl")" -ge "$iters" ]; then return; fi
  local flag=(--out "$dir"); [ -d "$dir" ] && flag=(--resume "$dir")
  # shellcheck disable=SC2086
  RAYON_NUM_THREADS=1 "$stac" train --model "$model" --iterations "$iters" "${flag[@]}" \
    --set ppo.minibatches=25 --set ppo.rollout_chunks=1 --set ppo.update_chunks=1 $sets > "$dir.log" 2>&1 || echo "failed: $name (see $dir.log)"
}
export -f run; export out iters model stac
printf '%s\n' "${jobs[@]}" | xargs -P 2 -I{} bash -c 'run "$@"' _ {}
echo "done: $out"
