// The live trend page: a `reset` event brings the server's ring (the last ten minutes), each
// `points` event the buckets closed since, and now and then the status fields. The values
// plotted last are also written to the chart container's data-* attributes, for tests and
// scripts that read the DOM.
"use strict";
(function () {
  const WINDOW_MS = 600000;
  const C = { t: 0, meas: 1, hat: 2, sp: 3, u: 4, sign: 5, misses: 6 };
  const box = document.getElementById("trend");
  let rows = [];
  let charts = null;
  let dirty = false;

  function take(points) {
    for (const p of points) {
      if (rows.length === 0 || p[C.t] > rows[rows.length - 1][C.t]) rows.push(p);
    }
    if (rows.length === 0) return;
    const oldest = rows[rows.length - 1][C.t] - WINDOW_MS;
    let cut = 0;
    while (cut < rows.length && rows[cut][C.t] <= oldest) cut++;
    if (cut > 0) rows.splice(0, cut);
    dirty = true;
  }

  function lastOf(col) {
    for (let i = rows.length - 1; i >= 0; i--) {
      if (rows[i][col] !== null) return rows[i][col];
    }
    return null;
  }

  function mark() {
    const d = box.dataset;
    d.points = String(rows.length);
    d.updates = String(Number(d.updates) + 1);
    const show = (v) => (v === null ? "" : String(v));
    d.lastTime = rows.length ? String(rows[rows.length - 1][C.t]) : "";
    d.lastT = show(lastOf(C.meas));
    d.lastTHat = show(lastOf(C.hat));
    d.lastU = show(lastOf(C.u));
    d.lastSetpoint = show(lastOf(C.sp));
    d.lastBetaSign = show(lastOf(C.sign));
    d.misses = String(rows.reduce((n, r) => n + r[C.misses], 0));
  }

  function series(cols) {
    return rows.map((r) => [new Date(r[C.t])].concat(cols.map((c) => r[c])));
  }

  function make() {
    const common = { legend: "always", labelsSeparateLines: false, axisLabelWidth: 70,
      connectSeparatedPoints: false, animatedZooms: false };
    const t = new Dygraph(document.getElementById("chart-t"), series([C.meas, C.hat, C.sp]),
      Object.assign({}, common, {
        labels: ["time", "T measured", "T̂", "set point"],
        colors: ["#90a4ae", "#d84315", "#2e7d32"],
        series: { "T measured": { strokeWidth: 0, drawPoints: true, pointSize: 1.5 },
          "set point": { stepPlot: true, strokePattern: [6, 3] } },
        ylabel: "K",
      }));
    const u = new Dygraph(document.getElementById("chart-u"), series([C.u]),
      Object.assign({}, common, {
        labels: ["time", "U"], colors: ["#1565c0"], stepPlot: true, fillGraph: true,
        ylabel: "cal/(cm² s K)",
      }));
    const b = new Dygraph(document.getElementById("chart-b"), series([C.sign, C.misses]),
      Object.assign({}, common, {
        labels: ["time", "sign of β", "misses"], colors: ["#6a1b9a", "#c62828"], stepPlot: true,
        series: { misses: { axis: "y2", fillGraph: true } },
        axes: { y: { valueRange: [-1.2, 1.2] }, y2: { independentTicks: true } },
      }));
    return { t, u, b };
  }

  function draw() {
    if (!dirty || rows.length === 0) return;
    dirty = false;
    if (charts === null) {
      charts = make();
      return;
    }
    charts.t.updateOptions({ file: series([C.meas, C.hat, C.sp]) });
    charts.u.updateOptions({ file: series([C.u]) });
    charts.b.updateOptions({ file: series([C.sign, C.misses]) });
  }

  function num(v, digits, unit) {
    if (v === null || v === undefined) return "—";
    const s = Math.abs(v) !== 0 && (Math.abs(v) < 1e-2 || Math.abs(v) >= 1e5)
      ? v.toExponential(digits) : v.toFixed(digits);
    return unit ? s + " " + unit : s;
  }

  function duration(s) {
    const h = Math.floor(s / 3600), m = Math.floor((s % 3600) / 60), r = Math.floor(s % 60);
    return (h ? h + " h " : "") + (h || m ? m + " min " : "") + r + " s";
  }

  function rowsOf(s) {
    const out = [];
    // Where U comes from, the strongest first, as `cstrctl ctl status` says it.
    const parts = [];
    if (s.tripped) parts.push("TRIPPED (maximum cooling until acknowledged once clear)");
    if (s.fail_safe_reasons.length) parts.push("FAIL-SAFE (" + s.fail_safe_reasons.join(", ") + ")");
    if (s.manual_u_cal_cm2_s_k !== null) parts.push("MANUAL (U " + num(s.manual_u_cal_cm2_s_k, 3) + ")");
    out.push(["mode", parts.length ? parts.join(", ") : "auto", s.mode === "fail-safe" || s.tripped]);
    if (s.tripped) {
      const t = s.time_to_extinction_s;
      out.push(["time to act", t === null || t === undefined
        ? "the model does not reach the point of no return within 1 h at the trip's U"
        : t <= 0 ? "none: past the point of no return, no U in range re-ignites the reactor"
          : duration(t) + " of plant time at the trip's U before the point of no return", true]);
    }
    out.push(["control", s.control_mode]);
    out.push(["T measured", num(s.temperature_measured_k, 2, "K") +
      (s.plant_time_s === null ? "" : " at plant time " + num(s.plant_time_s, 1, "s"))]);
    out.push(["T̂", num(s.temperature_hat_k, 2, "K")]);
    out.push(["ĉ", num(s.c_hat_mol_cm3, 4, "mol/cm³")]);
    for (const p of s.params) out.push([p.name + "̂", num(p.value, 4)]);
    out.push(["U in force", num(s.u_cal_cm2_s_k, 3, "cal/(cm² s K)") +
      (s.manual_u_cal_cm2_s_k === null ? "" : " (manual)")]);
    out.push(["β", num(s.beta, 3)]);
    const sp = s.setpoint;
    out.push(["set point", "T^d " + num(sp.current_k, 2, "K") +
      (sp.ramp_k_per_min ? ", ramp " + num(sp.ramp_k_per_min, 2, "K/min") + " to " +
        num(sp.target_k, 2, "K") : "")]);
    const f = s.filter;
    const nis = f.nis_window_mean !== null ? "NIS window " + num(f.nis_window_mean, 2)
      : f.consistency_monitor ? "NIS window filling" : "no consistency monitor";
    out.push(["filter", nis + ", " + f.inflations +
      " inflations, " + f.failures + " failures, " + f.gate_restarts + " gate restarts",
      f.failures > 0]);
    out.push(["deadline misses", s.deadline_misses + " total, " + s.deadline_misses_last_minute +
      " in the last minute", s.deadline_misses_last_minute > 0]);
    out.push(["samples", s.samples_ok + " ok, " + s.samples_rejected + " rejected"]);
    out.push(["alarms", s.alarms.length ? s.alarms.map((a) => a.name + " " + a.state).join(", ")
      : "none standing", s.alarms.length > 0]);
    const a = s.actuator;
    if (a) {
      out.push(["actuator", a.agrees ? "read-back agrees with the commands"
        : "read-back disagrees (" + (a.last || "?") + "); estimate on the " +
          a.estimate_integrates + " U" + (a.other_temperature_hat_k === null ? ""
            : ", other T̂ " + num(a.other_temperature_hat_k, 2, "K")), !a.agrees]);
    }
    out.push(["uptime", duration(s.uptime_s) + ", " + s.ticks + " ticks"]);
    out.push(["recorder", s.recorder.enabled ? "recording to " + s.recorder.dir + ", " +
      s.recorder.events_lost + " events lost" : "off", s.recorder.events_lost > 0]);
    return out;
  }

  function setStatus(s) {
    if (!s) return;
    const tb = document.querySelector("#status tbody");
    const trs = rowsOf(s).map(([k, v, bad]) => {
      const tr = document.createElement("tr");
      const a = document.createElement("td");
      const b = document.createElement("td");
      a.textContent = k;
      b.textContent = v;
      if (bad) b.className = "bad";
      tr.append(a, b);
      return tr;
    });
    tb.replaceChildren(...trs);
    const m = document.getElementById("mode");
    m.textContent = s.tripped ? "tripped" : s.mode;
    m.className = "mode " + (s.tripped ? "tripped" : s.mode);
    box.dataset.mode = s.mode;
  }

  function state(st) {
    box.dataset.state = st;
    document.getElementById("conn").textContent = st;
  }

  // `?events=N`: close the stream after N updates and say so (data-state="done"). For a
  // headless browser's --dump-dom, whose virtual time stands still while a stream is open.
  const limit = Number(new URLSearchParams(location.search).get("events")) || 0;
  const es = new EventSource("trend/events");
  function counted() {
    if (limit > 0 && Number(box.dataset.updates) >= limit) {
      es.close();
      draw();
      state("done");
    }
  }
  es.addEventListener("reset", (e) => {
    const d = JSON.parse(e.data);
    rows = [];
    take(d.points);
    setStatus(d.status);
    box.dataset.resets = String(Number(box.dataset.resets) + 1);
    mark();
    state("live");
    draw();
    counted();
  });
  es.addEventListener("points", (e) => {
    const d = JSON.parse(e.data);
    take(d.points);
    setStatus(d.status);
    mark();
    counted();
  });
  es.onerror = () => state(es.readyState === EventSource.CLOSED ? "closed" : "reconnecting");
  // Redrawn twice a second, not per event: ten events a second of three charts would cost the
  // browser more than the page is worth.
  setInterval(draw, 500);
})();
