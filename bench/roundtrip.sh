#!/usr/bin/env bash
# bench/roundtrip.sh: the plant's round trip (sample sent → first command answering it
# received, the plant's `round_trip_us`) beside the floor, a minimal UDP echo between two
# processes on the same CPUs (examples/udp_echo.rs), in the same run; without and with the
# controller's phase alignment (`"align": {"enabled": true}`).
#
#   bench/roundtrip.sh [--secs S] [--echo-secs S] [--layouts "cross same"] [--cpu C] [--prio P]
#
# Per layout: echo (before), HIL without alignment, HIL with alignment, echo (after); the HIL
# runs are paper-control's filtered case at 1 kHz (one sample per loop period, time_scale 100),
# S seconds each (default 15), the echo runs --echo-secs each (default 6) at one datagram per
# millisecond, like the samples.
#   cross  the plant (and everything but the loop's thread) on the other CPU, the loop's thread
#          on --cpu (default 1): the layout of bench/loop.sh. Echo: client on the other CPU
#          (SCHED_OTHER, as the plant), server on --cpu (SCHED_FIFO --prio, 1 ns timer slack,
#          as the loop's thread).
#   same   everything on --cpu: plant, controller, echo client and server.
# The floor is the mean of the two echo medians; the ratio is the HIL median over it. In the
# cross layout a third echo run has both ends busy-polling (no wakeup at all: the transport
# alone), for what the sleeping floor is made of.
#
# Raw outputs: out/bench/roundtrip/ (echo JSON lines, each HIL run's directory); the summary:
# out/bench/roundtrip/summary.json and the table printed at the end. No timing asserts.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

SECS=15 ECHO_SECS=6 LAYOUTS="cross same" CPU=1 PRIO=80
while (($#)); do
  case $1 in
    --secs) SECS=$2; shift 2 ;;
    --echo-secs) ECHO_SECS=$2; shift 2 ;;
    --layouts) LAYOUTS=$2; shift 2 ;;
    --cpu) CPU=$2; shift 2 ;;
    --prio) PRIO=$2; shift 2 ;;
    -h|--help) sed -n '2,22p' "$0"; exit 0 ;;
    *) echo "roundtrip.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
OTHER=$(( CPU == 0 ? 1 : 0 ))
(($(nproc) >= 2)) || { echo "roundtrip.sh: needs 2 CPUs" >&2; exit 1; }
OUT=out/bench/roundtrip
rm -rf "$OUT"; mkdir -p "$OUT"

source bench/children.sh

echo "== cargo build --release (cstrctl, examples/udp_echo)"
cargo build --release --quiet
cargo build --release --quiet --example udp_echo
BIN=target/release/cstrctl
ECHO=target/release/examples/udp_echo
echo "date: $(date -u +%FT%TZ) kernel: $(uname -r) git: $(git rev-parse --short HEAD 2>/dev/null || echo '?')" >"$OUT/machine.txt"

# echo NAME CLIENT_CPU SERVER_CPU [spin]: one echo run, its client's JSON line in $OUT/NAME.json
echo_run() {
  local name=$1 ccpu=$2 scpu=$3 spin=${4:-} sargs=(--fifo "$PRIO" --timer-slack-ns 1) cargs=()
  # Spinning, the server stays SCHED_OTHER: a spinning SCHED_FIFO task is throttled by the
  # kernel (sched_rt_runtime_us) for tens of ms every second.
  [[ $spin == spin ]] && { sargs=(--spin); cargs=(--spin); }
  "$ECHO" server 127.0.0.1:0 --cpu "$scpu" "${sargs[@]}" \
    >"$OUT/$name-server.json" 2>"$OUT/$name-server.log" &
  local spid=$! addr="" i
  PIDS+=("$spid")
  for i in $(seq 1 100); do
    addr=$(sed -n 's/.*"listening":"\([0-9.:]*\)".*/\1/p' "$OUT/$name-server.json" | head -1)
    [[ -n $addr ]] && break
    sleep 0.05
  done
  [[ -n $addr ]] || { echo "udp_echo server did not start:" >&2; cat "$OUT/$name-server.log" >&2; return 1; }
  "$ECHO" client "$addr" --count $((ECHO_SECS * 1000)) --interval-us 1000 --cpu "$ccpu" \
    "${cargs[@]}" >"$OUT/$name.json"
  wait "$spid" || true   # the client's "quit" ends it
  forget "$spid"
}

# hil NAME PLANT_CPU LOOP_CPU ALIGN(0|1)
hil() {
  local name=$1 pcpu=$2 lcpu=$3 align=$4 dir=$OUT/$1
  mkdir -p "$dir"
  local extra='{}'
  ((align)) && extra='{"align": {"enabled": true}}'
  python3 bench/scenario.py "$dir/scenario.json" --name bench-roundtrip \
    --description "bench/roundtrip.sh: paper-control's filtered case at 1 kHz" \
    --period-us 1000 --secs "$SECS" --prio "$PRIO" --cpu "$lcpu" --controller "$extra"
  taskset -c "$pcpu" "$BIN" hil --scenario "$dir/scenario.json" --out "$dir" >"$dir/hil.log" 2>&1 &
  local pid=$!; PIDS+=("$pid")
  wait "$pid" || { echo "hil $name failed:" >&2; tail -5 "$dir/hil.log" >&2; return 1; }
  forget "$pid"
}

