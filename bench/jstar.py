#!/usr/bin/env python3
"""J*: the deterministic optimum of a scenario's ISE, by multiple shooting with IPOPT.

The least ISE any controller can reach from a case's initial state when it knows the true
state: the optimal control problem

    minimise  J = ∫_0^T (x1 − x1^d(t))² + (x2 − x2^d(t))² dτ      (the project's ISE, τ = q t/V:
                                                                  src/offline/metrics.rs)
    subject to Eqs. (30)–(31) of docs/MODEL.md with the case's plant,
               u_* ≤ u(t) ≤ u*   (the case's bounds of U over U^d),
               x(0) = the case's initial state,

with u piecewise constant on a grid of `h` seconds (the loop's sample period is the coarsest
grid that matters: the controller holds U over a sample), solved by direct multiple shooting
(one RK4 shooting interval per grid step, `--substeps` RK4 steps in it, the ISE integrated as
a quadrature state by the same steps) with IPOPT's interior point (CasADi's build of it).
x^d(t) is the design point, or the set point in force of the case's `operator` schedule (steps
only: at each `setpoint_k` the steady state of docs/MODEL.md, "Set-point changes").

Every figure is printed and written as JSON (`--out`, default out/jstar/jstar.json):
J* per grid, the ISE of the optimal trajectory sampled as `cstrctl sim` samples (the
trapezoid over the loop's samples, as src/offline/metrics.rs), the end of the first bang and
the time at which u stays within 1 % of its final value. `cstrctl sweep` reads J* from the
scenario (a case's `optimal_ise`), which cites this command.

    python3 -m venv out/venv-jstar && out/venv-jstar/bin/pip install -r bench/requirements-jstar.txt
    out/venv-jstar/bin/python bench/jstar.py --scenario config/scenarios/shipped-law.json
    out/venv-jstar/bin/python bench/jstar.py --scenario config/scenarios/setpoint-change.json --grids 0.1

(about 1 min per grid of 0.1 s over 500 s on the project's 2-vCPU VM; 0.025 s takes ~6 min).
"""

import argparse
import copy
import json
import math
import os
import sys
import time

import casadi as ca
import numpy as np

# The reconstructed parameter set of docs/MODEL.md (CstrPhysical::default in
# src/core/model/cstr.rs) and the plant's default initial state (PlantSpec::default).
PHYSICAL = {
    "residence_time_s": 100.0,
    "feed_concentration_mol_cm3": 6.521540e-6,
    "feed_temperature_k": 350.0,
    "coolant_temperature_k": 350.0,
    "frequency_factor_per_s": 7.86e12,
    "activation_temperature_k": 14090.0,
    "adiabatic_heat_k_cm3_mol": 2.612335e7,
    "heat_removal_group": 0.5,
    "design_u_cal_cm2_s_k": 5e-4,
    "desired_concentration_mol_cm3": 1.531e-7,
    "desired_temperature_k": 460.91,
}
PLANT = {"initial_concentration_mol_cm3": 3.531e-7, "initial_temperature_k": 440.91}
CONTROL = {"u_lower_cal_cm2_s_k": 0.0, "u_upper_cal_cm2_s_k": 1.5e-3}


def merge(base, over):
    """The scenario's deep merge of a case over `defaults` (src/offline/scenario.rs)."""
    if isinstance(base, dict) and isinstance(over, dict):
        for k, v in over.items():
            base[k] = merge(base.get(k), v)
        return base
    return copy.deepcopy(over)


def groups(p):
    """The dimensionless groups of Eqs. (30)–(31) (CstrPhysical::groups)."""
    c0, t0 = p["feed_concentration_mol_cm3"], p["feed_temperature_k"]
    return {
        "phi": p["desired_concentration_mol_cm3"] / c0,
        "psi": p["desired_temperature_k"] / t0,
        "theta": math.log(p["residence_time_s"] * p["frequency_factor_per_s"]),
        "e0": p["activation_temperature_k"] / t0,
        "l": -p["adiabatic_heat_k_cm3_mol"] * c0 / t0,
        "psi_c": p["coolant_temperature_k"] / t0,
        "k": p["heat_removal_group"],
        "c0": c0,
        "t0": t0,
        "c_d": p["desired_concentration_mol_cm3"],
        "t_d": p["desired_temperature_k"],
        "u_d": p["design_u_cal_cm2_s_k"],
        "tau_s": p["residence_time_s"],
    }


