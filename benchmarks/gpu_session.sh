#!/usr/bin/env bash
# One GPU session of the simulation core: environment check, sim throughput, expert success.
# Run on the device machine after the offline wheels are unpacked into /tmp/site (see README).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
stage=${1:-all}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
python -c "import mujoco, mujoco_warp, warp, torch; print(mujoco.__version__, warp.__version__, torch.__version__)"
if [ "$stage" = all ] || [ "$stage" = throughput ]; then
  python benchmarks/sim_throughput.py --device cuda --nworld 1024 2048 4096 8192 --primitives 3 \
    --out "$OUT/sim_throughput_gpu.json" 2>&1 | grep -v "^Module" | tee "$OUT/sim_throughput.log"
fi
if [ "$stage" = all ] || [ "$stage" = experts ]; then
  python benchmarks/expert_success.py --device cuda --episodes 100 --worlds 100 \
    --out "$OUT/expert_success_gpu.json" 2>&1 | grep -v "^Module" | tee "$OUT/expert_success.log"
fi
