#!/usr/bin/env bash
# bench/loops.sh: many loops per machine. N controller/plant pairs (separate processes, as one
# cstrctl-controller@.service and one cstrctl-plant@.service per reactor would run them) at
# 1 kHz, with cyclictest in the same run, for N = 1 2 4 8 16, without and with SCHED_FIFO.
#
#   bench/loops.sh [--duration S] [--ns "1 2 4 8 16"] [--policies "other fifo"]
#                  [--layouts "free pinned"] [--settle S] [--base-port P] [--prio P]
#                  [--keep-telemetry] [--tolerance T]
#
# Per point (layout, policy, N): N plants, then N controllers, each with its own generated
# config in out/bench/loops/LAYOUT-POLICY-nNN/loopI/ (bench/loops.py configs: the shipped
# config/controller.json and config/plant.json, ports 127.0.0.1:P+2I and P+2I+1, default P
# 23100; one sample per 1 ms: the plant's time_scale = 0.1 s / 1 ms = 100). The controller's
# rt: fifo_priority PRIO (default 80) for fifo, null for other; lock_memory true;
# timer_slack_ns 1. The plant runs under the default policy (its unit forbids real-time).
# After --settle seconds (default 2), a window of --duration seconds (default 20) during
# which cyclictest runs at 1 kHz with one thread per CPU (-t NCPU -a 0-LAST, each thread on
# its own CPU), with the same policy and priority as the loops (fifo: -p PRIO --policy=fifo;
# other: --policy=other, priority 0), memory locked, --default-system (no
# /dev/cpu_dma_latency, as the controllers by default). /proc is read at both ends of the
# window; the loops' figures are their telemetry ticks scheduled inside it.
#
# Layouts:
#   free    no pinning at all (the shipped unit and config): the scheduler places the
#           controllers' loop threads, their other threads and the plants on either CPU.
#   pinned  bench/loop.sh's layout for every pair: the loop threads on CPU 1
#           (rt.cpu_affinity [1]), each controller's other threads and its plant on CPU 0
#           (taskset -c 0). The loops are set against cyclictest's CPU-1 thread.
#
# Deadline miss: a command sent more than one period (1000 µs) after its tick's scheduled
# start (src/core/deadline.rs); cyclictest's late wakeups: at least one period late.
# Per point: out/bench/loops/POINT/ (configs, logs, controller-stats.json,
# plant-summary.json, telemetry.csv(.gz), cyclictest.hist/.out, snap-start/end.json,
# point.json, and one line printed); the whole sweep: out/bench/loops/summary.json and a
# markdown table printed at the end, ready for a bench/results/ file (docs/PERFORMANCE.md, 7), and per layout and policy
# the largest N up to which every point "held": the loops' mean misses at most T times
# cyclictest's late wakeups per thread (at least 1), and their median wakeup p99 at most T
# times cyclictest's p99 (default T = 2: one loop against cyclictest, bench/loop.sh, spreads
# that much here). Default sweep: 20 points of about 25 s, under 9 minutes.
# No timing asserts: this only measures and prints.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

DURATION=20 NS="1 2 4 8 16" POLICIES="other fifo" LAYOUTS="free pinned" SETTLE=2 BASE_PORT=23100
PRIO=80 KEEP_TELEMETRY=0 TOLERANCE=2 PERIOD_US=1000 LOOP_CPU=1 HIST_MAX_US=20000
while (($#)); do
  case $1 in
    --duration) DURATION=$2; shift 2 ;;
    --ns) NS=$2; shift 2 ;;
    --policies) POLICIES=$2; shift 2 ;;
    --layouts) LAYOUTS=$2; shift 2 ;;
    --settle) SETTLE=$2; shift 2 ;;
    --base-port) BASE_PORT=$2; shift 2 ;;
    --prio) PRIO=$2; shift 2 ;;
    --keep-telemetry) KEEP_TELEMETRY=1; shift ;;
    --tolerance) TOLERANCE=$2; shift 2 ;;
    -h|--help) sed -n '2,40p' "$0"; exit 0 ;;
    *) echo "loops.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
for x in $POLICIES; do [[ $x == other || $x == fifo ]] || { echo "loops.sh: --policies takes other and/or fifo, not $x" >&2; exit 2; }; done
for x in $LAYOUTS; do [[ $x == free || $x == pinned ]] || { echo "loops.sh: --layouts takes free and/or pinned, not $x" >&2; exit 2; }; done
for x in $NS; do [[ $x =~ ^[1-9][0-9]*$ ]] || { echo "loops.sh: --ns takes positive integers, not $x" >&2; exit 2; }; done
[[ $DURATION =~ ^[1-9][0-9]*$ ]] || { echo "loops.sh: --duration takes whole seconds >= 1, not $DURATION" >&2; exit 2; }
NCPU=$(nproc)
((NCPU >= 2)) || { echo "loops.sh: needs 2 CPUs (the pinned layout puts the loops on CPU 1)" >&2; exit 1; }
OUT=out/bench/loops
rm -rf "$OUT"; mkdir -p "$OUT"

source bench/children.sh

if ! command -v cyclictest >/dev/null; then
  echo "== installing rt-tests (cyclictest)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rt-tests >/dev/null
