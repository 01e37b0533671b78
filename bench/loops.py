#!/usr/bin/env python3
r"""bench/loops.py: the helpers of bench/loops.sh (many controller/plant pairs on one machine).

    python3 bench/loops.py configs DIR --n N --policy other|fifo --layout free|pinned \
        --base-port P [--prio 80] [--period-us 1000] [--loop-cpu 1]
    python3 bench/loops.py ports-free BASE COUNT
    python3 bench/loops.py snap OUT.json PIDFILE --at start|end
    python3 bench/loops.py point DIR [--period-us 1000]
    python3 bench/loops.py summary OUTDIR [--tolerance 2]

configs   writes DIR/loopI/{controller,plant}.json for I = 0 … N-1 from the shipped
          config/controller.json and config/plant.json: loop I's controller listens on
          127.0.0.1:P+2I and its plant on P+2I+1; the plant sends one sample per loop period
          (time_scale = sample_period_s / period, i.e. 100 at 1 kHz with 0.1 s samples), seed
          I+1, no per-sample record; the controller runs the shipped law and filter with
          rt = {fifo_priority: PRIO (fifo) or null (other), lock_memory: true,
          timer_slack_ns: 1, cpu_affinity: [LOOP_CPU] (pinned) or null (free)}, its stats and
          per-tick telemetry (every tick) in DIR/loopI/.
ports-free  exits 1 naming the first UDP port of 127.0.0.1:BASE … BASE+COUNT-1 already bound.
snap      /proc figures of every pid in PIDFILE (lines "ROLE INDEX PID") and of the machine
          (/proc/stat, /proc/loadavg), with CLOCK_MONOTONIC and the wall clock.
point     reads one point's snapshots, cyclictest histogram, telemetry and stats, restricted to
          the window between the two snapshots; writes DIR/point.json and prints one line.
summary   reads every OUTDIR/*/point.json, writes OUTDIR/summary.json and prints the tables
          (the last one is the markdown table of bench/results/2026-12-15-many-loops.md).
"""
import argparse
import csv
import gzip
import json
import math
import os
import socket
import statistics
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
TCK = os.sysconf("SC_CLK_TCK")


# --- configs ------------------------------------------------------------------------------
def configs(a):
    ctrl0 = json.load(open(os.path.join(ROOT, "config", "controller.json")))
    plant0 = json.load(open(os.path.join(ROOT, "config", "plant.json")))
    period_s = a.period_us * 1e-6
    for i in range(a.n):
        d = os.path.join(a.dir, f"loop{i}")
        os.makedirs(d, exist_ok=True)
        cport, pport = a.base_port + 2 * i, a.base_port + 2 * i + 1
        c = json.loads(json.dumps(ctrl0))
        c.update(listen=f"127.0.0.1:{cport}", plant=f"127.0.0.1:{pport}", period_us=a.period_us,
                 stats_path=os.path.join(d, "controller-stats.json"),
                 telemetry_path=os.path.join(d, "telemetry.csv"), telemetry_decimation=1,
                 key_file=None)
        # One recording directory per loop, as each unit instance has its own state directory
        # (the recorder prunes the oldest files of its directory).
        if "recorder" in c:
            c["recorder"] = dict(c["recorder"], dir=os.path.join(d, "recordings"))
        c["rt"] = dict(c.get("rt", {}), fifo_priority=a.prio if a.policy == "fifo" else None,
                       lock_memory=True, timer_slack_ns=1,
                       cpu_affinity=[a.loop_cpu] if a.layout == "pinned" else None)
        p = json.loads(json.dumps(plant0))
        p.update(listen=f"127.0.0.1:{pport}", controller=f"127.0.0.1:{cport}", seed=i + 1,
                 time_scale=p["sample_period_s"] / period_s, duration_s=None, record_path=None,
                 summary_path=os.path.join(d, "plant-summary.json"), key_file=None)
        if abs(c["sample_period_s"] - p["sample_period_s"]) > 1e-12:
            sys.exit("loops.py: config/controller.json and config/plant.json disagree on sample_period_s")
        json.dump(c, open(os.path.join(d, "controller.json"), "w"), indent=1)
        json.dump(p, open(os.path.join(d, "plant.json"), "w"), indent=1)


def ports_free(a):
    for port in range(a.base, a.base + a.count):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as e:
            sys.exit(f"loops.py: UDP port 127.0.0.1:{port} is not free ({e.strerror}); pick another --base-port")
        finally:
            s.close()


