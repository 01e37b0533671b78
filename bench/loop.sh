#!/usr/bin/env bash
# bench/loop.sh: the controller loop's wakeup latency and deadline misses against cyclictest,
# measured in the same run, at the same period, policy (SCHED_FIFO), priority and CPU.
#
#   bench/loop.sh [--rounds R] [--round-secs S] [--spin-us U] [--rates "2000 5000 10000"]
#                 [--sweep-rounds R] [--sweep-secs S] [--cpu C] [--prio P] [--pm-qos]
#
# 1 kHz: R rounds (default 5) of seven subjects, S seconds each (default 5):
#   ct-idle        cyclictest --default-system, the other CPU idle;
#   ct-loaded      the same while the same HIL pair runs entirely on the other CPU (the load the
#                  measured loop's neighbours put on this 2-vCPU VM: it matters, see
#                  PERFORMANCE.md);
#   ct-default     cyclictest with its own default (it holds /dev/cpu_dma_latency at 0), idle;
#   ct-default-loaded  the same with the HIL pair on the other CPU;
#   loop           the controller's loop inside `cstrctl hil`;
#   looppm         the same with `rt.cpu_dma_latency_us` = 0: the controller holds
#                  /dev/cpu_dma_latency at 0 while it runs, as cyclictest does by default;
#   loopspin       the loop with `rt.spin_us` = U (default 150): it wakes U µs early and
#                  busy-waits to the start.
# The subjects alternate so that the host's drift falls on all of them alike. Each subject's
# figures are over its R·S seconds, and each ratio is also given per round (the loop against
# the cyclictest run next to it), as the median and range over the rounds. Then per rate of
# --rates, --sweep-rounds rounds (default 2) of [ct-idle, ct-loaded, ct-default, loop, looppm],
# --sweep-secs each (default 6): the loop's deadline misses (command sent more than one period
# after the scheduled start) against cyclictest's wakeups later than one period, without and
# with cpu_dma_latency held at 0 on both sides.
#
# Layout: cyclictest and the loop's thread on CPU --cpu (default 1); the plant, the
# controller's non-real-time thread and the `hil` supervisor on the other CPU (taskset).
# --pm-qos holds /dev/cpu_dma_latency at 0 for the whole script (all subjects alike).
#
# Raw outputs: out/bench/loop/ (cyclictest histograms and stdout, each HIL run's directory
# with summary.json, controller-stats.json, telemetry.csv); the summary: out/bench/loop/summary.json
# and the table printed at the end. No timing asserts: this only measures and prints.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

ROUNDS=5 ROUND_SECS=5 SPIN_US=150 RATES="2000 5000 10000" SWEEP_ROUNDS=2 SWEEP_SECS=6
CPU=1 PRIO=80 PM_QOS=0 HIST_MAX_US=20000
while (($#)); do
  case $1 in
    --rounds) ROUNDS=$2; shift 2 ;;
    --round-secs) ROUND_SECS=$2; shift 2 ;;
    --spin-us) SPIN_US=$2; shift 2 ;;
    --rates) RATES=$2; shift 2 ;;
    --sweep-rounds) SWEEP_ROUNDS=$2; shift 2 ;;
    --sweep-secs) SWEEP_SECS=$2; shift 2 ;;
    --cpu) CPU=$2; shift 2 ;;
    --prio) PRIO=$2; shift 2 ;;
    --pm-qos) PM_QOS=1; shift ;;
    -h|--help) sed -n '2,34p' "$0"; exit 0 ;;
    *) echo "loop.sh: unknown argument $1" >&2; exit 2 ;;
  esac
done
NCPU=$(nproc)
OTHER=$(( CPU == 0 ? 1 : 0 ))
((NCPU >= 2)) || { echo "loop.sh: needs 2 CPUs (the loop's and the plant's)" >&2; exit 1; }
OUT=out/bench/loop
rm -rf "$OUT"; mkdir -p "$OUT"

# --- children: tracked by pid, ended on exit -------------------------------------------
source bench/children.sh

