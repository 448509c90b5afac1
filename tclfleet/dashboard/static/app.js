// tclfleet dashboard: draws the frames the server pushes (live) or the timeline of a recorded run (replay).
// Everything comes from this page's own server (no CDN): uPlot is vendored under /static/vendor/.
"use strict";

const MAX_POINTS = 6000;          // points kept per curve in live mode (50 min at 2 frames/s)
const $ = (id) => document.getElementById(id);
// what the page costs to draw, read by benchmarks/bench_dashboard.py (messages taken, draws, ms per draw)
window.tclfleetPerf = { messages: 0, draws: 0, drawMs: [] };
const S = {                        // the page's state
  meta: null, frames: [], events: [], lastEvent: -1, windows: new Map(), verdicts: new Map(),
  charts: {}, replay: false, cursorT: null, playing: null, grid: null,
};

// ---------------------------------------------------------------- formatting
function fmt(x, digits = 1) { return (x === null || x === undefined || !isFinite(x)) ? "–" : Number(x).toFixed(digits); }
function fmtSci(x) { return (x === null || x === undefined || !isFinite(x)) ? "–" : Number(x).toExponential(2); }

// ---------------------------------------------------------------- charts
function seriesData(frames) {
  const n = frames.length, cols = Array.from({ length: 13 }, () => new Array(n));
  for (let i = 0; i < n; i++) {
    const f = frames[i], T = f.T || [null, null, null, null, null], c = S.meta.comfort || [null, null];
    cols[0][i] = f.t; cols[1][i] = f.p_agg; cols[2][i] = f.base; cols[3][i] = f.target;
    cols[4][i] = f.f_spread > 0 ? f.f_spread : null; cols[5][i] = f.f_cv > 0 ? f.f_cv : null;
    cols[6][i] = T[0]; cols[7][i] = T[1]; cols[8][i] = T[2]; cols[9][i] = T[3]; cols[10][i] = T[4];
    cols[11][i] = f.live; cols[12][i] = c[0] === null ? null : c;
  }
  return cols;
}

// nemesis windows shaded behind every chart; the replay cursor as a line
function shade(u) {
  const ctx = u.ctx, top = u.bbox.top, h = u.bbox.height;
  ctx.save();
  ctx.fillStyle = "rgba(220, 60, 60, 0.18)";
  for (const w of S.windows.values()) {
    const end = w.end === null ? (S.frames.length ? S.frames[S.frames.length - 1].t : w.start) : w.end;
    const x0 = u.valToPos(w.start, "x", true), x1 = u.valToPos(end, "x", true);
    if (isFinite(x0) && isFinite(x1)) ctx.fillRect(x0, top, Math.max(x1 - x0, 2), h);
  }
  if (S.replay && S.cursorT !== null) {
    const x = u.valToPos(S.cursorT, "x", true);
    ctx.strokeStyle = "#e6e6e6"; ctx.lineWidth = 1; ctx.beginPath(); ctx.moveTo(x, top); ctx.lineTo(x, top + h); ctx.stroke();
  }
  ctx.restore();
}

function makeChart(el, series, scales, extra = {}) {
  const width = Math.max(el.clientWidth, 300);
  const log = scales.y && scales.y.distr === 3;
  const opts = {
    width, height: 200, scales: { x: { time: false }, ...scales },
    axes: [{ stroke: "#8a97ad", grid: { stroke: "#26324a" }, label: "run time, s" },
           { stroke: "#8a97ad", grid: { stroke: "#26324a" }, size: 60,
             ...(log ? { values: (u, vals) => vals.map((v) => (v === null ? "" : Number(v).toExponential(0))) } : {}) }],
    series: [{ label: "t" }, ...series], hooks: { drawClear: [shade] }, legend: { live: true }, ...extra,
  };
  return new uPlot(opts, [[], ...series.map(() => [])], el);
}

function buildCharts() {
  const c = S.charts;
  c.p = makeChart($("chart-p"), [
    { label: "P_agg", stroke: "#ffb000", width: 1.5 },
    { label: "baseline", stroke: "#6fa8ff", dash: [6, 4] },
    { label: "target", stroke: "#6fd08c", width: 1.5 }], {});
  c.f = makeChart($("chart-f"), [
    { label: "spread", stroke: "#c792ea", width: 1.5 },
    { label: "std / mean", stroke: "#7fdbca" }], { y: { distr: 3 } });
  c.T = makeChart($("chart-T"), [
    { label: "min", stroke: "#4b6a9b" }, { label: "p10", stroke: "#6fa8ff" }, { label: "median", stroke: "#ffffff", width: 1.5 },
    { label: "p90", stroke: "#ff9e64" }, { label: "max", stroke: "#c0504d" },
    { label: "comfort low", stroke: "#6fd08c", dash: [4, 4] }, { label: "comfort high", stroke: "#6fd08c", dash: [4, 4] }], {});
  c.n = makeChart($("chart-n"), [{ label: "live", stroke: "#6fd08c", width: 1.5 }], {});
  window.addEventListener("resize", () => {
    for (const [k, u] of Object.entries(c)) u.setSize({ width: Math.max($("chart-" + k).clientWidth, 300), height: 200 });
  });
}

