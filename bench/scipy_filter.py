#!/usr/bin/env python3
"""One sample interval of the paper's nonlinear filter, computed the way a Python user would.

The counterpart of `benches/filter.rs` (the CSTR cases of `benches/filter_scaling.rs` differ
only in P(0) = 0.1 I and x(0) at the steady state): paper Eqs. (16)-(17) for the CSTR, at n = 2 (c, T) and n = 3 (c, T and the heat-transfer
group k estimated, Eqs. 18-19),

    x' = f(x, u) + P h_x^T M (y - h(x))                                       (16)
    P' = f_x P + P f_x^T + P [h_x^T M (y - h(x))]_x P = f_x P + P f_x^T - P h_x^T M h_x P   (17)

(h(x) = x2 is linear, so the bracket is -h_x^T M h_x), with x and the n(n+1)/2 upper-triangle
elements of P packed into one vector of n(n+3)/2 elements (5 and 9), numpy for the matrix
algebra, and scipy's `solve_ivp` integrating one interval of dtau = 0.001 (0.1 s of plant time)
per call with the sample held over it. Same settings as benches/filter.rs: u = 1, M = 20,
n = 2 from x = 0 with P(0) = 2 in every element, n = 3 from x(0) = (0.030668, -0.057143),
k(0) = 0.3 with the paper's P(0); the same deterministic pseudo-noise measurement; RK45 and
LSODA at the Rust Kutta-Merson tolerances (atol 1e-8, rtol 1e-6); and a hand-written numpy
RK4 step, the counterpart of the Rust `rk4` cases.

Each case runs a warm-up, then times consecutive intervals (one `solve_ivp` call each, with
unpacking the result) with time.perf_counter_ns and prints one JSON line:

    {"case": "scipy solve_ivp RK45 n=3", "median_ns": ..., "p90_ns": ..., "intervals": ..., ...}

with the right-hand-side evaluations per interval. `solve_ivp` keeps no step size between
calls, so every interval pays for its first-step selection (2 evaluations) before RK45's one
step (6); the Rust Kutta-Merson carries its step over and does 5.

Before timing, a check that these are the filter's equations integrated correctly: the filter
is run for 1 tau (1000 intervals, as timed) with the measurement held at y = -0.057143
(440.91 K), and compared with (a) one DOP853 run at rtol 1e-12 over the same tau, and (b) the
values cstrctl's own `Filter` gives for the same run (Kutta-Merson at atol = rtol = 1e-12),
pasted below as RUST_REFERENCE. Each prints one JSON line with the largest difference.

The dimensionless groups are computed from the physical set exactly as `CstrPhysical::groups`
in src/core/model/cstr.rs does (docs/MODEL.md, "The parameter set").

Run: `python3 bench/scipy_filter.py [--intervals 2000] [--warmup 200]`
(requirements: bench/requirements.txt).
"""

import argparse
import json
import math
import time

import numpy as np
from scipy.integrate import solve_ivp

# CstrPhysical::default() (src/core/model/cstr.rs), CGS.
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


def groups(p):
    """The dimensionless groups of paper Eqs. (30)-(31), as CstrPhysical::groups."""
    return {
        "phi": p["desired_concentration_mol_cm3"] / p["feed_concentration_mol_cm3"],
        "psi": p["desired_temperature_k"] / p["feed_temperature_k"],
        "theta": math.log(p["residence_time_s"] * p["frequency_factor_per_s"]),
        "e0": p["activation_temperature_k"] / p["feed_temperature_k"],
        "l": -p["adiabatic_heat_k_cm3_mol"]
        * p["feed_concentration_mol_cm3"]
        / p["feed_temperature_k"],
        "psi_c": p["coolant_temperature_k"] / p["feed_temperature_k"],
        "k": p["heat_removal_group"],
    }


G = groups(PHYSICAL)
DT = 0.001  # one sample interval, in tau (0.1 s)
U = 1.0  # u = U/U^d, held
M_WEIGHT = 20.0  # M of Eqs. (16)-(17), as benches/filter.rs
RTOL, ATOL = 1e-6, 1e-8  # the Rust Kutta-Merson bench tolerances
Y_CHECK = -0.057143  # the held measurement of the check: T(0) = 440.91 K