# --- prerequisites -------------------------------------------------------------------
if ! command -v cyclictest >/dev/null; then
  echo "== installing rt-tests (cyclictest)"
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq rt-tests >/dev/null
fi
echo "== cargo build --release"
cargo build --release --quiet
BIN=target/release/cstrctl
if ((PM_QOS)); then
  exec {PMFD}>/dev/cpu_dma_latency
  printf '\0\0\0\0' >&"$PMFD"   # held until this script exits
fi
{
  echo "date: $(date -u +%FT%TZ)"; echo "kernel: $(uname -r)"; echo "nproc: $NCPU"
  echo "cyclictest: $(cyclictest --help 2>&1 | head -1)"; echo "git: $(git rev-parse --short HEAD 2>/dev/null || echo '?')"
  echo "cpu: $CPU (plant and the rest on $OTHER)  prio: $PRIO  pm_qos_held: $PM_QOS"
  echo "cpuidle: $(cat /sys/devices/system/cpu/cpuidle/current_driver 2>/dev/null || echo '?')"
  echo "clocksource: $(cat /sys/devices/system/clocksource/clocksource0/current_clocksource 2>/dev/null || echo '?')"
} >"$OUT/machine.txt"

# --- one cyclictest run: NAME PERIOD_US SECS [extra args] ------------------------------
cyclic() {
  local name=$1 period=$2 secs=$3; shift 3
  cyclictest -m -p "$PRIO" --policy=fifo -a "$CPU" -t 1 -i "$period" -D "$secs" -q \
    -h "$HIST_MAX_US" --histfile="$OUT/$name.hist" "$@" >"$OUT/$name.out" 2>&1 &
  local pid=$!; PIDS+=("$pid")
  wait "$pid" || { echo "cyclictest $name failed:" >&2; cat "$OUT/$name.out" >&2; return 1; }
  forget "$pid"
}

# --- one HIL run of the loop: NAME PERIOD_US SECS LOOP_CPU [SPIN_US [DMA_LATENCY_US]] --------
# A one-case scenario (paper-control's filtered case) whose sample period equals the loop's
# period in wall time: time_scale = 0.1 s / period. The supervisor, the plant and the
# controller's non-real-time thread run on $OTHER; the loop's thread on LOOP_CPU.
hil_start() {
  local name=$1 period=$2 secs=$3 loop_cpu=$4 spin=${5:-0} dma=${6:-null} dir=$OUT/$1
  mkdir -p "$dir"
  python3 bench/scenario.py "$dir/scenario.json" --name "bench-loop-${period}us" \
    --description "bench/loop.sh: paper-control's filtered case with one sample per loop period" \
    --period-us "$period" --secs "$secs" --prio "$PRIO" --cpu "$loop_cpu" \
    --controller "{\"rt\": {\"spin_us\": $spin, \"cpu_dma_latency_us\": $dma}}"
  taskset -c "$OTHER" "$BIN" hil --scenario "$dir/scenario.json" --out "$dir" >"$dir/hil.log" 2>&1 &
  HIL_PID=$!; PIDS+=("$HIL_PID")
}
hil_wait() {
  local pid=$1 dir=$2
  wait "$pid" || { echo "hil in $dir failed:" >&2; tail -5 "$dir/hil.log" >&2; return 1; }
  forget "$pid"
}
hil() { hil_start "$@"; hil_wait "$HIL_PID" "$OUT/$1"; }
# cyclictest on $CPU while the same HIL pair runs entirely on $OTHER (loop thread included):
# the limit under the load the measured loop's neighbours put on the VM. NAME PERIOD SECS
# [cyclictest args]
cyclic_loaded() {
  local name=$1 period=$2 secs=$3; shift 3
  hil_start "load-$name" "$period" $((secs + 2)) "$OTHER"
  local pid=$HIL_PID
  sleep 1
  cyclic "$name" "$period" "$secs" "$@"
  hil_wait "$pid" "$OUT/load-$name"
}

