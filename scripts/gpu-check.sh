#!/usr/bin/env bash
# The wgpu backend on a real GPU (issue 14), in one run on a fresh machine:
#   scripts/gpu-check.sh            an NVIDIA GPU: fails loudly if the adapter is not one
#   scripts/gpu-check.sh --quick    any Vulkan adapter (lavapipe on a CPU), tiny sizes
# Installs the Vulkan loader (and, on a GPU machine, an ICD file for the NVIDIA driver if
# the image lacks one), builds release, prints the adapter, runs the test suite with
# STAC_REQUIRE_WGPU=1, the backend/MPC/training benches on wgpu and on the CPU (ndarray)
# in the same run, trains 3 iterations on wgpu, evaluates that checkpoint on both devices
# and a CPU checkpoint on both, compares the metrics, and prints a summary table.
# Figures land in $OUT (default runs/gpu-check). Budget: under 8 minutes of GPU time.
set -euo pipefail
cd "$(dirname "$0")/.."

QUICK=0
if [[ "${1:-}" == "--quick" ]]; then QUICK=1; elif [[ -n "${1:-}" ]]; then echo "usage: $0 [--quick]" >&2; exit 2; fi
OUT=${OUT:-runs/gpu-check}
mkdir -p "$OUT"
T0=$(date +%s)
say() { echo "== [$(( $(date +%s) - T0 )) s] $*"; }
fail() { echo "gpu-check FAILED: $*" >&2; exit 1; }
apt_install() {
  command -v apt-get >/dev/null || fail "cannot install $* (no apt-get): install it and run again"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null 2>&1 ||
    { apt-get update -qq >/dev/null 2>&1 && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" >/dev/null; } ||
    fail "apt-get install $* failed"
}

# 1. Vulkan: the loader, a driver, and vulkaninfo to name the adapter.
say "Vulkan loader and driver"
ldconfig -p | grep -q 'libvulkan.so.1' || apt_install libvulkan1
command -v vulkaninfo >/dev/null || apt_install vulkan-tools
if [[ $QUICK == 1 ]]; then
  ls /usr/share/vulkan/icd.d/lvp_icd*.json >/dev/null 2>&1 || apt_install mesa-vulkan-drivers
else
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader || true
  ICD=""
  for f in /usr/share/vulkan/icd.d/nvidia_icd.json /etc/vulkan/icd.d/nvidia_icd.json; do [[ -f $f ]] && ICD=$f && break; done
  if [[ -z $ICD ]]; then
    # Containers often mount the driver's libraries but not its ICD manifest.
    LIB=$(ldconfig -p | awk '/libGLX_nvidia.so.0/ {print $NF; exit}')
    [[ -n $LIB ]] || fail "no NVIDIA Vulkan driver: neither nvidia_icd.json nor libGLX_nvidia.so.0 is present"
    ICD=$OUT/nvidia_icd.json
    printf '{"file_format_version":"1.0.0","ICD":{"library_path":"%s","api_version":"1.3.0"}}\n' "$LIB" >"$ICD"
    say "wrote $ICD for $LIB"
  fi
  # Only the NVIDIA driver: wgpu cannot fall back to a software adapter.
  export VK_ICD_FILENAMES=$ICD VK_DRIVER_FILES=$ICD
fi
vulkaninfo --summary 2>/dev/null | tee "$OUT/vulkaninfo.txt" | grep -E 'deviceName|deviceType|driverName' || fail "vulkaninfo sees no adapter"
if [[ $QUICK == 0 ]] && ! grep -q 'PHYSICAL_DEVICE_TYPE_DISCRETE_GPU\|PHYSICAL_DEVICE_TYPE_INTEGRATED_GPU' "$OUT/vulkaninfo.txt"; then
  fail "the Vulkan adapter is not a GPU (see $OUT/vulkaninfo.txt)"
fi
ADAPTER=$(grep -m1 deviceName "$OUT/vulkaninfo.txt" | sed 's/.*= *//')

# 2. Build and test on that adapter.
say "build (release, --features wgpu)"
cargo build --release --quiet --features wgpu
S=target/release/stac
say "tests with STAC_REQUIRE_WGPU=1"
if [[ $QUICK == 1 ]]; then
  STAC_REQUIRE_WGPU=1 cargo test --release --quiet --features wgpu --lib -- wgpu backend 2>&1 | tail -3
else
  STAC_REQUIRE_WGPU=1 cargo test --release --quiet --features wgpu 2>&1 | grep -E '^test result|FAILED|panicked' | tee "$OUT/tests.txt"
  grep -q FAILED "$OUT/tests.txt" && fail "tests failed on $ADAPTER"
fi

# 3. Benches, wgpu and ndarray in the same run.
if [[ $QUICK == 1 ]]; then
  MODEL=model/stac.toml; BT="--steps 2 --minibatches 1"; BM="--batch 256 --reps 2 --iterations 1"; BB="--batch 256 --iters 2 --reps 1"
else
  MODEL=model/paper-stac.toml; BT="--steps 10 --minibatches 2"; BM="--batch 2048 --reps 5"; BB=""
fi
say "stac bench backends --wgpu"
$S bench backends --wgpu $BB | tee "$OUT/bench-backends.txt"
for dev in wgpu ndarray; do
  say "stac bench mpc --device $dev"
  $S bench mpc --device $dev $BM | tee "$OUT/bench-mpc-$dev.txt"
  say "stac bench train --model $MODEL --device $dev"
  $S bench train --model $MODEL --device $dev $BT | tee "$OUT/bench-train-$dev.txt"
done

# 4. Train on wgpu, then evaluate across devices.
TRAIN=$OUT/train-wgpu
rm -rf "$TRAIN"
if [[ $QUICK == 1 ]]; then
  printf 'extends = "stac.toml"\n[scenario]\nepisode_steps = 20\n[net]\nd_model = 16\nffn_dim = 16\nactor_hidden = [32]\ncritic_hidden = [32]\n[ppo]\nn_envs = 4\nrollout_steps = 20\nepochs = 1\nminibatches = 2\nreg_samples = 2\n' >"$OUT/tiny.toml"
  TMODEL=$OUT/tiny.toml; EP=3
else
  TMODEL=model/paper-stac.toml; EP=20
fi
say "train 3 iterations of $TMODEL on wgpu"
T1=$(date +%s)
$S train --device wgpu --model "$TMODEL" --out "$TRAIN" --iterations 3 | tee "$OUT/train-wgpu.txt"
TRAIN_S=$(( $(date +%s) - T1 ))
for ck in "$TRAIN" checkpoints/stac-reach-cpu; do
  name=$(basename "$ck")
  for dev in wgpu ndarray; do
    say "eval $name on $dev"
    $S eval --device $dev --checkpoint "$ck" --episodes $EP --noise 0 --disturbance 0 --out "$OUT/eval-$name-$dev" >"$OUT/eval-$name-$dev.txt"
  done
done
say "compare the metrics across devices"
python3 - "$OUT" <<'EOF' | tee "$OUT/compare.txt"
import json, sys
out = sys.argv[1]
worst = 0.0
for name in ["train-wgpu", "stac-reach-cpu"]:
    a = json.load(open(f"{out}/eval-{name}-wgpu/metrics.json"))["metrics"][0]
    b = json.load(open(f"{out}/eval-{name}-ndarray/metrics.json"))["metrics"][0]
    for k in ["final_pos_err_mean_m", "mean_tracking_err_m", "return_mean", "attitude_err_std_rad"]:
        d = abs(a[k] - b[k]) / max(1.0, abs(b[k]))
        worst = max(worst, d)
        print(f"{name:16} {k:24} wgpu {a[k]:.6f}  ndarray {b[k]:.6f}  rel diff {d:.1e}")
    for k in ["collisions", "crashes", "successes"]:
        if a[k] != b[k]:
            print(f"{name}: {k} differ ({a[k]} vs {b[k]})"); worst = max(worst, 1.0)
print(f"largest relative difference {worst:.1e}")
sys.exit(0 if worst < 1e-3 else 1)
EOF

# 5. Summary.
fig() { grep -m1 "$2" "$1" | awk '{for (i=1;i<=NF;i++) if ($i ~ /^[0-9.]+$/) {print $i; exit}}'; }
say "summary"
{
  echo "| figure | wgpu ($ADAPTER) | ndarray (this machine's CPU) |"
  echo "| --- | --- | --- |"
  opfb() { awk '$1 == "1" {print $8; exit}' "$1"; }
  echo "| MPC op forward + backward, 1 SQP iteration [solves/s] | $(opfb "$OUT/bench-mpc-wgpu.txt") | $(opfb "$OUT/bench-mpc-ndarray.txt") |"
  echo "| rollout [env-steps/s] ($MODEL) | $(fig "$OUT/bench-train-wgpu.txt" 'rollout ') | $(fig "$OUT/bench-train-ndarray.txt" 'rollout ') |"
  echo "| update [samples/s] ($MODEL) | $(fig "$OUT/bench-train-wgpu.txt" 'update ') | $(fig "$OUT/bench-train-ndarray.txt" 'update ') |"
  echo "| 3 training iterations of $TMODEL [s] | $TRAIN_S | — |"
  echo "| eval metrics, wgpu vs ndarray | $(tail -1 "$OUT/compare.txt") | |"
} | tee "$OUT/summary.md"
say "gpu-check passed in $(( $(date +%s) - T0 )) s"
