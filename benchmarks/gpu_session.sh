#!/usr/bin/env bash
# One GPU session of the simulation core; results go to $OUT (the device tool brings them back).
# Run on the device machine from the repo root after the offline wheels are unpacked into
# /tmp/site (see benchmarks/RESULTS.md):  bash benchmarks/gpu_session.sh throughput|cubes|shapes-train|shapes-zero_shot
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
esac
nvidia-smi --query-gpu=memory.used --format=csv,noheader | tee -a "$OUT/gpu.txt"