def steady_state_at(g, t_k):
    """x^d and u^d at a set point (core::operator::steady_state_at)."""
    x2 = (t_k - g["t_d"]) / g["t0"]
    tt = x2 + g["psi"]
    r = math.exp(g["theta"] - g["e0"] / tt)
    c = 1.0 / (1.0 + r)
    u = (1.0 - tt - g["l"] * c * r) / (g["k"] * (tt - g["psi_c"]))
    return (c - g["phi"], x2), u


def rhs(g, x, u):
    """Eqs. (30)–(31)."""
    r = ca.exp(g["theta"] - g["e0"] / (x[1] + g["psi"]))
    return ca.vertcat(
        1 - x[0] - g["phi"] - (x[0] + g["phi"]) * r,
        1 - x[1] - g["psi"] - g["l"] * (x[0] + g["phi"]) * r - g["k"] * (x[1] + g["psi"] - g["psi_c"]) * u,
    )


def cases_of(path, only):
    """Each case of the scenario with what the problem needs of it."""
    with open(path) as f:
        sc = json.load(f)
    out = []
    for c in sc["cases"]:
        m = merge(copy.deepcopy(sc.get("defaults", {})), c)
        if only and m["name"] not in only:
            continue
        plant = merge(copy.deepcopy(PLANT), m.get("plant", {}))
        phys = merge(copy.deepcopy(PHYSICAL), plant.get("physical", {}))
        if plant.get("parameter_steps"):
            print(f"case {m['name']}: parameter steps are not modelled here; skipped", file=sys.stderr)
            continue
        ctl = merge(copy.deepcopy(CONTROL), m.get("control", {}))
        sched = []
        for op in m.get("operator", []):
            if "setpoint_k" in op:
                if op.get("ramp_k_per_min") is not None:
                    sys.exit(f"case {m['name']}: a set-point ramp is not modelled here")
                sched.append((float(op["at_s"]), float(op["setpoint_k"])))
        out.append({
            "name": m["name"],
            "mode": m.get("mode", "filtered"),
            "duration_s": float(m.get("duration_s", 500.0)),
            "sample_period_s": float(m.get("sample_period_s", 0.1)),
            "physical": phys,
            "c0": float(plant["initial_concentration_mol_cm3"]),
            "t0": float(plant["initial_temperature_k"]),
            "u_bounds": (float(ctl["u_lower_cal_cm2_s_k"]), float(ctl["u_upper_cal_cm2_s_k"])),
            "setpoints": sorted(sched),
        })
    return sc["name"], out


def problem_key(c):
    """Cases with the same optimal control problem share one solution."""
    return json.dumps([c["duration_s"], c["physical"], c["c0"], c["t0"], c["u_bounds"], c["setpoints"]],
                      sort_keys=True)