for layout in $LAYOUTS; do
  case $layout in
    cross) pcpu=$OTHER lcpu=$CPU ;;
    same) pcpu=$CPU lcpu=$CPU ;;
    *) echo "roundtrip.sh: unknown layout $layout" >&2; exit 2 ;;
  esac
  echo "== layout $layout: plant side on CPU $pcpu, controller side on CPU $lcpu"
  echo_run "$layout-echo-before" "$pcpu" "$lcpu"
  hil "$layout-noalign" "$pcpu" "$lcpu" 0
  hil "$layout-align" "$pcpu" "$lcpu" 1
  echo_run "$layout-echo-after" "$pcpu" "$lcpu"
  # Both ends busy-polling: the transport without any wakeup (cross-CPU only: on one CPU a
  # spinning end would starve the other).
  [[ $layout == cross ]] && echo_run "$layout-echo-spin" "$pcpu" "$lcpu" spin
done

echo "== summary"
python3 - "$OUT" "$LAYOUTS" <<'PY'
import json, os, sys
out, layouts = sys.argv[1], sys.argv[2].split()
res = {}
print(f"\n{'layout':7}{'run':22}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>10}{'count':>8}{'× floor p50':>12}")
for lay in layouts:
    e = {"echo": {}, "hil": {}}
    for w in ("before", "after"):
        e["echo"][w] = json.loads(open(os.path.join(out, f"{lay}-echo-{w}.json")).read().strip().splitlines()[-1])
    floor = (e["echo"]["before"]["p50_us"] + e["echo"]["after"]["p50_us"]) / 2
    e["floor_p50_us"] = floor
    for w in ("before", "after"):
        x = e["echo"][w]
        print(f"{lay:7}{'echo ' + w:22}{x['p50_us']:9.1f}{x['p99_us']:9.1f}{x['p999_us']:9.1f}{x['max_us']:10.1f}{x['count']:8d}{x['p50_us'] / floor:12.2f}")
    for run in ("noalign", "align"):
        c = json.load(open(os.path.join(out, f"{lay}-{run}", "summary.json")))["cases"][0]
        r, ctl = c["timing"]["round_trip_us"], c["controller"]
        e["hil"][run] = {"round_trip_us": r, "ratio_p50": r["p50"] / floor,
                         "deadline_misses": ctl["deadline_misses"], "missed_cycles": ctl["missed_cycles"],
                         "stale_ticks": ctl["stale_ticks"], "ticks": ctl["ticks"],
                         "realignments": ctl["realignments"], "waited_for_sample": ctl["waited_for_sample"],
                         "wakeup_latency_us": ctl["wakeup_latency_us"], "exec_time_us": ctl["exec_time_us"],
                         "plant_late_samples": c["plant"]["late_samples"],
                         "commands_ok": c["plant"]["commands_ok"], "samples": c["plant"]["samples"],
                         "rt_thread_allocations": ctl["rt_thread_allocations"]}
        label = "hil, align off" if run == "noalign" else "hil, align on"
        print(f"{lay:7}{label:22}{r['p50']:9.1f}{r['p99']:9.1f}{r['p999']:9.1f}{r['max']:10.1f}{r['count']:8d}{r['p50'] / floor:12.2f}")
    sp = os.path.join(out, f"{lay}-echo-spin.json")
    if os.path.exists(sp):
        x = e["echo_spin"] = json.loads(open(sp).read().strip().splitlines()[-1])
        r = e["hil"]["align"]["round_trip_us"]["p50"]
        print(f"{lay:7}{'echo, both spinning':22}{x['p50_us']:9.1f}{x['p99_us']:9.1f}{x['p999_us']:9.1f}{x['max_us']:10.1f}{x['count']:8d}{x['p50_us'] / floor:12.2f}"
              f"   (hil align on / this: {r / x['p50_us']:.2f}×)")
    res[lay] = e
print()
for lay, e in res.items():
    a = e["hil"]["align"]
    print(f"{lay}: target p50 ≤ 3× echo floor with alignment: {'met' if a['ratio_p50'] <= 3 else 'NOT met'}"
          f" ({a['round_trip_us']['p50']:.1f} µs = {a['ratio_p50']:.2f}× {e['floor_p50_us']:.1f} µs)")
    for run, h in e["hil"].items():
        print(f"   {run:8} ticks {h['ticks']} stale {h['stale_ticks']} waited {h['waited_for_sample']}"
              f" realignments {h['realignments']} misses {h['deadline_misses']} (cycles {h['missed_cycles']})"
              f" exec p50/p99 {h['exec_time_us']['p50']:.1f}/{h['exec_time_us']['p99']:.1f} µs"
              f" wake p99 {h['wakeup_latency_us']['p99']:.1f} µs  plant late samples {h['plant_late_samples']}"
              f" commands {h['commands_ok']}/{h['samples']} samples  rt allocs {h['rt_thread_allocations']}")
json.dump(res, open(os.path.join(out, "summary.json"), "w"), indent=1)
PY
echo "raw outputs in $OUT/"
