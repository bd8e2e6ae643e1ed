#!/usr/bin/env bash
# One warm GPU machine, several back-to-back device calls (each ≤ 10 min): Cubes at scale —
# collection speed cold and warm (issue 10), the whole pipeline (collect 200k, train, evaluation
# and ranking sets, evaluate, plan, report: issues 11 and 13) in the background, and the
# optimal expert on all 21 tasks and the oracle planner beside its training.
# Run from the repo root on the device machine with the offline wheels in /tmp/site
# (benchmarks/RESULTS.md, "How the GPU runs are made"), except `torch`, which needs only torch and
# tqdm (the first call, while it carries the pack's first part). Stages, several per call allowed:
#   torch         compiled decision latency of the GNN formulations $VARIANTS (gnn_variants.py),
#                 20 and 1 members (torch only)
#   train-speed   the compiled training step, 20 members (torch only); COMPILE_MODES="default
#                 reduce-overhead": a row per torch.compile mode (CUDA graphs for the step);
#                 TRAIN_PRECISIONS (default "bf16-autocast tf32")
#   cold          collect_throughput.py, 8,192 worlds ($COLLECT_WORLDS: one row per count), in
#                 a new empty kernel cache /tmp/cold-cache (start-up + rate)
#   aot           the same with only the kernels of `fwm sim kernels` (built on a CPU, carried as
#                 .offline-gpu/warp-cache.tar.xz) in a new cache /tmp/aot-cache: what they save
#                 of a cold start; $OUT/compiled_aot*.txt lists the modules still compiled on
#                 the GPU (those `fwm sim kernels` lacks; also compiled_cold/warm*.txt), and
#                 $OUT/modules_<stage>*.txt every module Warp loaded, with its time
#   warm          the same in a new process, in the cache the last `cold` or `aot` filled (warm
#                 start-up); e.g. COLLECT_WORLDS="10240 20480 32768" TAG=wide for fuller waves
#                 (TAG names the JSON: collect_warm_wide.json); POLICY_THREADS="16 1": one row
#                 per policy thread count (collect_throughput.py --policy-threads);
#                 TIMESTEP="0.002 0.003": one row per physics step (--timestep);
#                 COLLECT_ENV=shapes for Shapes (TAG=shapes names its JSON); PROFILE=1: a
#                 cProfile of each collection beside the JSON (collect_<stage>_<TAG>-W.prof)
#   physics       sim_throughput.py, $PHYSICS_ENVS (default cubes shapes) at $PHYSICS_WORLDS
#                 (default 4,096 and 8,192) worlds, plain MuJoCo (all CPU threads) beside it at
#                 4,096, in the last stage's kernel cache if any; POLICY_STEPS=K adds K
#                 data-policy steps per env, their physics timed alone (collection's primitives);
#                 PICK_OBJECTS="6 0 7": the table primitives at those blocks (Shapes' prisms);
#                 PHYSICS_COLUMNS="mjwarp mjwarp_one_graph": chunked CUDA graphs against one
#                 graph per primitive (capture cost and speed), no plain MuJoCo
#   clutter       clutter_probe.py at $CLUTTER_WORLDS (default 8,192) worlds of $CLUTTER_ENVS
#                 (default shapes cubes): per primitive the Newton iterations (mean, max over
#                 worlds, share of steps at the cap), constraint rows and contacts by pair, one
#                 table pick then $CLUTTER_STEPS (default 4) data-policy steps (counts, no timing)
#   ccd-speed     Shapes convex-collision variants $CCD_VARIANTS (default fast ccd16 ccd10):
#                 physics of table picks and of 5 data-policy steps at 4,096 worlds
#                 (solver_sweep.py), alone
#   ccd-experts-bg  the same variants' optimal expert on the 16 Shapes tasks x $EPISODES, in
#                 the background (correctness only: it may share the GPU)
#   pipeline-bg   fwm pipeline --preset cubes-paper (+ $OVERRIDES $MORE_OVERRIDES) in the
#                 background
#   wait-collect  wait until the pipeline's collect step has finished
#   experts-bg    optimal expert, 21 tasks x $EPISODES episodes, on MJWarp (solver_sweep.py;
#                 $EXPERT_VARIANTS, default fast, e.g. "fast dt3"), in the background (its
#                 correctness, not its speed, is measured: it may share the GPU)
#   oracle        oracle closed loop, 5 Cubes tasks x $ORACLE_EPISODES episodes
#   delta         issue 13's δ grid search on the pipeline's ensemble: closed-loop stack4,
#                 $DELTA_EPISODES (default 20) episodes per δ of $DELTAS (default 0.05 0.5 1.5),
#                 failed-pick memory 0.02 m, one process per δ side by side (success rates
#                 only: they share the GPU). The pipeline (preset v4) runs its own search
#                 (0.01 0.02 0.05 0.1) before its plan step; this stage tries other δ beside it
#   table3        issue 13's Table 3 beside the pipeline's plan step (all members, FWM-H): FWM-H
#                 with the first $T3_MEMBERS (default "1 10") members, then FWM-L² with all
#                 (T3_L2=0: not); $T3_EPISODES (default 20) episodes per Cubes task, train and
#                 zero-shot, on a $T3_GRID (default 100) grid, δ from the run's planning.json; a
#                 run starts only while $DEADLINE leaves 90 s; then `fwm plan-report` over the
#                 pipeline's plan and these into $OUT/table3
#   sweep-bg      issue 11's recipe sweep beside the pipeline, in the background
#                 (recipe_sweep.py): once the pipeline has collected, one `fwm train` per
#                 recipe of $RECIPES (default: all of recipe_sweep.py's, in order) on its data,
#                 $SWEEP_PARALLEL (default 2) at a time, flags $SWEEP_COMMON (default 5
#                 members and the preset's recipe), each evaluated on the
#                 pipeline's sets once they exist; the table ($OUT/sweep/sweep.md) has the
#                 pipeline's model as the baseline; RECIPES="fwm_ae no_rgb ..." (the
#                 ablations' names): Table 2 of them beside it ($OUT/sweep/table2)
#   wait          wait for the pipeline (and the -bg experts and sweep, if started) until
#                 they end or the call has run $DEADLINE s
# Progress is timestamped in session.log; the pipeline's log and small outputs are copied beside
# it after every stage and come back as $OUT/results.tgz (benchmarks/gpu_out.sh). The pipeline
# lives in /tmp/fwm-q (kept between calls of one machine).
set -uo pipefail
export PYTHONPATH=/tmp/site:$PWD:${PYTHONPATH:-} PYTHONUNBUFFERED=1 FWM_PROGRESS=1
. "$(dirname "$0")/gpu_out.sh"; Q=/tmp/fwm-q; mkdir -p $Q
trap 'log "stopped by SIGTERM"; copy_outputs; bundle; exit 143' TERM  # a call cut at its limit
# (or by `timeout`) still brings back what the stage wrote so far
DEADLINE=${DEADLINE:-560}; DEV=${DEV:-cuda}
OVERRIDES=${OVERRIDES:-collect.worlds=10240 collect.transitions=204800 train.ensemble=5
  evaluate.episodes=64 evaluate.examples=200 evaluate.worlds=512
  plan.episodes=20 plan.worlds=100 plan.failed_pick_radius=0.02
  plan.memory_budget=17179869184}  # the preset (v5) trains issue 11's recipe: 20 epochs,
