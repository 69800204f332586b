// fsitrack live view: one WebSocket to the view server, everything drawn on canvas.
import { decodeFrame } from "./frames.js";
import { drawColourbar, drawImage, drawLines, drawScaleBar } from "./plot.js";

const $ = (id) => document.getElementById(id);
const token = new URLSearchParams(location.search).get("token") || "";
const csrf = document.querySelector('meta[name="fsitrack-csrf"]').content;
const q = (path) => `${path}${path.includes("?") ? "&" : "?"}token=${encodeURIComponent(token)}`;

// What the page shows, exposed for the browser tests and for a curious physicist's console.
const view = window.fsiview = {
  connected: false, daemonUp: null, connects: 0, status: null, snapshot: null, result: null,
  runId: null, run: null, scale: null, traj: [], updates: 0, drawn: [], latencies: [],
  images: {}, frameTimes: [], errors: [], drawMs: [], skipped: 0,
};

const MAPS = { image: "gray", edges: "magma" };
let ws = null, backoff = 250;

function connect() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  ws = new WebSocket(`${proto}//${location.host}${q("/ws")}`);
  ws.binaryType = "arraybuffer";
  ws.onopen = () => { view.connected = true; view.connects++; backoff = 250; showDaemon(); };
  ws.onclose = () => {
    view.connected = false; showDaemon();
    setTimeout(connect, backoff); backoff = Math.min(2 * backoff, 4000);  // reconnect by itself
  };
  ws.onmessage = (ev) => {
    try { typeof ev.data === "string" ? onText(JSON.parse(ev.data)) : onFrame(decodeFrame(ev.data)); }
    catch (e) { view.errors.push(String(e)); console.error(e); }
  };
}

function showDaemon() {
  const el = $("daemon");
  if (!view.connected) { el.textContent = "view server: reconnecting"; el.className = "pill down"; return; }
  el.textContent = view.daemonUp ? "daemon: up" : `daemon: down${view.daemonError ? " (" + view.daemonError + ")" : ""}`;
  el.className = `pill ${view.daemonUp ? "up" : "down"}`;
}

function onText(m) {
  switch (m.type) {
    case "hello": $("controls").hidden = !m.control; break;
    case "daemon": view.daemonUp = m.up; view.daemonError = m.error; showDaemon(); break;
    case "status": onStatus(m.status); break;
    case "snapshot": onSnapshot(m.snapshot); break;
    case "trajectory": if (m.run_id) { setRun(m.run_id); view.traj = m.points.slice(); drawTraj(); } break;
    case "run_started": setRun(m.run_id); break;
    case "result": onResult(m); break;
    case "event": onEvent(m.event); break;
  }
}

function setState(state) {
  const el = $("state"); el.textContent = `state: ${state}`; el.className = `pill ${state}`;
}

function onStatus(s) {
  view.status = s; setState(s.state);
  if (s.calibration !== undefined) view.scale = s.calibration;  // the daemon's calibration (or why none)
  if (s.run_id && s.state !== "idle") setRun(s.run_id);
  $("frames").textContent = `${s.frames_done} / ${s.frames_total} frames`;
}

function onEvent(e) {
  if (e.kind === "state") { setState(e.to); if (e.to === "preparing" || e.run_id) setRun(e.run_id); }
  if (e.kind === "state" && e.to === "error" && e.reason) showVerdict("failed", e.reason, e.run_id);
  if (e.kind === "progress" && e.what !== "frames") $("rate").textContent = `${e.what} ${e.done}/${e.total}`;
}

async function setRun(runId) {
  if (!runId || runId === view.runId) return;
  view.runId = runId; view.traj = []; view.result = null; view.run = null;
  $("runid").textContent = runId;
  $("verdict").textContent = "running"; $("verdict").className = "verdict";
  $("figures").replaceChildren(); $("files").replaceChildren(); $("missing").textContent = "";
  $("verdict-reasons").replaceChildren(); $("figures-note").textContent = "";
  try {
    const r = await fetch(q(`/api/runs/${encodeURIComponent(runId)}`));
    if (r.ok && view.runId === runId) { view.run = await r.json(); drawTraj(); drawTrigger(); }
  } catch (e) { view.errors.push(String(e)); }
}