fi
echo "== cargo build --release"
cargo build --release --quiet
BIN=target/release/cstrctl
{
  echo "date: $(date -u +%FT%TZ)"; echo "kernel: $(uname -r)"; echo "nproc: $NCPU"
  echo "cyclictest: $(cyclictest --help 2>&1 | head -1)"
  echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo '?')$(git diff --quiet 2>/dev/null || echo ' (dirty)')"
  echo "command: bench/loops.sh --duration $DURATION --ns \"$NS\" --policies \"$POLICIES\" --layouts \"$LAYOUTS\" --settle $SETTLE --base-port $BASE_PORT --prio $PRIO"
  echo "cpuidle: $(cat /sys/devices/system/cpu/cpuidle/current_driver 2>/dev/null || echo '?')"
  echo "sched_rt_runtime_us: $(cat /proc/sys/kernel/sched_rt_runtime_us 2>/dev/null || echo '?')"
  echo "loadavg at start: $(cat /proc/loadavg)"
} >"$OUT/machine.txt"

# Stop a point's processes: the controllers first (each writes its stats on SIGTERM), then the
# plants (their summaries). SIGKILL after 10 s.
stop_all() {
  local p n
  for role in controller plant; do
    for p in "${ROLE_PIDS[@]}"; do
      [[ ${p%%:*} == "$role" ]] || continue
      kill -TERM "${p##*:}" 2>/dev/null || true
    done
    for p in "${ROLE_PIDS[@]}"; do
      [[ ${p%%:*} == "$role" ]] || continue
      n=0
      while kill -0 "${p##*:}" 2>/dev/null && ((n < 100)); do sleep 0.1; n=$((n + 1)); done
      kill -KILL "${p##*:}" 2>/dev/null || true
      wait "${p##*:}" 2>/dev/null || true
      forget "${p##*:}"
    done
  done
  ROLE_PIDS=()
}

run_point() {
  local layout=$1 policy=$2 n=$3 name dir i ld pin=() ct_pol
  name=$layout-$policy-n$(printf '%02d' "$n"); dir=$OUT/$name
  mkdir -p "$dir"
  python3 bench/loops.py ports-free "$BASE_PORT" $((2 * n))
  python3 bench/loops.py configs "$dir" --n "$n" --policy "$policy" --layout "$layout" \
    --base-port "$BASE_PORT" --prio "$PRIO" --period-us "$PERIOD_US" --loop-cpu "$LOOP_CPU"
  printf '{"layout": "%s", "policy": "%s", "n": %d, "period_us": %d, "duration_s": %d, "settle_s": %s, "prio": %d, "loop_cpu": %d}\n' \
    "$layout" "$policy" "$n" "$PERIOD_US" "$DURATION" "$SETTLE" "$PRIO" "$LOOP_CPU" >"$dir/meta.json"
  [[ $layout == pinned ]] && pin=(taskset -c $(( LOOP_CPU == 0 ? 1 : 0 )))
  ROLE_PIDS=(); : >"$dir/pids"
  for ((i = 0; i < n; i++)); do
    ld=$dir/loop$i
    "${pin[@]}" "$BIN" plant --config "$ld/plant.json" >"$ld/plant.log" 2>&1 &
    PIDS+=("$!"); ROLE_PIDS+=("plant:$!"); echo "plant $i $!" >>"$dir/pids"
  done
  for ((i = 0; i < n; i++)); do
    ld=$dir/loop$i
    "${pin[@]}" "$BIN" controller --config "$ld/controller.json" >"$ld/controller.log" 2>&1 &
    PIDS+=("$!"); ROLE_PIDS+=("controller:$!"); echo "controller $i $!" >>"$dir/pids"
  done
  sleep "$SETTLE"
  for p in "${ROLE_PIDS[@]}"; do
    kill -0 "${p##*:}" 2>/dev/null || { echo "loops.sh: a ${p%%:*} of $name did not start:" >&2; tail -3 "$dir"/loop*/*.log >&2; return 1; }
  done
  if [[ $policy == fifo ]]; then ct_pol=(-p "$PRIO" --policy=fifo); else ct_pol=(--policy=other); fi
  # The /proc reader runs SCHED_FIFO 1: below the loops and cyclictest, above everything
  # SCHED_OTHER, so that a saturated machine does not hold the window's ends back.
  chrt -f 1 python3 bench/loops.py snap "$dir/snap-start.json" "$dir/pids" --at start
  cyclictest -m "${ct_pol[@]}" -t "$NCPU" -a "0-$((NCPU - 1))" -i "$PERIOD_US" -D "$DURATION" -q \
    -h "$HIST_MAX_US" --histfile="$dir/cyclictest.hist" --default-system >"$dir/cyclictest.out" 2>&1 &
  local ct=$!; PIDS+=("$ct")
  wait "$ct" || { echo "loops.sh: cyclictest in $name failed:" >&2; cat "$dir/cyclictest.out" >&2; return 1; }
  forget "$ct"
  chrt -f 1 python3 bench/loops.py snap "$dir/snap-end.json" "$dir/pids" --at end
  stop_all
  python3 bench/loops.py point "$dir"
  if ((!KEEP_TELEMETRY)); then gzip -1 "$dir"/loop*/telemetry.csv; fi
}

npoints=0
for layout in $LAYOUTS; do for policy in $POLICIES; do for n in $NS; do npoints=$((npoints + 1)); done; done; done
echo "== $npoints points (layouts: $LAYOUTS; policies: $POLICIES; N: $NS), ${SETTLE} s settle + ${DURATION} s window each"
T0=$SECONDS
for layout in $LAYOUTS; do
  for policy in $POLICIES; do
    for n in $NS; do
      run_point "$layout" "$policy" "$n"
    done
  done
done
echo "loadavg at end: $(cat /proc/loadavg)" >>"$OUT/machine.txt"
echo "== summary (sweep took $((SECONDS - T0)) s)"
python3 bench/loops.py summary "$OUT" --tolerance "$TOLERANCE"
echo "raw outputs in $OUT/"
