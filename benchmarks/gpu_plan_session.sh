#!/usr/bin/env bash
# One GPU session for planning (issue 13); results go to $OUT (the device tool brings them back).
# Run from the repo root on the device machine; stages that simulate need the offline wheels
# unpacked into /tmp/site (benchmarks/RESULTS.md, "GPU how-to"). Timestamped progress in
# $OUT/session.log; every benchmark writes its JSON as it goes.
#   bash benchmarks/gpu_plan_session.sh throughput   # decision latency table (torch only)
#   bash benchmarks/gpu_plan_session.sh oracle       # oracle closed loop, Cubes then Shapes
#   bash benchmarks/gpu_plan_session.sh trained      # collect, train, delta sweep, plan (Cubes)
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1 FWM_PROGRESS=1
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"; D=/tmp/fwm-plan; mkdir -p $D
log() { echo "[$(date +%T)] $*" | tee -a "$OUT/session.log"; }
fwm() { python -m fwm "$@"; }
log "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader)"
case ${1:-throughput} in
  throughput)
    log "plan_throughput"
    python benchmarks/plan_throughput.py --device cuda --members 1 5 20 --objects 6 8 \
      --grid 100 --compile fp32 bf16 --repeats 5 --out "$OUT/plan_throughput.json" 2>&1 \
      | tee "$OUT/plan_throughput.log" ;;
  oracle)
    log "oracle cubes ${CUBES_EPISODES:=100} episodes/task"
    python benchmarks/plan_closed_loop.py --model oracle --env cubes --episodes $CUBES_EPISODES \
      --worlds $CUBES_EPISODES --device cuda --out "$OUT/oracle_cubes.json" 2>&1 \
      | tee "$OUT/oracle_cubes.log"
    log "oracle shapes ${SHAPES_EPISODES:=20} episodes/task"
    python benchmarks/plan_closed_loop.py --model oracle --env shapes \
      --episodes $SHAPES_EPISODES --worlds $SHAPES_EPISODES --device cuda \
      --out "$OUT/oracle_shapes.json" 2>&1 | tee "$OUT/oracle_shapes.log" ;;
  trained)
    log "collect ${TRANSITIONS:=40960} cubes transitions"
    fwm collect --env cubes --split train --transitions $TRANSITIONS --worlds 8192 \
      --device cuda --out $D/train 2>&1 | tail -2 | tee -a "$OUT/session.log"
    log "train ${MEMBERS:=5} members ${EPOCHS:=10} epochs"
    fwm train --data $D/train --ensemble $MEMBERS --epochs $EPOCHS --device cuda \
      --out $D/run 2>&1 | tail -2 | tee -a "$OUT/session.log"
    cp $D/run/summary.json "$OUT/train_summary.json"
    log "delta sweep"
    python benchmarks/plan_delta_sweep.py $D/run --env cubes --task stack4 --episodes 20 \
      --worlds 20 --deltas 0.05 0.175 0.5 1 2 --device cuda --write \
      --out "$OUT/delta_sweep.json" 2>&1 | tail -12 | tee -a "$OUT/session.log"
    log "plan cubes with the ensemble"
    python benchmarks/plan_closed_loop.py --model $D/run --env cubes --episodes ${PLAN_EPISODES:=20} \
      --worlds $PLAN_EPISODES --device cuda --out "$OUT/trained_cubes.json" 2>&1 \
      | tee "$OUT/trained_cubes.log" ;;
esac
log "done; $(nvidia-smi --query-gpu=memory.used --format=csv,noheader)"
