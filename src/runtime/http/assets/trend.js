// The live trend page: a `reset` event brings the server's ring (the last ten minutes), each
// `points` event the buckets closed since, and now and then the status fields. T̂ and the set
// point have a chart of their own, on their own scale; the measurements (optional) another.
// The values plotted last are also written to the chart container's data-* attributes, and
// each chart's drawn layout (plot area, ranges, ticks) to its own, for tests and scripts that
// read the DOM.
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

  function series(cols, scale) {
    const k = scale || 1;
    return rows.map((r) => [new Date(r[C.t])].concat(
      cols.map((c) => (r[c] === null ? null : r[c] * k))));
  }

  // The extent of `cols` over the rows (nulls left out); null when there is none.
  function extent(cols, scale) {
    let lo = Infinity, hi = -Infinity;
    for (const r of rows) {
      for (const c of cols) {
        if (r[c] !== null) {
          lo = Math.min(lo, r[c] * (scale || 1));
          hi = Math.max(hi, r[c] * (scale || 1));
        }
      }
    }
    return lo <= hi ? [lo, hi] : null;
  }

  // [lo, hi] padded by a tenth of its span each side, and at least `minSpan` wide.
  function padded(e, minSpan) {
    if (e === null) return null;
    const mid = (e[0] + e[1]) / 2;
    const half = Math.max((e[1] - e[0]) * 0.6, minSpan / 2);
    return [mid - half, mid + half];
  }

  // Ticks at a step of 1, 2, 2.5 or 5 × 10^k, about one per 24 px (at least four), labelled
  // with the digits the step needs: the default ticker gave U two ticks.
  function niceTicks(min, max, pixels) {
    const want = Math.max(5, Math.floor(pixels / 24));
    const raw = (max - min) / want;
    if (!(raw > 0) || !isFinite(raw)) return [{ v: min, label: String(min) }];
    const mag = Math.pow(10, Math.floor(Math.log10(raw)));
    const m = [1, 2, 2.5, 5, 10].find((f) => f * mag >= raw);
    const step = m * mag;
    const digits = Math.max(0, -Math.floor(Math.log10(step) + 1e-9) + (m === 2.5 ? 1 : 0));
    const out = [];
    for (let v = Math.ceil(min / step - 1e-9) * step; v <= max + step * 1e-9; v += step) {
      const x = Math.abs(v) < step * 1e-9 ? 0 : v;
      out.push({ v: x, label: x.toFixed(digits) });
    }
    return out;
  }

  // The sign of β has three values: each its own tick, labelled.
  const SIGN_TICKS = [{ v: -1, label: "−" }, { v: 0, label: "0" }, { v: 1, label: "+" }];

  // What each chart plots: its container, columns, scale, and the y range it takes.
  const SPEC = {
    t: { el: "chart-t", cols: [C.hat, C.sp], labels: ["T̂", "set point"],
      colors: ["#d84315", "#2e7d32"], ylabel: "K",
      // T̂ and T^d only: the measurements' ±50 K noise would make their 1–10 K a few pixels.
      range: () => padded(extent([C.hat, C.sp]), 2) },
    y: { el: "chart-y", cols: [C.meas, C.hat], labels: ["T measured", "T̂"],
      colors: ["#90a4ae", "#d84315"], ylabel: "K",
      range: () => padded(extent([C.meas, C.hat]), 2) },
    u: { el: "chart-u", cols: [C.u], scale: 1000, labels: ["U"], colors: ["#1565c0"],
      ylabel: "10⁻³", step: true, fill: true,
      range: () => { const e = extent([C.u], 1000); return e && padded([Math.min(0, e[0]), e[1]], 0.1); } },
    b: { el: "chart-b", cols: [C.sign], labels: ["sign of β"], colors: ["#6a1b9a"],
      ylabel: "β", step: true, range: () => [-1.5, 1.5], ticks: () => SIGN_TICKS },
    m: { el: "chart-m", cols: [C.misses], labels: ["misses"], colors: ["#c62828"],
      ylabel: "n", step: true, fill: true,
      range: () => { const e = extent([C.misses]); return [0, Math.max(1, e ? e[1] : 0) * 1.15]; } },
  };

  // The measurements' chart is optional: `?measured=0` starts it hidden.
  const params = new URLSearchParams(location.search);
  const toggle = document.getElementById("show-measured");
  toggle.checked = params.get("measured") !== "0";

  function shown(k) {
    return k !== "y" || toggle.checked;
  }

  // Every chart shows the same ten minutes, to the newest point, in a plot area of the same
  // left edge and width (the same y-label and tick-label widths, no second axis): the same
  // instant is at the same x in all of them.
  function window_() {
    const last = rows[rows.length - 1][C.t];
    return [last - WINDOW_MS, last];
  }

  // The y ticks each chart drew last.
  const drawnTicks = {};

  function options(k) {
    const sp = SPEC[k];
    const o = {
      file: series(sp.cols, sp.scale),
      labels: ["time"].concat(sp.labels),
      colors: sp.colors,
      legend: "always", labelsSeparateLines: false, animatedZooms: false,
      connectSeparatedPoints: false, ylabel: sp.ylabel, yLabelWidth: 18, rightGap: 12,
      dateWindow: window_(), valueRange: sp.range(), stepPlot: !!sp.step, fillGraph: !!sp.fill,
      axes: { y: { axisLabelWidth: 56, pixelsPerLabel: 24,
        ticker: (min, max, pixels) => {
          drawnTicks[k] = sp.ticks ? sp.ticks() : niceTicks(min, max, pixels);
          return drawnTicks[k];
        } },
        x: { axisLabelWidth: 60 } },
      drawCallback: (g) => layout(k, g),
    };
    if (k === "t") o.series = { "set point": { stepPlot: true, strokePattern: [6, 3] } };
    if (k === "y") o.series = { "T measured": { strokeWidth: 0, drawPoints: true, pointSize: 1.5 } };
    return o;
  }

  // The drawn layout on each chart's container, for tests and scripts that read the DOM:
  // the plot area (x, width, px), the time and value shown, the x of the newest point, the
  // y ticks' labels and the series.
  function layout(k, g) {
    const d = document.getElementById(SPEC[k].el).dataset;
    const a = g.getArea();
    const x = g.xAxisRange(), y = g.yAxisRange();
    const r = SPEC[k].range();
    const ticks = drawnTicks[k] || [];
    d.plotX = String(a.x);
    d.plotW = String(a.w);
    d.xFrom = String(x[0]);
    d.xTo = String(x[1]);
    d.yFrom = String(y[0]);
    d.yTo = String(y[1]);
    d.yTicks = ticks.map((t) => t.label).join(" ");
    d.xOfLast = rows.length ? String(g.toDomXCoord(rows[rows.length - 1][C.t])) : "";
    d.shown = String(shown(k));
    d.range = r ? r.join(" ") : "";
    d.series = g.getLabels().slice(1).join("|");
  }

  function create(k) {
    const o = options(k);
    return new Dygraph(document.getElementById(SPEC[k].el), o.file, o);
  }

  function make() {
    const out = {};
    for (const k of Object.keys(SPEC)) {
      if (shown(k)) out[k] = create(k);
    }
    return out;
  }

  function draw() {
    if (!dirty || rows.length === 0) return;
    dirty = false;
    if (charts === null) {
      charts = make();
      return;
    }
    for (const k of Object.keys(SPEC)) {
      if (!shown(k)) continue;
      if (charts[k]) charts[k].updateOptions(options(k));
      else charts[k] = create(k);
    }
  }

  function showMeasured() {
    const on = toggle.checked;
    box.dataset.measured = on ? "shown" : "hidden";
    for (const el of document.querySelectorAll(".chart.measured")) el.hidden = !on;
    document.getElementById("chart-y").dataset.shown = String(on);
    // Drawn while hidden it would have no size: drawn again at its size now.
    if (on && charts && charts.y) charts.y.resize();
    dirty = true;
    draw();
  }
  toggle.addEventListener("change", showMeasured);
  showMeasured();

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
  const limit = Number(params.get("events")) || 0;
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
