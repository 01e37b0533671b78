#!/usr/bin/env python3
"""cstrctl's estimator against a reference EKF (filterpy) on the same measurement sequences.

For each seed, `cstrctl sim --scenario SCENARIO --seed S --out DIR` is run (or its output read
with --from), and every case's `DIR/trajectory-CASE.csv` is read: the true state (t_s,
c_mol_cm3, temperature_k), the measurement (measured_temperature_k), cstrctl's estimate
(temperature_hat_k), its `filter_failed` flag and U (u_cal_cm2_s_k, applied from that sample
to the next). Per case and seed:

- cstrctl's own figures: RMS |T^ - T| over 50 <= t <= 500 s and over 0 <= t < 50 s of plant
  time, and the samples it refused (filter_failed), as the trajectory records them.
- filterpy's ExtendedKalmanFilter on exactly the same measurements, converted to the
  dimensionless x2 = (T - T^d)/T0: state (x1, x2), x^(0) = 0 (the desired state, as the
  scenario), the sample at t = 0 not used (cstrctl's continuous filter folds sample k in over
  the interval (t_{k-1}, t_k] that ends at it, so its first sample changes nothing). Per
  interval k: prediction of x^ by one classic RK4 step of Eqs. (30)-(31) over dtau = 0.001
  (0.1 s) with u = U/U^d of row k-1 held, P <- F P F^T + Q with F = expm(J dtau), J the
  Jacobian at the start of the interval; then the update with y_k, H = [0, 1]. The grid:
  R in {50 (the paper's M = 20: R = 1/(M dtau)), the run's true mean noise variance
  (mean of (y - x2)^2 over the samples used), R(x^) from the known noise model (model I:
  (0.1 (x^2 + psi))^2, model II: (0.1 sigma x^2)^2 with sigma = 0.5, floored at
  --r-floor-k)}, Q in {0, 1e-8, 1e-6} times I per interval, P(0) in {2 * ones (singular, the
  paper's), 2 I}.

F comes from the closed form of the exponential of a 2x2 matrix (scipy.linalg.expm costs
60-180 us per call on this VM, more than the rest of an interval together, and the grid
makes 3.6 million); it is checked against scipy.linalg.expm on every --expm-check-every'th
interval and the largest relative difference reported (--expm scipy uses scipy's throughout).

A run *fails* when its estimate or P becomes non-finite (the run stops there, its RMS counts
as infinite), or when |T^ - T| exceeds --diverged-k (100 K) at any sample after the first 50 s
(before that, the transient from x^(0) at the desired state is legitimately large under error
model I). cstrctl's failures are its own: the seeds with a `filter_failed` sample.

The model check: the same RK4 prediction from the true state of row k-1 (u of row k-1) against
the true state of row k, every interval of every run: the largest |dT| (K) and |dc| is printed
(cstrctl's plant integrates with RK4 in 4 substeps per sample; --check-substeps 4 matches it
to round-off); a warning is printed when it exceeds 1e-6 K. The physical set and the groups
are bench/scipy_filter.py's, imported; f and its Jacobian are a scalar copy of its
FilterEquations.f_and_jacobian (for speed), checked against it at start-up.

Output: a markdown table per error model (the best EKF setting: least median RMS 50-500 s among
the settings with no failure in any seed; the EKF at cstrctl's own settings R = 50, Q = 0,
P(0) = 2 ones; and cstrctl), --all for every setting, and everything in OUT/summary.json.
Optional: --ukf adds filterpy's UnscentedKalmanFilter (MerweScaledSigmaPoints, beta = 2,
kappa = 0, alpha in {1e-3, 0.1, 1}) over the same R, Q and P(0) grid (about 3x the EKF's time).

Run: python3 bench/ekf_compare.py [--scenario paper-estimation] [--seeds 1..20] [--all]
(requirements: bench/requirements.txt; target/release/cstrctl built).
"""

import argparse
import csv
import datetime
import json
import math
import multiprocessing
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import scipy.linalg
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.dont_write_bytecode = True  # no bench/__pycache__ from the import below
import scipy_filter  # noqa: E402  the model code: PHYSICAL, groups, FilterEquations

PHYS = scipy_filter.PHYSICAL
G = scipy_filter.groups(PHYS)
T0 = PHYS["feed_temperature_k"]  # 350 K
T_D = PHYS["desired_temperature_k"]
C0 = PHYS["feed_concentration_mol_cm3"]
C_D = PHYS["desired_concentration_mol_cm3"]
U_D = PHYS["design_u_cal_cm2_s_k"]
TAU_S = PHYS["residence_time_s"]  # one unit of tau, s
PHI, PSI, THETA, E0, L, PSI_C, K = (G[n] for n in ("phi", "psi", "theta", "e0", "l", "psi_c", "k"))

