// tanklab live HMI: faceplates and trends fed by server-sent events; writes go through /api/write.
"use strict";
const STALE_S = 3;
const $ = (id) => document.getElementById(id);
const fmt = (x, d = 2) => (x === undefined || x === null || Number.isNaN(x)) ? "–" : Number(x).toFixed(d);
let last = null;
// The token comes in the URL the dashboard printed (?token=...); it is kept for this tab only
// and taken out of the address bar, so that it is not left in the history or a screenshot.
const TOKEN = (() => {
  const url = new URL(window.location.href);
  const t = url.searchParams.get("token");
  if (t) {
    sessionStorage.setItem("tanklab-token", t);
    url.searchParams.delete("token");
    window.history.replaceState(null, "", url.pathname + url.search + url.hash);
  }
  return sessionStorage.getItem("tanklab-token") || "";
})();
const AUTH = TOKEN ? { Authorization: "Bearer " + TOKEN } : {};
const withToken = (path) => TOKEN ? `${path}?token=${encodeURIComponent(TOKEN)}` : path;
let trendKeys = [];
const series = { t: [], pv: [], sp: [], out1: [], out2: [], kp: [], ki: [], kd: [], ep: [] };
const MAX_POINTS = 3000;
const charts = {};

function episodeMarkers(u) {
  // vertical lines where the episode id changes
  const ctx = u.ctx, ep = series.ep, t = series.t;
  ctx.save(); ctx.strokeStyle = "#a371f7"; ctx.setLineDash([4, 4]); ctx.lineWidth = 1;
  for (let i = 1; i < ep.length; i++) {
    if (ep[i] !== ep[i - 1] && ep[i] > 0) {
      const x = Math.round(u.valToPos(t[i], "x", true));
      ctx.beginPath(); ctx.moveTo(x, u.bbox.top); ctx.lineTo(x, u.bbox.top + u.bbox.height); ctx.stroke();
    }
  }
  ctx.restore();
}

function makeChart(el, title, lines, yLabel) {
  const opts = {
    title, width: el.clientWidth - 10 || 800, height: 210,
    scales: { x: { time: false } },
    axes: [{ label: "plant time [s]", stroke: "#8b98a5", grid: { stroke: "#333" } },
           { label: yLabel, stroke: "#8b98a5", grid: { stroke: "#333" } }],
    series: [{}, ...lines.map(([label, stroke]) => ({ label, stroke, width: 1.5, points: { show: false } }))],
    hooks: { draw: [episodeMarkers] },
  };
  return new uPlot(opts, [[], ...lines.map(() => [])], el);
}

function initCharts() {
  charts.level = makeChart($("chart-level"), "level", [["PV [cm]", "#3fb950"], ["SP [cm]", "#f0c000"]], "cm");
  charts.out = makeChart($("chart-out"), "outputs", [["LIC-1 out [%]", "#58a6ff"], ["FIC-2 out (pump) [%]", "#db61a2"]], "%");
  charts.gains = makeChart($("chart-gains"), "level-loop gains", [["kp", "#3fb950"], ["ki×60 [1/min]", "#f0c000"], ["kd [s]", "#58a6ff"]], "");
}

function kFromHc(g, r, rate) { return [g, g * r / 60, g * rate * 60]; }

function push(v) {
  const t = v["plant.time_s"];
  if (t === undefined) return;
  const n = series.t.length;
  if (n && t <= series.t[n - 1]) {
    if (t < series.t[n - 1]) for (const k in series) series[k].length = 0; // PLC restarted
    else return;
  }
  const [kp, ki, kd] = kFromHc(v["loop1.gain"], v["loop1.reset"], v["loop1.rate"]);
  series.t.push(t); series.pv.push(v["loop1.pv"]); series.sp.push(v["loop1.wsp"]);
  series.out1.push(v["loop1.out"]); series.out2.push(v["loop2.out"]);
  series.kp.push(kp); series.ki.push(ki * 60); series.kd.push(kd); series.ep.push(v["lab.episode"] || 0);
  if (series.t.length > MAX_POINTS) for (const k in series) series[k].shift();
}

function redraw() {
  charts.level.setData([series.t, series.pv, series.sp]);
  charts.out.setData([series.t, series.out1, series.out2]);
  charts.gains.setData([series.t, series.kp, series.ki, series.kd]);
}

function bar(id, value, lo, hi) {
  const el = $(id); if (!el || value === undefined) return;
  const pct = Math.max(0, Math.min(100, 100 * (value - lo) / (hi - lo)));
  if (el.classList.contains("mark")) el.style.bottom = pct + "%"; else el.style.height = pct + "%";
}