def solve(c, h_s, substeps, tol, warm=None, hold=None):
    g = groups(c["physical"])
    tau = g["tau_s"]
    n = int(round(c["duration_s"] / h_s))
    if abs(n * h_s - c["duration_s"]) > 1e-9 * c["duration_s"]:
        sys.exit(f"grid {h_s} s does not divide the duration {c['duration_s']} s")
    h = h_s / tau
    lo, hi = (b / g["u_d"] for b in c["u_bounds"])
    x_init = np.array([(c["c0"] - g["c_d"]) / g["c0"], (c["t0"] - g["t_d"]) / g["t0"]])
    # x^d and u^d on each interval: the set point in force at its start (as the loop applies a
    # step at the sample it is accepted with).
    xd = np.zeros((2, n))
    ud = np.ones(n)
    for at_s, t_k in c["setpoints"]:
        k0 = int(math.ceil(at_s / h_s - 1e-9))
        (a, b), u = steady_state_at(g, t_k)
        xd[0, k0:], xd[1, k0:], ud[k0:] = a, b, u

    # One shooting interval: RK4 in `substeps` steps, the ISE a quadrature state.
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    d = ca.SX.sym("d", 2)

    def ode(xx):
        e = xx[:2] - d
        return ca.vertcat(rhs(g, xx[:2], u), ca.dot(e, e))

    z = ca.vertcat(x, 0)
    dt = h / substeps
    for _ in range(substeps):
        k1 = ode(z)
        k2 = ode(z + dt / 2 * k1)
        k3 = ode(z + dt / 2 * k2)
        k4 = ode(z + dt * k3)
        z = z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    step = ca.Function("step", [x, u, d], [z[:2], z[2]])
    steps = step.map(n, "serial")

    X = ca.MX.sym("X", 2, n + 1)
    U = ca.MX.sym("U", 1, n)
    xn, q = steps(X[:, :n], U, ca.DM(xd))
    # Scaled: J is ~1e-3, the defects ~1e-2; IPOPT's tolerances are absolute.
    scale = 1e3
    nlp = {
        "x": ca.veccat(X, U),
        "f": scale * ca.sum2(q),
        "g": ca.veccat(X[:, 0] - x_init, xn - X[:, 1:]),
    }
    opts = {
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": tol,
        "ipopt.max_iter": 3000,
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.mu_strategy": "adaptive",
    }
    solver = ca.nlpsol("jstar", "ipopt", nlp, opts)

    # Initial guess: the paper's law on the true state, simulated (or a coarser solution).
    sim = ca.Function("sim", [x, u, d], [z[:2]])
    if warm is None:
        u0 = np.empty(n)
        xs = np.empty((2, n + 1))
        xs[:, 0] = x_init
        for k in range(n):
            e2 = xs[1, k] - xd[1, k]
            beta = -2 * g["k"] * (xs[1, k] + g["psi"] - g["psi_c"]) * e2
            u0[k] = ud[k] if abs(beta) < 1e-4 else (hi if beta < 0 else lo)
            xs[:, k + 1] = np.array(sim(xs[:, k], u0[k], xd[:, k])).ravel()
    else:
        t_w, u_w = warm
        t = (np.arange(n) + 0.5) * h_s
        u0 = np.interp(t, t_w, u_w)
        xs = np.empty((2, n + 1))
        xs[:, 0] = x_init
        for k in range(n):
            xs[:, k + 1] = np.array(sim(xs[:, k], u0[k], xd[:, k])).ravel()
    w0 = np.concatenate([xs.ravel(order="F"), u0])
    lbx = np.concatenate([np.full(2 * (n + 1), -np.inf), np.full(n, lo)])
    ubx = np.concatenate([np.full(2 * (n + 1), np.inf), np.full(n, hi)])
    if hold is not None:
        # U fixed over the first seconds (what a start that commits late or wrongly costs).
        u_hold, s_hold = hold
        k_hold = int(round(s_hold / h_s))
        lbx[2 * (n + 1):2 * (n + 1) + k_hold] = u_hold / g["u_d"]
        ubx[2 * (n + 1):2 * (n + 1) + k_hold] = u_hold / g["u_d"]
        w0[2 * (n + 1):2 * (n + 1) + k_hold] = u_hold / g["u_d"]
    t_start = time.time()
    r = solver(x0=w0, lbx=lbx, ubx=ubx, lbg=0, ubg=0)
    wall = time.time() - t_start
    st = solver.stats()
    w = np.array(r["x"]).ravel()
    xs = w[: 2 * (n + 1)].reshape((2, n + 1), order="F")
    us = w[2 * (n + 1):]
    j = float(r["f"]) / scale
    # The ISE as `cstrctl sim` measures it: the trapezoid over the samples of the true state.
    stride = int(round(c["sample_period_s"] / h_s))
    samples_x = xs[:, ::stride] if stride >= 1 else xs
    ns = samples_x.shape[1]
    k_s = np.arange(ns) * max(stride, 1)
    xd_s = np.concatenate([xd, xd[:, -1:]], axis=1)[:, k_s]
    e2 = ((samples_x - xd_s) ** 2).sum(axis=0)
    trap = float(np.sum(0.5 * (e2[1:] + e2[:-1])) * c["sample_period_s"] / tau)
    t_mid = (np.arange(n) + 0.5) * h_s
    first_bang_end = None
    if us[0] <= lo + 1e-3 * (hi - lo) or us[0] >= hi - 1e-3 * (hi - lo):
        edge = us[0]
        k = int(np.argmax(np.abs(us - edge) > 1e-3 * (hi - lo)))
        first_bang_end = float(k * h_s)
    u_final = ud[-1]
    # (The last intervals' u barely moves J, so the solver leaves them loose: not counted.)
    early = t_mid < c["duration_s"] - 10.0
    off = np.nonzero((np.abs(us - u_final) > 0.01 * u_final) & early)[0]
    within_1pct_from = float((off[-1] + 1) * h_s) if off.size else 0.0
    return {
        "grid_s": h_s,
        "intervals": n,
        "rk4_substeps": substeps,
        "j_star": j,
        "ise_sampled_trapezoid": trap,
        "first_bang": None if first_bang_end is None else {
            "u": float(us[0]), "until_s": first_bang_end},
        "u_within_1pct_of_final_from_s": within_1pct_from,
        "solver": {"status": st["return_status"], "iterations": st["iter_count"], "tol": tol,
                   "wall_s": round(wall, 1)},
        "u": us,
        "t_mid": t_mid,
        "x": xs,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="config/scenarios/shipped-law.json",
                    help="a scenario file (default: %(default)s)")
    ap.add_argument("--case", action="append", default=[],
                    help="only this case (repeatable; default: every case)")
    ap.add_argument("--grids", default="0.1,0.05,0.025",
                    help="the control grids, s, coarsest first (default: %(default)s)")
    ap.add_argument("--substeps", type=int, default=4,
                    help="RK4 steps per shooting interval (default: %(default)s)")
    ap.add_argument("--tol", type=float, default=1e-10, help="IPOPT's tol (default: %(default)s)")
    ap.add_argument("--out", default="out/jstar/jstar.json", help="JSON output (default: %(default)s)")
    ap.add_argument("--hold", metavar="U:SECONDS",
                    help="fix U (cal/(cm² s K)) over the first SECONDS: the optimum after a held start")
    ap.add_argument("--profile", help="also write the finest grid's optimal u(t), x(t) as CSV here")
    a = ap.parse_args()
    os.chdir(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    name, cases = cases_of(a.scenario, set(a.case))
    grids = [float(s) for s in a.grids.split(",")]
    hold = tuple(float(v) for v in a.hold.split(":")) if a.hold else None
    solved = {}
    report = {"scenario": name, "file": a.scenario, "casadi": ca.__version__,
              "command": " ".join(["bench/jstar.py"] + sys.argv[1:]),
              "hold": None if hold is None else {"u_cal_cm2_s_k": hold[0], "s": hold[1]}, "cases": []}
    for c in cases:
        if c["mode"] == "open-loop":
            continue
        key = problem_key(c)
        if key not in solved:
            runs, warm = [], None
            for h_s in grids:
                r = solve(c, h_s, a.substeps, a.tol, warm, hold)
                warm = (r["t_mid"], r["u"])
                print(f"{name}/{c['name']}: grid {h_s} s ({r['intervals']} intervals): "
                      f"J* = {r['j_star']:.7e}, sampled trapezoid {r['ise_sampled_trapezoid']:.7e}, "
                      f"first bang {r['first_bang']}, u within 1 % of u^d from "
                      f"{r['u_within_1pct_of_final_from_s']:.1f} s; IPOPT {r['solver']}",
                      flush=True)
                runs.append(r)
            solved[key] = runs
            if a.profile:
                f = runs[-1]
                with open(a.profile, "w") as out:
                    out.write("t_start_s,u,x1_start,x2_start\n")
                    for k in range(f["intervals"]):
                        out.write(f"{k * f['grid_s']:.6f},{f['u'][k]:.9g},{f['x'][0, k]:.9g},{f['x'][1, k]:.9g}\n")
        runs = solved[key]
        report["cases"].append({
            "name": c["name"],
            "initial_state": {"concentration_mol_cm3": c["c0"], "temperature_k": c["t0"]},
            "duration_s": c["duration_s"],
            "u_bounds_cal_cm2_s_k": list(c["u_bounds"]),
            "setpoints": [{"at_s": t, "setpoint_k": s} for t, s in c["setpoints"]],
            "j_star": runs[-1]["j_star"],
            "grids": [{k: v for k, v in r.items() if k not in ("u", "t_mid", "x")} for r in runs],
        })
    os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump(report, f, indent=2)
    print(f"written to {a.out}")


if __name__ == "__main__":
    main()