R_PAPER = 50.0  # 1/(M dtau), M = 20, dtau = 0.001
Q_GRID = (0.0, 1e-8, 1e-6)
P0_GRID = {"2*ones": np.full((2, 2), 2.0), "2*I": 2.0 * np.eye(2)}
R_GRID = ("50", "true-mean", "state-dependent")
ALPHAS = (1e-3, 0.1, 1.0)
H = np.array([[0.0, 1.0]])
MATH_ERRORS = (OverflowError, ValueError, ZeroDivisionError, FloatingPointError,
               np.linalg.LinAlgError)
WINDOWS = {"50-500 s": (50.0, 500.0, True), "0-50 s": (0.0, 50.0, False)}


# ---------------------------------------------------------------------------------------
# The model: Eqs. (30)-(31), scalar (fast) and checked against scipy_filter's numpy version.

def f_scalar(x1, x2, u):
    tt = x2 + PSI
    r = math.exp(THETA - E0 / tt)
    c = x1 + PHI
    return 1.0 - x1 - PHI - c * r, 1.0 - x2 - PSI - L * c * r - K * (tt - PSI_C) * u


def jacobian(x1, x2, u):
    tt = x2 + PSI
    r = math.exp(THETA - E0 / tt)
    c = x1 + PHI
    dr = r * E0 / (tt * tt)
    return (-1.0 - r, -c * dr, -L * r, -1.0 - L * c * dr - K * u)


def rk4(x1, x2, u, h, substeps=1):
    h = h / substeps
    for _ in range(substeps):
        a1, a2 = f_scalar(x1, x2, u)
        b1, b2 = f_scalar(x1 + 0.5 * h * a1, x2 + 0.5 * h * a2, u)
        c1, c2 = f_scalar(x1 + 0.5 * h * b1, x2 + 0.5 * h * b2, u)
        d1, d2 = f_scalar(x1 + h * c1, x2 + h * c2, u)
        x1 = x1 + h / 6.0 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        x2 = x2 + h / 6.0 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
    return x1, x2


def rk4_vec(x, u, h, substeps):
    """RK4 over arrays of states (columns 0, 1) and inputs, for the model check."""
    def f(z):
        tt = z[:, 1] + PSI
        r = np.exp(THETA - E0 / tt)
        c = z[:, 0] + PHI
        return np.stack([1.0 - z[:, 0] - PHI - c * r,
                         1.0 - z[:, 1] - PSI - L * c * r - K * (tt - PSI_C) * u], axis=1)
    h = h / substeps
    for _ in range(substeps):
        a = f(x)
        b = f(x + 0.5 * h * a)
        c = f(x + 0.5 * h * b)
        d = f(x + h * c)
        x = x + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
    return x


def expm2(a, b, c, d):
    """exp([[a, b], [c, d]]) in closed form: e^s (cosh(q) I + sinh(q)/q (A - s I)),
    s = tr/2, q^2 = ((a - d)/2)^2 + b c (cos/sin for q^2 < 0, series for small |q^2|)."""
    s = 0.5 * (a + d)
    q2 = 0.25 * (a - d) ** 2 + b * c
    if abs(q2) < 1e-6:
        # cosh(q) and sinh(q)/q as series in q^2, exact to round-off for |q^2| < 1e-6.
        ch = 1.0 + q2 / 2.0 * (1.0 + q2 / 12.0 * (1.0 + q2 / 30.0))
        sh = 1.0 + q2 / 6.0 * (1.0 + q2 / 20.0 * (1.0 + q2 / 42.0))
    elif q2 > 0.0:
        q = math.sqrt(q2)
        ch, sh = math.cosh(q), math.sinh(q) / q
    else:
        q = math.sqrt(-q2)
        ch, sh = math.cos(q), math.sin(q) / q
    e = math.exp(s)
    return np.array([[e * (ch + sh * (a - s)), e * sh * b], [e * sh * c, e * (ch + sh * (d - s))]])


def self_check():
    """f and J of this file against scipy_filter.FilterEquations; expm2 against scipy."""
    eq = scipy_filter.FilterEquations(2)
    worst_f = worst_e = 0.0
    rng = np.random.default_rng(0)
    for _ in range(200):
        x1, x2, u = rng.uniform(-0.02, 0.05), rng.uniform(-0.1, 0.1), rng.uniform(0.0, 3.0)
        f_ref, j_ref = eq.f_and_jacobian(np.array([x1, x2]), u)
        f_here = np.array(f_scalar(x1, x2, u))
        j_here = np.array(jacobian(x1, x2, u)).reshape(2, 2)
        worst_f = max(worst_f, np.max(np.abs(f_here - f_ref)) / max(np.max(np.abs(f_ref)), 1e-300),
                      np.max(np.abs(j_here - j_ref)) / np.max(np.abs(j_ref)))
        for scale in (0.001, 0.01, 0.1, 1.0):
            a = j_ref * scale
            ref = scipy.linalg.expm(a)
            worst_e = max(worst_e, np.max(np.abs(expm2(*a.ravel()) - ref)) / np.max(np.abs(ref)))
    for a in ([[0.0, 1.0], [-1.0, 0.0]], [[-1.0, 0.0], [0.0, -1.0]], [[2.0, 1.0], [0.0, 2.0]]):
        a = np.array(a)
        ref = scipy.linalg.expm(a)
        worst_e = max(worst_e, np.max(np.abs(expm2(*a.ravel()) - ref)) / np.max(np.abs(ref)))
    if worst_f > 1e-12 or worst_e > 1e-12:
        raise SystemExit(f"ekf_compare.py: self-check failed: f/J rel diff {worst_f:.1e}, "
                         f"expm2 rel diff {worst_e:.1e} (limit 1e-12)")
    return {"f_and_jacobian_vs_scipy_filter_max_rel_diff": worst_f,
            "expm2_vs_scipy_expm_max_rel_diff": worst_e}