// frames per second of the run's plan: pattern rate / patterns per frame (from its manifest)
function frameRate() {
  const man = view.run?.info?.manifest;
  const rate = man?.config?.optics?.pattern_rate_hz, ppf = man?.plan?.patterns_per_frame;
  return rate && ppf ? rate / ppf : null;
}

function onSnapshot(s) {
  view.snapshot = s;
  if (s.run_id) setRun(s.run_id);
  setState(s.state);
  $("progress").max = s.frames_total || 1; $("progress").value = s.frames_done;
  $("frames").textContent = `${s.frames_done} / ${s.frames_total} frames`;
  $("rate").textContent = `${s.rate_hz.toFixed(0)} frames/s`;
  if (s.monitor) drawTrigger();
  if (s.dx_px !== null && s.frames_done) {
    const last = view.traj[view.traj.length - 1];
    if (!last || last[0] !== s.frames_done - 1) view.traj.push([s.frames_done - 1, s.x_px, s.y_px, s.dx_px, s.dy_px]);
    if (!view.result) drawTraj();
  }
}

// Frames are drawn at the browser's next animation frame, the newest of each kind only: a page
// that falls behind (a busy machine, a hidden tab) skips stale frames instead of queueing them.
const pending = {};
let drawScheduled = false;

function onFrame(f) {
  const final = f.kind.startsWith("final_"), which = final ? f.kind.slice(6) : f.kind;
  if (!final && view.result && view.result.run_id === view.runId) return;  // results stay on screen
  if (pending[which]) view.skipped++;
  pending[which] = f;
  if (!drawScheduled) { drawScheduled = true; requestAnimationFrame(drawPending); }
}

function drawPending() {
  drawScheduled = false;
  for (const which of ["image", "edges"]) {
    const f = pending[which];
    if (f) { delete pending[which]; drawFrame(which, f); }
  }
}

function drawFrame(which, f) {
  const final = f.kind.startsWith("final_");
  if (!final && view.result && view.result.run_id === view.runId) return;
  const t0 = performance.now();
  view.images[which] = f;
  drawImage($(which), f, MAPS[which]);
  drawColourbar($(`${which}-bar`), f.vmin, f.vmax, MAPS[which], "a.u.");
  // the pictures' scale: the calibration, else the bench's optics or the nominal one (said so)
  const sc = view.scale?.image_scale, mm = sc?.mm_per_px ?? view.scale?.mm_per_px;
  drawScaleBar($(`${which}-scale`), f.cols, mm,
               !mm ? `px: ${view.scale?.why || "no calibration"}` : sc && !sc.source.startsWith("calibration") ? sc.source : "");
  $(`${which}-title`).textContent = `${which === "image" ? "Image" : "Edges"}: ` +
    (final ? `final, results/${which}.npy (${f.framesDone} frames)` : `live, ${f.framesDone} frames`);
  view.drawMs.push(performance.now() - t0);
  if (which === "image") {
    const now = performance.timeOrigin + performance.now();
    view.updates++;
    view.drawn.push({ seq: f.seq, final, sum: checksum(f.pixels) });
    view.frameTimes.push(now);
    // snapshot-to-pixel: from the daemon publishing the snapshot to its frame drawn, in the
    // animation frame whose paint shows it
    if (!final) { view.latencies.push(now - f.t * 1000); showViewRate(); }
  }
}

function checksum(px) { let s = 0; for (let i = 0; i < px.length; i += 7) s += px[i] * (1 + (i % 13)); return s; }

