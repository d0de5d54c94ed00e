#!/usr/bin/env bash
# One prepared device check for a machine with a real GPU.
#
#   scripts/device-check.sh            # full size: H100-class GPU, 16 cores, < 8 minutes
#   scripts/device-check.sh --small    # dry run sized for lavapipe / a 2-core CPU machine
#
# Writes one JSON file per measurement under $OUT (default out/device-check), plus
# steps.jsonl (name, exit code, seconds of every step) and the machine's description.
# The measurements take at most DEADLINE_S (default 450 s) after the build; on a device
# machine that cannot build quickly, build in a first call (or carry dist/grasplab).
# Every step has its own time limit, so one slow step cannot eat the whole budget, and a
# failed step is recorded and the script goes on.
#
# The binary: $GRASPLAB_BIN if set, else dist/grasplab if present (copy a release build
# there and carry `dist` when the device machine cannot build), else a release build with
# the target folder kept between calls ($CARGO_TARGET_DIR, default ./target).
set -uo pipefail
cd "$(dirname "$0")/.."

SMALL=0
[ "${1:-}" = "--small" ] && SMALL=1
OUT=${OUT:-out/device-check}
mkdir -p "$OUT"
WORK=${DEVICE_CHECK_WORK:-/tmp/grasplab-device-check}
mkdir -p "$WORK"
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$PWD/target}
# kernel and autotune caches next to the build, so a second call starts warm
export GRASPLAB_KERNEL_CACHE=${GRASPLAB_KERNEL_CACHE:-$CARGO_TARGET_DIR/cubecl}

t_start=$(date +%s)
log_step() { # name rc seconds
  printf '{"step":"%s","rc":%s,"seconds":%s}\n' "$1" "$2" "$3" >>"$OUT/steps.jsonl"
  echo "device-check: $1 rc=$2 ${3}s (total $(( $(date +%s) - t_start ))s)"
}
# The measurements (after the build) must fit DEADLINE_S in all: each step's limit is cut
# to the time left, and steps that no longer fit are recorded as skipped (rc -1).
DEADLINE_S=${DEADLINE_S:-450}
step() { # name limit_s args...
  local name=$1 limit=$2
  shift 2
  local left=$(( DEADLINE_S - ($(date +%s) - t_measure) ))
  if [ "$left" -lt 15 ]; then
    log_step "$name" -1 0
    return
  fi
  [ "$limit" -gt "$left" ] && limit=$left
  local t0
  t0=$(date +%s%N)
  timeout "$limit" "$BIN" --json "$@" >"$OUT/$name.json" 2>"$OUT/$name.err"
  local rc=$?
  log_step "$name" "$rc" "$(( ($(date +%s%N) - t0) / 1000000 ))e-3"
}

# ---------------------------------------------------------------- machine
{
  echo "date: $(date -u +%FT%TZ)"
  echo "git: $(git rev-parse HEAD 2>/dev/null || echo unknown)"
  echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2) x $(nproc)"
  free -g | head -2
  command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv
} >"$OUT/machine.txt" 2>&1

# ---------------------------------------------------------------- binary
BIN=${GRASPLAB_BIN:-}
if [ -z "$BIN" ] && [ -x dist/grasplab ]; then BIN=dist/grasplab; fi
if [ -z "$BIN" ]; then
  t0=$(date +%s)
  cargo build --release --offline >"$OUT/build.log" 2>&1 || cargo build --release >>"$OUT/build.log" 2>&1
  rc=$?
  log_step build "$rc" $(( $(date +%s) - t0 ))
  [ "$rc" = 0 ] || { echo "device-check: build failed, see $OUT/build.log" >&2; exit 1; }
  BIN=$CARGO_TARGET_DIR/release/grasplab
fi

t_measure=$(date +%s)

# ---------------------------------------------------------------- sizes
if [ "$SMALL" = 1 ]; then
  ENVS_BIG=256; ENVS_128=64; SIM_STEPS=5; CPU_ENVS=64
  ACT_BIG=64; TRAJ=200; TRAIN_IT=4; EVAL_EVERY=2; EVAL_EP=8; BATCH_BIG=64; BATCH=32; TRAIN_STEPS=2
else
  ENVS_BIG=16384; ENVS_128=2048; SIM_STEPS=20; CPU_ENVS=2048
  ACT_BIG=4096; TRAJ=4000; TRAIN_IT=500; EVAL_EVERY=250; EVAL_EP=100; BATCH_BIG=1024; BATCH=256; TRAIN_STEPS=10
fi

step info 60 info
step bench-sim-single 120 bench sim --scene single --envs $ENVS_BIG --steps $SIM_STEPS --cpu-envs $CPU_ENVS
step bench-sim-multi 120 bench sim --scene multi --envs $ENVS_BIG --steps $SIM_STEPS --cpu-envs $CPU_ENVS
step bench-sim-128 120 bench sim --scene single --resolution 128 --envs $ENVS_128 --steps $SIM_STEPS --cpu-envs $(( CPU_ENVS / 4 ))
step bench-act-1 120 bench act --envs 1
step bench-act-batched 120 bench act --envs $ACT_BIG

DATA=$WORK/single_random
if [ ! -f "$DATA/manifest.json" ]; then
  step collect 120 collect --scene single --policy random --trajectories $TRAJ --envs 2048 --out "$DATA" --force
fi
step bench-train-$BATCH 180 bench train --dataset "$DATA" --batch $BATCH --steps $TRAIN_STEPS
step bench-train-$BATCH_BIG 180 bench train --dataset "$DATA" --batch $BATCH_BIG --steps $TRAIN_STEPS
rm -rf "$WORK/run"
step train-$TRAIN_IT 300 train --dataset "$DATA" --out "$WORK/run" --iterations $TRAIN_IT \
  --batch-size $BATCH --eval-every $EVAL_EVERY --eval-episodes $EVAL_EP --force
cp "$WORK/run/summary.json" "$OUT/train-summary.json" 2>/dev/null || true
# the device-resident evaluation loop's traffic on this GPU (the simulator's queue
# submissions, dispatches and host reads, and the learner's uploads, reads and kernel
# launches per rollout and per training step: tests/learner_gpu.rs prints them). The JSON
# above holds the same counters: bench sim's gpu_traffic_per_step, bench act's
# eval_traffic_per_step and eval_learner_transfers_per_step, bench train's
# main.transfers_per_step.
t0=$(date +%s)
timeout 300 cargo test --release --test learner_gpu -- --nocapture >"$OUT/eval-traffic.txt" 2>&1
rc=$?
printf '{"step":"eval-traffic","rc":%s,"seconds":%s}\n' "$rc" "$(( $(date +%s) - t0 ))" >>"$OUT/steps.jsonl"
echo "device-check: done in $(( $(date +%s) - t_start ))s; results in $OUT"