# ---------------------------------------------------------------------------------------
# Reading cstrctl's output.

def read_trajectory(path):
    cols = ("t_s", "c_mol_cm3", "temperature_k", "measured_temperature_k", "temperature_hat_k",
            "u_cal_cm2_s_k", "filter_failed")
    data = {c: [] for c in cols}
    with open(path, newline="") as fh:
        rd = csv.DictReader(fh)
        missing = [c for c in cols if c not in (rd.fieldnames or [])]
        if missing:
            raise SystemExit(f"ekf_compare.py: {path}: missing column(s) {', '.join(missing)}")
        for row in rd:
            for c in cols:
                data[c].append(float(row[c]))
    out = {c: np.array(v) for c, v in data.items()}
    n = len(out["t_s"])
    if n < 2:
        raise SystemExit(f"ekf_compare.py: {path}: fewer than 2 samples")
    dt = np.diff(out["t_s"])
    if not np.allclose(dt, dt[0], rtol=1e-9, atol=1e-9):
        raise SystemExit(f"ekf_compare.py: {path}: samples not evenly spaced")
    out["dt_s"] = float(dt[0])
    out["x1"] = (out["c_mol_cm3"] - C_D) / C0
    out["x2"] = (out["temperature_k"] - T_D) / T0
    out["y"] = (out["measured_temperature_k"] - T_D) / T0
    out["u"] = out["u_cal_cm2_s_k"] / U_D
    return out


def run_cstrctl(binary, scenario, seed, out_dir):
    os.makedirs(out_dir, exist_ok=True)
    cmd = [binary, "sim", "--scenario", scenario, "--seed", str(seed), "--out", out_dir]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        raise SystemExit(f"ekf_compare.py: {' '.join(cmd)} failed (exit {p.returncode}):\n"
                         f"{p.stderr.strip()}")


def cases_of(out_dir):
    path = os.path.join(out_dir, "summary.json")
    try:
        s = json.load(open(path))
    except (OSError, ValueError) as e:
        raise SystemExit(f"ekf_compare.py: cannot read {path}: {e}")
    return s.get("scenario", "?"), [(c["name"], c["noise"], c.get("filter_failures", 0))
                                    for c in s["cases"]]


# ---------------------------------------------------------------------------------------
# The filters.

def rms_windows(t, err_k):
    out = {}
    for name, (a, b, closed) in WINDOWS.items():
        sel = (t >= a) & ((t <= b) if closed else (t < b))
        e = err_k[sel]
        out[name] = float(math.sqrt(np.mean(e * e))) if len(e) and np.all(np.isfinite(e)) \
            else math.inf
    return out


def noise_r(model, x2_hat, floor_var, sigma_ii):
    if model == "I":
        return (0.1 * (x2_hat + PSI)) ** 2
    if model == "II":
        return max((0.1 * sigma_ii * x2_hat) ** 2, floor_var)
    raise ValueError(model)


class CstrEKF(ExtendedKalmanFilter):
    """filterpy's EKF with the prediction of x^ by RK4 of the CSTR model."""

    def __init__(self, dtau):
        super().__init__(dim_x=2, dim_z=1)
        self.dtau = dtau

    def predict_x(self, u=0):
        self.x[0, 0], self.x[1, 0] = rk4(self.x[0, 0], self.x[1, 0], u, self.dtau)


def h_jacobian(_x):
    return H


def h_x(x):
    return x[1:2, :]  # (1, 1), as z: filterpy adds K @ (z - h) to the (2, 1) column x