# cosine from 1e-3 after 500 warm-up steps, bf16-autocast, compiled
OVERRIDES="$OVERRIDES ${MORE_OVERRIDES:-}"  # MORE_OVERRIDES: added to the default (or given) ones
OVERRIDES=${OVERRIDES//$'\n'/ }  # one line: bg pastes it into a bash -c script
log() { echo "[$(date +%T)] $*" | tee -a "$OUT/session.log"; }
step() { grep -a '^\[[0-9]/[0-9]\]\|^preset' $Q/pipeline.log 2>/dev/null | tail -1; }
last() { tail -c 400 "$1" 2>/dev/null | tr '\r' '\n' | grep -a . | tail -1; }
bg() {  # bg NAME COMMAND: COMMAND in its own process session (it outlives the call), logging to
  # $Q/NAME.log and touching $Q/NAME.done when it ends
  rm -f "$Q/$1.done"; : >>"$Q/$1.log"  # the log exists before `running` can look
  ( setsid nohup bash -c "echo \"[\$(date +%T)] $1 starts\"; $2; \
      echo \"[\$(date +%T)] $1 exit \$?\"; touch $Q/$1.done" >>"$Q/$1.log" 2>&1 & )
}
running() { [ -f "$Q/$1.log" ] && [ ! -f "$Q/$1.done" ]; }

copy_outputs() {  # small files only: logs, configs, summaries, metrics, the report
  cp $Q/pipeline.log "$OUT/pipeline.log" 2>/dev/null
  for n in experts ccd_experts; do grep -av '^Module ' $Q/$n.log >"$OUT/$n.log" 2>/dev/null; done
  cp $Q/expert_all_tasks.json $Q/ccd_experts.json "$OUT/" 2>/dev/null
  cp $Q/sweep.log "$OUT/" 2>/dev/null
  [ -d $Q/sweep ] && (cd $Q && find sweep -name '*.json' -size -2M -o -name '*.md' \
     -o -name '*.png' -size -3M -o -name '*.log' -size -1M \
     -o -name 'events.out.tfevents*' -size -4M | grep -v '/checkpoints/' | tar -cf - -T - \
     2>/dev/null) | tar -xf - -C "$OUT"
  [ -d $Q/run ] || return 0
  (cd $Q/run && find . -name '*.json' -size -2M -o -name '*.md' -o -name '*.html' \
     -o -name '*.png' -size -3M -o -name 'events.out.tfevents*' -size -4M \
     | grep -v '/shards/\|/checkpoints/' | tar -cf - -T - 2>/dev/null) | (mkdir -p "$OUT/run" \
     && tar -xf - -C "$OUT/run")
}

log "$(nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null)"
for stage in "$@"; do
  log "stage $stage"
  case $stage in
    torch)
      python benchmarks/gnn_variants.py --device $DEV --members 20 --precisions bf16 \
        --variants ${VARIANTS:-committed gram edges} --out "$OUT/gnn_variants_m20.json" \
        --profile "$OUT/decide_profile_m20.txt" 2>&1 \
        | grep --line-buffered -v 'Warning\|check(' | tee -a "$OUT/session.log"
      python benchmarks/gnn_variants.py --device $DEV --members 1 --precisions bf16 \
        --variants ${VARIANTS:-committed gram edges} --out "$OUT/gnn_variants_m1.json" 2>&1 \
        | grep --line-buffered -v 'Warning\|check(' | tee -a "$OUT/session.log" ;;
    train-speed)  # AB=DIR: also with DIR's training package first on the path (an A/B)
      for v in committed ${AB:+ab}; do
        ( [ $v = ab ] && export PYTHONPATH=$AB:$PYTHONPATH
          python benchmarks/train_throughput.py --device $DEV --members 20 --batches 10 \
            --warmup 2 --precisions ${TRAIN_PRECISIONS:-bf16-autocast tf32} --compile \
            ${COMPILE_MODES:+--compile-modes $COMPILE_MODES} \
            --out "$OUT/train_throughput_compile_$v.json" ) 2>&1 \
          | grep --line-buffered -v 'Warning\|check(' | tee -a "$OUT/session.log"
      done ;;
    cold|warm|aot)  # issue 10's goal: 200k transitions in <= 2 min, start-up included
      case $stage in  # each names its kernel cache; Warp's default cache is never used
        cold) rm -rf /tmp/cold-cache && mkdir -p /tmp/cold-cache && echo /tmp/cold-cache >$Q/cache ;;
        aot) rm -rf /tmp/aot-cache && mkdir -p /tmp/aot-cache && echo /tmp/aot-cache >$Q/cache
          tar -xJf .offline-gpu/warp-cache.tar.xz -C /tmp/aot-cache || exit 2 ;;
        warm) [ -s $Q/cache ] || { log "warm needs cold or aot earlier on this machine"; exit 2; } ;;
      esac
      log "kernel cache $(cat $Q/cache): $(find $(cat $Q/cache) -name '*.meta' | wc -l) modules"
      ( export WARP_CACHE_PATH=$(cat $Q/cache)
        python benchmarks/collect_throughput.py --device $DEV --env ${COLLECT_ENV:-cubes} \
          --worlds ${COLLECT_WORLDS:-8192} \
          --transitions ${COLLECT_TRANSITIONS:-204800} \
          ${POLICY_THREADS:+--policy-threads $POLICY_THREADS} ${TIMESTEP:+--timestep $TIMESTEP} \
          ${PROFILE:+--profile "$OUT/collect_${stage}${TAG:+_$TAG}"} \
          --out "$OUT/collect_${stage}${TAG:+_$TAG}.json" ) 2>&1 | tr '\r' '\n' \
        | tee $Q/collect.log | grep --line-buffered -v '^Module \|it/s\]$' \
        | tee -a "$OUT/session.log"
      grep -a '^Module ' $Q/collect.log >"$OUT/modules_${stage}${TAG:+_$TAG}.txt"
      grep -a '(compiled)' $Q/collect.log >"$OUT/compiled_${stage}${TAG:+_$TAG}.txt" ;;
    physics)  # issue 10: world-steps/s per env, side by side with plain MuJoCo
      for e in ${PHYSICS_ENVS:-cubes shapes}; do
        ( [ -s $Q/cache ] && export WARP_CACHE_PATH=$(cat $Q/cache)
          python benchmarks/sim_throughput.py --device $DEV --env $e \
            --nworld ${PHYSICS_WORLDS:-4096 8192} --primitives 2 --policy-steps ${POLICY_STEPS:-0} \
            ${PICK_OBJECTS:+--objects $PICK_OBJECTS} \
            --columns ${PHYSICS_COLUMNS:-mjwarp mujoco} --mujoco-max-nworld 4096 \
            --out "$OUT/sim_throughput_$e.json" ) 2>&1 | grep --line-buffered -v '^Module ' \
          | tee -a "$OUT/session.log"
      done ;;
    clutter)  # issue 10: Newton iterations (the max over worlds, what a GPU step pays) and
      # contacts per primitive, table vs data policy, at collection's world count
      ( [ -s $Q/cache ] && export WARP_CACHE_PATH=$(cat $Q/cache)
        python benchmarks/clutter_probe.py --device $DEV --env ${CLUTTER_ENVS:-shapes cubes} \
          --nworld ${CLUTTER_WORLDS:-8192} --table 1 --policy-steps ${CLUTTER_STEPS:-4} \
          --out "$OUT/clutter_probe.json" ) 2>&1 | grep --line-buffered -v '^Module ' \
        | tee -a "$OUT/session.log" ;;
    ccd-speed)  # issue 10: is Shapes collection's physics the prisms' GJK/EPA (35 iterations)?
      python benchmarks/solver_sweep.py --device $DEV --variants ${CCD_VARIANTS:-fast ccd16 ccd10} \
        --speed-env shapes --nworld ${CCD_WORLDS:-4096} --primitives 2 --policy-steps 5 \
        --slip-worlds 0 --tasks --out "$OUT/solver_sweep_shapes_ccd_speed.json" 2>&1 \
        | grep --line-buffered -v '^Module \|Warning' | tee -a "$OUT/session.log" ;;
    ccd-experts-bg)
      bg ccd_experts "python benchmarks/solver_sweep.py --device $DEV \
        --variants ${CCD_VARIANTS:-fast ccd16 ccd10} --nworld --slip-worlds 0 --tasks shapes \
        --episodes ${EPISODES:-100} --out $Q/ccd_experts.json" ;;
    pipeline-bg)
      bg pipeline "python -m fwm pipeline --preset cubes-paper --device $DEV --out $Q/run \
        $OVERRIDES" ;;
    sweep-bg)
      bg sweep "python benchmarks/recipe_sweep.py --pipeline $Q/run --out $Q/sweep \
        --device $DEV --parallel ${SWEEP_PARALLEL:-2} ${RECIPES:+--recipes $RECIPES} \
        --common '${SWEEP_COMMON:---ensemble 5 --epochs 20 --lr 1e-3 --lr-schedule cosine \
        --warmup-steps 500 --precision bf16-autocast --compile --device $DEV}'" ;;
    wait-collect)
      until grep -aq '^\[2/' $Q/pipeline.log || ! running pipeline \
        || [ $SECONDS -ge $DEADLINE ]; do sleep 5; done
      log "$(step)" ;;
    experts-bg)
      bg experts "python benchmarks/solver_sweep.py --device $DEV \
        --variants ${EXPERT_VARIANTS:-fast} --nworld --slip-worlds 0 --tasks all \
        --episodes ${EPISODES:-100} --out $Q/expert_all_tasks.json" ;;
    oracle)
      python -m fwm plan oracle --env cubes --tasks train zero_shot \
        --episodes ${ORACLE_EPISODES:-100} --worlds ${ORACLE_EPISODES:-100} --grid ${ORACLE_GRID:-100} \
        --device $DEV --out $Q/oracle --overwrite 2>&1 | tr '\r' '\n' \
        | grep --line-buffered -v 'it/s\]$' \
        | tail -5 | tee -a "$OUT/session.log"
      cp $Q/oracle/summary.json "$OUT/oracle_cubes_summary.json" ;;
    delta)
      for d in ${DELTAS:-0.05 0.5 1.5}; do
        python benchmarks/plan_delta_sweep.py $Q/run/model --task stack4 --deltas $d \
          --episodes ${DELTA_EPISODES:-20} \
          --failed-pick-radius 0.02 --device $DEV --out "$OUT/delta_sweep_$d.json" \
          --runs $Q/delta_runs >"$Q/delta_$d.log" 2>&1 &
      done
      wait; for d in ${DELTAS:-0.05 0.5 1.5}; do last $Q/delta_$d.log; done | tee -a "$OUT/session.log" ;;
    table3)
      runs=()
      for m in ${T3_MEMBERS:-1 10} l2; do
        [ $m = l2 ] && [ "${T3_L2:-1}" = 0 ] && continue
        [ $SECONDS -lt $((DEADLINE - 90)) ] || { log "table3: no time for $m"; break; }
        if [ $m = l2 ]; then args="--heuristic l2"; else args="--members $m"; fi
        python -m fwm plan $Q/run/model --tasks train zero_shot --episodes ${T3_EPISODES:-20} \
          --worlds $((5 * ${T3_EPISODES:-20})) --grid ${T3_GRID:-100} $args --compile \
          --failed-pick-radius 0.02 --memory-budget 17179869184 --device $DEV --out $Q/t3_$m \
          $([ -d $Q/t3_$m ] && echo --resume) 2>&1 | tr '\r' '\n' \
          | grep --line-buffered -v 'it/s\]$\|^Module ' | tail -3 | tee -a "$OUT/session.log"
        [ -f $Q/t3_$m/summary.json ] || continue
        cp $Q/t3_$m/summary.json "$OUT/t3_${m}_summary.json"; runs+=($Q/t3_$m)
      done
      python -m fwm plan-report $Q/run/plan "${runs[@]}" --out "$OUT/table3" 2>&1 \
        | tail -3 | tee -a "$OUT/session.log" ;;
    wait)
      while { running pipeline || running experts || running ccd_experts || running sweep; } \
          && [ $SECONDS -lt $DEADLINE ]; do
        sleep 15; log "$(step) | $(last $Q/pipeline.log) | experts: $(last $Q/experts.log)\
 | ccd experts: $(last $Q/ccd_experts.log) | sweep: $(last $Q/sweep.log)"
      done ;;
    *) log "unknown stage $stage"; exit 2 ;;
  esac
  copy_outputs; bundle
done
log "done; GPU memory used $(nvidia-smi --query-gpu=memory.used --format=csv,noheader 2>/dev/null)"
bundle
