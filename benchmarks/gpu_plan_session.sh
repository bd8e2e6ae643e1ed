#!/usr/bin/env bash
# One GPU session for planning (issue 13), in stages that fit one device call each (≤ 10 min).
# Run from the repo root on the device machine. Stages that simulate need the offline wheels
# unpacked into /tmp/site (benchmarks/RESULTS.md, "GPU how-to"); `throughput` needs only torch
# (+ tqdm from .whl). Timestamped progress in session.log; every benchmark writes its JSON beside
# it as it goes, all back as $OUT/results.tgz after every stage (benchmarks/gpu_out.sh); plan
# directories, datasets and runs stay in /tmp/fwm-plan (they persist between the calls of one
# warm machine, so a killed stage resumes in the next call).
#   bash benchmarks/gpu_plan_session.sh throughput      # decision latency table
#   bash benchmarks/gpu_plan_session.sh train-bg        # collect + train in the background
#   bash benchmarks/gpu_plan_session.sh oracle-cubes    # oracle closed loop, 5 Cubes tasks
#   bash benchmarks/gpu_plan_session.sh oracle-shapes   # oracle closed loop, 16 Shapes tasks
#   bash benchmarks/gpu_plan_session.sh wait-train      # wait for train-bg, copy its summary
#   bash benchmarks/gpu_plan_session.sh sweep           # δ grid search on stack4 (trained run;
#                                                       # FPR=0.02: --failed-pick-radius)
#   bash benchmarks/gpu_plan_session.sh table3          # trained ensemble: 20 / 10 / 1, L²
#   bash benchmarks/gpu_plan_session.sh solver          # issue 10: solver settings sweep
# Several stages may be given in one call: bash benchmarks/gpu_plan_session.sh train-bg oracle-cubes
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1 FWM_PROGRESS=1
. "$(dirname "$0")/gpu_out.sh"; D=/tmp/fwm-plan; mkdir -p $D
DEV=${DEV:-cuda}
log() { echo "[$(date +%T)] $*" | tee -a "$OUT/session.log"; }
fwm() { python -m fwm "$@"; }
loop() { python benchmarks/plan_closed_loop.py --device $DEV --runs "$D/$1" --out "$OUT/$1.json" \
           ${TASKS:+--tasks $TASKS} "${@:2}" 2>&1 | grep -v '^plan \|^Module ' | tee -a "$OUT/session.log"; }

train_pipeline() {  # collect, then train; its log is /tmp/fwm-plan/train.log
  fwm collect --env cubes --split train --policy data --transitions ${TRANSITIONS:=81920} \
    --worlds ${COLLECT_WORLDS:=8192} --device $DEV --out $D/train --resume 2>&1 | tail -3
  echo "[$(date +%T)] collected"
  fwm train --data $D/train --ensemble ${MEMBERS:=20} --epochs ${EPOCHS:=10} \
    --lr ${LR:=5e-4} --batch-size ${BATCH:=256} --precision ${PRECISION:=fp32} --device $DEV \
    --out $D/run $([ -f $D/run/config.json ] && echo --resume) \
    2>&1 | tail -3
  echo "[$(date +%T)] trained"
  touch $D/train.done
}

log "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null)"
for stage in "${@:-throughput}"; do
  log "stage $stage"
  case $stage in
    throughput)
      python benchmarks/plan_throughput.py --device $DEV --members 1 5 20 --objects 6 8 \
        --grid ${GRID:=100} --compile bf16 --repeats 5 --out "$OUT/plan_throughput.json" \
        2>&1 | tee -a "$OUT/session.log" ;;
    train-bg)
      rm -f $D/train.done
      ( export -f train_pipeline fwm; export D DEV TRANSITIONS COLLECT_WORLDS MEMBERS EPOCHS LR BATCH PRECISION
        setsid nohup bash -c train_pipeline >$D/train.log 2>&1 & ) ;;
    oracle-cubes)
      loop oracle_cubes --model oracle --env cubes --episodes ${CUBES_EPISODES:=100} \
        --worlds ${CUBES_EPISODES} --grid ${GRID:=100} ;;
    oracle-shapes)
      loop oracle_shapes --model oracle --env shapes --episodes ${SHAPES_EPISODES:=20} \
        --worlds ${SHAPES_EPISODES} --grid ${GRID:=100} ;;
    wait-train)
      while [ ! -f $D/train.done ]; do sleep 10; tail -c 300 $D/train.log | tr '\r' '\n' | tail -1; done
      cp $D/train.log "$OUT/train.log"; cp $D/run/summary.json "$OUT/train_summary.json" ;;
    sweep)
      python benchmarks/plan_delta_sweep.py $D/run --env cubes --task stack4 \
        --episodes ${SWEEP_EPISODES:=20} --grid ${GRID:=100} \
        --deltas ${DELTAS:=0.1 0.3 1 3} --failed-pick-radius ${FPR:-0} --device $DEV --write \
        --runs $D/sweep \
        --out "$OUT/delta_sweep.json" 2>&1 | grep -v '^plan \|^Module ' | tee -a "$OUT/session.log" ;;
    table3)
      for m in ${TABLE3_MEMBERS:=20 10 1}; do
        loop trained_m$m --model $D/run --env cubes --episodes ${PLAN_EPISODES:=100} \
          --worlds ${PLAN_EPISODES} --grid ${GRID:=100} --members $m
      done
      [ -n "${L2-1}" ] && loop trained_l2 --model $D/run --env cubes \
        --episodes ${PLAN_EPISODES} --worlds ${PLAN_EPISODES} --grid ${GRID} --heuristic l2 ;;
    solver)  # issue 10: solver variants, speed + carry slip + expert success (SOLVER_TASKS="": speed only)
      python benchmarks/solver_sweep.py --device $DEV --variants ${VARIANTS:-committed fast} \
        --nworld ${SOLVER_NWORLD-4096 8192} --slip-worlds ${SLIP_WORLDS:-256} \
        --tasks ${SOLVER_TASKS-cubes:stack4 cubes:stairs cubes:wall shapes:2b2b2r shapes:1l2b2r} \
        --episodes ${SOLVER_EPISODES:-100} --out "$OUT/${SOLVER_OUT:-solver_sweep}.json" 2>&1 \
        | grep -v '^Module ' | tee -a "$OUT/session.log" ;;
    *) log "unknown stage $stage"; exit 2 ;;
  esac
  bundle
done
log "done; $(nvidia-smi --query-gpu=memory.used --format=csv,noheader 2>/dev/null)"
bundle