def run_ekf(tr, r_kind, q, p0, model, opts, expm_stats):
    t, y, u, x2 = tr["t_s"], tr["y"], tr["u"], tr["x2"]
    dtau = tr["dt_s"] / TAU_S
    n = len(t)
    ekf = CstrEKF(dtau)
    ekf.x = np.zeros((2, 1))
    ekf.P = p0.copy()
    ekf.Q = q * np.eye(2)
    r_const = R_PAPER if r_kind == "50" else tr["r_true"]
    est = np.full(n, np.nan)
    est[0] = 0.0
    status = "ok"
    for k in range(1, n):
        xa, xb, uk = ekf.x[0, 0], ekf.x[1, 0], u[k - 1]
        try:
            ja = jacobian(xa, xb, uk)
            a = [v * dtau for v in ja]
            if opts.expm == "scipy":
                ekf.F = scipy.linalg.expm(np.array(a).reshape(2, 2))
            else:
                ekf.F = expm2(*a)
                if opts.expm_check_every and k % opts.expm_check_every == 0:
                    ref = scipy.linalg.expm(np.array(a).reshape(2, 2))
                    d = float(np.max(np.abs(ekf.F - ref)) / np.max(np.abs(ref)))
                    expm_stats[0] = max(expm_stats[0], d)
                    expm_stats[1] += 1
            with np.errstate(all="ignore"):
                ekf.predict(u=uk)
                rk = noise_r(model, ekf.x[1, 0], opts.r_floor_var, opts.sigma_ii) \
                    if r_kind == "state-dependent" else r_const
                ekf.update(np.array([[y[k]]]), h_jacobian, h_x, R=rk)
        except MATH_ERRORS:
            # exp() of an estimate far outside the model's range overflowed: diverged.
            status = "non-finite"
            break
        xh, pp = ekf.x[1, 0], ekf.P
        # Any NaN or infinity among x and P makes this sum non-finite.
        if not math.isfinite(ekf.x[0, 0] + xh + pp[0, 0] + pp[0, 1] + pp[1, 0] + pp[1, 1]):
            status = "non-finite"
            break
        est[k] = xh
    err_k = (est - x2) * T0
    return finish(t, err_k, status, opts)


def finish(t, err_k, status, opts):
    rms = rms_windows(t, err_k)
    after = t > 50.0
    worst = math.inf if np.any(np.isnan(err_k)) else float(np.max(np.abs(err_k[after])))
    failed_at = None
    if status != "ok":
        failed_at = float(t[np.argmax(np.isnan(err_k))])
    elif worst > opts.diverged_k:
        status = "diverged"
        failed_at = float(t[np.argmax(after & (np.abs(err_k) > opts.diverged_k))])
    return {"rms_k": rms, "max_abs_err_after_50s_k": worst, "status": status,
            "failed_at_s": failed_at}


def run_ukf(tr, r_kind, q, p0, model, alpha, opts):
    t, y, u, x2 = tr["t_s"], tr["y"], tr["u"], tr["x2"]
    dtau = tr["dt_s"] / TAU_S
    n = len(t)
    pts = MerweScaledSigmaPoints(2, alpha=alpha, beta=2.0, kappa=0.0)

    def fx(x, _dt, u=1.0):
        return np.array(rk4(x[0], x[1], u, dtau))

    def hx(x):
        return x[1:2]

    ukf = UnscentedKalmanFilter(dim_x=2, dim_z=1, dt=dtau, hx=hx, fx=fx, points=pts)
    ukf.x = np.zeros(2)
    ukf.P = p0.copy()
    ukf.Q = q * np.eye(2)
    r_const = R_PAPER if r_kind == "50" else tr["r_true"]
    est = np.full(n, np.nan)
    est[0] = 0.0
    status = "ok"
    for k in range(1, n):
        try:
            with np.errstate(all="ignore"):
                ukf.predict(u=u[k - 1])
                rk = noise_r(model, ukf.x[1], opts.r_floor_var, opts.sigma_ii) \
                    if r_kind == "state-dependent" else r_const
                ukf.update(np.array([y[k]]), R=rk)
        except np.linalg.LinAlgError:
            status = "P not positive definite"  # MerweScaledSigmaPoints' Cholesky factor
            break
        except MATH_ERRORS:
            status = "non-finite"
            break
        if not (np.all(np.isfinite(ukf.x)) and np.all(np.isfinite(ukf.P))):
            status = "non-finite"
            break
        est[k] = ukf.x[1]
    return finish(t, (est - x2) * T0, status, opts)


def settings(opts):
    out = []
    for r in R_GRID:
        for q in Q_GRID:
            for p0 in P0_GRID:
                if opts.only and (r, q, p0) not in opts.only:
                    continue
                out.append({"filter": "EKF", "R": r, "Q": q, "P0": p0})
                if opts.ukf:
                    for a in ALPHAS:
                        out.append({"filter": "UKF", "alpha": a, "R": r, "Q": q, "P0": p0})
    return out


def label(s):
    extra = f", α = {s['alpha']:g}" if s["filter"] == "UKF" else ""
    return f"{s['filter']}{extra}, R = {s['R']}, Q = {s['Q']:g}, P(0) = {p0_label(s['P0'])}"


def model_check(tr, substeps):
    """RK4 from the true state of row k-1 against the true state of row k."""
    x = np.stack([tr["x1"], tr["x2"]], axis=1)
    pred = rk4_vec(x[:-1], tr["u"][:-1], tr["dt_s"] / TAU_S, substeps)
    return (float(np.max(np.abs(pred[:, 1] - x[1:, 1])) * T0),
            float(np.max(np.abs(pred[:, 0] - x[1:, 0])) * C0))


