// tiltcam's page: the live state arrives as server-sent events (/events),
// one JSON object a few times a second; plots are drawn here on canvases
// (no library, nothing fetched from elsewhere).
"use strict";

const HISTORY_S = 60;
const history = [];
const $ = (id) => document.getElementById(id);
const fmt = (v, d) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Number(v).toFixed(d));

function row(cells) {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = c;
    tr.appendChild(td);
  }
  return tr;
}

function table(id, rows) {
  const t = $(id);
  t.replaceChildren(...rows.map(row));
}

function readout(box, value, sigma, axis) {
  $(box).className = "readout " + axis.verdict;
  $(value).textContent = fmt(axis.tilt_deg, 3) + "°";
  $(sigma).textContent = "σ " + fmt(axis.sigma_deg, 4) + "°";
}

const COLOURS = ["#ff6b6b", "#51cf66", "#4dabf7", "#fcc419", "#cc5de8", "#ff922b", "#20c997", "#adb5bd"];

// Lines over the last 60 s: series = [{name, colour, value(sample)}].
function plot(id, series, band) {
  const c = $(id);
  const g = c.getContext("2d");
  const w = c.width, h = c.height;
  g.clearRect(0, 0, w, h);
  if (history.length < 2) return;
  const t1 = history[history.length - 1].t_s, t0 = t1 - HISTORY_S;
  let lo = Infinity, hi = -Infinity;
  for (const s of series) for (const p of history) {
    const v = s.value(p);
    if (v === null || v === undefined || !Number.isFinite(v)) continue;
    lo = Math.min(lo, v); hi = Math.max(hi, v);
  }
  if (band !== undefined) { lo = Math.min(lo, -band); hi = Math.max(hi, band); }
  if (!Number.isFinite(lo)) return;
  if (hi - lo < 1e-9) { hi += 1; lo -= 1; }
  const pad = (hi - lo) * 0.08; lo -= pad; hi += pad;
  const x = (t) => ((t - t0) / HISTORY_S) * (w - 50) + 45;
  const y = (v) => h - 4 - ((v - lo) / (hi - lo)) * (h - 8);
  g.fillStyle = "#889"; g.font = "11px sans-serif";
  g.fillText(hi.toPrecision(3), 2, 12); g.fillText(lo.toPrecision(3), 2, h - 4);
  if (band !== undefined) {
    g.fillStyle = "rgba(80, 200, 120, 0.12)";
    g.fillRect(45, y(band), w - 50, y(-band) - y(band));
  }
  series.forEach((s, i) => {
    g.strokeStyle = s.colour || COLOURS[i % COLOURS.length];
    g.lineWidth = 1.5;
    g.beginPath();
    let pen = false;
    for (const p of history) {
      const v = s.value(p);
      if (v === null || v === undefined || !Number.isFinite(v) || p.t_s < t0) { pen = false; continue; }
      if (pen) g.lineTo(x(p.t_s), y(v)); else g.moveTo(x(p.t_s), y(v));
      pen = true;
    }
    g.stroke();
    g.fillStyle = g.strokeStyle;
    g.fillText(s.name, w - 150 + (i % 3) * 50, 12 + Math.floor(i / 3) * 12);
  });
}

let dropReasons = [];

// The live image's points by what became of them: the names and colours the
// overlay draws them in, as the server gives them (/api/point_reasons).
let pointReasons = [];

function pointsLegend(aids) {
  const items = pointReasons.map(({ name, colour }, i) => {
    const span = document.createElement("span");
    span.className = "reason";
    span.style.color = colour;
    span.dataset.reason = name;
    span.textContent = `● ${name}: ${aids ? aids.points[i] : "–"}`;
    return span;
  });
  $("points-legend").replaceChildren(...items);
}