# --- snap ---------------------------------------------------------------------------------
def stat_fields(path):
    f = open(path).read().rsplit(")", 1)[1].split()
    return int(f[11]), int(f[12])   # utime, stime (fields 14 and 15), clock ticks


def status_fields(path):
    d = {}
    for line in open(path):
        k, _, v = line.partition(":")
        if k in ("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches", "VmRSS"):
            d[k] = int(v.split()[0])
    return d


def snap(a):
    # The window's clock is read after the /proc reads at its start and before them at its end
    # (--at start|end), so the reader's own work falls outside the window.
    out = {"loadavg": open("/proc/loadavg").read().strip(), "procs": []}
    if a.at == "end":
        out["monotonic_ns"], out["unix_s"] = time.monotonic_ns(), time.time()
    st = {}
    for line in open("/proc/stat"):
        w = line.split()
        if w[0].startswith("cpu"):
            st[w[0]] = [int(x) for x in w[1:]]
        elif w[0] in ("ctxt", "intr"):
            st[w[0]] = int(w[1])
    out["stat"] = st
    for line in open(a.pidfile):
        role, idx, pid = line.split()
        e = {"role": role, "index": int(idx), "pid": int(pid), "tasks": {}}
        try:
            e["utime"], e["stime"] = stat_fields(f"/proc/{pid}/stat")
            e.update(status_fields(f"/proc/{pid}/status"))
            for tid in os.listdir(f"/proc/{pid}/task"):
                t = {"comm": open(f"/proc/{pid}/task/{tid}/comm").read().strip()}
                t["utime"], t["stime"] = stat_fields(f"/proc/{pid}/task/{tid}/stat")
                t["run_ns"] = int(open(f"/proc/{pid}/task/{tid}/schedstat").read().split()[0])
                t.update(status_fields(f"/proc/{pid}/task/{tid}/status"))
                e["tasks"][tid] = t
            e["alive"] = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
        except (OSError, IndexError, ValueError):
            e["alive"] = False
        out["procs"].append(e)
    if a.at == "start":
        out["monotonic_ns"], out["unix_s"] = time.monotonic_ns(), time.time()
    json.dump(out, open(a.out, "w"))


# --- point --------------------------------------------------------------------------------
def pct(v, q):
    """The q-quantile of v (nearest rank), NaN for no values."""
    if not v:
        return float("nan")
    v = sorted(v)
    return v[min(len(v) - 1, max(0, math.ceil(q * len(v) - 1e-9) - 1))]


def cyclictest_hist(path, period_us):
    """Per-thread figures from a cyclictest histogram file (1 µs buckets, one column per
    thread); overflows (latencies past the histogram) count as late and as the maximum."""
    hist, over, mx, total = None, [], [], []
    for line in open(path):
        if line.startswith("# Histogram Overflows:"):
            over = [int(x) for x in line.split(":")[1].split()]
        elif line.startswith("# Max Latencies:"):
            mx = [int(x) for x in line.split(":")[1].split()]
        elif line.startswith("# Total:"):
            total = [int(x) for x in line.split(":")[1].split()]
        elif not line.startswith("#") and line.strip():
            w = [int(x) for x in line.split()]
            if hist is None:
                hist = [dict() for _ in w[1:]]
            for j, n in enumerate(w[1:]):
                if n:
                    hist[j][w[0]] = n
    threads = []
    for j, h in enumerate(hist or []):
        o = over[j] if j < len(over) else 0
        n = sum(h.values()) + o

        def q(p):
            c = 0
            for k in sorted(h):
                c += h[k]
                if c >= p * n:
                    return float(k)
            return float(mx[j]) if j < len(mx) else float("nan")
        threads.append({"count": n, "p50": q(0.5), "p99": q(0.99), "p999": q(0.999),
                        "max": float(mx[j]) if j < len(mx) else float("nan"),
                        "late": sum(v for k, v in h.items() if k >= period_us) + o, "overflows": o})
    return threads


def cpu_busy(st0, st1, key):
    a, b = st0[key], st1[key]
    d = [y - x for x, y in zip(a, b)]
    idle = d[3] + (d[4] if len(d) > 4 else 0)   # idle + iowait
    return (sum(d[:7]) - idle) / TCK   # user … softirq (guest time is already in user; steal apart)


