#!/usr/bin/env bash
# The GPU benchmarks the README quotes, in the batches one `device` call can hold (≤ 10 min
# each); at most 8 files per phase land in OUTDIR.
#
#   bash scripts/gpu_suite.sh PHASE OUTDIR
#
# PHASE: throughput (bench_gpu compacted/plain/float64 + profile_step, issue #6),
#        grad (bench_grad + gain sweep vs gradient tuning, issue #7),
#        tune (the gain sweep, then gradient tuning with its held-out evaluation, issue #7),
#        qp (bench_qp batched on the GPU, issue #3),
#        short (sweep + a shorter tuning run + ADMM throughput, for one call),
#        kernels (the fused kernels, first measured 2026-12-15 on an H200: qp_kernel's batched float32
#          throughput on the cascade and corpus rHQP level 1, its default early stop and then
#          its fixed polish rounds, issue #3; bench_gpu with kkt="fused" and physics in the
#          same run, then the default, issue #6),
#        kernels_baseline (kernels' baselines: qp.solve's ADMM on the same QPs, and
#          bench_gpu --solver admm, which takes qp_kernel on a GPU; then bench_gpu --largest),
#        one (the default and ADMM rollouts with --trace, --largest and the corpus level's
#          early stop, in one call of < 9.5 min),
#        cmdbuf (the rollouts with while loops and conditionals in CUDA graphs, and --largest),
#        breakdown (the kernel breakdown with command buffers off at 65 536 and 16 384, and
#          ADMM's; then the default with them on),
#        idle (the default at 16 384 traced with command buffers on: idle gaps and graph
#          cover, controlled and physics-only; then float64).
# The default and ADMM rollouts also print their kernel time by named scope (--trace).
# Every step runs under its own `timeout` so that one slow step still leaves the others' JSON.
# The GPU machine has no MuJoCo: see ../shared/gpu/README.md (wheels carried in .whl/). bench_qp's
# references are daqp, else proxsuite, which it lacks too: `pip download --no-deps
# --only-binary=:all: --python-version 3.12 --platform manylinux_2_28_x86_64 -d .whl daqp
# proxsuite` before the qp / short / kernels / one phases.
set -uo pipefail
PHASE="$1"
OUT="$2"
mkdir -p "$OUT"
export PYTHONUNBUFFERED=1
step() {  # step SECONDS NAME CMD...
  local secs="$1" name="$2"
  shift 2
  local t0=$SECONDS
  timeout "$secs" "$@" >"$OUT/$name.log" 2>&1
  echo "[gpu_suite] $name rc=$? $((SECONDS - t0)) s"
  tail -n 4 "$OUT/$name.log"
}
# The sweep's best row joins the held-out evaluation only when the sweep finished (on an H100
# it took ~85 s, 2026-12-14: a shorter limit left no results.csv and tune_gains stopped there).
sweep_arg() { [ -f /tmp/sweep/results.csv ] && echo "--sweep /tmp/sweep"; }
# sweep_then_tune TUNE_SECONDS ITERS EVAL LR: the default gain sweep (4096 x 4 poses, 1000
# steps), then tune_gains from the paper's gains scored against it on EVAL held-out tasks.
sweep_then_tune() {
  step 120 sweep python3 scripts/gain_sweep.py --n 4096 --steps 1000 --reps 4 --out /tmp/sweep \
    --json "$OUT/sweep.json"
  step "$1" tune python3 scripts/tune_gains.py --iters "$2" --batch 64 --steps 1000 --eval "$3" \
    --grid 0 $(sweep_arg) --lr "$4" --out /tmp/tune
  cp /tmp/tune/summary.json "$OUT/tune_summary.json"
  cp /tmp/tune/loss_curve.png "$OUT/tune_loss_curve.png"
}
case "$PHASE" in
  throughput)
    step 240 bench_gpu_f32 python3 scripts/bench_gpu.py --batches 4096,16384,65536 --steps 100 \
      --repeats 2 --json "$OUT/bench_gpu_f32.json"
    step 90 bench_gpu_plain python3 scripts/bench_gpu.py --batches 16384 --steps 100 --repeats 2 \
      --no-compact --skip-physics --json "$OUT/bench_gpu_plain.json"
    step 120 bench_gpu_f64 python3 scripts/bench_gpu.py --batches 16384 --steps 100 --repeats 2 \
      --x64 --json "$OUT/bench_gpu_f64.json"
    step 140 profile python3 scripts/profile_step.py --batch 16384 --repeats 5 \
      --variants ipm-compact,ipm-nowarm,osf --json "$OUT/profile.json"
    ;;
  grad)
    # Measured on an H200 (2026-12-13): bench_grad 155 s (compile 31 + 109 s), the sweep 70 s,
    # tune_gains 110 s compile + 9 s per iteration + the held-out evaluation.
    step 180 bench_grad python3 scripts/bench_grad.py --batches 1024 --steps 1000 --repeats 1 \
      --no-warmup --json "$OUT/bench_grad.json"
    sweep_then_tune 270 10 32 0.3
    ;;
  tune)
    # grad's sweep + tune_gains with room for the held-out evaluation (it did not fit 240 s).
    sweep_then_tune 450 12 64 0.3
    ;;
  short)
    # One call of < 8.5 min when device time is short: the sweep, a 6-iteration tuning run (Adam lr
    # 0.6: the CPU run at 0.3 needed ~11 iterations to reach the box's corner) with its held-out
    # evaluation, and the batched ADMM throughput on two corpus kinds.
    sweep_then_tune 270 6 32 0.6
    if [ "${SHORT_QP:-1}" = 1 ]; then
      step 110 bench_qp_admm python3 scripts/bench_qp.py --device gpu --dtype float32 \
        --skip-sweep --source corpus --kinds rhqp_level1,hqp_level1 --n-solves 100 --refs '' \
        --batches 1,4096,65536 --json "$OUT/bench_qp_gpu_admm.json"
    fi
    ;;
  kernels | kernels_baseline)
    # float32, 60 corpus QPs + 12 cascade states; one QP solver each, the same problems
    # (arrays, not strings: --refs '' must reach Python as an empty argument).
    qp_f32=(python3 scripts/bench_qp.py --device gpu --dtype float32 --skip-sweep --source both
      --cascade-states 12 --formulations rhqp --kinds rhqp_level1 --n-problems 60 --refs ''
      --n-solves 2000 --chunk 262144 --batch-kinds cascade_rhqp_level1,rhqp_level1)
    rollouts=(python3 scripts/bench_gpu.py --steps 100 --repeats 2 --batches 16384)
    if [ "$PHASE" = kernels ]; then
      step 110 bench_qp_kernel "${qp_f32[@]}" --solver kernel --batches 4096,65536,262144 \
        --json "$OUT/bench_qp_gpu_kernel.json"
      step 110 bench_qp_kernel_fixed "${qp_f32[@]}" --solver kernel --no-early-stop \
        --batches 262144 --json "$OUT/bench_qp_gpu_kernel_fixed.json"
      step 150 bench_gpu_fused "${rollouts[@]}" --kkt fused --json "$OUT/bench_gpu_fused.json"
      step 100 bench_gpu_default "${rollouts[@]}" --skip-physics --trace /tmp/trace_default \
        --json "$OUT/bench_gpu_default.json"
    else
      step 110 bench_qp_admm "${qp_f32[@]}" --solver admm --batches 65536,262144 \
        --json "$OUT/bench_qp_gpu_admm.json"
      step 110 bench_gpu_admm "${rollouts[@]}" --skip-physics --solver admm \
        --trace /tmp/trace_admm --json "$OUT/bench_gpu_admm.json"
      # the largest batch that fits (default solver), from 262 144's compiled memory
      step 200 bench_gpu_largest python3 scripts/bench_gpu.py --batches 65536,262144 --steps 20 \
        --repeats 1 --skip-physics --largest --json "$OUT/bench_gpu_largest.json"
    fi
    ;;
  one)
    # One call (< 9.5 min) when device time is short: the default and ADMM rollouts with their
    # kernel breakdowns (issue #6's profile), the largest batch, the corpus level's early stop.
    rollouts=(python3 scripts/bench_gpu.py --steps 100 --repeats 2 --batches 16384 --skip-physics)
    step 100 bench_gpu_default "${rollouts[@]}" --trace /tmp/trace_default \
      --json "$OUT/bench_gpu_default.json"
    step 110 bench_gpu_admm "${rollouts[@]}" --solver admm --trace /tmp/trace_admm \
      --json "$OUT/bench_gpu_admm.json"
    step 190 bench_gpu_largest python3 scripts/bench_gpu.py --batches 65536,262144 --steps 20 \
      --repeats 1 --skip-physics --largest --json "$OUT/bench_gpu_largest.json"
    step 100 bench_qp_kernel python3 scripts/bench_qp.py --device gpu --dtype float32 \
      --skip-sweep --source both --cascade-states 12 --formulations rhqp --kinds rhqp_level1 \
      --n-problems 60 --refs '' --n-solves 500 --chunk 262144 \
      --batch-kinds cascade_rhqp_level1,rhqp_level1 --solver kernel --batches 262144 \
      --json "$OUT/bench_qp_gpu_kernel.json"
    ;;
  cmdbuf)
    # Whether the host walking loop bodies limits the rollout (asked when a faulty breakdown
    # showed the GPU mostly idle; with busy as the union of kernel intervals it is not, H100,
    # 2026-12-21): the default (physics in the same run), then
    # the default and ADMM with while loops and conditionals inside CUDA graphs; then --largest
    # from 262 144's compiled memory.
    rollouts=(python3 scripts/bench_gpu.py --steps 100 --repeats 2 --batches 16384)
    cb="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,WHILE,CONDITIONAL"
    step 150 base "${rollouts[@]}" --json "$OUT/base.json"
    XLA_FLAGS="$cb" step 110 cb_default "${rollouts[@]}" --skip-physics --json "$OUT/cb_default.json"
    XLA_FLAGS="$cb" step 100 cb_admm "${rollouts[@]}" --skip-physics --solver admm \
      --json "$OUT/cb_admm.json"
    step 200 largest python3 scripts/bench_gpu.py --batches 262144 --steps 20 --repeats 1 \
      --skip-physics --largest --json "$OUT/largest.json"
    ;;
  breakdown)
    # The kernel breakdown by hqp.* scope (busy: the union of the kernels' intervals) with
    # command buffers off, so that every kernel maps to its HLO op and none to an opaque
    # command_buffer_N: the default at 65 536 (physics in the same run) and 16 384, ADMM at
    # 65 536; then the default with them on (busy vs wall of the real program).
    b64=(python3 scripts/bench_gpu.py --batches 65536 --steps 20 --repeats 2)
    b16=(python3 scripts/bench_gpu.py --batches 16384 --steps 100 --repeats 2 --skip-physics)
    nocb="--xla_gpu_enable_command_buffer="
    XLA_FLAGS="$nocb" step 120 nocb_64k "${b64[@]}" --trace /tmp/t64 --json "$OUT/nocb_64k.json"
    XLA_FLAGS="$nocb" step 100 nocb_16k "${b16[@]}" --trace /tmp/t16 --json "$OUT/nocb_16k.json"
    XLA_FLAGS="$nocb" step 90 nocb_64k_admm "${b64[@]}" --skip-physics --solver admm \
      --trace /tmp/t64a --json "$OUT/nocb_64k_admm.json"
    step 90 cb_64k "${b64[@]}" --skip-physics --trace /tmp/c64 --json "$OUT/cb_64k.json"
    step 100 cb_16k "${b16[@]}" --trace /tmp/c16 --json "$OUT/cb_16k.json"
    ;;
  idle)
    # Where the device waits (session 26, not yet run): the default at 16 384 with command
    # buffers on and physics in the same run, both traced (idle gaps keyed by the events on
    # either side, the graphs' kernel cover), the controlled trace kept gzipped for offline
    # reading; then float64 (the Gram-Schmidt kernel's in-kernel projection, 7ec54a3 and
    # cdfdff0, has not run in float64 on a GPU).
    b16=(python3 scripts/bench_gpu.py --batches 16384 --steps 100 --repeats 2)
    # (150 s was too short on an H200, 2026-12-24: killed after the controlled trace.)
    step 330 idle_16k "${b16[@]}" --trace /tmp/i16 --json "$OUT/idle_16k.json"
    f=$(find /tmp/i16/b16384 -name "*.xplane.pb" 2>/dev/null | head -1)
    [ -n "$f" ] && gzip -c "$f" > "$OUT/idle_16k_ctrl.xplane.pb.gz"
    gzip -c /tmp/i16/b16384.hlo.txt > "$OUT/idle_16k_ctrl.hlo.txt.gz"
    step 90 x64_16k "${b16[@]}" --skip-physics --x64 --json "$OUT/x64_16k.json"
    ;;
  qp)
    step 270 bench_qp_admm python3 scripts/bench_qp.py --device gpu --dtype float32 --skip-sweep \
      --refs '' --n-solves 2000 --json "$OUT/bench_qp_gpu_admm.json"
    step 270 bench_qp_ipm python3 scripts/bench_qp.py --device gpu --dtype float32 --solver ipm \
      --refs '' --n-solves 1000 --json "$OUT/bench_qp_gpu_ipm.json"
    ;;
  *)
    echo "unknown phase $PHASE" >&2
    exit 2
    ;;
esac
