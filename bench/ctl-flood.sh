#!/usr/bin/env bash
# bench/ctl-flood.sh: `cstrctl hil` (the main job: shipped-law, case filtered, x100) with and
# without a flood on the controller's control socket, alternating in one session
# (docs/PERFORMANCE.md, "The control socket under a flood").
#
#   bench/ctl-flood.sh [PAIRS] [OUT]     (default 3 pairs, out/bench/ctl-flood)
#   HIL_ARGS="--fifo-priority 80" bench/ctl-flood.sh 6   (the loop under SCHED_FIFO; root)
#
# Each pair runs a plain case and a flooded one (bench/ctl_flood.py: 1,000 status requests a
# second, one connection each, plus a client that never sends and one that never reads; it
# starts as soon as the case's control socket appears and lasts 4 s, inside the case's 5 s of wall time).
# The order within a pair alternates, so a trend in the host's load falls on both alike.
# Prints one line per run: deadline misses, missed cycles, wakeup and execution p99, the
# allocations on the real-time thread, and the flood's own figures.
set -euo pipefail
pairs=${1:-3}
out=${2:-out/bench/ctl-flood}
exe=${CSTRCTL:-target/release/cstrctl}
mkdir -p "$out"
run() { # NAME FLOOD(0|1)
  local dir="$out/$1" flood=""
  rm -rf "$dir"
  if [ "$2" = 1 ]; then
    python3 bench/ctl_flood.py "$dir/filtered/control.sock" --duration 4 > "$dir.flood.json" &
    flood=$!
  fi
  "$exe" hil ${HIL_ARGS:-} --out "$dir" > "$dir.table" 2> "$dir.log"
  if [ -n "$flood" ]; then wait "$flood" || true; fi
  python3 - "$dir" "$2" <<'PY'
import json, sys, os
d, flood = sys.argv[1], sys.argv[2] == "1"
c = json.load(open(os.path.join(d, "summary.json")))["cases"][0]
t, r = c["timing"], c["controller"]
f = json.load(open(d + ".flood.json")) if flood else {}
print(f'{os.path.basename(d):<10} misses {t["deadline_misses"]:>5} missed_cycles {t["missed_cycles"]:>4} '
      f'wake_p99 {t["wakeup_latency_us"]["p99"]:>8.1f} us exec_p99 {t["exec_time_us"]["p99"]:>6.1f} us '
      f'allocs {r.get("rt_thread_allocations")} ticks {t["ticks"]} '
      + (f'flood answered {f["answered"]} failed {f["failed"]} rate {f["rate"]}/s never-read sent {f["never_reading_client_sent"]}' if flood else ''))
PY
}
for i in $(seq 1 "$pairs"); do
  if [ $((i % 2)) = 1 ]; then run "plain-$i" 0; run "flood-$i" 1; else run "flood-$i" 1; run "plain-$i" 0; fi
done