function render(snap) {
  last = snap;
  const v = snap.values || {};
  const age = snap.age_s;
  const conn = $("conn");
  if (!snap.connected) { conn.className = "conn offline"; conn.textContent = "PLC offline" + (snap.error ? ": " + snap.error : ""); }
  else if (age !== null && age > STALE_S) { conn.className = "conn stale"; conn.textContent = `stale data (${fmt(age, 0)} s old)`; }
  else { conn.className = "conn online"; conn.textContent = "PLC online"; }
  document.body.classList.toggle("stale-values", !snap.connected || (age !== null && age > STALE_S));
  $("plant-time").textContent = fmt(v["plant.time_s"], 1);
  $("episode").textContent = fmt(v["lab.episode"], 0);
  $("fallbacks").textContent = fmt(v["lab.fallback_count"], 0);
  for (const n of [1, 2]) {
    const L = "loop" + n;
    $(L + "-pv").textContent = fmt(v[L + ".pv"], n === 1 ? 3 : 2);
    $(L + "-wsp").textContent = fmt(v[L + ".wsp"]);
    $(L + "-out").textContent = fmt(v[L + ".out"]);
    const auto = v[L + ".auto"] >= 0.5;
    const mode = $(L + "-mode"); mode.textContent = auto ? "AUTO" : "MAN"; mode.className = "mode " + (auto ? "auto" : "man");
    $(L + "-hc").textContent = `${fmt(v[L + ".gain"], 3)} / ${fmt(v[L + ".reset"], 3)} / ${fmt(v[L + ".rate"], 5)}`;
    const span = n === 1 ? 100 : 30;
    bar(`bar-${L}-pv`, v[L + ".pv"], 0, span); bar(`mark-${L}-sp`, v[L + ".wsp"], 0, span); bar(`bar-${L}-out`, v[L + ".out"], 0, 100);
  }
  const [kp, ki, kd] = kFromHc(v["loop1.gain"], v["loop1.reset"], v["loop1.rate"]);
  $("loop1-k").textContent = `${fmt(kp, 3)} / ${fmt(ki, 5)} / ${fmt(kd, 4)}`;
  $("plant-level").textContent = fmt(v["plant.level_cm"], 3);
  $("plant-outflow").textContent = fmt(v["plant.outflow_lpm"]);
  $("plant-pump").textContent = fmt(v["plant.pump_pct"]);
  $("plant-valve").textContent = fmt(v["plant.outflow_valve_pct"], 0);
  if (snap.connected) { push(v); redraw(); }
}

function message(text, ok) { const m = $("msg"); m.textContent = text; m.className = "msg " + (ok ? "ok" : "err"); }

async function write(body, what) {
  if (!window.confirm(`Write ${what} to the PLC?`)) { message("write cancelled", true); return; }
  try {
    const r = await fetch("/api/write", { method: "POST", headers: { "Content-Type": "application/json", ...AUTH }, body: JSON.stringify(body) });
    const j = await r.json();
    if (r.status === 401) { message("refused: " + j.error + " (open the dashboard with the URL it printed)", false); return; }
    if (j.ok) message("written: " + Object.entries(j.written).map(([k, x]) => `${k} = ${(+x).toPrecision(5)}`).join(", "), true);
    else message("refused: " + j.error, false);
  } catch (e) { message("write failed: " + e, false); }
}

function wire() {
  $("form-sp").addEventListener("submit", (e) => { e.preventDefault(); const sp = parseFloat($("in-sp").value);
    write({ values: { "loop1.wsp": sp } }, `SP = ${sp} cm`); });
  $("form-out").addEventListener("submit", (e) => { e.preventDefault(); const out = parseFloat($("in-out").value);
    write({ values: { "loop1.out": out } }, `output = ${out} %`); });
  $("btn-mode").addEventListener("click", () => { const auto = last && last.values["loop1.auto"] >= 0.5;
    write({ values: { "loop1.auto": auto ? 0 : 1 } }, auto ? "MANUAL mode" : "AUTO mode"); });
  $("form-gains").addEventListener("submit", (e) => { e.preventDefault();
    const g = { kp: parseFloat($("in-kp").value), ki: parseFloat($("in-ki").value), kd: parseFloat($("in-kd").value) };
    write({ gains: g }, `kp = ${g.kp}, ki = ${g.ki} 1/s, kd = ${g.kd} s`); });
}

async function start() {
  initCharts(); wire();
  const r = await fetch("/api/state", { headers: AUTH });
  const s = await r.json();
  if (!r.ok) { const c = $("conn"); c.className = "conn offline"; c.textContent = "not allowed: " + s.error; return; }
  if (s.read_only) {
    document.body.classList.add("read-only");
    for (const el of document.querySelectorAll(".control input, .control button")) el.disabled = true;
    message("read-only dashboard: writes are refused", true);
  }
  for (const row of s.history) {
    const v = { "plant.time_s": row[0], "loop1.pv": row[1], "loop1.wsp": row[2], "loop1.out": row[3], "loop2.out": row[4],
                "loop1.gain": row[5], "loop1.reset": row[6], "loop1.rate": row[7], "lab.episode": row[8] };
    push(v);
  }
  render(s);
  const es = new EventSource(withToken("/api/stream"));
  es.onmessage = (ev) => render(JSON.parse(ev.data));
  es.onerror = () => { const c = $("conn"); c.className = "conn offline"; c.textContent = "dashboard server unreachable"; };
  setInterval(() => { if (last && last.age_s !== null) { last.age_s += 1; } }, 1000);
  window.addEventListener("resize", () => { for (const c of Object.values(charts)) c.setSize({ width: c.root.parentElement.clientWidth - 10, height: 210 }); });
}
start();