# benches/filter.rs: n = 2 from the desired state with P(0) = 2 everywhere (singular, as in
# the paper); n = 3 from the true x(0) with k(0) = 0.3 and the paper's P(0).
INITIAL = {
    2: (np.array([0.0, 0.0]), np.full((2, 2), 2.0)),
    3: (
        np.array([0.030668, -0.057143, 0.3]),
        np.array([[1.0, -1.0, -1.0], [-1.0, 12.0, -2.0], [-1.0, -2.0, 25.0]]),
    ),
}

# cstrctl's Filter on the same check run (Kutta-Merson, atol = rtol = 1e-12, p_floor 0), 1000
# samples of y = Y_CHECK at tau = 0.001 .. 1: (x, upper triangle of P row by row). Produced
# with a throwaway program against cstrctl at commit ddc0db5; if the Rust filter equations
# change, regenerate these.
RUST_REFERENCE = {
    2: [6.71291875813585358e-3, -1.03625381985365111e-2,
        9.52567257353771054e-6, -9.75213407873378669e-6, 9.98397944711371600e-6],
    3: [4.23974983040556613e-2, -4.38418231374118270e-2, 6.55501923375929496e-1,
        2.86478920744422660e-1, -2.05718181677306822e-1, 7.14667985486570179e-1,
        1.47979767015579966e-1, -5.17183645616182019e-1, 1.84808696947801443e0],
}


class FilterEquations:
    """Eqs. (16)-(17) for the CSTR with n = 2 (x) or n = 3 (x, k), on a packed vector."""

    def __init__(self, n):
        self.n = n
        self.iu = np.triu_indices(n)
        self.H = np.zeros((1, n))
        self.H[0, 1] = 1.0  # h(x) = x2
        self.M = np.array([[M_WEIGHT]])
        self.nfev = 0

    def pack(self, x, P):
        return np.concatenate([x, P[self.iu]])

    def unpack(self, v):
        n = self.n
        P = np.empty((n, n))
        P[self.iu] = v[n:]
        P[self.iu[1], self.iu[0]] = v[n:]
        return v[:n], P

    def f_and_jacobian(self, z, u):
        """f and f_x of Eqs. (30)-(31) (with k' = 0 appended when k is estimated)."""
        g = G
        x1, x2 = z[0], z[1]
        k = z[2] if self.n == 3 else g["k"]
        tt = x2 + g["psi"]
        r = math.exp(g["theta"] - g["e0"] / tt)
        c = x1 + g["phi"]
        dr = r * g["e0"] / (tt * tt)
        f = np.zeros(self.n)
        f[0] = 1.0 - x1 - g["phi"] - c * r
        f[1] = 1.0 - x2 - g["psi"] - g["l"] * c * r - k * (tt - g["psi_c"]) * u
        F = np.zeros((self.n, self.n))
        F[0, 0] = -1.0 - r
        F[0, 1] = -c * dr
        F[1, 0] = -g["l"] * r
        F[1, 1] = -1.0 - g["l"] * c * dr - k * u
        if self.n == 3:
            F[1, 2] = -(tt - g["psi_c"]) * u  # df2/dk
        return f, F

    def rhs(self, _t, v, u, y):
        self.nfev += 1
        z, P = self.unpack(v)
        f, F = self.f_and_jacobian(z, u)
        H, M = self.H, self.M
        residual = np.array([y]) - H @ z
        dz = f + P @ H.T @ M @ residual  # paper Eq. (16)
        FP = F @ P
        dP = FP + FP.T - P @ H.T @ M @ H @ P  # paper Eq. (17)
        return np.concatenate([dz, dP[self.iu]])


def pseudo_noise(k):
    """The measurement of benches/filter.rs for sample k: +-0.1 about 0 (u64 arithmetic)."""
    return 0.1 * ((((k * 2654435761) & 0xFFFFFFFFFFFFFFFF) >> 8) % 2001 / 1000.0 - 1.0)


def step_solve_ivp(method):
    def step(eq, t0, v, y):
        sol = solve_ivp(
            eq.rhs, (t0, t0 + DT), v, method=method, rtol=RTOL, atol=ATOL, args=(U, y)
        )
        return sol.y[:, -1] if sol.status == 0 else None

    return step


