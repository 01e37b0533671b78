#!/usr/bin/env bash
# bench/http_cost.sh: what the HTTP endpoint costs the loop (issue 24, part 4; docs/PERFORMANCE.md,
# "The HTTP endpoint and the trend page"): `cstrctl hil` (the main job: shipped-law, case
# filtered, 500 s of plant time at x100) in four arms, alternating in one session:
#
#   plain     the shipped settings: no endpoint, status snapshots every 100 ms (status_interval_ms)
#   http      the endpoint on 127.0.0.1, a scrape of /metrics every second and one client of the
#             trend page's events (/trend/events) for the whole run
#   nostatus  as plain, with status snapshots only once a minute (status_interval_ms 60000)
#   both      http and nostatus together
#
#   bench/http_cost.sh [ROUNDS] [OUT]     (default 3 rounds, out/bench/http-cost)
#
# Each round runs every arm once, the order rotated from round to round, so a trend in the
# host's load falls on every arm alike. Prints one line per run (deadline misses, missed cycles,
# wakeup and execution p99, allocations on the real-time thread, and the clients' own counts:
# scrapes answered, event bytes and events received) and, at the end, each arm's runs side by
# side and the host's load (uptime) before and after.
set -euo pipefail
cd "$(dirname "$0")/.."
rounds=${1:-3}
out=${2:-out/bench/http-cost}
exe=${CSTRCTL:-target/release/cstrctl}
port=${HTTP_COST_PORT:-39464}
cargo build --release --quiet
mkdir -p "$out"
echo "host before: $(uptime)" | tee "$out/host.txt"
# The scenario of an arm: shipped-law with hil.controller fields merged into each case.
scenario() { # ARM
  python3 - "$1" "$port" > "$out/$1.json" <<'PY'
import json, sys
arm, port = sys.argv[1], int(sys.argv[2])
s = json.load(open("config/scenarios/shipped-law.json"))
ctrl = {}
if arm in ("http", "both"):
    ctrl["http"] = {"listen": f"127.0.0.1:{port}"}
if arm in ("nostatus", "both"):
    ctrl["status_interval_ms"] = 60000
for c in s["cases"]:
    c.setdefault("hil", {}).setdefault("controller", {}).update(ctrl)
s["name"] = f"shipped-law-{arm}"
json.dump(s, sys.stdout, indent=1)
PY
}
for arm in plain http nostatus both; do scenario "$arm"; done
run() { # ARM ROUND
  local arm=$1 dir="$out/$1-$2" clients=""
  rm -rf "$dir"
  if [ "$arm" = http ] || [ "$arm" = both ]; then
    python3 bench/http_clients.py "127.0.0.1:$port" > "$dir.clients.json" &
    clients=$!
  fi
  "$exe" hil --scenario "$out/$arm.json" --case filtered --out "$dir" > "$dir.table" 2> "$dir.log"
  if [ -n "$clients" ]; then kill -TERM "$clients" 2>/dev/null || true; wait "$clients" || true; fi
  python3 - "$dir" "$arm" <<'PY'
import json, sys, os
d, arm = sys.argv[1], sys.argv[2]
c = json.load(open(os.path.join(d, "summary.json")))["cases"][0]
t, r = c["timing"], c["controller"]
f = d + ".clients.json"
cl = json.load(open(f)) if os.path.exists(f) and os.path.getsize(f) else {}
line = {"run": os.path.basename(d), "arm": arm, "misses": t["deadline_misses"],
        "missed_cycles": t["missed_cycles"], "wake_p99_us": t["wakeup_latency_us"]["p99"],
        "exec_p99_us": t["exec_time_us"]["p99"], "ticks": t["ticks"],
        "rt_allocs": r.get("rt_thread_allocations"), **cl}
print(json.dumps(line))
PY
}
arms=(plain http nostatus both)
: > "$out/runs.jsonl"
for i in $(seq 1 "$rounds"); do
  for k in 0 1 2 3; do
    arm=${arms[$(( (k + i - 1) % 4 ))]}
    run "$arm" "$i" | tee -a "$out/runs.jsonl"
  done
done
echo "host after: $(uptime)" | tee -a "$out/host.txt"
python3 - "$out/runs.jsonl" <<'PY'
import json, sys, statistics
runs = [json.loads(l) for l in open(sys.argv[1])]
print(f'{"arm":<9} {"misses (each run)":<28} {"median":>6}  {"wake p99 us (each run)":<34} {"median":>7}')
for arm in ("plain", "http", "nostatus", "both"):
    rs = [r for r in runs if r["arm"] == arm]
    m = [r["misses"] for r in rs]
    w = [round(r["wake_p99_us"]) for r in rs]
    print(f'{arm:<9} {str(m):<28} {statistics.median(m):>6}  {str(w):<34} {statistics.median(w):>7}')
PY