function drawCharts() {
  const d = seriesData(S.frames), c = S.charts, t = d[0];
  const lo = d[12].map((x) => (x ? x[0] : null)), hi = d[12].map((x) => (x ? x[1] : null));
  c.p.setData([t, d[1], d[2], d[3]]);
  c.f.setData([t, d[4], d[5]]);
  c.T.setData([t, d[6], d[7], d[8], d[9], d[10], lo, hi]);
  c.n.setData([t, d[11]]);
}

// ---------------------------------------------------------------- the LED grid
function unpack(b64, n) {
  const bin = atob(b64 || ""), out = new Uint8Array(n);
  for (let i = 0; i < n; i++) { const byte = bin.charCodeAt(i >> 3); out[i] = isNaN(byte) ? 0 : (byte >> (i & 7)) & 1; }
  return out;
}

function drawGrid(frame) {
  if (!frame || !frame.on) return;
  const n = frame.n_agents, canvas = $("grid");
  if (!n) return;
  const box = canvas.parentElement, aspect = Math.max(box.clientWidth, 1) / Math.max(box.clientHeight, 1);
  const cols = Math.max(1, Math.ceil(Math.sqrt(n * aspect))), rows = Math.ceil(n / cols);
  if (!S.grid || S.grid.cols !== cols || S.grid.rows !== rows) {
    // one pixel per agent, scaled up by CSS (pixelated): 10,000 agents are one putImageData
    canvas.width = cols; canvas.height = rows;
    const scale = Math.max(1, Math.floor(Math.min(box.clientWidth / cols, box.clientHeight / rows)));
    canvas.style.width = cols * scale + "px"; canvas.style.height = rows * scale + "px";
    const ctx = canvas.getContext("2d");
    S.grid = { cols, rows, ctx, img: ctx.createImageData(cols, rows) };
  }
  const on = unpack(frame.on, n), up = unpack(frame.up, n), px = S.grid.img.data;
  px.fill(0);
  for (let i = 0; i < n; i++) {
    const o = i * 4;
    if (!up[i]) { px[o] = 122; px[o + 1] = 31; px[o + 2] = 31; }
    else if (on[i]) { px[o] = 255; px[o + 1] = 176; px[o + 2] = 0; }
    else { px[o] = 43; px[o + 1] = 58; px[o + 2] = 87; }
    px[o + 3] = 255;
  }
  S.grid.ctx.putImageData(S.grid.img, 0, 0);
}

// ---------------------------------------------------------------- numbers
function showFrame(f) {
  $("t").textContent = fmt(f.t, 1);
  $("live").textContent = String(f.live);
  $("pagg").textContent = fmt(f.p_agg, 1);
  $("base").textContent = fmt(f.base, 1);
  $("target").textContent = fmt(f.target, 1);
  $("stats").dataset.ts = String(f.ts);
  $("stats").dataset.t = String(f.t);
  const cm = f.cmd || {};
  $("cmdmode").textContent = cm.mode ? `${cm.mode}, α ${fmt(cm.alpha, 4)} rad` : "–";
  $("cmds").textContent = `${cm.valid ?? 0} / ${cm.rejected ?? 0}`;
  $("agentcmds").textContent = `${cm.applied ?? 0} / ${cm.rejected_by_agents ?? 0}`;
  $("fspread").textContent = fmtSci(f.f_spread);
  drawGrid(f);
}

// ---------------------------------------------------------------- events
function li(text, cls) { const e = document.createElement("li"); e.textContent = text; if (cls) e.className = cls; return e; }

