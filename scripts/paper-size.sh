#!/usr/bin/env bash
# The paper's own regime at its own size on `obstacle`: stac and vanilla, one seed each,
# trained side by side (one core each), resumable. Re-running continues both runs from
# their last checkpoints (one every iteration), so killing this script pauses them.
#
#   scripts/paper-size.sh [ITERATIONS]     # train both up to ITERATIONS (default 30)
#   scripts/paper-size.sh --stop           # pause: kill both (resume by re-running)
#
# STAC (default target/release/stac) names the binary; OUT (default runs/paper-size) the
# directory of the two runs. Each run is `stac train --model model/paper-<p>-obstacle.toml
# --seed 0 --set ppo.checkpoint_every=1`: 2048 environments, 200-step episodes, 4 epochs,
# 25 minibatches (16,384 samples each), lr 1e-3 constant, entropy 1e-3 (the paper's table).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-runs/paper-size}
if [ "${1:-}" = "--stop" ]; then
  for p in stac vanilla; do
    if [ -f "$OUT/$p.pid" ]; then kill "$(cat "$OUT/$p.pid")" 2>/dev/null || true; rm -f "$OUT/$p.pid"; fi
  done
  exit 0
fi
N=${1:-30}
STAC=${STAC:-target/release/stac}
mkdir -p "$OUT"
for p in stac vanilla; do
  dir="$OUT/$p-obstacle"
  if [ -f "$dir/run.json" ]; then
    cmd=(train --resume "$dir" --iterations "$N")
  else
    cmd=(train --model "model/paper-$p-obstacle.toml" --out "$dir" --seed 0 --iterations "$N" --set ppo.checkpoint_every=1)
  fi
  echo "== $(date -u +%FT%TZ) $STAC ${cmd[*]}" >> "$OUT/$p.log"
  RAYON_NUM_THREADS=1 "$STAC" "${cmd[@]}" >> "$OUT/$p.log" 2>&1 &
  echo $! > "$OUT/$p.pid"
done
wait
