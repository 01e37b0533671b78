#!/usr/bin/env bash
# bench/footprint.sh: what the controller costs the machine at 1 kHz: heap allocations of its
# real-time thread after the first tick (the controller's own counter, `rt_thread_allocations`:
# must be 0), resident memory (VmRSS, VmHWM) of the controller and of the plant, and CPU time
# per second of loop (utime + stime of the whole controller process from /proc/PID/stat, and
# of its real-time thread alone, over the run's wall time; /proc/.../schedstat beside it, in
# ns). Optionally (default on, --no-callgrind to skip) the instructions of one filter interval
# under valgrind's callgrind, on the Criterion bench binary (benches/filter.rs).
#
#   bench/footprint.sh [--secs S] [--cpu C] [--prio P] [--no-callgrind]
#
# One HIL run (paper-control's filtered case, one sample per 1 ms period, S seconds, default
# 20) in bench/loop.sh's layout (the loop's thread on --cpu, default 1; the rest on the other
# CPU), sampled every 0.25 s. Raw outputs: out/bench/footprint/ (samples.csv, the HIL run's
# directory, callgrind files); summary: out/bench/footprint/summary.json and the table printed.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

SECS=20 CPU=1 PRIO=80 CALLGRIND=1
while (($#)); do
  case $1 in
    --secs) SECS=$2; shift 2 ;;
    --cpu) CPU=$2; shift 2 ;;
    --prio) PRIO=$2; shift 2 ;;
    --no-callgrind) CALLGRIND=0; shift ;;
    -h|--help) sed -n '2,16p' "$0"; exit 0 ;;
    *) echo "footprint.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
OTHER=$(( CPU == 0 ? 1 : 0 ))
OUT=out/bench/footprint
rm -rf "$OUT"; mkdir -p "$OUT"

source bench/children.sh

echo "== cargo build --release"
cargo build --release --quiet
BIN=target/release/cstrctl
DIR=$OUT/hil
mkdir -p "$DIR"
python3 bench/scenario.py "$DIR/scenario.json" --name bench-footprint \
  --description "bench/footprint.sh: paper-control's filtered case at 1 kHz" \
  --period-us 1000 --secs "$SECS" --prio "$PRIO" --cpu "$CPU"

echo "== 1 kHz HIL run, ${SECS} s, sampling /proc every 0.25 s"
taskset -c "$OTHER" "$BIN" hil --scenario "$DIR/scenario.json" --out "$DIR" >"$DIR/hil.log" 2>&1 &
HIL=$!; PIDS+=("$HIL")
# The sampler: the supervisor's children are the controller and the plant (by command line).
python3 - "$HIL" "$OUT/samples.csv" <<'PY' &
import os, sys, time
hil, path = int(sys.argv[1]), sys.argv[2]
def children(p):
    try:
        out = []
        for t in os.listdir(f"/proc/{p}/task"):
            out += open(f"/proc/{p}/task/{t}/children").read().split()
        return [int(c) for c in out]
    except OSError:
        return []
def status(p):
    d = {}
    for line in open(f"/proc/{p}/status"):
        k, _, v = line.partition(":")
        if k in ("VmRSS", "VmHWM", "VmLck", "VmSize", "Threads"):
            d[k] = int(v.split()[0])
    return d
def stat(path):
    f = open(path).read().rsplit(")", 1)[1].split()
    return int(f[11]), int(f[12])   # utime, stime (fields 14, 15)
with open(path, "w") as out:
    out.write("t_s,role,pid,tid,comm,utime_ticks,stime_ticks,run_ns,vmrss_kib,vmhwm_kib,vmlck_kib,vmsize_kib,threads\n")
    t0 = time.monotonic()
    while os.path.exists(f"/proc/{hil}") and open(f"/proc/{hil}/stat").read().split()[2] != "Z":
        t = time.monotonic() - t0
        for c in children(hil):
            try:
                cmd = open(f"/proc/{c}/cmdline").read().split("\0")
                role = "controller" if "controller" in cmd else "plant" if "plant" in cmd else None
                if role is None:
                    continue
                s = status(c)
                u, k = stat(f"/proc/{c}/stat")
                run = sum(int(open(f"/proc/{c}/task/{x}/schedstat").read().split()[0])
                          for x in os.listdir(f"/proc/{c}/task"))
                out.write(f"{t:.3f},{role},{c},,process,{u},{k},{run},{s.get('VmRSS',0)},{s.get('VmHWM',0)},"
                          f"{s.get('VmLck',0)},{s.get('VmSize',0)},{s.get('Threads',0)}\n")
                for x in os.listdir(f"/proc/{c}/task"):
                    comm = open(f"/proc/{c}/task/{x}/comm").read().strip()
                    u, k = stat(f"/proc/{c}/task/{x}/stat")
                    run = int(open(f"/proc/{c}/task/{x}/schedstat").read().split()[0])
                    out.write(f"{t:.3f},{role},{c},{x},{comm},{u},{k},{run},,,,,\n")
            except (OSError, IndexError, ValueError):
                pass   # the process ended between two reads
        out.flush()
        time.sleep(0.25)
PY
SAMPLER=$!; PIDS+=("$SAMPLER")
wait "$HIL" || { echo "hil failed:" >&2; tail -5 "$DIR/hil.log" >&2; exit 1; }
forget "$HIL"
wait "$SAMPLER" || true
forget "$SAMPLER"

