#!/usr/bin/env bash
# bench/run-all.sh: every benchmark of docs/PERFORMANCE.md, in one run (about 20 minutes on
# the 2-vCPU VM, plus the first build).
#
#   bench/run-all.sh [filter] [loop] [roundtrip] [footprint] [loops] [ekf]
#                    (default: the five timing parts, in order; ekf only when named)
#
#   filter     the filter's cost per sample interval (Criterion: benches/filter.rs and
#              benches/filter_scaling.rs, medians from target/criterion/*/new/estimates.json)
#              beside the same interval in Python (bench/scipy_filter.py; numpy and scipy are
#              pip-installed from bench/requirements.txt if missing), and the Rust/Python ratios.
#              Done here; the other parts are the scripts beside this one:
#   loop       bench/loop.sh       wakeup latency and deadline misses against cyclictest
#   roundtrip  bench/roundtrip.sh  the plant's round trip against a UDP echo floor, ±alignment
#   footprint  bench/footprint.sh  allocations, memory, CPU time; instructions per interval
#   loops      bench/loops.sh      N = 1…16 controller/plant pairs at 1 kHz, other and fifo, against
#                                  cyclictest in the same run: misses, wakeup p99, CPU per loop
#   ekf        bench/ekf_compare.py the estimator's accuracy against filterpy's EKF on the same
#              measurements (paper-estimation, seeds 1..20; about 5 minutes; numpy, scipy and
#              filterpy pip-installed from bench/requirements.txt if missing). Not timing, so
#              not in the default set.
#
# Raw outputs under out/bench/ (one directory per part, each with a summary.json); the whole
# console output is also kept in out/bench/run-all.log. Nothing leaves 127.0.0.1, except the
# package installs (apt, pip) when cyclictest, valgrind, numpy, scipy or filterpy are missing.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