function show(s) {
  history.push(s);
  while (history.length && history[0].t_s < s.t_s - HISTORY_S) history.shift();
  readout("rx", "tx", "sx", s.x);
  readout("ry", "ty", "sy", s.y);
  $("tol").textContent = fmt(s.tolerance_deg, 3);
  $("validity").textContent = s.valid ? `valid — frame ${s.seq} (${s.kind})` : `INVALID: ${s.invalid_reason} — frame ${s.seq}`;
  $("validity").dataset.seq = s.seq;
  $("epoch").textContent = "reference epoch " + s.reference_epoch;
  const m = $("mode");
  m.textContent = s.mode; m.className = "badge " + s.mode;
  if (s.alarm) {
    $("alarm").classList.remove("hidden");
    $("alarm-name").textContent = `ALARM ${s.alarm.code} ${s.alarm.name}`;
    $("alarm-todo").textContent = s.alarm.what_to_do;
  } else {
    $("alarm").classList.add("hidden");
  }
  const frames = [
    ["captured", s.captured],
    ["frames/s", fmt(s.frames_per_s, 1)],
    ["e2e p50 / p99 (ms)", fmt(s.e2e.p50_ms, 2) + " / " + fmt(s.e2e.p99_ms, 2)],
    ["CPU per keyframe / tracked (ms)", fmt(s.cpu_keyframe_ms, 2) + " / " + fmt(s.cpu_tracked_ms, 2)],
  ];
  for (const [k, v] of Object.entries(s.dropped)) frames.push(["dropped: " + k, v]);
  for (const [k, v] of Object.entries(s.invalid)) frames.push(["refused: " + k, v]);
  table("frames", frames);
  pointsLegend(s.aids);
  table("aids", s.aids ? [
    ["focus (gradient energy)", fmt(s.aids.focus, 1)],
    ["clipped bright / dark", fmt(100 * s.aids.clipped_bright, 2) + " % / " + fmt(100 * s.aids.clipped_dark, 2) + " %"],
    ["measured in (px)", s.aids.region.join(", ")],
  ] : [["(shown while the live image is watched)", ""]]);
  const b = s.texture;
  const xy = (v, d) => fmt(v[0], d) + " / " + fmt(v[1], d);
  table("texture", b ? [
    ["bound, refined points x / y (°)", xy(b.points_deg, 4)],
    ["bound, every platform pixel x / y (°)", xy(b.platform_deg, 4)],
    ["achieved σ x / y (°)", xy([s.x.sigma_deg, s.y.sigma_deg], 4)],
    ["speckle label would allow x / y (°)", b.speckle_deg ? xy(b.speckle_deg, 4) : "–"],
    ["sensor noise σ (gray levels)", fmt(b.noise_sigma, 2)],
  ] : [["no bound for this reference: teach it with `tiltcam reference`", ""]]);
  if (s.plc) {
    $("plc-link").textContent = `link ${s.plc.link} — ${s.plc.written} writes, ${s.plc.timeouts} timeouts, ${s.plc.errors} errors, ${s.plc.reconnects} reconnects`;
    const r = s.plc.registers;
    table("plc", r ? [
      ["words 0–21", r.words.join(" ")],
      ["status bits", r.status_bits.join(", ") || "none"],
      ["tilt x / y (REAL)", fmt(r.tilt_x_deg, 3) + " / " + fmt(r.tilt_y_deg, 3)],
      ["sigma x / y", fmt(r.sigma_x_deg, 3) + " / " + fmt(r.sigma_y_deg, 3)],
      ["alarm_code", r.alarm_code], ["heartbeat", r.heartbeat], ["frame_seq", r.frame_seq],
      ["invalid_reason", r.invalid_reason], ["read", fmt(r.age_s, 1) + " s ago"],
    ] : [["not read yet", s.plc.read_back_error || ""]]);
  } else {
    $("plc-link").textContent = "no PLC link";
  }
  const log = $("log");
  log.replaceChildren(...s.log.slice().reverse().map((l) => {
    const li = document.createElement("li");
    li.textContent = `${fmt(l.t_s, 1)} s ${l.done ? "done" : "REFUSED"} ${l.what}: ${l.detail}`;
    return li;
  }));
  // A reason is plotted from the first time it has frames.
  for (const [k, n] of Object.entries(s.dropped_recent)) if (n > 0 && !dropReasons.includes(k)) dropReasons.push(k);
  plot("p-tilt", [
    { name: "x", colour: COLOURS[0], value: (p) => (p.valid ? p.x.tilt_deg : null) },
    { name: "y", colour: COLOURS[1], value: (p) => (p.valid ? p.y.tilt_deg : null) },
  ], s.tolerance_deg);
  plot("p-e2e", [
    { name: "p50", colour: COLOURS[2], value: (p) => p.e2e.p50_ms },
    { name: "p99", colour: COLOURS[0], value: (p) => p.e2e.p99_ms },
  ]);
  plot("p-cpu", [
    { name: "keyframe", colour: COLOURS[3], value: (p) => p.cpu_keyframe_ms },
    { name: "tracked", colour: COLOURS[2], value: (p) => p.cpu_tracked_ms },
  ]);
  plot("p-drop", dropReasons.map((k, i) => ({ name: k.slice(0, 8), colour: COLOURS[i % COLOURS.length], value: (p) => p.dropped_recent[k] || 0 })));
  $("drop-legend").textContent = dropReasons.length
    ? dropReasons.map((k) => `${k}: ${s.dropped_recent[k] || 0}`).join(", ")
    : "none in the last minute";
}

