#!/usr/bin/env python3
"""bench/scenario.py: the one-case HIL scenario every bench script runs.

    python3 bench/scenario.py OUT.json --name NAME --description TEXT --period-us P --secs S \
        --prio PRIO --cpu CPU [--controller JSON]

paper-control's filtered case (seed 1, error model I) with one sample per loop period
(hil.time_scale = 0.1 s / period, so S seconds of wall time are S * time_scale of plant time),
and the controller's loop thread under SCHED_FIFO PRIO, memory-locked, 1 ns timer slack,
pinned to CPU. --controller: more hil.controller fields as a JSON object, merged over these
(its "rt" into theirs), e.g. '{"align": {"enabled": true}}' or '{"rt": {"spin_us": 150}}'.
"""
import argparse
import json

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("out")
ap.add_argument("--name", required=True)
ap.add_argument("--description", required=True)
ap.add_argument("--period-us", type=int, required=True)
ap.add_argument("--secs", type=float, required=True)
ap.add_argument("--prio", type=int, required=True)
ap.add_argument("--cpu", type=int, required=True)
ap.add_argument("--controller", type=json.loads, default={})
a = ap.parse_args()

ts = 0.1 / (a.period_us * 1e-6)
ctrl = {"rt": {"fifo_priority": a.prio, "lock_memory": True, "timer_slack_ns": 1, "cpu_affinity": [a.cpu]}}
for k, v in a.controller.items():
    if k == "rt":
        ctrl["rt"].update(v)
    else:
        ctrl[k] = v
json.dump({
    "name": a.name,
    "description": a.description,
    "defaults": {
        "duration_s": round(a.secs * ts, 6), "sample_period_s": 0.1, "seed": 1,
        "noise": {"model": "I"},
        "control": {"u_lower_cal_cm2_s_k": 0.0, "u_upper_cal_cm2_s_k": 1.5e-3},
        "filter": {"initial_state": "desired", "p0": 2, "m": 20},
    },
    "cases": [{"name": "loop", "mode": "filtered",
               "hil": {"time_scale": ts, "period_us": a.period_us, "controller": ctrl}}],
}, open(a.out, "w"), indent=1)