def work(job):
    """One (seed, case): cstrctl's figures, the model check and every filter setting."""
    seed, case, noise, path, opts = job
    tr = read_trajectory(path)
    used = slice(1, None)
    tr["r_true"] = float(np.mean((tr["y"][used] - tr["x2"][used]) ** 2))
    res = {"seed": seed, "case": case, "noise": noise, "samples": len(tr["t_s"]),
           "dt_s": tr["dt_s"], "r_true": tr["r_true"],
           "u_values": sorted(set(np.round(tr["u"], 12).tolist()))[:10]}
    # The noise model's scale, from the data: model I's e/(x2 + psi), model II's e/x2.
    e = tr["y"][used] - tr["x2"][used]
    if noise == "I":
        res["noise_scale_sd"] = float(np.std(e / (tr["x2"][used] + PSI)))  # 0.1 by Eq. (32)
    elif noise == "II":
        nz = np.abs(tr["x2"][used]) > 1e-9
        res["noise_scale_sd"] = float(np.std(e[nz] / tr["x2"][used][nz]))  # 0.1 sigma, Eq. (33)
    err = tr["temperature_hat_k"] - tr["temperature_k"]
    failed = int(np.sum(tr["filter_failed"] != 0))
    res["cstrctl"] = {"rms_k": rms_windows(tr["t_s"], err), "failed_samples": failed,
                      "max_abs_err_after_50s_k": float(np.max(np.abs(err[tr["t_s"] > 50.0])))}
    one_dt, one_dc = model_check(tr, 1)
    res["model_check"] = {"rk4_1_step_max_dT_k": one_dt, "rk4_1_step_max_dc_mol_cm3": one_dc,
                          f"rk4_{opts.check_substeps}_substeps_max_dT_k":
                              model_check(tr, opts.check_substeps)[0]}
    res["runs"] = []
    expm_stats = [0.0, 0]
    t_start, cpu_start = time.perf_counter(), time.process_time()
    for s in settings(opts):
        if noise not in ("I", "II") and s["R"] == "state-dependent":
            continue
        if s["filter"] == "EKF":
            r = run_ekf(tr, s["R"], s["Q"], P0_GRID[s["P0"]], noise, opts, expm_stats)
        else:
            r = run_ukf(tr, s["R"], s["Q"], P0_GRID[s["P0"]], noise, s["alpha"], opts)
        res["runs"].append({**s, **r})
    res["filter_seconds"] = time.perf_counter() - t_start
    res["filter_cpu_seconds"] = time.process_time() - cpu_start
    res["expm_check"] = {"max_rel_diff": expm_stats[0], "intervals_checked": expm_stats[1]}
    return res


# ---------------------------------------------------------------------------------------

def parse_seeds(text):
    try:
        if ".." in text:
            a, b = text.split("..", 1)
            a, b = int(a), int(b)
            if a > b:
                raise ValueError
            return list(range(a, b + 1))
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--seeds {text!r}: want A..B (A <= B) or a,b,c")


def parse_setting(text):
    """R:Q:P0, e.g. true-mean:0:2*I (one grid point, for --only)."""
    parts = text.split(":")
    try:
        if len(parts) != 3 or parts[0] not in R_GRID or parts[2] not in P0_GRID:
            raise ValueError
        q = float(parts[1])
        if q not in Q_GRID:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--only {text!r}: want R:Q:P0 with R in {{{', '.join(R_GRID)}}}, Q in "
            f"{{{', '.join(f'{v:g}' for v in Q_GRID)}}}, P0 in {{{', '.join(P0_GRID)}}}")
    return parts[0], q, parts[2]


def median(vals):
    return float(np.median(np.array(vals, dtype=float))) if vals else math.nan


def fmt_k(v):
    return f"{v:.3g} K" if math.isfinite(v) else ("–" if math.isnan(v) else "∞")


def p0_label(name):
    return {"2*ones": "2·𝟙", "2*I": "2·I"}.get(name, name)


