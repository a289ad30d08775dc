// rths monitor page. A live test arrives as a stream (/api/stream, server-sent events: each event the
// samples after the page's last one); a finished run is read from /api/state?t= when the slider moves.
// Drawing is apart from receiving: every event is merged at once (cheap), and the plots are redrawn once
// per animation frame from the newest data, so a slow draw skips snapshots instead of queueing them.
// uPlot is vendored (see LICENSE.uPlot).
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
  // text that did not change is not written: no style and layout work for the browser
  function text(el, v) { v = String(v); if (el.textContent !== v) el.textContent = v; }
  const cells = new Map();  // table element -> {keys, value cells}
  function rows(el, obj) {
    const keys = Object.keys(obj), have = cells.get(el);
    if (!have || have.keys.join("\u0000") !== keys.join("\u0000")) {
      el.innerHTML = keys.map((k) => `<tr><td>${k}</td><td class="v"></td></tr>`).join("");
      cells.set(el, { keys: keys, tds: Array.from(el.querySelectorAll("td.v")) });
    }
    const tds = cells.get(el).tds;
    keys.forEach((k, i) => text(tds[i], obj[k]));
  }
  const RIG = { 0: "OFF", 1: "ARMED", 2: "RUNNING", 3: "FAULT" };

  let mode = null, runId = null, latest = null, dirty = false, drawnSeq = -1, sliderT = null, stream = null;
  let received = 0, updates = 0;
  let buf = {}, fbuf = {};  // the last 10 s of samples; fbuf: the floors (hybrid tests)
  const draws = [];   // times of the draws of the last 2 s (the rate shown)
  const gaps = [];    // intervals between updates drawn (ms), for window.rthsStats()
  const drawMs = [];  // script time of one draw (ms)
  const med = (a) => a.length ? a.slice().sort((x, y) => x - y)[Math.floor(a.length / 2)] : null;
  // an update: a snapshot of the server (its seq) newly drawn into the header, the numbers and the plots
  window.rthsStats = () => {
    const g = gaps.filter((x) => x < 1000).sort((a, b) => a - b);  // gaps of 1 s and more: no test publishing
    return { draws: updates, received: received, last_seq: latest ? latest.seq : null, drawn_seq: drawnSeq,
             median_interval_ms: g.length ? g[Math.floor(g.length / 2)] : null,
             p90_interval_ms: g.length ? g[Math.floor(0.9 * g.length)] : null,
             median_draw_ms: med(drawMs), transport: stream ? "stream" : "poll", run_id: runId,
             window_t_s: buf.t_s && buf.t_s.length ? [buf.t_s[0], buf.t_s[buf.t_s.length - 1]] : null,
             visibility: document.visibilityState };
  };
  // live: each event has the samples after the last one the page has; the page keeps 10 s of them
  function merge(d) {
    if (mode !== "live" || d.run_id !== runId) { buf = {}; fbuf = {}; runId = d.run_id; }
    const have = buf.t_s && buf.t_s.length ? buf.t_s[buf.t_s.length - 1] : -Infinity;
    const nt = d.series.t_s || [];
    let skip = 0; while (skip < nt.length && nt[skip] <= have) skip++;  // a reconnected stream's overlap
    for (const [k, v] of Object.entries(d.series)) buf[k] = (buf[k] || []).concat(skip ? v.slice(skip) : v);
    if (d.floors) {
      const fh = fbuf.t_s && fbuf.t_s.length ? fbuf.t_s[fbuf.t_s.length - 1] : -Infinity;
      d.floors.t_s.forEach((tf, i) => { if (tf > fh) { (fbuf.t_s = fbuf.t_s || []).push(tf); (fbuf.floors_m = fbuf.floors_m || []).push(d.floors.floors_m[i]); } });
    }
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
  function take(d) {
    if (mode === null) {
      mode = d.mode;
      if (mode === "run") { $("stop").disabled = true; $("stop").title = "a finished run"; $("replay").className = "";
        $("slider").max = d.duration_s; $("slider").value = d.duration_s; }
    }
    merge(d); latest = d; received++; dirty = true;
  }
  function draw(d) {
    const s = buf, n = d.numbers, snap = d.snapshot || {};
    const st = snap.state || "waiting for a controller";
    text($("state"), st); if ($("state").className !== st) $("state").className = st;
    text($("title"), (snap.test || "") + (snap.clock ? " · " + snap.clock : ""));
    text($("rig"), RIG[snap.rig_state] || snap.rig_state); text($("cycle"), snap.cycle || 0);
    text($("seq"), d.seq);
    if (mode === "run") text($("tnow"), fmt(d.t_s, 2));
    const t = s.t_s || [];
    const safe = (a) => (a || t.map(() => null));
    const mm = (a) => safe(a).map((v) => v === null ? null : 1e3 * v);  // displacements are plotted in mm
    const target = mm(s.target_m), measured = mm(s.measured_m);
    plots.p_track.setData([t, target, measured]);
    plots.p_err.setData([t, mm(s.error_m)]);
    plots.p_valve.setData([t, safe(s.valve_v), safe(s.force_n)]);
    plots.p_osi.setData([t, safe(s.osi_theta_norm), safe(s.osi_cov_trace), safe(s.osi_est_delay_s).map((v) => v === null ? null : 1e3 * v), safe(s.osi_healthy)]);
    plots.p_time.setData([t, safe(s.compute_us), safe(s.lateness_us)]);
    const hyb = fbuf.t_s && fbuf.t_s.length;
    const show = hyb ? "" : "none"; if ($("hybrid1").style.display !== show) $("hybrid1").style.display = show;
    if (hyb) {
      const ft = fbuf.t_s, fm = fbuf.floors_m, nf = fm[0].length;
      plots.p_floors.setData([ft].concat([0, 1, 2, 3, 4].map((j) => j < nf ? fm.map((r) => 1e3 * r[j]) : ft.map(() => null))));
    }
    const recent = Math.max(0, t.length - 200);  // the last 2 s at 100 Hz
    plots.p_phase.setData([null, [target.slice(recent), measured.slice(recent)]]);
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
  // one draw per animation frame at most, of the newest data (a hidden page draws nothing)
  function frame() {
    const now = performance.now();
    if (dirty) {
      dirty = false;
      const a = performance.now(); draw(latest); drawMs.push(performance.now() - a); if (drawMs.length > 2000) drawMs.shift();
      if (latest.seq !== drawnSeq) {
        if (draws.length) { gaps.push(now - draws[draws.length - 1]); if (gaps.length > 5000) gaps.shift(); }
        drawnSeq = latest.seq; updates++; draws.push(now);
      }
    }
    while (draws.length && draws[0] < now - 2000) draws.shift();
    text($("rate"), (draws.length / 2).toFixed(1));  // over the last 2 s
    requestAnimationFrame(frame);
  }
  async function fetchState(query) {
    const r = await fetch("/api/state" + query, { headers: hdr, cache: "no-store" });
    if (!r.ok) throw new Error("HTTP " + r.status);
    take(await r.json());
  }
  // the stream resumes after the page's last sample when it reconnects (a monitor busy or restarted)
  function openStream() {
    const last = buf.t_s && buf.t_s.length ? buf.t_s[buf.t_s.length - 1] : null;
    const q = "?token=" + encodeURIComponent(token) + (last !== null ? "&after=" + last + "&run=" + runId : "");
    stream = new EventSource("/api/stream" + q);
    stream.onmessage = (e) => { try { take(JSON.parse(e.data)); } catch (err) { /* a torn event: the next has it all */ } };
    stream.onerror = () => { stream.close(); stream = null; setTimeout(openStream, 1000); };
  }
  async function start() {
    for (;;) {
      try { await fetchState(""); break; } catch (e) { await new Promise((ok) => setTimeout(ok, 1000)); }
    }
    if (mode === "live") openStream();
  }
  $("slider").addEventListener("input", (e) => { sliderT = e.target.value; fetchState("?t=" + sliderT).catch(() => {}); });
  $("stop").addEventListener("click", async () => {
    const r = await fetch("/api/stop", { method: "POST", headers: hdr });
    const d = await r.json().catch(() => ({}));
    $("stopmsg").textContent = d.stop ? "STOP sent: ramping out" : ("STOP refused: " + (d.why || r.status));
    if (d.stop) $("stop").disabled = true;
  });
  requestAnimationFrame(frame);
  start();
})();