echo "== 1 kHz: $ROUNDS rounds of cyclictest (idle, loaded, own pm-qos idle and loaded), loop, loop (pm-qos), loop (spin ${SPIN_US} µs); ${ROUND_SECS} s each"
for r in $(seq 1 "$ROUNDS"); do
  echo "   round $r"
  cyclic "ct-idle-1000-r$r" 1000 "$ROUND_SECS" --default-system
  cyclic_loaded "ct-loaded-1000-r$r" 1000 "$ROUND_SECS" --default-system
  cyclic "ct-default-1000-r$r" 1000 "$ROUND_SECS"
  cyclic_loaded "ct-defaultloaded-1000-r$r" 1000 "$ROUND_SECS"
  hil "loop-1000-r$r" 1000 "$ROUND_SECS" "$CPU"
  hil "looppm-1000-r$r" 1000 "$ROUND_SECS" "$CPU" 0 0
  hil "loopspin-1000-r$r" 1000 "$ROUND_SECS" "$CPU" "$SPIN_US"
done
for rate in $RATES; do
  period=$((1000000 / rate))
  echo "== $rate Hz (period $period µs): $SWEEP_ROUNDS rounds of cyclictest (idle, loaded, own pm-qos), loop, loop (pm-qos); ${SWEEP_SECS} s each"
  for r in $(seq 1 "$SWEEP_ROUNDS"); do
    cyclic "ct-idle-$period-r$r" "$period" "$SWEEP_SECS" --default-system
    cyclic_loaded "ct-loaded-$period-r$r" "$period" "$SWEEP_SECS" --default-system
    cyclic "ct-default-$period-r$r" "$period" "$SWEEP_SECS"
    hil "loop-$period-r$r" "$period" "$SWEEP_SECS" "$CPU"
    hil "looppm-$period-r$r" "$period" "$SWEEP_SECS" "$CPU" 0 0
  done
done

echo "== summary"
python3 - "$OUT" "$RATES" "$PRIO" "$SPIN_US" <<'EOF'
import csv, glob, json, os, re, statistics, sys

out, rates, prio, spin_us = sys.argv[1], [int(x) for x in sys.argv[2].split()], sys.argv[3], sys.argv[4]

def cyclic(paths, period_us):
    """Merge cyclictest histograms (1 µs buckets); overflows count as above the range."""
    hist, over, mx, n_cyc = {}, 0, 0, 0
    for p in paths:
        for line in open(p):
            if line.startswith("# Histogram Overflows:"):
                over += int(line.split(":")[1])
            elif line.startswith("# Max Latencies:"):
                mx = max(mx, int(line.split(":")[1]))
            elif line.startswith("# Total:"):
                n_cyc += int(line.split(":")[1])
            elif not line.startswith("#"):
                a = line.split()
                if len(a) >= 2:
                    hist[int(a[0])] = hist.get(int(a[0]), 0) + int(a[1])
    n = sum(hist.values()) + over
    def q(p):
        c = 0
        for k in sorted(hist):
            c += hist[k]
            if c >= p * n:
                return float(k)
        return float(mx)
    late = sum(v for k, v in hist.items() if k >= period_us) + over
    return {"count": n, "p50": q(0.5), "p99": q(0.99), "p999": q(0.999), "max": float(mx),
            "later_than_period": late, "overflows": over}