def point(a):
    d = a.dir
    meta = json.load(open(os.path.join(d, "meta.json")))
    s0, s1 = json.load(open(os.path.join(d, "snap-start.json"))), json.load(open(os.path.join(d, "snap-end.json")))
    t0, t1 = s0["monotonic_ns"], s1["monotonic_ns"]
    wall = (t1 - t0) * 1e-9
    p0 = {(p["role"], p["index"]): p for p in s0["procs"]}
    p1 = {(p["role"], p["index"]): p for p in s1["procs"]}

    def proc_cpu(key):
        a_, b_ = p0.get(key), p1.get(key)
        if not a_ or not b_ or "utime" not in a_ or "utime" not in b_:
            return None
        r = {"cpu_pct": 100 * ((b_["utime"] + b_["stime"]) - (a_["utime"] + a_["stime"])) / TCK / wall,
             "run_pct": 100 * sum(b_["tasks"][t]["run_ns"] - a_["tasks"][t]["run_ns"]
                                  for t in b_["tasks"] if t in a_["tasks"]) * 1e-9 / wall}
        rt = [t for t, x in b_["tasks"].items() if x["comm"] == "cstrctl-rt" and t in a_["tasks"]]
        if rt:
            x, y = a_["tasks"][rt[0]], b_["tasks"][rt[0]]
            r["rt_thread"] = {
                "cpu_pct": 100 * ((y["utime"] + y["stime"]) - (x["utime"] + x["stime"])) / TCK / wall,
                "run_pct": 100 * (y["run_ns"] - x["run_ns"]) * 1e-9 / wall,
                "voluntary_per_s": (y["voluntary_ctxt_switches"] - x["voluntary_ctxt_switches"]) / wall,
                "nonvoluntary_per_s": (y["nonvoluntary_ctxt_switches"] - x["nonvoluntary_ctxt_switches"]) / wall}
        return r

    loops = []
    for i in range(meta["n"]):
        ld = os.path.join(d, f"loop{i}")
        tel = os.path.join(ld, "telemetry.csv")
        opener = open
        if not os.path.exists(tel) and os.path.exists(tel + ".gz"):
            tel, opener = tel + ".gz", gzip.open
        wake, exe, misses, cycles, failsafe, stale, rows, run, longest = [], [], 0, 0, 0, 0, 0, 0, 0
        with opener(tel, "rt") as f:
            for r in csv.DictReader(f):
                rows += 1
                s = int(r["scheduled_ns"])
                if s < t0 or s > t1:
                    continue
                wake.append(float(r["wakeup_latency_us"]))
                exe.append(float(r["exec_us"]))
                misses += r["missed"] == "1"
                # A run of misses, as the controller counts it for max_consecutive_misses.
                run = run + 1 if r["missed"] == "1" else 0
                longest = max(longest, run)
                cycles += int(r["skipped"])
                failsafe += r["mode"] != "normal"
                stale += r["new_samples"] == "0"
        st = json.load(open(os.path.join(ld, "controller-stats.json")))
        ps = json.load(open(os.path.join(ld, "plant-summary.json")))
        loops.append({
            "index": i, "ticks": len(wake), "deadline_misses": misses, "missed_cycles": cycles,
            "fail_safe_ticks": failsafe, "ticks_without_new_sample": stale, "longest_miss_run": longest,
            "wakeup_us": {"p50": pct(wake, 0.5), "p99": pct(wake, 0.99), "p999": pct(wake, 0.999),
                          "max": max(wake) if wake else float("nan")},
            "exec_us": {"p50": pct(exe, 0.5), "p99": pct(exe, 0.99)},
            "controller": proc_cpu(("controller", i)), "plant": proc_cpu(("plant", i)),
            "lifetime": {"ticks": st["ticks"], "deadline_misses": st["deadline_misses"],
                         "telemetry_rows": st["telemetry_rows"], "telemetry_rows_in_file": rows,
                         "records_dropped": st["records_dropped"],
                         "rt_thread_allocations": st["rt_thread_allocations"],
                         "final_mode": st["final_mode"], "plant_late_samples": ps["late_samples"],
                         "plant_samples": ps["samples"], "plant_round_trip_us": ps["round_trip_us"]},
        })
    ct = cyclictest_hist(os.path.join(d, "cyclictest.hist"), meta["period_us"])
    ncpu = len([k for k in s0["stat"] if k != "cpu" and k.startswith("cpu")])
    busy = cpu_busy(s0["stat"], s1["stat"], "cpu") / wall * 100
    ours_c = sum(l["controller"]["cpu_pct"] for l in loops if l["controller"])
    ours_p = sum(l["plant"]["cpu_pct"] for l in loops if l["plant"])

    def med(v):
        v = [x for x in v if x == x]
        return statistics.median(v) if v else float("nan")
    # The cyclictest thread(s) the loops are set against: both in the free layout (the loops
    # run anywhere), the loop CPU's in the pinned one.
    ref = ct if meta["layout"] == "free" else [ct[meta["loop_cpu"]]] if len(ct) > meta["loop_cpu"] else ct
    ctrl_pct = [l["controller"]["cpu_pct"] for l in loops if l["controller"]]
    rt_pct = [l["controller"]["rt_thread"]["cpu_pct"] for l in loops if l["controller"] and "rt_thread" in l["controller"]]
    rt_run = [l["controller"]["rt_thread"]["run_pct"] for l in loops if l["controller"] and "rt_thread" in l["controller"]]
    nonvol = [l["controller"]["rt_thread"]["nonvoluntary_per_s"] for l in loops if l["controller"] and "rt_thread" in l["controller"]]
    plant_pct = [l["plant"]["cpu_pct"] for l in loops if l["plant"]]
    res = {
        "meta": meta, "window_s": wall, "loadavg_start": s0["loadavg"], "loadavg_end": s1["loadavg"],
        "unix_start": s0["unix_s"], "loops": loops, "cyclictest": ct,
        "agg": {
            "misses_per_loop_mean": statistics.mean(l["deadline_misses"] for l in loops),
            "misses_per_loop_max": max(l["deadline_misses"] for l in loops),
            "missed_cycles_per_loop_mean": statistics.mean(l["missed_cycles"] for l in loops),
            "fail_safe_ticks_total": sum(l["fail_safe_ticks"] for l in loops),
            "loops_with_fail_safe": sum(l["fail_safe_ticks"] > 0 for l in loops),
            "longest_miss_run_max": max(l["longest_miss_run"] for l in loops),
            "ticks_per_loop_mean": statistics.mean(l["ticks"] for l in loops),
            "wakeup_p99_median": med([l["wakeup_us"]["p99"] for l in loops]),
            "wakeup_p99_max": max(l["wakeup_us"]["p99"] for l in loops),
            "wakeup_p50_median": med([l["wakeup_us"]["p50"] for l in loops]),
            "exec_p99_median": med([l["exec_us"]["p99"] for l in loops]),
            "exec_p50_median": med([l["exec_us"]["p50"] for l in loops]),
            "ct_late_per_thread": statistics.mean(t["late"] for t in ref),
            "ct_late_by_thread": [t["late"] for t in ct],
            "ct_p99": max(t["p99"] for t in ref), "ct_p99_by_thread": [t["p99"] for t in ct],
            "ct_p50": max(t["p50"] for t in ref),
            "controller_cpu_pct_mean": statistics.mean(ctrl_pct) if ctrl_pct else float("nan"),
            "controller_cpu_pct_max": max(ctrl_pct) if ctrl_pct else float("nan"),
            "rt_thread_cpu_pct_mean": statistics.mean(rt_pct) if rt_pct else float("nan"),
            "rt_thread_run_pct_mean": statistics.mean(rt_run) if rt_run else float("nan"),
            "rt_thread_nonvoluntary_per_s_mean": statistics.mean(nonvol) if nonvol else float("nan"),
            "plant_cpu_pct_mean": statistics.mean(plant_pct) if plant_pct else float("nan"),
            "controllers_cpu_pct_total": ours_c, "plants_cpu_pct_total": ours_p,
            "machine_busy_pct": busy, "machine_cpus": ncpu,
            "rest_of_machine_pct": busy - ours_c - ours_p,
            "ctxt_per_s": (s1["stat"]["ctxt"] - s0["stat"]["ctxt"]) / wall,
            # Time the host ran something else on the vCPUs (all CPUs, in the window).
            "steal_ms": (s1["stat"]["cpu"][7] - s0["stat"]["cpu"][7]) / TCK * 1000,
            "intr_per_s": (s1["stat"]["intr"] - s0["stat"]["intr"]) / wall,
            "telemetry_complete": all(l["lifetime"]["telemetry_rows"] == l["lifetime"]["telemetry_rows_in_file"]
                                      and l["lifetime"]["records_dropped"] == 0 for l in loops),
            "rt_thread_allocations": sorted({str(l["lifetime"]["rt_thread_allocations"]) for l in loops}),
        },
    }
    json.dump(res, open(os.path.join(d, "point.json"), "w"), indent=1)
    g = res["agg"]
    print(f"   {meta['layout']:6} {meta['policy']:5} N={meta['n']:<2}  misses/loop {g['misses_per_loop_mean']:.1f}"
          f" (max {g['misses_per_loop_max']})  ct late/thread {g['ct_late_per_thread']:.1f}"
          f"  wake p99 {g['wakeup_p99_median']:.0f} (max {g['wakeup_p99_max']:.0f}) µs  ct p99 {g['ct_p99']:.0f} µs"
          f"  ctrl {g['controller_cpu_pct_mean']:.1f} % plant {g['plant_cpu_pct_mean']:.1f} % /loop"
          f"  machine {g['machine_busy_pct']:.0f} % of {100 * ncpu} %  load {s0['loadavg'].split()[0]}→{s1['loadavg'].split()[0]}")


