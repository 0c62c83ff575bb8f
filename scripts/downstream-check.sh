#!/usr/bin/env bash
# Builds and runs a crate outside this one that depends on it, as a user would: the
# manifest is the one docs/your-own-plant.md shows (the ```toml block after the
# `<!-- downstream-manifest -->` marker), its src/main.rs is examples/own_plant.rs, and
# this repository's Cargo.lock is copied in, as the page says. The build shares the
# target directory (CARGO_TARGET_DIR, default ./target) so that only the new crate compiles.
#
#   scripts/downstream-check.sh [iterations = 30]
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
iterations="${1:-30}"
work="$(mktemp -d "${TMPDIR:-/tmp}/stac-downstream.XXXXXX")"
trap 'rm -rf "$work"' EXIT
mkdir -p "$work/own-plant/src"
# The manifest from the docs, with the path of this clone.
awk '/<!-- downstream-manifest -->/{found=1; next} found && /^```toml/{inside=1; next} inside && /^```/{exit} inside{print}' \
  "$repo/docs/your-own-plant.md" > "$work/own-plant/Cargo.toml"
grep -q '^stac-mpc = { path = "../stac-mpc" }' "$work/own-plant/Cargo.toml" || {
  echo "error: docs/your-own-plant.md has no downstream manifest with 'stac-mpc = { path = \"../stac-mpc\" }'" >&2
  exit 1
}
sed -i "s#^stac-mpc = { path = \"../stac-mpc\" }#stac-mpc = { path = \"$repo\" }#" "$work/own-plant/Cargo.toml"
cp "$repo/examples/own_plant.rs" "$work/own-plant/src/main.rs"
cp "$repo/Cargo.lock" "$work/own-plant/Cargo.lock"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$repo/target}"
cd "$work/own-plant"
echo "== downstream crate in $work/own-plant (target directory $CARGO_TARGET_DIR)"
cargo run --release --offline -- "$iterations"
# The copied lock must not have moved any version: every crate of the downstream resolve
# is one this repository's Cargo.lock holds, at the same version.
python3 - "$repo/Cargo.lock" Cargo.lock <<'PY'
import sys, tomllib
def pkgs(path):
    with open(path, "rb") as f:
        return {(p["name"], p["version"]) for p in tomllib.load(f)["package"]}
ours, theirs = pkgs(sys.argv[1]), pkgs(sys.argv[2])
new = sorted(p for p in theirs - ours if p[0] != "own-plant")
if new:
    sys.exit("error: the downstream resolve has crates or versions this repository's Cargo.lock does not: %s" % new)
PY
echo "== downstream crate built and ran; its resolve is this repository's Cargo.lock"