function connect() {
  const es = new EventSource("/events");
  es.onopen = () => { $("conn").textContent = "live"; };
  es.onerror = () => { $("conn").textContent = "reconnecting…"; };
  es.onmessage = (e) => show(JSON.parse(e.data));
}

async function post(path, body) {
  const r = await fetch(path, {
    method: "POST",
    headers: { "Content-Type": "application/json", "X-Tiltcam-Token": $("token").value },
    body: JSON.stringify(body || {}),
  });
  const j = await r.json().catch(() => ({ done: false, detail: `HTTP ${r.status}` }));
  const a = $("answer");
  a.textContent = (j.done ? "done: " : "refused: ") + j.detail;
  a.className = "answer " + (j.done ? "done" : "refused");
  return j;
}

$("edit").onclick = () => post("/api/edit");
$("run").onclick = () => post("/api/run");
$("keyframe").onclick = () => post("/api/action/force-keyframe");
$("reref").onclick = () => {
  const sure = window.confirm("Re-reference: the platform as it is now becomes the level reference. Is it level?");
  if (sure) post("/api/action/re-reference", { confirm: true });
};
// The calibration's coverage map: the grid of corner counts, the platform's box over it.
function drawCoverage(c) {
  const canvas = $("coverage");
  $("coverage-verdict").textContent = c.verdict;
  const m = c.map;
  if (!m) { canvas.classList.add("hidden"); return; }
  canvas.height = Math.round(canvas.width * m.height / m.width);
  const g = canvas.getContext("2d");
  const sx = canvas.width / m.width, sy = canvas.height / m.height;
  const cw = canvas.width / m.cols, ch = canvas.height / m.rows;
  const most = Math.max(1, ...m.counts);
  let reached = 0;
  g.font = "9px sans-serif"; g.textAlign = "center"; g.textBaseline = "middle";
  for (let r = 0; r < m.rows; r++) for (let k = 0; k < m.cols; k++) {
    const n = m.counts[r * m.cols + k];
    reached += n > 0;
    const shade = 0.25 + 0.75 * Math.log1p(n) / Math.log1p(most);
    g.fillStyle = n > 0 ? `rgba(60, 200, 100, ${shade})` : "#4a1f1f";
    g.fillRect(k * cw + 0.5, r * ch + 0.5, cw - 1, ch - 1);
    if (n > 0) { g.fillStyle = "#e6e6e6"; g.fillText(String(n), (k + 0.5) * cw, (r + 0.5) * ch); }
  }
  if (c.platform_box) {
    const [x0, y0, x1, y1] = c.platform_box;
    g.strokeStyle = "#fab41e"; g.lineWidth = 2;
    g.strokeRect(x0 * sx, y0 * sy, (x1 - x0) * sx, (y1 - y0) * sy);
  }
  canvas.dataset.reached = reached;
  canvas.dataset.cells = m.counts.length;
}

fetch("/api/point_reasons").then((r) => r.json()).then((reasons) => {
  pointReasons = reasons;
  if (history.length) pointsLegend(history[history.length - 1].aids);
});
fetch("/api/coverage").then((r) => r.json()).then(drawCoverage)
  .catch((e) => { $("coverage-verdict").textContent = "the coverage map: " + e; });
connect();