function showViewRate() {
  const t = view.frameTimes, n = t.length, lat = view.latencies.slice(-50).sort((a, b) => a - b);
  const k = t.findIndex((x) => x > t[n - 1] - 2000);
  const rate = n - k > 1 ? ((n - 1 - k) * 1000) / (t[n - 1] - t[k]) : 0;
  $("viewrate").textContent = `view ${rate.toFixed(1)} updates/s, latency ${lat.length ? lat[lat.length >> 1].toFixed(0) : "?"} ms`;
}

function drawTraj() {
  const fps = frameRate(), res = view.result;
  const tOf = (frame) => (fps ? (frame / fps) * 1e3 : frame);
  let series, note;
  if (res && res.trajectory && res.run_id === view.runId) {
    const tr = res.trajectory, t = tr.t_s.map((v) => v * 1e3);
    series = [{ x: t, y: tr.dx_px, colour: "#1f5fbf", label: "x (dx, tracked)" },
              { x: t, y: tr.dy_px, colour: "#c0392b", label: "y (dy, tracked)" }];
    if (res.truth) {
      const tt = res.truth.frame.map((f) => tOf(f));
      series.push({ x: tt, y: res.truth.dx_px, colour: "#1f5fbf", dash: [5, 4], label: "x, stage truth" });
      series.push({ x: tt, y: res.truth.dy_px, colour: "#c0392b", dash: [5, 4], label: "y, stage truth" });
    }
    note = `${t.length} frames from results/trajectory.csv` + (res.truth ? "; dashed: the stage's logged truth (truth.csv)" : "; no stage truth for this run");
  } else {
    const t = view.traj.map((p) => tOf(p[0]));
    series = [{ x: t, y: view.traj.map((p) => p[3]), colour: "#1f5fbf", label: "x (dx, tracked)", dots: true },
              { x: t, y: view.traj.map((p) => p[4]), colour: "#c0392b", label: "y (dy, tracked)", dots: true }];
    note = `live: ${view.traj.length} snapshots (one point per snapshot); every frame, and the stage truth, once the run's results are written`;
  }
  view.trajPlotted = series[0].x.length;
  drawLines($("traj"), series, { xlabel: fps || res ? "time since the first frame (ms)" : "frame", ylabel: "displacement (px)" });
  $("traj-note").textContent = note;
}

// The armed photodiode stream of the daemon's snapshots (a monitor run, from arming on): a
// min/max envelope of its newest half second, with the background level and the threshold.
function drawMonitor(mon, closed) {
  const rate = mon.rate_hz, per = mon.bin_samples, n = mon.min_v.length;
  const crossed = mon.cross_index !== null && mon.cross_index !== undefined;
  const ref = crossed ? mon.cross_index : mon.end_index;  // t = 0: the crossing, or the newest sample
  const x = [], y = [];
  for (let i = 0; i < n; i++) {  // each bin a vertical stroke from its min to its max
    const t = ((mon.first_index + (i + 0.5) * per - ref) * 1e3) / rate;
    x.push(t, t); y.push(mon.min_v[i], mon.max_v[i]);
  }
  const marks = [];
  if (mon.level_v !== null) {
    marks.push({ y: mon.level_v, colour: "#444", dash: [], label: `background level ${mon.level_v.toFixed(4)} V (noise ${mon.noise_v.toExponential(2)} V)` },
               { y: mon.level_v + mon.threshold_v, colour: "#c0392b", label: `threshold level +- ${mon.threshold_v.toFixed(4)} V` },
               { y: mon.level_v - mon.threshold_v, colour: "#c0392b" });
  }
  if (crossed) marks.push({ x: 0, colour: "#2a7a3a", dash: [2, 2], label: "threshold crossing" });
  drawLines($("pd"), [{ x, y, colour: "#1f5fbf", width: 1, label: crossed ? "photodiode" : "photodiode (live)" }],
            { ylabel: "photodiode (V)", marks,
              xlabel: crossed ? "time from the threshold crossing (ms)" : "time before the newest sample (ms)" });
  const span = ((n * per) / rate) * 1e3;
  view.pd = { live: !crossed, bins: n, end: mon.end_index, cross: crossed ? mon.cross_index : null };
  view.pdDraws = (view.pdDraws || 0) + 1;
  const lat = view.result?.closed?.trigger_latency_s;
  $("pd-note").textContent = (crossed
    ? `the armed stream around the crossing (monitor sample ${mon.cross_index}), ${span.toFixed(0)} ms` +
      (closed && lat !== undefined && lat !== null ? `; first pattern ${(lat * 1e3).toFixed(2)} ms later` : "")
    : `armed, waiting for the object: the newest ${span.toFixed(0)} ms of the monitor stream at ${(rate / 1e3).toFixed(0)} kS/s` +
      (mon.level_v === null ? " (measuring the background level)" : "")) +
    ` (min/max of every ${per} samples). The run's record keeps the ${closed ? "" : "last "}samples up to the crossing (stop.json trigger.trace_v).`;
}

