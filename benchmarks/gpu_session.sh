#!/usr/bin/env bash
# One GPU session of the simulation core; results go to $OUT (the device tool brings them back).
# Run on the device machine from the repo root after the offline wheels are unpacked into
# /tmp/site (see benchmarks/RESULTS.md):  bash benchmarks/gpu_session.sh STAGE
# STAGE: throughput | cubes | shapes-train | shapes-zero_shot | collect | train | quality | all | short
# (all: the collect and train benchmarks and a short Cubes quality run, sized for one call;
#  short: the training benchmark and the 8192-world collection row only)
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
stage=${1:-throughput}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee -a "$OUT/gpu.txt"
python -c "import mujoco, warp, torch; print('mujoco', mujoco.__version__, 'warp', warp.__version__, 'torch', torch.__version__)"
case $stage in
  throughput)
    python benchmarks/sim_throughput.py --device cuda --nworld 1024 2048 4096 8192 --primitives 2 \
      --out "$OUT/sim_throughput_gpu.json" 2>&1 | tee "$OUT/sim_throughput.log" ;;
  cubes)
    python benchmarks/expert_success.py --device cuda --env cubes --episodes 100 --worlds 100 \
      --out "$OUT/expert_success_cubes.json" 2>&1 | tee "$OUT/expert_success_cubes.log" ;;
  shapes-train|shapes-zero_shot)
    python benchmarks/expert_success.py --device cuda --env shapes --split "${stage#shapes-}" \
      --episodes 100 --worlds 100 --out "$OUT/expert_success_$stage.json" 2>&1 \
      | tee "$OUT/expert_success_$stage.log" ;;
  collect)  # end-to-end collection: sim + render + crops + write, growing worlds per GPU
    for wt in 1024:20480 4096:40960 8192:81920; do
      python benchmarks/collect_throughput.py --device cuda --worlds "${wt%%:*}" \
        --transitions "${wt##*:}" --out "$OUT/collect_throughput_${wt%%:*}.json" 2>&1 \
        | tee -a "$OUT/collect_throughput.log"
    done ;;
  train)
    python benchmarks/train_throughput.py --device cuda --members 1 5 20 --batches 20 \
      --out "$OUT/train_throughput_gpu.json" 2>&1 | tee "$OUT/train_throughput.log" ;;
  quality)  # Cubes: collect train + evaluation sets, train a 5-member ensemble, evaluate
    D=/tmp/fwm-data; R=$OUT/run_cubes; export FWM_PROGRESS=1
    fwm() { python -m fwm "$@"; }
    fwm collect --env cubes --split train --transitions "${QUALITY_TRANSITIONS:-50000}" \
      --worlds 5120 --device cuda --out $D/train 2>&1 | tail -2 | tee -a "$OUT/quality.log"
    for split in train zero_shot; do
      fwm collect --env cubes --split $split --policy optimal --episodes 500 --worlds 500 \
        --device cuda --out $D/opt_$split 2>&1 | tail -1 | tee -a "$OUT/quality.log"
      fwm collect --env cubes --split $split --ranking --examples 200 --worlds 2200 \
        --device cuda --out $D/rank_$split 2>&1 | tail -1 | tee -a "$OUT/quality.log"
    done
    fwm train --data $D/train --ensemble 5 --epochs "${QUALITY_EPOCHS:-30}" --device cuda \
      --inline --out $R 2>&1 | tail -3 | tee -a "$OUT/quality.log"
    fwm evaluate $R --data $D/opt_train $D/opt_zero_shot $D/rank_train $D/rank_zero_shot \
      --device cuda 2>&1 | tail -20 | tee -a "$OUT/quality.log"
    for d in train opt_train rank_train; do fwm data info $D/$d >> "$OUT/quality.log"; done ;;
  short)
    timeout 45 python benchmarks/train_throughput.py --device cuda --members 1 5 20 --batches 10 \
      --out "$OUT/train_throughput_gpu.json" 2>&1 | tee "$OUT/train_throughput.log"
    timeout 160 python benchmarks/collect_throughput.py --device cuda --worlds 8192 \
      --transitions 81920 --out "$OUT/collect_throughput_8192.json" 2>&1 \
      | tee -a "$OUT/collect_throughput.log" ;;
  all)
    D=/tmp/fwm-data; R=$OUT/run_cubes; mkdir -p $D
    timeout 170 python benchmarks/collect_throughput.py --device cuda --worlds 8192 \
      --transitions 81920 --keep $D/tp --out "$OUT/collect_throughput_8192.json" 2>&1 \
      | tee -a "$OUT/collect_throughput.log"
    timeout 50 python benchmarks/train_throughput.py --device cuda --members 1 5 20 --batches 10 \
      --out "$OUT/train_throughput_gpu.json" 2>&1 | tee "$OUT/train_throughput.log"
    timeout 40 python -m fwm collect --env cubes --split zero_shot --policy optimal --episodes 256 \
      --worlds 256 --device cuda --out $D/opt_zero_shot 2>&1 | tail -1 | tee -a "$OUT/quality.log"
    timeout 60 python -m fwm train --data $D/tp/worlds-8192 --ensemble 5 --epochs "${QUALITY_EPOCHS:-3}" \
      --device cuda --inline --out $R 2>&1 | tail -3 | tee -a "$OUT/quality.log"
    timeout 30 python -m fwm evaluate $R --data $D/opt_zero_shot --device cuda 2>&1 | tail -8 \
      | tee -a "$OUT/quality.log"
    rm -rf $R/checkpoints
    timeout 60 python benchmarks/collect_throughput.py --device cuda --worlds 2048 \
      --transitions 20480 --out "$OUT/collect_throughput_2048.json" 2>&1 \
      | tee -a "$OUT/collect_throughput.log" ;;
esac
nvidia-smi --query-gpu=memory.used --format=csv,noheader | tee -a "$OUT/gpu.txt"