def aggregate(results, opts):
    by_case = {}
    for r in results:
        by_case.setdefault(r["case"], []).append(r)
    out = {}
    for case, rs in by_case.items():
        rs.sort(key=lambda r: r["seed"])
        n = len(rs)
        c = {"noise": rs[0]["noise"], "seeds": [r["seed"] for r in rs]}
        c["cstrctl"] = {
            "median_rms_k": {w: median([r["cstrctl"]["rms_k"][w] for r in rs]) for w in WINDOWS},
            "seeds_with_failures": sum(1 for r in rs if r["cstrctl"]["failed_samples"] > 0),
            "failed_samples": sum(r["cstrctl"]["failed_samples"] for r in rs),
            "per_seed": [{"seed": r["seed"], **r["cstrctl"]} for r in rs],
        }
        c["model_check"] = {k: max(r["model_check"][k] for r in rs) for k in rs[0]["model_check"]}
        c["r_true_median"] = median([r["r_true"] for r in rs])
        c["noise_scale_sd_median"] = median([r.get("noise_scale_sd", math.nan) for r in rs])
        c["expm_check_max_rel_diff"] = max(r["expm_check"]["max_rel_diff"] for r in rs)
        sets = []
        for i, s in enumerate(rs[0]["runs"]):
            key = {k: s[k] for k in ("filter", "alpha", "R", "Q", "P0") if k in s}
            per = [r["runs"][i] for r in rs]
            sets.append({**key,
                         "median_rms_k": {w: median([p["rms_k"][w] for p in per]) for w in WINDOWS},
                         "failures": sum(1 for p in per if p["status"] != "ok"),
                         "statuses": [p["status"] for p in per],
                         "failed": [{"status": p["status"], "failed_at_s": p["failed_at_s"]}
                                    for p in per],
                         "per_seed_rms_k": [p["rms_k"] for p in per],
                         "max_abs_err_after_50s_k": max(p["max_abs_err_after_50s_k"] for p in per)})
        c["settings"] = sets
        for f in ("EKF", "UKF"):
            ok = [s for s in sets if s["filter"] == f and s["failures"] == 0]
            if ok:
                c[f"best_{f.lower()}"] = min(ok, key=lambda s: s["median_rms_k"]["50-500 s"])
        if "best_ekf" in c:
            w = "50-500 s"
            per = [r["cstrctl"]["rms_k"][w] / p[w]
                   for r, p in zip(rs, c["best_ekf"]["per_seed_rms_k"])]
            c["cstrctl_over_best_ekf"] = {
                "ratio_of_medians": c["cstrctl"]["median_rms_k"][w] / c["best_ekf"]["median_rms_k"][w],
                "median_of_per_seed_ratios": median(per), "per_seed": per}
        same = [s for s in sets if s["filter"] == "EKF" and s["R"] == "50" and s["Q"] == 0.0
                and s["P0"] == "2*ones"]
        if same:
            c["ekf_at_cstrctl_settings"] = same[0]
            ratios = {w: [r["cstrctl"]["rms_k"][w] / p[w]
                          for r, p in zip(rs, same[0]["per_seed_rms_k"])] for w in WINDOWS}
            c["cstrctl_over_ekf_same_settings"] = {
                w: {"median": median(v), "min": min(v), "max": max(v)} for w, v in ratios.items()}
        c["n_seeds"] = n
        out[case] = c
    return out


def print_tables(agg, opts, meta):
    seeds = meta["seeds"]
    print(f"\n### `{meta['scenario']}`, seeds {seeds[0]}..{seeds[-1]} ({len(seeds)} seeds), "
          f"{meta['date']}, git {meta['git']}\n")
    print(f"| median over {len(seeds)} seeds | RMS \\|T̂ − T\\|, 50–500 s | RMS \\|T̂ − T\\|, 0–50 s "
          "| failures |")
    print("|---|---|---|---|")
    for case, c in agg.items():
        n = c["n_seeds"]
        cs = c["cstrctl"]
        rows = [(f"cstrctl, {case}", cs["median_rms_k"], f"{cs['seeds_with_failures']} of {n}")]
        e = c.get("ekf_at_cstrctl_settings")
        if e:
            rows.append((f"EKF at the paper's settings, {case} (R = 50, Q = 0, P(0) = 2·𝟙)",
                         e["median_rms_k"], f"{e['failures']} of {n}"))
        for f in ("ekf", "ukf"):
            b = c.get(f"best_{f}")
            if b:
                rows.append((f"best {f.upper()}, {case} ({label(b).split(', ', 1)[1]})",
                             b["median_rms_k"], f"{b['failures']} of {n}"))
            elif f == "ekf" or opts.ukf:
                rows.append((f"best {f.upper()}, {case}", {w: math.nan for w in WINDOWS},
                             f"every setting failed at least once"))
        for name, rms, fails in rows:
            print(f"| {name} | {fmt_k(rms['50-500 s'])} | {fmt_k(rms['0-50 s'])} | {fails} |")
    print()
    for case, c in agg.items():
        b, e = c.get("best_ekf"), c.get("ekf_at_cstrctl_settings")
        cs = c["cstrctl"]["median_rms_k"]["50-500 s"]
        parts = []
        if e:
            q = c["cstrctl_over_ekf_same_settings"]
            parts.append("cstrctl / EKF at the paper's settings (cstrctl's own in the paper "
                         "scenarios), per seed: " + ", ".join(
                f"{w} median {q[w]['median']:.3f} (range {q[w]['min']:.3f}–{q[w]['max']:.3f})"
                for w in WINDOWS))
        if b:
            q = c["cstrctl_over_best_ekf"]
            parts.append(f"cstrctl / best EKF: {q['ratio_of_medians']:.3f} (of the medians; "
                         f"the median of the per-seed ratios {q['median_of_per_seed_ratios']:.3f})")
        print(f"- {case}: " + "; ".join(parts))
        failing = [st for st in c["settings"] if st["failures"]]
        if failing and not opts.all:
            print(f"  - {len(failing)} setting(s) failed in at least one seed (--all lists them)")
        for st in failing if opts.all else []:
            if st["failures"]:
                where = ", ".join(f"seed {sd}: {f['status']} at {f['failed_at_s']:g} s"
                                  for sd, f in zip(c["seeds"], st["failed"]) if f["status"] != "ok")
                print(f"  - failed, {label(st)}: {where if len(where) < 300 else where[:300] + ' …'}")
    print()
    for case, c in agg.items():
        mc = c["model_check"]
        print(f"- {case}: model check, RK4 from the true state over each interval against the "
              f"next true state: max |ΔT| {mc['rk4_1_step_max_dT_k']:.2e} K (1 step), "
              + ", ".join(f"{v:.2e} K ({k.split('_')[1]} substeps)" for k, v in mc.items()
                          if k.startswith("rk4_") and "substeps" in k)
              + f"; max |Δc| {mc['rk4_1_step_max_dc_mol_cm3']:.2e} mol/cm³ (1 step). "
              f"Noise: true mean variance (median) {c['r_true_median']:.3e}, scale sd "
              f"{c['noise_scale_sd_median']:.4f}; expm2 vs scipy.linalg.expm max rel diff "
              f"{c['expm_check_max_rel_diff']:.1e}")
    for case, c in agg.items():
        if c["model_check"]["rk4_1_step_max_dT_k"] > 1e-6:
            print(f"WARNING: {case}: the model here does not reproduce the trajectory's true states "
                  "(the scenario's physical set differs from cstrctl's defaults?): the EKF "
                  "figures are of a mismatched model")
        want = {"I": 0.1, "II": 0.1 * opts.sigma_ii}.get(c["noise"])
        got = c["noise_scale_sd_median"]
        if want and abs(got / want - 1.0) > 0.1:
            print(f"WARNING: {case}: the noise's scale is {got:.4f}, not the {want:.4f} the "
                  f"state-dependent R assumes (--sigma-ii for model II)")
    if opts.all:
        for case, c in agg.items():
            n = c["n_seeds"]
            print(f"\nEvery setting, {case} (median over {n} seeds; failures: seeds with a "
                  f"non-finite or diverged run)\n")
            print("| filter | R | Q | P(0) | RMS 50–500 s | RMS 0–50 s | failures |")
            print("|---|---|---|---|---|---|---|")
            for s in sorted(c["settings"], key=lambda s: (s["failures"] > 0,
                                                          s["median_rms_k"]["50-500 s"])):
                fname = s["filter"] + (f" α={s['alpha']:g}" if "alpha" in s else "")
                print(f"| {fname} | {s['R']} | {s['Q']:g} | {p0_label(s['P0'])} | "
                      f"{fmt_k(s['median_rms_k']['50-500 s'])} | {fmt_k(s['median_rms_k']['0-50 s'])} "
                      f"| {s['failures']} |")