function drawTrigger() {
  const trig = view.result?.closed?.trigger, mode = view.run?.info?.manifest?.request?.mode;
  const mon = view.snapshot?.run_id === view.runId ? view.snapshot?.monitor : null;
  if (mon && mon.min_v.length) { drawMonitor(mon, !!view.result); return; }
  const missing = "The trace comes with the run's trigger record (the armed samples up to the crossing) " +
    "once the run closes; until then: the trigger's figures only.";
  if (!trig) {
    drawLines($("pd"), [], { xlabel: "", ylabel: "photodiode (V)" });
    $("pd-note").textContent = mode && mode !== "monitor" ? `${mode} run: no trigger (monitor runs only). ` + missing
      : (view.result ? "this run has no trigger record. "
        : ["acquiring", "finishing"].includes(view.snapshot?.state)
          ? "triggered: the trigger's figures come with the run's record when it closes. "
          : "waiting for the trigger. ") + missing;
    return;
  }
  const lv = trig.level_v, thr = trig.threshold_v, trace = trig.trace_v;
  const marks = [{ y: lv, colour: "#444", dash: [], label: `background level ${lv.toFixed(4)} V (noise ${trig.noise_v.toExponential(2)} V)` },
                 { y: lv + thr, colour: "#c0392b", label: `threshold level +- ${thr.toFixed(4)} V` },
                 { y: lv - thr, colour: "#c0392b" }];
  if (trace && trace.length) {  // the armed stream up to the crossing, from the run's trigger record
    const dt = 1e3 / trig.trace_rate_hz, n = trace.length;
    drawLines($("pd"), [{ x: trace.map((_, i) => (i - (n - 1)) * dt), y: trace, colour: "#1f5fbf",
                          label: "photodiode, armed (constant pattern)" }],
              { ylabel: "photodiode (V)", xlabel: "time to the threshold crossing (ms)", marks });
  } else {
    drawLines($("pd"), [], { ylabel: "photodiode (V)", xlabel: "armed monitor stream (no trace in this record)",
                             xlim: [0, 1], marks });
  }
  const lat = view.result?.closed?.trigger_latency_s;
  $("pd-note").textContent = `crossing at monitor sample ${trig.sample_index}` +
    (lat !== undefined && lat !== null ? `, first pattern ${(lat * 1e3).toFixed(2)} ms later. ` : ". ") +
    (trace && trace.length ? `${trace.length} samples before the crossing, ${(trace.length * 1e3 / trig.trace_rate_hz).toFixed(1)} ms.` : missing);
}

function showVerdict(status, reason, runId) {
  const el = $("verdict");
  el.className = `verdict ${status}`;
  el.textContent = `${runId || ""}: ${status}${reason ? " — " + reason : ""}`;
  $("verdict-reasons").replaceChildren();
}

// A run's verdict from its record (stop.json, the run_closed event and summary.json merged):
// `verdict` ("success" | "degraded" | "failed" | "aborted") with `verdict_reasons` where the
// record has them; otherwise its status, flagged degraded when the record says so.
export function verdictOf(rec) {
  if (rec.verdict) return { verdict: rec.verdict, status: rec.status, reason: rec.reason,
                            reasons: rec.verdict_reasons || [], fromVerdict: true };
  const degraded = rec.degraded && rec.status === "success";
  return { verdict: degraded ? "degraded" : rec.status, status: rec.status, reason: rec.reason,
           reasons: rec.degraded ? [`degraded: ${rec.degraded}`] : [], fromVerdict: false };
}