def step_rk4(eq, t0, v, y):
    """One classic RK4 step over the interval, as the Rust `rk4` cases (substeps: 1)."""
    h = DT
    k1 = eq.rhs(t0, v, U, y)
    k2 = eq.rhs(t0 + h / 2, v + h / 2 * k1, U, y)
    k3 = eq.rhs(t0 + h / 2, v + h / 2 * k2, U, y)
    k4 = eq.rhs(t0 + h, v + h * k3, U, y)
    return v + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def healthy(eq, v):
    """The Rust filter's check: finite, and a positive diagonal of P."""
    if v is None or not np.all(np.isfinite(v)):
        return False
    _, P = eq.unpack(v)
    return bool(np.all(np.diag(P) > 0.0))


def run_case(name, n, step, warmup, intervals):
    eq = FilterEquations(n)
    x0, p0 = INITIAL[n]
    v0 = eq.pack(x0, p0)
    v = v0.copy()
    times = []
    resets = 0
    nfev_timed = 0
    for k in range(1, warmup + intervals + 1):
        y = pseudo_noise(k)
        t0 = (k - 1) * DT
        before = eq.nfev
        start = time.perf_counter_ns()
        out = step(eq, t0, v, y)
        if out is not None:
            eq.unpack(out)  # reading x and P back is part of a user's interval
        elapsed = time.perf_counter_ns() - start
        if healthy(eq, out):
            v = out
        else:
            resets += 1
            v = v0.copy()
        if k > warmup:
            times.append(elapsed)
            nfev_timed += eq.nfev - before
    times = np.array(times, dtype=np.float64)
    return {
        "case": name,
        "median_ns": int(np.median(times)),
        "p90_ns": int(np.percentile(times, 90)),
        "mean_ns": int(times.mean()),
        "intervals": intervals,
        "rhs_evaluations_per_interval": round(nfev_timed / intervals, 2),
        "resets": resets,
    }


def check(n, method):
    """1 tau with y held: the timed method interval by interval vs. DOP853 rtol 1e-12."""
    eq = FilterEquations(n)
    x0, p0 = INITIAL[n]
    v = eq.pack(x0, p0)
    step = step_rk4 if method == "rk4" else step_solve_ivp(method)
    for k in range(1000):
        v = step(eq, k * DT, v, Y_CHECK)
    tight = solve_ivp(
        eq.rhs, (0.0, 1.0), eq.pack(x0, p0), method="DOP853", rtol=1e-12, atol=1e-14,
        args=(U, Y_CHECK),
    )
    ref = tight.y[:, -1]
    out = {
        "check": f"{method} n={n}: 1 tau, y held at {Y_CHECK}, vs DOP853 rtol 1e-12",
        "max_abs_diff": float(np.max(np.abs(v - ref))),
        "max_rel_diff": float(np.max(np.abs(v - ref) / np.maximum(np.abs(ref), 1e-300))),
        "tight_x": ref[:n].tolist(),
        "tight_p_upper": ref[n:].tolist(),
    }
    return out, ref


def check_rust(n, ref):
    """cstrctl's Filter on the check run (RUST_REFERENCE) vs. the DOP853 run."""
    rust = np.array(RUST_REFERENCE[n])
    return {
        "check": f"cstrctl Filter (Merson 1e-12) n={n}: 1 tau, y held at {Y_CHECK}, vs DOP853"
        " rtol 1e-12",
        "max_abs_diff": float(np.max(np.abs(rust - ref))),
        "max_rel_diff": float(np.max(np.abs(rust - ref) / np.maximum(np.abs(ref), 1e-300))),
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--intervals", type=int, default=2000, help="timed intervals per case")
    ap.add_argument("--warmup", type=int, default=200, help="untimed intervals first")
    ap.add_argument("--check-only", action="store_true", help="only the reference check")
    args = ap.parse_args()

    cases = [
        ("RK45", step_solve_ivp("RK45"), "scipy solve_ivp RK45"),
        ("LSODA", step_solve_ivp("LSODA"), "scipy solve_ivp LSODA"),
        ("rk4", step_rk4, "numpy rk4"),
    ]
    for n in (2, 3):
        for method, _, _ in cases:
            out, ref = check(n, method)
            print(json.dumps(out), flush=True)
        print(json.dumps(check_rust(n, ref)), flush=True)
    if args.check_only:
        return
    for n in (2, 3):
        for _, step, label in cases:
            print(json.dumps(run_case(f"{label} n={n}", n, step, args.warmup, args.intervals)),
                  flush=True)


if __name__ == "__main__":
    main()