PARTS=("$@")
((${#PARTS[@]})) || PARTS=(filter loop roundtrip footprint loops)
for p in "${PARTS[@]}"; do
  case $p in filter|loop|roundtrip|footprint|loops|ekf) ;; *) echo "run-all.sh: unknown part $p" >&2; exit 2 ;; esac
done
mkdir -p out/bench
exec > >(tee out/bench/run-all.log) 2>&1

CHILD=""
cleanup() { [[ -n $CHILD ]] && kill -TERM "$CHILD" 2>/dev/null || true; }
trap cleanup EXIT
trap 'exit 130' INT TERM

echo "== bench/run-all.sh ${PARTS[*]}: $(date -u +%FT%TZ), $(uname -r), $(nproc) CPUs," \
  "git $(git rev-parse --short HEAD 2>/dev/null || echo '?')$(git diff --quiet 2>/dev/null || echo ' (dirty)')"
T0=$SECONDS

filter() {
  local out=out/bench/filter
  rm -rf "$out"; mkdir -p "$out"
  if ! python3 -c 'import numpy, scipy' 2>/dev/null; then
    echo "== pip install -r bench/requirements.txt"
    python3 -m pip install --quiet -r bench/requirements.txt
  fi
  echo "== cargo bench --bench filter (Criterion, 1 s warm-up, 3 s measurement per case)"
  cargo bench --bench filter -- --warm-up-time 1 --measurement-time 3 >"$out/criterion-filter.txt" 2>&1
  echo "== cargo bench --bench filter_scaling"
  cargo bench --bench filter_scaling -- --warm-up-time 1 --measurement-time 3 \
    >"$out/criterion-filter_scaling.txt" 2>&1
  echo "== python3 bench/scipy_filter.py"
  python3 bench/scipy_filter.py --intervals 2000 >"$out/scipy.jsonl"
  for d in target/criterion/filter\ interval\ * target/criterion/filter\ scaling\ *; do
    [[ -f $d/new/estimates.json ]] && cp "$d/new/estimates.json" "$out/$(basename "$d" | tr ' =' '_-').json"
  done
  python3 - "$out" <<'PY'
import glob, json, os, re, sys
out = sys.argv[1]
def median(name):
    p = os.path.join("target", "criterion", name, "new", "estimates.json")
    if not os.path.exists(p):
        return None
    e = json.load(open(p))
    return {"median_ns": e["median"]["point_estimate"],
            "ci95_ns": [e["median"]["confidence_interval"]["lower_bound"], e["median"]["confidence_interval"]["upper_bound"]]}
res = {"rust": {}, "python": {}, "scaling": {}, "ratios": {}}
for n in (2, 3):
    for m in ("rk4", "merson"):
        res["rust"][f"n={n} {m}"] = median(f"filter interval n={n} {m}")
py = {}
for line in open(os.path.join(out, "scipy.jsonl")):
    d = json.loads(line)
    if "case" in d:
        py[d["case"]] = d
    elif "check" in d:
        res.setdefault("python_checks", []).append(d)
res["python"] = py
evals = {}
for line in open(os.path.join(out, "criterion-filter_scaling.txt")):
    m = re.match(r"filter scaling n=(\d+) (\w+): ([\d.]+) rhs evaluations per interval over (\d+) intervals, (\d+) resets", line)
    if m:
        evals[(int(m.group(1)), m.group(2))] = (float(m.group(3)), int(m.group(5)))
for n in (2, 4, 6, 10, 20):
    for m in ("rk4", "merson"):
        e = median(f"filter scaling n={n} {m}")
        if e:
            e["equations"] = n * (n + 3) // 2
            e["rhs_evaluations_per_interval"], e["resets"] = evals.get((n, m), (None, None))
            res["scaling"][f"n={n} {m}"] = e
print("\nFilter cost per sample interval (Δτ = 0.001, 0.1 s of plant time), median")
print(f"{'n':>3} {'Rust rk4':>10} {'Rust merson':>12} {'numpy rk4':>11} {'scipy RK45':>11} {'scipy LSODA':>12}"
      f"   Rust/Python: rk4/numpy-rk4  merson/RK45  merson/LSODA")
for n in (2, 3):
    r4, rm = res["rust"][f"n={n} rk4"], res["rust"][f"n={n} merson"]
    p4, pr, pl = py[f"numpy rk4 n={n}"], py[f"scipy solve_ivp RK45 n={n}"], py[f"scipy solve_ivp LSODA n={n}"]
    rat = {"rk4/numpy-rk4": r4["median_ns"] / p4["median_ns"], "merson/RK45": rm["median_ns"] / pr["median_ns"],
           "merson/LSODA": rm["median_ns"] / pl["median_ns"]}
    res["ratios"][f"n={n}"] = rat
    print(f"{n:>3} {r4['median_ns'] / 1e3:8.3f}µs {rm['median_ns'] / 1e3:10.3f}µs {p4['median_ns'] / 1e3:9.1f}µs"
          f" {pr['median_ns'] / 1e3:9.1f}µs {pl['median_ns'] / 1e3:10.1f}µs   "
          + "  ".join(f"{v:.2e} (×{1 / v:,.0f})" for v in rat.values()))
t = res["rust"]["n=3 rk4"]["median_ns"] / 1e3, res["rust"]["n=3 merson"]["median_ns"] / 1e3
print(f"target ≤ 0.5 µs median at n = 3: rk4 {t[0]:.3f} µs {'met' if t[0] <= 0.5 else 'NOT met'};"
      f" merson {t[1]:.3f} µs {'met' if t[1] <= 0.5 else 'NOT met'}")
print("\nGrowth with n (a cascade of CSTRs, last temperature measured; n = 2: the single CSTR)")
print(f"{'n':>3} {'eqs':>4} {'rk4':>10} {'ns/eq':>6} {'merson':>10} {'ns/eq':>6} {'merson rhs/interval':>20}")
for n in (2, 4, 6, 10, 20):
    a, b = res["scaling"].get(f"n={n} rk4"), res["scaling"].get(f"n={n} merson")
    if a and b:
        q = a["equations"]
        print(f"{n:>3} {q:>4} {a['median_ns'] / 1e3:8.3f}µs {a['median_ns'] / q:6.1f} {b['median_ns'] / 1e3:8.3f}µs"
              f" {b['median_ns'] / q:6.1f} {b['rhs_evaluations_per_interval'] or float('nan'):>20.2f}")
for c in res.get("python_checks", []):
    print(f"check: {c['check']}: max rel diff {c['max_rel_diff']:.1e}")
json.dump(res, open(os.path.join(out, "summary.json"), "w"), indent=1)
PY
  echo "raw outputs in $out/"
}

ekf() {
  if ! python3 -c 'import numpy, scipy, filterpy' 2>/dev/null; then
    echo "== pip install -r bench/requirements.txt"
    python3 -m pip install --quiet -r bench/requirements.txt
  fi
  echo "== cargo build --release"
  cargo build --release 2>&1 | tail -1
  echo "== python3 bench/ekf_compare.py --all (writes out/bench/ekf/)"
  python3 bench/ekf_compare.py --all & CHILD=$!; wait "$CHILD"; CHILD=""
}

run_part() {
  local t=$SECONDS
  case $1 in
    filter) filter ;;
    ekf) ekf ;;
    *) bash "bench/$1.sh" & CHILD=$!; wait "$CHILD"; CHILD="" ;;
  esac
  echo "== $1 took $((SECONDS - t)) s"
}
for p in "${PARTS[@]}"; do run_part "$p"; done
echo "== all done in $((SECONDS - T0)) s; outputs under out/bench/"