function verdictNodes(runId, rec) {
  const v = verdictOf(rec);
  const line = document.createElement("div");
  line.className = `verdict ${v.verdict}`;
  line.textContent = `${runId}: ${v.verdict || "open"}` +
    (v.status && v.status !== v.verdict ? ` (run ${v.status})` : "") + (v.reason ? " — " + v.reason : "");
  const ul = document.createElement("ul");
  ul.className = "reasons";
  ul.replaceChildren(...v.reasons.map((r) => Object.assign(document.createElement("li"), { textContent: r })));
  return { v, line, ul };
}

const FIGURES = [
  ["frames_acquired", "frames acquired", (v) => v],
  ["frames_reconstructed", "frames reconstructed", (v) => v],
  ["tracking_rmse_px", "tracking RMSE vs stage truth", (v) => `${v.toFixed(3)} px`],
  ["trigger_latency_s", "trigger latency", (v) => `${(v * 1e3).toFixed(2)} ms`],
  ["samples_written", "samples written", (v) => v],
  ["samples_delivered", "samples delivered by the DAQ", (v) => v],
  ["samples_lost", "samples lost", (v) => v],
  ["results_error", "results error", (v) => v],
];

// a quality figure's label and value from its name: the unit from the suffix
const UNITS = { _px: "px", _db: "dB", _ms: "ms", _s: "s", _mm: "mm", _hz: "Hz", _v: "V", _pct: "%" };
export function qualityRow(key, value) {
  let label = key, unit = "";
  for (const [suf, u] of Object.entries(UNITS)) if (key.endsWith(suf)) { label = key.slice(0, -suf.length); unit = u; break; }
  label = label.replace(/_/g, " ").replace(/\bsnr\b/gi, "SNR").replace(/\brmse\b/gi, "RMSE")
    .replace(/\bpsnr\b/gi, "PSNR").replace(/\bssim\b/gi, "SSIM");
  const num = typeof value === "number" ? (Number.isInteger(value) ? String(value) : value.toPrecision(4)) : null;
  const text = value === null ? "—" : num !== null ? `${num}${unit ? " " + unit : ""}`
    : typeof value === "object" ? JSON.stringify(value) : String(value);
  return [label, text];
}

function tableRows(pairs) {
  return pairs.map(([label, text]) => {
    const tr = document.createElement("tr");
    tr.innerHTML = "<td></td><td></td>"; tr.children[0].textContent = label; tr.children[1].textContent = text;
    return tr;
  });
}

// The figures of a run's record: the quality figures (`quality`) when it has them, then the rest.
function figureRows(rec) {
  const q = rec.quality && typeof rec.quality === "object" ? rec.quality : null;
  const rows = [];
  if (q) rows.push(...Object.entries(q).map(([k, v]) => qualityRow(k, v)));
  const shown = new Set(rows.map((r) => r[0]));
  for (const [k, label, f] of FIGURES) {
    if (rec[k] === undefined || rec[k] === null || (q && k in q)) continue;
    if (!shown.has(label)) rows.push([label, String(f(rec[k]))]);
  }
  return { rows: tableRows(rows), quality: !!q };
}

function linkTo(runId, name, text) {
  const a = document.createElement("a");
  a.href = q(`/runs/${encodeURIComponent(runId)}/files/${name}`); a.textContent = text || name; a.target = "_blank";
  return a;
}

function exportLink(url) {
  const a = document.createElement("a");
  a.href = q(url); a.textContent = "export.h5"; a.className = "export";
  a.title = "the run as one NeXus-style HDF5 file (what `fsitrack export RUN` writes), made on request";
  return a;
}

