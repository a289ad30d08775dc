// rths monitor page: polls /api/state every 30 ms, draws with uPlot (vendored, see LICENSE.uPlot).
"use strict";
(function () {
  const token = window.RTHS_TOKEN;
  const hdr = { "X-RTHS-Token": token };
  const $ = (id) => document.getElementById(id);
  const W = () => Math.max(380, Math.floor(($("p_track").parentElement.clientWidth || 440) - 14));
  const plots = {};
  function plot(id, labels, opts) {
    const series = [{}].concat(labels.map((l, i) => Object.assign({ label: l, stroke: ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e"][i % 5], width: 1.2 }, (opts && opts.series && opts.series[i]) || {})));
    const o = Object.assign({ width: W(), height: 170, series: series, legend: { live: false },
      scales: { x: { time: false } }, axes: [{}, { size: 60 }] }, opts ? opts.extra : {});
    plots[id] = new uPlot(o, [[]].concat(labels.map(() => [])), $(id));
  }
  plot("p_track", ["target", "measured"]);
  plot("p_err", ["error"]);
  plot("p_valve", ["valve V", "force N"], { series: [{}, { scale: "N" }],
    extra: { axes: [{}, { size: 50 }, { scale: "N", side: 1, size: 70, grid: { show: false } }] } });
  plot("p_osi", ["θ norm", "cov trace", "delay ms", "healthy"], { extra: { scales: { x: { time: false }, y: { distr: 3 } } } });
  plot("p_time", ["compute", "lateness"]);
  plot("p_floors", ["floor 1", "floor 2", "floor 3", "floor 4", "floor 5"]);
  // the phase plane (seed Fig. 6: measured against target) is a scatter: uPlot's mode 2, x per series
  plots.p_phase = new uPlot({ mode: 2, width: W(), height: 170, legend: { live: false },
    scales: { x: { time: false, auto: true }, y: { auto: true } }, axes: [{}, { size: 60 }],
    series: [{}, { label: "measured vs target", stroke: "#d62728", fill: "#d62728",
      points: { show: false }, paths: uPlot.paths.points() }] }, [null, [[], []]], $("p_phase"));

  function fmt(v, d) { return (v === null || v === undefined || Number.isNaN(v)) ? "–" : (typeof v === "number" ? v.toFixed(d === undefined ? 3 : d) : String(v)); }
  function rows(el, obj) { el.innerHTML = Object.entries(obj).map(([k, v]) => `<tr><td>${k}</td><td class="v">${v}</td></tr>`).join(""); }
  const RIG = { 0: "OFF", 1: "ARMED", 2: "RUNNING", 3: "FAULT" };

  let mode = null, lastSeq = -1, updates = 0, t0 = performance.now(), busy = false, sliderT = null;
  let buf = {}, fbuf = {}, runId = null;  // fbuf: the floors (hybrid tests)
  const draws = [];  // times of the draws of the last 2 s (the rate shown)
  const gaps = [];   // intervals between draws (ms), for window.rthsStats()
  const drawMs = []; // time one draw takes (ms)
  const fetchMs = []; // time one poll takes (ms)
  const med = (a) => a.length ? a.slice().sort((x, y) => x - y)[Math.floor(a.length / 2)] : null;
  window.rthsStats = () => {
    const g = gaps.filter((x) => x < 1000).sort((a, b) => a - b);  // gaps of 1 s and more: no test publishing
    return { draws: updates, median_interval_ms: g.length ? g[Math.floor(g.length / 2)] : null,
             p90_interval_ms: g.length ? g[Math.floor(0.9 * g.length)] : null,
             median_draw_ms: med(drawMs), median_poll_ms: med(fetchMs), polls: fetchMs.length,
             visibility: document.visibilityState };
  };
  // live: the server sends the samples after the last one the page has; the page keeps 10 s of them
  function merge(d) {
    if (mode !== "live" || d.run_id !== runId) { buf = {}; fbuf = {}; runId = d.run_id; }
    for (const [k, v] of Object.entries(d.series)) buf[k] = (buf[k] || []).concat(v);
    if (d.floors) { fbuf.t_s = (fbuf.t_s || []).concat(d.floors.t_s); fbuf.floors_m = (fbuf.floors_m || []).concat(d.floors.floors_m); }
    const t = buf.t_s || [];
    if (t.length) {
      const cut = t[t.length - 1] - 10.0;
      let i = 0; while (i < t.length && t[i] < cut) i++;
      if (i) for (const k of Object.keys(buf)) buf[k] = buf[k].slice(i);
      const ft = fbuf.t_s || [];
      let j = 0; while (j < ft.length && ft[j] < cut) j++;
      if (j) { fbuf.t_s = ft.slice(j); fbuf.floors_m = fbuf.floors_m.slice(j); }
    }
  }
  function draw(d) {
    merge(d);
    const s = buf, n = d.numbers, snap = d.snapshot || {};
    const st = snap.state || "waiting for a controller"; $("state").textContent = st; $("state").className = st;
    $("title").textContent = (snap.test || "") + (snap.clock ? " · " + snap.clock : "");
    $("rig").textContent = RIG[snap.rig_state] || snap.rig_state; $("cycle").textContent = snap.cycle || 0;
    $("seq").textContent = d.seq;
    const t = s.t_s || [];
    const safe = (a) => (a || t.map(() => null));
    const mm = (a) => safe(a).map((v) => v === null ? null : 1e3 * v);  // displacements are plotted in mm
    plots.p_track.setData([t, mm(s.target_m), mm(s.measured_m)]);
    plots.p_err.setData([t, mm(s.error_m)]);
    plots.p_valve.setData([t, safe(s.valve_v), safe(s.force_n)]);
    plots.p_osi.setData([t, safe(s.osi_theta_norm), safe(s.osi_cov_trace), safe(s.osi_est_delay_s).map((v) => v === null ? null : 1e3 * v), safe(s.osi_healthy)]);
    plots.p_time.setData([t, safe(s.compute_us), safe(s.lateness_us)]);
    const hyb = fbuf.t_s && fbuf.t_s.length;
    $("hybrid1").style.display = hyb ? "" : "none";
    if (hyb) {
      const ft = fbuf.t_s, fm = fbuf.floors_m, nf = fm[0].length;
      plots.p_floors.setData([ft].concat([0, 1, 2, 3, 4].map((j) => j < nf ? fm.map((r) => 1e3 * r[j]) : ft.map(() => null))));
    }
    const recent = Math.max(0, t.length - 200);  // the last 2 s at 100 Hz
    plots.p_phase.setData([null, [mm(s.target_m).slice(recent), mm(s.measured_m).slice(recent)]]);
    const late = (snap.indications || {}).late || 0;
    rows($("numbers"), {
      "J1 (window, ms)": fmt(n.J1_window_ms, 2), "J2 running (%)": fmt(n.J2_running_pct, 2),
      "period error p99 (µs)": fmt(n.period_error_p99_us, 1), "compute p50 (µs)": fmt(n.compute_p50_us, 1),
      "late cycles": late, "stalls": fmt(snap.stalls, 0), "missed cycles": fmt(snap.missed_cycles, 0),
      "OSI healthy": s.osi_healthy && s.osi_healthy.length ? fmt(s.osi_healthy[s.osi_healthy.length - 1], 0) : "–",
      "final state": snap.final_state || "–", "abort reason": snap.abort_reason || "–" });
    const fr = Object.assign({}, snap.classes || {});
    if (snap.lost_frames !== undefined) fr["lost frames"] = snap.lost_frames;
    Object.entries(snap.indications || {}).forEach(([k, v]) => { fr["indication " + k] = v; });
    if (snap.publisher) fr["monitor updates dropped"] = snap.publisher.dropped;
    rows($("frames"), fr);
  }
  async function poll() {
    if (busy) return; busy = true;
    try {
      const last = buf.t_s && buf.t_s.length ? buf.t_s[buf.t_s.length - 1] : null;
      const url = "/api/state" + (mode === "run" ? (sliderT !== null ? "?t=" + sliderT : "")
        : (last !== null ? "?after=" + last + "&run=" + runId : ""));
      const f0 = performance.now();
      const r = await fetch(url, { headers: hdr, cache: "no-store" });
      fetchMs.push(performance.now() - f0); if (fetchMs.length > 2000) fetchMs.shift();
      if (r.ok) {
        const d = await r.json();
        if (mode === null) {
          mode = d.mode;
          if (mode === "run") { $("stop").disabled = true; $("stop").title = "a finished run"; $("replay").className = "";
            $("slider").max = d.duration_s; $("slider").value = d.duration_s; }
        }
        if (mode === "run") $("tnow").textContent = fmt(d.t_s, 2);
        const now = performance.now();
        if (d.seq !== lastSeq || mode === "run") {
          if (draws.length) { gaps.push(now - draws[draws.length - 1]); if (gaps.length > 5000) gaps.shift(); }
          lastSeq = d.seq; updates++; draws.push(now);
          const a = performance.now(); draw(d); drawMs.push(performance.now() - a); if (drawMs.length > 2000) drawMs.shift();
        }
        while (draws.length && draws[0] < now - 2000) draws.shift();
        $("rate").textContent = (draws.length / Math.min(2, (now - t0) / 1000)).toFixed(1);  // over the last 2 s
      }
    } catch (e) { /* the monitor restarted or the page is closing: try again next tick */ }
    busy = false;
  }
  $("slider").addEventListener("input", (e) => { sliderT = e.target.value; poll(); });
  $("stop").addEventListener("click", async () => {
    const r = await fetch("/api/stop", { method: "POST", headers: hdr });
    const d = await r.json().catch(() => ({}));
    $("stopmsg").textContent = d.stop ? "STOP sent: ramping out" : ("STOP refused: " + (d.why || r.status));
    if (d.stop) $("stop").disabled = true;
  });
  // one poll at a time, the next one as soon as this one is drawn but not sooner than 30 ms after the
  // last start (faster than the 25 Hz publishes, so each one is seen); no timer queue piles up
  async function pollLoop() {
    for (;;) {
      const start = performance.now();
      await poll();
      await new Promise((ok) => setTimeout(ok, Math.max(0, 30 - (performance.now() - start))));
    }
  }
  pollLoop();
})();
