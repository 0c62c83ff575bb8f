#!/usr/bin/env bash
# What users see, captured so a refactor can be diffed against it: the main job's per-iteration
# figures (timings dropped), every shipped checkpoint's `stac eval` metrics (with fixed-mpc) and
# `stac certify --json` report, and the default certify text.
#
#   scripts/refactor-check.sh OUT            # capture with STAC (default target/release/stac)
#   diff -r OUT_BEFORE OUT_AFTER             # nothing printed: nothing users see changed
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:?usage: scripts/refactor-check.sh OUT}
STAC=${STAC:-target/release/stac}
mkdir -p "$OUT"
# Timings, wall-clock lines and the output paths are dropped from the text outputs.
normalise() { sed -E -e 's/  rollout [0-9.]+s.*$//' -e '/done in [0-9.]+ s$/d' -e '/^wrote /d' -e "s|$OUT/||g"; }
"$STAC" train --model model/stac.toml --out "$OUT/main-run" --iterations 20 2>&1 | normalise > "$OUT/main.log"
python3 - "$OUT/main-run/metrics.jsonl" > "$OUT/main.jsonl" <<'PY'
import json, sys
for line in open(sys.argv[1]):
    m = json.loads(line)
    print(json.dumps({k: v for k, v in m.items() if k not in ("rollout_s", "update_s", "wall_s")}, sort_keys=True))
PY
rm -rf "$OUT/main-run"
for c in checkpoints/*/; do
  n=$(basename "$c")
  "$STAC" eval --checkpoint "$c" --controller fixed-mpc --episodes 8 --out "$OUT/eval-$n" > /dev/null 2>&1
  python3 -c "import json,sys; m=json.load(open(sys.argv[1])); print(json.dumps(m, sort_keys=True, indent=1))" "$OUT/eval-$n/metrics.json" > "$OUT/eval-$n.json"
  rm -rf "$OUT/eval-$n"
  "$STAC" certify --model "$c/config.toml" --checkpoint "$c" --json "$OUT/certify-$n.json" 2>&1 | normalise > "$OUT/certify-$n.txt"
done
echo "captured in $OUT"