# --- summary ------------------------------------------------------------------------------
def summary(a):
    pts = []
    for name in sorted(os.listdir(a.outdir)):
        f = os.path.join(a.outdir, name, "point.json")
        if os.path.exists(f):
            pts.append(json.load(open(f)))
    if not pts:
        sys.exit("loops.py: no point.json under " + a.outdir)
    order = {"free": 0, "pinned": 1, "other": 0, "fifo": 1}
    pts.sort(key=lambda p: (order.get(p["meta"]["layout"], 9), order.get(p["meta"]["policy"], 9), p["meta"]["n"]))
    res = {"machine": open(os.path.join(a.outdir, "machine.txt")).read() if os.path.exists(os.path.join(a.outdir, "machine.txt")) else "",
           "points": [{"layout": p["meta"]["layout"], "policy": p["meta"]["policy"], "n": p["meta"]["n"],
                       "window_s": p["window_s"], "loadavg_start": p["loadavg_start"], "loadavg_end": p["loadavg_end"],
                       "unix_start": p["unix_start"], **p["agg"],
                       "misses_by_loop": [l["deadline_misses"] for l in p["loops"]],
                       "wakeup_p99_by_loop": [l["wakeup_us"]["p99"] for l in p["loops"]]} for p in pts]}
    # Where it breaks, per layout and policy. A point holds when its loops stay at the machine's
    # limit measured beside them: the mean misses per loop at most TOL times cyclictest's late
    # wakeups per thread (at least 1), and the median wakeup p99 at most TOL times cyclictest's
    # p99. Reported: the largest N up to which every point held, the first N that did not, and
    # the first N with a fail-safe tick.
    tol = a.tolerance
    res["tolerance"] = tol
    res["breaks"] = {}
    for p in res["points"]:
        p["holds"] = (p["misses_per_loop_mean"] <= tol * max(p["ct_late_per_thread"], 1.0)
                      and p["wakeup_p99_median"] <= tol * p["ct_p99"])
    for lay in sorted({p["layout"] for p in res["points"]}, key=lambda x: order.get(x, 9)):
        for pol in sorted({p["policy"] for p in res["points"]}, key=lambda x: order.get(x, 9)):
            ps = [p for p in res["points"] if p["layout"] == lay and p["policy"] == pol]
            if not ps:
                continue
            held, first_bad = None, None
            for p in ps:
                if p["holds"] and first_bad is None:
                    held = p["n"]
                elif not p["holds"] and first_bad is None:
                    first_bad = p["n"]
            fs = [p["n"] for p in ps if p["fail_safe_ticks_total"] > 0]
            res["breaks"][f"{lay}/{pol}"] = {"held_up_to_n": held, "first_n_not_held": first_bad,
                                            "first_n_with_fail_safe": fs[0] if fs else None}
    json.dump(res, open(os.path.join(a.outdir, "summary.json"), "w"), indent=1)

    pts_w = [dict(p, duration_s=q["meta"]["duration_s"]) for p, q in zip(res["points"], pts)]
    w = pts[0]["window_s"]
    print(f"\nMany loops at 1 kHz: per point a {w:.0f} s window (cyclictest's duration: {pts[0]['meta']['duration_s']} s); misses = commands sent more than one period after the"
          " scheduled start; cyclictest late = wakeups >= one period late, per cyclictest thread (one per CPU;"
          " the pinned layout: the loop CPU's thread)")
    hdr = ("| layout | policy | N | misses per loop, mean (max) | cyclictest late per thread | wakeup p99, median over loops (max) |"
           " cyclictest p99 | exec p50 / p99 | controller CPU per loop | of which loop thread | plant CPU per loop |"
           " all pairs | machine busy (rest) | steal | ctx switches/s | longest miss run | fail-safe ticks (loops) | load 1 min start → end | holds |")
    print()
    print(hdr)
    print("|" + "---|" * (hdr.count("|") - 1))
    for p in res["points"]:
        cpus = p["machine_cpus"]
        print(f"| {p['layout']} | {p['policy']} | {p['n']} | {p['misses_per_loop_mean']:.1f} ({p['misses_per_loop_max']}) |"
              f" {p['ct_late_per_thread']:.1f} | {p['wakeup_p99_median']:.0f} ({p['wakeup_p99_max']:.0f}) µs |"
              f" {p['ct_p99']:.0f} µs | {p['exec_p50_median']:.0f} / {p['exec_p99_median']:.0f} µs | {p['controller_cpu_pct_mean']:.1f} % |"
              f" {p['rt_thread_cpu_pct_mean']:.1f} % | {p['plant_cpu_pct_mean']:.1f} % |"
              f" {p['controllers_cpu_pct_total'] + p['plants_cpu_pct_total']:.0f} % |"
              f" {p['machine_busy_pct']:.0f} % ({p['rest_of_machine_pct']:.0f} %) of {100 * cpus} % | {p['steal_ms']:.0f} ms |"
              f" {p['ctxt_per_s'] / 1000:.1f} k | {p['longest_miss_run_max']} | {p['fail_safe_ticks_total']} ({p['loops_with_fail_safe']}) |"
              f" {p['loadavg_start'].split()[0]} → {p['loadavg_end'].split()[0]} | {'yes' if p['holds'] else 'no'} |")
    print("\nCPU figures: % of one CPU, utime + stime from /proc/PID/stat over the window (the loop thread:"
          " /proc/PID/task/TID/stat); 'rest' = machine busy (/proc/stat) minus all pairs: cyclictest and other tenants;"
          " steal: /proc/stat's steal time over the window, all CPUs (the host running something else on them).")
    print(f"A point holds when its loops' mean misses <= {tol} x cyclictest's late wakeups per thread (at least 1)"
          f" and their median wakeup p99 <= {tol} x cyclictest's p99.")
    for k, v in res["breaks"].items():
        print(f"{k}: held at every N up to {v['held_up_to_n'] or 'none'}; first N not held: {v['first_n_not_held'] or 'none'};"
              f" first N with a fail-safe tick: {v['first_n_with_fail_safe'] or 'none'}")
    # The loops' counts are over the window between the snapshots, cyclictest's over its
    # --duration inside it: flag a window that came out much longer (a starved reader).
    long = [f"{p['layout']}/{p['policy']}/N={p['n']} ({p['window_s']:.1f} s)" for p in pts_w
            if p["window_s"] > 1.1 * p["duration_s"] + 1]
    print("windows within 10 % + 1 s of cyclictest's duration: " + ("yes" if not long else "NO at " + ", ".join(long)))
    bad = [f"{p['layout']}/{p['policy']}/N={p['n']}" for p in res["points"] if not p["telemetry_complete"]]
    print("telemetry complete (rows = the controller's count, no record dropped): " + ("yes" if not bad else "NO at " + ", ".join(bad)))
    print("rt_thread_allocations seen: " + ", ".join(sorted({x for p in res["points"] for x in p["rt_thread_allocations"]})))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("configs")
    c.add_argument("dir")
    c.add_argument("--n", type=int, required=True)
    c.add_argument("--policy", choices=["other", "fifo"], required=True)
    c.add_argument("--layout", choices=["free", "pinned"], required=True)
    c.add_argument("--base-port", type=int, required=True)
    c.add_argument("--prio", type=int, default=80)
    c.add_argument("--period-us", type=int, default=1000)
    c.add_argument("--loop-cpu", type=int, default=1)
    c.set_defaults(f=configs)
    c = sub.add_parser("ports-free")
    c.add_argument("base", type=int)
    c.add_argument("count", type=int)
    c.set_defaults(f=ports_free)
    c = sub.add_parser("snap")
    c.add_argument("out")
    c.add_argument("pidfile")
    c.add_argument("--at", choices=["start", "end"], required=True)
    c.set_defaults(f=snap)
    c = sub.add_parser("point")
    c.add_argument("dir")
    c.set_defaults(f=point)
    c = sub.add_parser("summary")
    c.add_argument("outdir")
    c.add_argument("--tolerance", type=float, default=2.0)
    c.set_defaults(f=summary)
    a = ap.parse_args()
    a.f(a)


if __name__ == "__main__":
    main()