function onResult(m) {
  if (m.run_id !== view.runId) { view.runId = null; setRun(m.run_id); }
  view.result = m;
  if (m.calibration) view.scale = m.calibration;
  const c = m.closed || {};
  const rec = { ...(m.stop || {}), ...c, ...(m.summary || {}) };
  const { v, line, ul } = verdictNodes(m.run_id, rec);
  view.verdict = v;
  $("verdict").className = line.className; $("verdict").textContent = line.textContent;
  $("verdict-reasons").replaceChildren(...ul.children);
  const figs = figureRows(rec);
  $("figures").replaceChildren(...figs.rows);
  $("figures-note").textContent = figs.quality ? "" : "this run's record has no quality figures (`quality`): the run's own counts";
  const links = (m.files || []).map((name) => { const span = document.createElement("span"); span.append(linkTo(m.run_id, name), " "); return span; });
  if (m.export) links.push(exportLink(m.export));
  $("files").replaceChildren(...links);
  $("missing").textContent = (m.missing || []).length ? `not available: ${m.missing.join("; ")}` : "";
  drawTraj(); drawTrigger(); loadRuns();
}

// ---------------------------------------------------------------- past runs
async function loadRuns() {
  try {
    const r = await fetch(q("/api/runs"));
    if (!r.ok) return;
    const runs = (await r.json()).sort((a, b) => (b.run_id > a.run_id ? 1 : -1));
    $("runs").replaceChildren(...runs.map((run) => {
      const li = document.createElement("li");
      li.textContent = `${run.run_id}  ${run.stop?.verdict || run.status || "open"}`;
      li.dataset.runId = run.run_id;
      li.onclick = () => showRun(run.run_id, li);
      return li;
    }));
  } catch (e) { view.errors.push(String(e)); }
}

async function showRun(runId, li) {
  document.querySelectorAll("#runs li.sel").forEach((x) => x.classList.remove("sel"));
  li.classList.add("sel");
  const panel = $("run-panel");
  const r = await fetch(q(`/api/runs/${encodeURIComponent(runId)}`));
  if (!r.ok) { panel.textContent = `${runId}: ${await r.text()}`; return; }
  const d = await r.json(), stop = d.info.stop || {};
  const rec = { status: d.info.status, ...stop, ...(d.summary || {}) };
  const { line, ul } = verdictNodes(runId, rec);
  const table = document.createElement("table"); table.className = "figures";
  table.replaceChildren(...figureRows(rec).rows);
  const links = document.createElement("p");
  for (const name of d.files) links.append(linkTo(runId, name), " ");
  if (d.export) links.append(exportLink(d.export));
  const kids = [line, ul, table, links];
  const png = d.files.find((f) => f === "results/panel.png") || d.files.find((f) => f === "results/image.png");
  if (png) { const img = document.createElement("img"); img.src = q(`/runs/${encodeURIComponent(runId)}/files/${png}`); img.alt = png; kids.push(img); }
  else kids.push(Object.assign(document.createElement("p"), { className: "note", textContent: "no panel.png for this run (`fsitrack show RUN` draws it)" }));
  panel.replaceChildren(...kids);
  view.panel = { runId, verdict: line.textContent, reasons: [...ul.children].map((x) => x.textContent),
                 figures: [...table.rows].map((tr) => [tr.cells[0].textContent, tr.cells[1].textContent]),
                 links: [...links.querySelectorAll("a")].map((a) => a.getAttribute("href")) };
}

// ---------------------------------------------------------------- control (with --control only)
async function control(action) {
  const r = await fetch(q(`/api/control/${action}`), {
    method: "POST", headers: { "Content-Type": "application/json", "X-CSRF-Token": csrf }, body: "{}",
  });
  if (!r.ok) alert(`${action}: ${(await r.json().catch(() => ({}))).error || r.status}`);
}
for (const a of ["start", "stop", "abort"]) $(`btn-${a}`).onclick = () => control(a);

drawTrigger(); drawTraj(); loadRuns(); connect();