def jsonable(o):
    if isinstance(o, float) and not math.isfinite(o):
        return None if math.isnan(o) else ("inf" if o > 0 else "-inf")
    if isinstance(o, dict):
        return {k: jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [jsonable(v) for v in o]
    return o


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 epilog="See the module docstring (head -60 bench/ekf_compare.py).")
    ap.add_argument("--scenario", default="paper-estimation",
                    help="a built-in scenario of `cstrctl sim` or a scenario file (default "
                         "paper-estimation; estimation-benchmark once it exists)")
    ap.add_argument("--seeds", type=parse_seeds, default=list(range(1, 21)),
                    help="A..B or a,b,c (default 1..20)")
    ap.add_argument("--out", default="out/bench/ekf", help="output directory (default out/bench/ekf)")
    ap.add_argument("--from", dest="from_dir", metavar="DIR",
                    help="read DIR/seed-S/ (a previous run's sim outputs) instead of running cstrctl")
    ap.add_argument("--cstrctl", default="target/release/cstrctl", help="the binary")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="worker processes (default 2)")
    ap.add_argument("--all", action="store_true", help="print every setting, not only the best")
    ap.add_argument("--ukf", action="store_true", help="also the UKF (about 3x longer)")
    ap.add_argument("--only", type=parse_setting, action="append", metavar="R:Q:P0",
                    help="run only these grid points (repeatable), e.g. --only 50:0:2*I --only "
                         "true-mean:0:2*I, the best of the full grid on estimation-benchmark "
                         "(docs/PERFORMANCE.md); the best EKF is then the best of these")
    ap.add_argument("--r-floor-k", type=float, default=0.01,
                    help="model II's state-dependent R: the noise sd floor, K (default 0.01)")
    ap.add_argument("--sigma-ii", type=float, default=0.5,
                    help="model II's sigma of Eq. (33) (default 0.5, as paper-estimation)")
    ap.add_argument("--diverged-k", type=float, default=100.0,
                    help="a run with |T^ - T| above this after 50 s has failed (default 100 K)")
    ap.add_argument("--expm", choices=("closed-form", "scipy"), default="closed-form",
                    help="how F = expm(J dtau) is computed (default closed-form, checked)")
    ap.add_argument("--expm-check-every", type=int, default=500,
                    help="check the closed form against scipy.linalg.expm every N intervals "
                         "(0: never; default 500)")
    ap.add_argument("--check-substeps", type=int, default=4,
                    help="the model check's second RK4 run: substeps per interval (default 4, "
                         "the plant's)")
    opts = ap.parse_args()
    if opts.jobs < 1 or opts.r_floor_k <= 0 or opts.diverged_k <= 0 or opts.check_substeps < 1:
        ap.error("--jobs, --check-substeps must be >= 1; --r-floor-k, --diverged-k > 0")
    opts.r_floor_var = (opts.r_floor_k / T0) ** 2
    # SIGTERM (run-all.sh's cleanup) unwinds like Ctrl-C, so the worker pool is ended too.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))

    # Paths given relative to the caller's directory stay so; the rest is the repository's.
    if os.path.isfile(opts.scenario):
        opts.scenario = os.path.abspath(opts.scenario)
    if opts.from_dir:
        opts.from_dir = os.path.abspath(opts.from_dir)
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    os.chdir(root)
    t_start = time.time()
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    try:  # the commit at the start: what runs is what was there then
        git = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True).stdout.strip() or "?"
        if subprocess.run(["git", "diff", "--quiet"]).returncode != 0:
            git += " (dirty)"
    except OSError:
        git = "?"
    checks = self_check()
    sim_root = opts.from_dir or os.path.join(opts.out, "sim")
    if not opts.from_dir:
        if not (os.path.isfile(opts.cstrctl) and os.access(opts.cstrctl, os.X_OK)):
            raise SystemExit(f"ekf_compare.py: {opts.cstrctl} not found: run `cargo build "
                             f"--release` first (or pass --cstrctl, or --from DIR)")
        if os.path.isdir(sim_root):
            shutil.rmtree(sim_root)
        for s in opts.seeds:
            run_cstrctl(opts.cstrctl, opts.scenario, s, os.path.join(sim_root, f"seed-{s}"))
    jobs = []
    scen_name = None
    for s in opts.seeds:
        d = os.path.join(sim_root, f"seed-{s}")
        scen_name, cases = cases_of(d)
        for name, noise, _ in cases:
            path = os.path.join(d, f"trajectory-{name}.csv")
            if not os.path.isfile(path):
                raise SystemExit(f"ekf_compare.py: {path} missing")
            jobs.append((s, name, noise, path, opts))
    sim_s = time.time() - t_start
    if opts.jobs > 1:
        # Workers leave Ctrl-C to this process, whose `with` ends them (terminate()).
        with multiprocessing.Pool(opts.jobs, initializer=signal.signal,
                                  initargs=(signal.SIGINT, signal.SIG_IGN)) as pool:
            results = pool.map(work, jobs, chunksize=1)
    else:
        results = [work(j) for j in jobs]
    agg = aggregate(results, opts)
    import filterpy
    meta = {
        "scenario": scen_name or opts.scenario, "scenario_arg": opts.scenario,
        "seeds": opts.seeds, "date": started, "git": git,
        "command": "python3 bench/ekf_compare.py " + " ".join(sys.argv[1:]),
        "versions": {"python": sys.version.split()[0], "numpy": np.__version__,
                     "scipy": scipy.__version__, "filterpy": filterpy.__version__},
        "grid": {"R": list(R_GRID), "R_paper": R_PAPER, "Q": list(Q_GRID), "P0": list(P0_GRID),
                 "only": [list(o) for o in opts.only] if opts.only else None,
                 "ukf_alphas": list(ALPHAS) if opts.ukf else None},
        "definitions": {
            "rms_windows": "50 <= t <= 500 s and 0 <= t < 50 s of plant time",
            "failure_ekf": f"non-finite estimate or P, or |T^ - T| > {opts.diverged_k} K after 50 s",
            "failure_cstrctl": "a seed with at least one filter_failed sample",
            "r_true": "mean over samples 1..N of (y - x2)^2, dimensionless",
            "r_state_dependent": {"I": "(0.1 (x^2 + psi))^2",
                                  "II": f"max((0.1 * {opts.sigma_ii} * x^2)^2, "
                                        f"({opts.r_floor_k} K / T0)^2)"},
            "expm": opts.expm},
        "self_check": checks,
        "seconds": {"sim": sim_s, "total": None,
                    "filters_worker_wall": sum(r["filter_seconds"] for r in results),
                    "filters_cpu": sum(r["filter_cpu_seconds"] for r in results)},
    }
    meta["seconds"]["total"] = time.time() - t_start
    os.makedirs(opts.out, exist_ok=True)
    with open(os.path.join(opts.out, "summary.json"), "w") as fh:
        json.dump(jsonable({"meta": meta, "cases": agg}), fh, indent=1)
    print_tables(agg, opts, meta)
    print(f"\n{len(jobs)} runs × {len(results[0]['runs'])} settings in "
          f"{meta['seconds']['total']:.0f} s ({opts.jobs} jobs); {opts.out}/summary.json")


if __name__ == "__main__":
    main()