if ((CALLGRIND)); then
  if ! command -v valgrind >/dev/null; then
    echo "== installing valgrind"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq valgrind >/dev/null
  fi
  echo "== callgrind: instructions per filter interval (benches/filter.rs, --profile-time 1)"
  EXE=$(cargo bench --bench filter --no-run --message-format=json 2>/dev/null |
    python3 -c 'import json,sys
for l in sys.stdin:
    m = json.loads(l)
    if m.get("executable") and "bench" in m.get("target", {}).get("kind", []): print(m["executable"])')
  for case in "n=2 rk4" "n=2 merson" "n=3 rk4" "n=3 merson"; do
    f=$OUT/callgrind-${case// /-}
    valgrind --tool=callgrind --callgrind-out-file="$f.out" "$EXE" --bench --profile-time 1 \
      "filter interval $case" >"$f.log" 2>&1
    callgrind_annotate --inclusive=yes --tree=caller "$f.out" >"$f.txt" 2>/dev/null
  done
fi

echo "== summary"
python3 - "$OUT" "$SECS" <<'PY'
import csv, json, os, re, sys
out, secs = sys.argv[1], float(sys.argv[2])
tck = os.sysconf("SC_CLK_TCK")
rows = list(csv.DictReader(open(os.path.join(out, "samples.csv"))))
res = {}
def cpu(rs):
    a, b = rs[0], rs[-1]
    wall = float(b["t_s"]) - float(a["t_s"])
    ticks = (int(b["utime_ticks"]) + int(b["stime_ticks"])) - (int(a["utime_ticks"]) + int(a["stime_ticks"]))
    return {"wall_s": wall, "cpu_s_per_s_stat": ticks / tck / wall if wall > 0 else None,
            "cpu_s_per_s_schedstat": (int(b["run_ns"]) - int(a["run_ns"])) * 1e-9 / wall if wall > 0 else None,
            "utime_s": (int(b["utime_ticks"]) - int(a["utime_ticks"])) / tck,
            "stime_s": (int(b["stime_ticks"]) - int(a["stime_ticks"])) / tck}
for role in ("controller", "plant"):
    p = [r for r in rows if r["role"] == role and r["comm"] == "process"]
    if len(p) < 2:
        continue
    e = {"process": cpu(p), "vmrss_kib_max": max(int(r["vmrss_kib"]) for r in p),
         "vmrss_kib_last": int(p[-1]["vmrss_kib"]), "vmhwm_kib": max(int(r["vmhwm_kib"]) for r in p),
         "vmlck_kib": int(p[-1]["vmlck_kib"]), "vmsize_kib": int(p[-1]["vmsize_kib"]),
         "threads": int(p[-1]["threads"]), "samples": len(p), "threads_cpu": {}}
    for tid in sorted({r["tid"] for r in rows if r["role"] == role and r["tid"]}):
        t = [r for r in rows if r["tid"] == tid]
        if len(t) >= 2:
            e["threads_cpu"][f"{t[0]['comm']} ({tid})"] = cpu(t)
    res[role] = e
s = json.load(open(os.path.join(out, "hil", "summary.json")))["cases"][0]
c = s["controller"]
res["controller_report"] = {k: c[k] for k in ("ticks", "rt_thread_allocations", "deadline_misses",
                            "missed_cycles", "records_dropped", "records_seen", "telemetry_rows")}
ir = {}
for f in sorted(os.listdir(out)):
    if f.startswith("callgrind-") and f.endswith(".txt"):
        txt = open(os.path.join(out, f)).read()
        # integrate_piece: the integration of Eqs. (16)-(17) over one sample interval, called
        # once per interval by the bench's routine.
        m = re.search(r"^\s*([\d,]+) \([^)]*\)\s+< [^\n]*Bencher<M>::iter \(([\d,]+)x\)\n\s*[\d,]+ \([^)]*\)\s+\*\s+[^\n]*Filter<[^\n]*>::integrate_piece \[", txt, re.M)
        if m:
            incl, calls = int(m.group(1).replace(",", "")), int(m.group(2).replace(",", ""))
            ir[f[len("callgrind-"):-4].replace("-", " ", 1)] = {"instructions_per_interval": incl / calls, "intervals": calls}
res["callgrind"] = ir
json.dump(res, open(os.path.join(out, "summary.json"), "w"), indent=1)

print(f"\nController at 1 kHz, {secs:.0f} s HIL run")
r = res["controller_report"]
print(f"  rt_thread_allocations (after the first tick): {r['rt_thread_allocations']} over {r['ticks']} ticks"
      f"  (records dropped {r['records_dropped']}, seen {r['records_seen']})")
for role in ("controller", "plant"):
    if role not in res:
        continue
    e = res[role]; p = e["process"]
    print(f"  {role:10} VmRSS {e['vmrss_kib_max'] / 1024:6.1f} MiB (max of {e['samples']} samples)  VmHWM {e['vmhwm_kib'] / 1024:6.1f} MiB"
          f"  VmLck {e['vmlck_kib'] / 1024:6.1f} MiB  threads {e['threads']}")
    print(f"  {'':10} CPU {100 * p['cpu_s_per_s_stat']:5.2f} % of one CPU (utime+stime {p['utime_s']:.2f}+{p['stime_s']:.2f} s over {p['wall_s']:.1f} s)"
          f"; schedstat {100 * p['cpu_s_per_s_schedstat']:5.2f} %")
    for name, t in e["threads_cpu"].items():
        print(f"  {'':12}{name:24} {100 * t['cpu_s_per_s_stat']:5.2f} % (stat)  {100 * t['cpu_s_per_s_schedstat']:5.2f} % (schedstat)")
for case, v in ir.items():
    print(f"  callgrind filter interval {case:12} {v['instructions_per_interval']:8.0f} instructions (integrate_piece, mean of {v['intervals']} intervals)")
PY
echo "raw outputs in $OUT/"