def loop(dirs, period_us):
    """The loop's ticks from telemetry.csv (tick 0 apart: it starts before the thread is set
    up), cross-checked against the controller's own counters."""
    wake, exec_, misses, ticks, first, rep_misses, rep_ticks, cycles, allocs, stale, spin_over = \
        [], [], 0, 0, [], 0, 0, 0, [], 0, 0
    cpu_pct = []
    rows_ok = True
    for d in dirs:
        s = json.load(open(os.path.join(d, "summary.json")))["cases"][0]
        c = s["controller"]
        rep_misses += c["deadline_misses"]; rep_ticks += c["ticks"]; cycles += c["missed_cycles"]
        stale += c["stale_ticks"]; spin_over += c["spin_overruns"]
        cpu_pct.append(c["rt_thread_cpu_percent"])
        allocs.append(c["rt_thread_allocations"])
        n_rows, m_rows = 0, 0
        with open(os.path.join(d, "loop", "telemetry.csv")) as f:
            for r in csv.DictReader(f):
                n_rows += 1
                missed = r["missed"] == "1"
                m_rows += missed
                if r["tick"] == "0":
                    first.append({"wakeup_us": float(r["wakeup_latency_us"]), "missed": missed,
                                  "skipped": int(r["skipped"])})
                    continue
                wake.append(float(r["wakeup_latency_us"])); exec_.append(float(r["exec_us"]))
                misses += missed; ticks += 1
        rows_ok &= (n_rows == c["ticks"] and m_rows == c["deadline_misses"])
    def pct(v):
        v = sorted(v); n = len(v)
        at = lambda p: v[min(n - 1, max(0, int(-(-p * n // 1)) - 1))]
        return {"count": n, "p50": at(0.5), "p99": at(0.99), "p999": at(0.999), "max": v[-1],
                "mean": sum(v) / n}
    return {"wakeup_us": pct(wake), "exec_us": pct(exec_), "deadline_misses": misses,
            "ticks": ticks, "report_deadline_misses_incl_tick0": rep_misses,
            "report_ticks": rep_ticks,
            "missed_cycles": cycles - sum(t["skipped"] for t in first), "stale_ticks": stale,
            "spin_overruns": spin_over,
            "rt_thread_cpu_percent": sum(cpu_pct) / len(cpu_pct),
            "tick0": first, "rt_thread_allocations": allocs,
            "telemetry_matches_report": rows_ok}

res = {"machine": open(os.path.join(out, "machine.txt")).read(), "spin_us": int(spin_us), "rates": {}}
def runs(pat):
    return sorted(glob.glob(os.path.join(out, pat)))
def round_of(path):
    return int(re.search(r"-r(\d+)", os.path.basename(path)).group(1))
CYCLIC = {"cyclictest_idle": "ct-idle", "cyclictest_loaded": "ct-loaded",
          "cyclictest_default": "ct-default", "cyclictest_default_loaded": "ct-defaultloaded"}
LOOPS = {"loop": "loop", "loop_pmqos": "looppm", "loop_spin": "loopspin"}
for period in [1000] + [1000000 // r for r in rates]:
    e = {"period_us": period}
    for key, pre in CYCLIC.items():
        paths = runs(f"{pre}-{period}-r*.hist")
        if paths:
            e[key] = cyclic(paths, period)
            one = {round_of(p): cyclic([p], period) for p in paths}
            e[key]["p99_by_round"] = {r: v["p99"] for r, v in one.items()}
            e[key]["late_by_round"] = {r: v["later_than_period"] for r, v in one.items()}
    for key, pre in LOOPS.items():
        dirs = runs(f"{pre}-{period}-r*")
        if dirs:
            e[key] = loop(dirs, period)
            one = {round_of(d): loop([d], period) for d in dirs}
            e[key]["p99_by_round"] = {r: v["wakeup_us"]["p99"] for r, v in one.items()}
            e[key]["misses_by_round"] = {r: v["deadline_misses"] for r, v in one.items()}
    res["rates"][str(1000000 // period)] = e

k = res["rates"]["1000"]
L = k["loop"]["wakeup_us"]
print(f"\n1 kHz wakeup latency, µs (SCHED_FIFO {prio}, same CPU; loop tick 0 excluded)")
print(f"{'':44}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>10}{'count':>9}")
NAMES = {"cyclictest_idle": "cyclictest, other CPU idle",
         "cyclictest_loaded": "cyclictest, HIL load on other CPU",
         "cyclictest_default": "cyclictest, cpu_dma_latency=0, idle",
         "cyclictest_default_loaded": "cyclictest, cpu_dma_latency=0, HIL load",
         "loop": "controller loop (hil)",
         "loop_pmqos": "controller loop, rt.cpu_dma_latency_us=0",
         "loop_spin": f"controller loop, rt.spin_us={spin_us}"}
def lat(key):
    return k[key]["wakeup_us"] if key in LOOPS else k[key]
for key in list(CYCLIC) + list(LOOPS):
    if key in k:
        v = lat(key)
        print(f"{NAMES[key]:44}{v['p50']:9.1f}{v['p99']:9.1f}{v['p999']:9.1f}{v['max']:10.1f}{v['count']:9d}")
# Each ratio pooled over all rounds, and per round (the loop against the cyclictest run of its
# own round): the host's drift between rounds moves both sides of a round alike.
PAIRS = [("loop", "cyclictest_idle"), ("loop", "cyclictest_loaded"),
         ("loop_pmqos", "cyclictest_default"), ("loop_pmqos", "cyclictest_default_loaded"),
         ("loop_spin", "cyclictest_idle"), ("loop_spin", "cyclictest_loaded")]
print(f"\n{'ratio':44}{'p50':>9}{'p99':>9}{'p99.9':>9}{'max':>10}   p99 per round: median [min–max]")
res["ratios_1khz"] = {}
for a, b in PAIRS:
    if a not in k or b not in k:
        continue
    A, B = lat(a), lat(b)
    r = {q: (A[q] / B[q] if B[q] else float("nan")) for q in ("p50", "p99", "p999", "max")}
    ra, rb = k[a]["p99_by_round"], k[b]["p99_by_round"]
    per = [ra[i] / rb[i] for i in sorted(set(ra) & set(rb)) if rb[i]]
    r["p99_by_round"] = per
    r["p99_round_median"] = statistics.median(per) if per else float("nan")
    res["ratios_1khz"][f"{a}/{b}"] = r
    label = f"{a} / {b}"
    print(f"{label:44}" + "".join(f"{r[q]:9.2f}" for q in ("p50", "p99", "p999")) + f"{r['max']:10.2f}"
          + (f"   {r['p99_round_median']:.2f} [{min(per):.2f}–{max(per):.2f}]" if per else ""))
for a, b in PAIRS[:4]:
    r = res["ratios_1khz"].get(f"{a}/{b}")
    if r:
        verdict = lambda x: "met" if x <= 1.2 else "NOT met"
        print(f"p99 target (≤ 1.2×) {a} / {b}: pooled {verdict(r['p99'])} ({r['p99']:.2f}×),"
              f" per-round median {verdict(r['p99_round_median'])} ({r['p99_round_median']:.2f}×)")
for key in LOOPS:
    if key in k:
        x = k[key]
        print(f"{NAMES[key]}: exec (wakeup → command sent) p50 {x['exec_us']['p50']:.1f} p99 {x['exec_us']['p99']:.1f}"
              f" p99.9 {x['exec_us']['p999']:.1f} max {x['exec_us']['max']:.1f} µs; misses {x['deadline_misses']};"
              f" spin overruns {x['spin_overruns']}; loop thread CPU {x['rt_thread_cpu_percent']:.1f} % of one CPU")
print(f"tick 0 of each run (excluded above): {k['loop']['tick0']}")
json.dump(res, open(os.path.join(out, "summary.json"), "w"), indent=1)
print("\nDeadline = one period. cyclictest: wakeups >= one period late; loop: commands sent > one period after the scheduled start (tick 0 excluded)")
print(f"{'rate Hz':>8}{'period':>7}{'ct idle':>8}{'ct load':>8}{'loop':>6}{'cycles':>7}{'ct p99':>7}{'ctL p99':>8}{'wake p99':>9}{'exec p99':>9}{'ticks':>8}  within idle / loaded")
# The highest rate up to which every rate measured kept within the limit.
best = {"idle": None, "loaded": None}
held = {"idle": True, "loaded": True}
for rate, e in sorted(res["rates"].items(), key=lambda x: int(x[0])):
    ci, cl, l = e["cyclictest_idle"], e["cyclictest_loaded"], e["loop"]
    ok = {"idle": l["deadline_misses"] <= ci["later_than_period"],
          "loaded": l["deadline_misses"] <= cl["later_than_period"]}
    for kk in ok:
        held[kk] = held[kk] and ok[kk]
        if held[kk]:
            best[kk] = int(rate)
    print(f"{rate:>8}{e['period_us']:>7}{ci['later_than_period']:>8}{cl['later_than_period']:>8}{l['deadline_misses']:>6}"
          f"{l['missed_cycles']:>7}{ci['p99']:>7.0f}{cl['p99']:>8.0f}{l['wakeup_us']['p99']:>9.1f}{l['exec_us']['p99']:>9.1f}{l['ticks']:>8}"
          f"  {'yes' if ok['idle'] else 'no'} / {'yes' if ok['loaded'] else 'no'}")
print("per round (ct idle / ct loaded / loop): " + "; ".join(
    f"{rate} Hz " + " / ".join(str(list(e[k][f].values())) for k, f in
                               (("cyclictest_idle", "late_by_round"), ("cyclictest_loaded", "late_by_round"), ("loop", "misses_by_round")))
    for rate, e in sorted(res["rates"].items(), key=lambda x: int(x[0]))))
print("\nThe same with cpu_dma_latency held at 0 (cyclictest's default; the loop with rt.cpu_dma_latency_us = 0)")
print(f"{'rate Hz':>8}{'period':>7}{'ct late':>8}{'loop':>6}{'cycles':>7}{'ct p99':>7}{'wake p99':>9}{'exec p99':>9}{'ticks':>8}  within")
best_pm, held_pm = None, True
for rate, e in sorted(res["rates"].items(), key=lambda x: int(x[0])):
    if "cyclictest_default" not in e or "loop_pmqos" not in e:
        continue
    c, l = e["cyclictest_default"], e["loop_pmqos"]
    ok = l["deadline_misses"] <= c["later_than_period"]
    held_pm = held_pm and ok
    best_pm = int(rate) if held_pm else best_pm
    print(f"{rate:>8}{e['period_us']:>7}{c['later_than_period']:>8}{l['deadline_misses']:>6}{l['missed_cycles']:>7}"
          f"{c['p99']:>7.0f}{l['wakeup_us']['p99']:>9.1f}{l['exec_us']['p99']:>9.1f}{l['ticks']:>8}  {'yes' if ok else 'no'}")
print(f"highest rate up to which it held at every rate: {best_pm or 'none'} Hz")
res["highest_rate_within"] = {"idle": best["idle"], "loaded": best["loaded"], "pmqos": best_pm}
json.dump(res, open(os.path.join(out, "summary.json"), "w"), indent=1)
if all(x in k for x in ("loop_pmqos", "loop_spin", "cyclictest_default", "cyclictest_default_loaded")):
    print(f"1 kHz misses: loop with rt.cpu_dma_latency_us=0 {k['loop_pmqos']['deadline_misses']} against cyclictest with"
          f" cpu_dma_latency=0 late {k['cyclictest_default']['later_than_period']} (idle) /"
          f" {k['cyclictest_default_loaded']['later_than_period']} (HIL load);"
          f" loop with rt.spin_us={spin_us} {k['loop_spin']['deadline_misses']}")
print(f"highest rate up to which the loop's misses stayed <= cyclictest's late wakeups at every rate: other CPU idle {best['idle'] or 'none'} Hz;"
      f" HIL load on the other CPU {best['loaded'] or 'none'} Hz")
bad = [r for r, e in res["rates"].items() if not e["loop"]["telemetry_matches_report"]]
print(f"telemetry rows and misses match the controller's counters: {'yes' if not bad else 'NO at ' + ', '.join(bad)}")
print("rt_thread_allocations per run: " + "; ".join(f"{r} Hz {e['loop']['rt_thread_allocations']}" for r, e in res['rates'].items()))
EOF
echo "raw outputs in $OUT/"