function takeEvents(events) {
  for (const ev of events) {
    if (ev.id <= S.lastEvent) continue;
    S.lastEvent = ev.id;
    S.events.push(ev);
    const t = fmt(ev.t, 1);
    if (ev.kind === "fault" || ev.kind === "heal") {
      const key = `${ev.fault}@${ev.t_s}`;
      let w = S.windows.get(key);
      if (!w) {
        w = { fault: ev.fault, start: ev.t, end: null, el: li("", "nemesis-window") };
        S.windows.set(key, w);
        $("nemesis").prepend(w.el);
      }
      if (ev.kind === "fault") { w.start = ev.t; if (ev.instant) w.end = ev.t; } else w.end = ev.t;
      w.el.dataset.fault = ev.fault; w.el.dataset.start = String(w.start);
      if (w.end !== null) w.el.dataset.end = String(w.end); else delete w.el.dataset.end;
      w.el.classList.toggle("active", w.end === null);
      w.el.textContent = w.end === w.start ? `${ev.fault} at ${fmt(w.start, 1)} s`
        : `${ev.fault} from ${fmt(w.start, 1)} s` + (w.end === null ? " (active)" : ` to ${fmt(w.end, 1)} s`);
    } else if (ev.kind === "command") {
      $("commands").prepend(li(`${t} s  ${ev.mode}  α = ${fmt(ev.alpha, 4)} rad  (N = ${ev.n})`, "command"));
    } else if (ev.kind === "command_rejected" || ev.kind === "signal_rejected") {
      $("commands").prepend(li(`${t} s  ${ev.kind === "command_rejected" ? "command" : "signal"} rejected: ${ev.reason || "?"}`, "rejected"));
    } else if (ev.kind === "verdict") {
      let row = S.verdicts.get(ev.name);
      if (!row) { row = document.createElement("tr"); row.dataset.checker = ev.name; S.verdicts.set(ev.name, row); $("verdicts").tBodies[0].append(row); }
      row.replaceChildren();
      const a = document.createElement("td"), b = document.createElement("td"), c = document.createElement("td");
      a.textContent = ev.name; b.textContent = ev.passed ? "pass" : "FAIL"; b.className = ev.passed ? "pass" : "fail"; c.textContent = ev.summary;
      row.dataset.passed = String(ev.passed);
      row.append(a, b, c);
    } else {
      const what = ev.process ? ` ${ev.process}` : ev.fault ? ` ${ev.fault}` : "";
      $("log").prepend(li(`${t} s  ${ev.kind}${what}`));
      while ($("log").children.length > 200) $("log").lastChild.remove();
    }
  }
}

// ---------------------------------------------------------------- live
function live() {
  let pending = false;
  const es = new EventSource(`/api/stream?after=${S.lastEvent}`);
  es.addEventListener("open", () => { $("status").textContent = "live"; });
  es.addEventListener("error", () => { $("status").textContent = "reconnecting…"; });
  es.addEventListener("frame", (m) => {
    const msg = JSON.parse(m.data), f = msg.frame;
    window.tclfleetPerf.messages += 1;
    takeEvents(msg.events || []);
    const last = S.frames[S.frames.length - 1];
    if (!last || f.ts > last.ts) S.frames.push(f);
    if (S.frames.length > MAX_POINTS) S.frames.splice(0, S.frames.length - MAX_POINTS);
    S.latest = f;
    if (!pending) {   // draw once per animation frame, however many messages came in
      pending = true;
      requestAnimationFrame(() => {
        pending = false;
        const t0 = performance.now();
        showFrame(S.latest); drawCharts();
        const p = window.tclfleetPerf;
        p.draws += 1; p.drawMs.push(performance.now() - t0);
        if (p.drawMs.length > 5000) p.drawMs.shift();
      });
    }
    $("status").textContent = `live · ${new Date(f.ts * 1000).toLocaleTimeString()}`;
  });
}

// ---------------------------------------------------------------- replay
function replay() {
  const slider = $("slider"), n = S.frames.length;
  $("replay").hidden = false;
  slider.max = String(Math.max(n - 1, 0));
  const show = (i) => {
    const f = S.frames[i];
    if (!f) return;
    S.cursorT = f.t;
    showFrame(f);
    $("slider-t").textContent = `${fmt(f.t, 1)} s`;
    for (const u of Object.values(S.charts)) u.redraw(false);
  };
  slider.addEventListener("input", () => show(Number(slider.value)));
  $("play").addEventListener("click", () => {
    if (S.playing) { clearInterval(S.playing); S.playing = null; $("play").textContent = "▶"; return; }
    $("play").textContent = "❚❚";
    S.playing = setInterval(() => {
      const i = Number(slider.value) + 1;
      if (i >= n) { clearInterval(S.playing); S.playing = null; $("play").textContent = "▶"; return; }
      slider.value = String(i); show(i);
    }, 1000 * (S.meta.period_s || 0.5));
  });
  slider.value = String(Math.max(n - 1, 0));
  show(Math.max(n - 1, 0));
  $("status").textContent = `replay · ${n} frames`;
}

// ---------------------------------------------------------------- start
async function main() {
  const get = async (p) => { const r = await fetch(p, { credentials: "same-origin" }); if (!r.ok) throw new Error(`${p}: ${r.status}`); return r.json(); };
  S.meta = await get("/api/meta");
  S.replay = S.meta.mode === "replay";
  $("title").textContent = S.meta.title;
  $("mode-badge").textContent = S.replay ? "REPLAY" : "LIVE";
  $("mode-badge").classList.toggle("replay", S.replay);
  document.title = `tclfleet · ${S.meta.title}`;
  buildCharts();
  const h = await get("/api/history");
  S.frames = h.frames;
  takeEvents(h.events);
  drawCharts();
  if (S.replay) replay(); else live();
}

main().catch((e) => { $("status").textContent = `error: ${e.message}`; console.error(e); });
