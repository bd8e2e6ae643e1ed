#!/usr/bin/env bash
# One GPU session of the simulation core; results come back as $OUT/results.tgz (gpu_out.sh).
# Run on the device machine from the repo root after the offline wheels are unpacked into
# /tmp/site (see benchmarks/RESULTS.md):  bash benchmarks/gpu_session.sh STAGE [STAGE ...]
# Every stage fits one device call (≤ 10 min) and runs to its end: no stage is cut by a
# timeout shorter than its start-up (MJWarp's first primitive at 8,192 worlds takes up to
# 2 minutes with an empty kernel cache). Timestamped progress goes to session.log.
#   throughput        physics world-steps/s at 1,024-8,192 worlds (sim_throughput.py)
#   cubes             optimal expert, every Cubes task, 100 episodes each
#   shapes-train      optimal expert, Shapes training tasks;  shapes-zero_shot: the others
#   collect           end-to-end collection at 1,024 / 4,096 / 8,192 worlds
#   collect-200k      200,000 Cubes data-policy transitions at 8,192 worlds (issue 10's goal)
#   train             training member-samples/s for 1 / 5 / 20 members, every precision
# Model quality at scale is benchmarks/gpu_quality_session.sh (the whole fwm pipeline).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1
. "$(dirname "$0")/gpu_out.sh"
log() { echo "[$(date +%T)] $*" | tee -a "$OUT/session.log"; }
run() { "$@" 2>&1 | tr '\r' '\n' | grep -v '^Module \|it/s\]$' | tee -a "$OUT/session.log"; }
log "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
log "$(python -c "import mujoco, warp, torch; print('mujoco', mujoco.__version__, 'warp', \
  warp.__version__, 'torch', torch.__version__)")"
for stage in "${@:-throughput}"; do
  log "stage $stage"
  case $stage in
    throughput)
      run python benchmarks/sim_throughput.py --device cuda --nworld 1024 2048 4096 8192 \
        --primitives 2 --out "$OUT/sim_throughput_gpu.json" ;;
    cubes)
      run python benchmarks/expert_success.py --device cuda --env cubes --episodes 100 \
        --worlds 100 --out "$OUT/expert_success_cubes.json" ;;
    shapes-train|shapes-zero_shot)
      run python benchmarks/expert_success.py --device cuda --env shapes \
        --split "${stage#shapes-}" --episodes 100 --worlds 100 \
        --out "$OUT/expert_success_$stage.json" ;;
    collect)  # sim + render + crops + policy + write, growing worlds per GPU
      for wt in 1024:20480 4096:40960 8192:81920; do
        run python benchmarks/collect_throughput.py --device cuda --worlds "${wt%%:*}" \
          --transitions "${wt##*:}" --out "$OUT/collect_throughput_${wt%%:*}.json"
      done ;;
    collect-200k)
      run python benchmarks/collect_throughput.py --device cuda --worlds 8192 \
        --transitions 200000 --out "$OUT/collect_throughput_200k.json" ;;
    train)
      run python benchmarks/train_throughput.py --device cuda --members 1 5 20 --batches 20 \
        --precisions fp32 tf32 bf16-autocast --compile --out "$OUT/train_throughput_gpu.json" ;;
    *) log "unknown stage $stage"; exit 2 ;;
  esac
  bundle
done
log "done; GPU memory used $(nvidia-smi --query-gpu=memory.used --format=csv,noheader)"
bundle
