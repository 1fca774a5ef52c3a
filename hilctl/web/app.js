// The operator page: plain JavaScript against /api/v1, uPlot for the live traces.
"use strict";

const API = "/api/v1";
const WINDOW_S = 5;          // seconds of trace on screen
const RATE_HZ = 100;         // telemetry rate asked of the service
const $ = (id) => document.getElementById(id);
const PHASES = ["FLIGHT", "STANCE", "EXT_FLIGHT", "COLLAPSED"];

// -- messages and requests -------------------------------------------------------------------

function say(text, ok = false) {
  const el = $("message");
  el.textContent = text;
  el.className = ok ? "message ok" : "message";
}

function token() { return $("token").value.trim(); }

async function call(method, path, body) {
  const headers = { "Accept": "application/json" };
  if (method !== "GET") headers["Authorization"] = "Bearer " + token();
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const res = await fetch(API + path, {
    method, headers, body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await res.text();
  const data = text ? JSON.parse(text) : null;
  if (!res.ok) {
    const msg = (data && (data.message || data.detail)) || res.statusText;
    throw new Error(`${method} ${path}: ${res.status} ${typeof msg === "string" ? msg : JSON.stringify(msg)}`);
  }
  return data;
}

async function act(label, fn) {
  try { const out = await fn(); say(label, true); return out; }
  catch (err) { say(err.message); return null; }
}

// -- status ----------------------------------------------------------------------------------

// a fault in the words the loop gave it (its `text`: the driver flags by name, the
// preparation's fatigue); an object from an older loop as it came
function faultWords(f) {
  if (typeof f === "string") return "fault: " + f;
  return `fault at tick ${f.tick}: ` + (f.text || JSON.stringify(f));
}

function fmt(v, digits = 1) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }

async function refreshStatus() {
  let s;
  try { s = await call("GET", "/status"); } catch (err) { return; }
  const badge = $("state");
  badge.textContent = s.state;
  badge.dataset.state = s.state;
  $("tick").textContent = s.tick ?? "–";
  $("phase").textContent = s.phase ?? "–";
  const t = s.timing || {};
  $("late").textContent = fmt((t.lateness_us || {}).p999);
  $("tet").textContent = fmt((t.tet_us || {}).p99);
  const faults = s.faults || [];
  $("faults").hidden = faults.length === 0 && !s.loop_error;
  $("faults").textContent = faults.length ? faults.map(faultWords).join("; ")
    : (s.loop_error ? "loop: " + s.loop_error : "");
  const active = s.active_trial;
  $("active-trial").textContent = active ? `${active.id.slice(0, 8)} (${active.status})` : "none";
  $("active-trial").dataset.id = active ? active.id : "";
  showStimulationInUse(s.stimulation);
}

// -- parameters ------------------------------------------------------------------------------

let shownParams = {};
let livePatchable = null;  // the fields PATCH /params accepts, from the OpenAPI schema

async function patchableFields() {
  if (livePatchable === null) {
    const res = await fetch("/openapi.json");
    const schema = await res.json();
    livePatchable = new Set(Object.keys(schema.components.schemas.ParamsPatch.properties));
  }
  return livePatchable;
}

async function loadParams() {
  let p;
  try { p = await call("GET", "/params"); } catch (err) { return; }
  const live = await patchableFields();
  shownParams = { ...p.params, ...(p.limits || {}) };
  const body = $("params").querySelector("tbody");
  body.replaceChildren();
  const names = Object.keys(shownParams).sort((a, b) => live.has(b) - live.has(a));
  for (const name of names) {
    const value = shownParams[name];
    const tr = document.createElement("tr");
    const input = document.createElement("input");
    input.name = name;
    input.value = value === null ? "" : value;
    input.dataset.original = input.value;
    input.disabled = !live.has(name);
    input.title = input.disabled ? "fixed for a trial: give it when starting one" : "live: applied at a tick boundary";
    input.addEventListener("input", () => input.classList.toggle("changed", input.value !== input.dataset.original));
    const th = document.createElement("td");
    th.textContent = name;
    const td = document.createElement("td");
    td.append(input);
    tr.append(th, td);
    body.append(tr);
  }
}

function changedParams() {
  const changes = {};
  for (const input of $("params").querySelectorAll("input.changed")) {
    const text = input.value.trim();
    const num = Number(text);
    changes[input.name] = text === "" ? null : (Number.isFinite(num) && typeof shownParams[input.name] === "number" ? num : text);
  }
  return changes;
}

// -- protocols and trials --------------------------------------------------------------------

async function loadProtocols() {
  let list;
  try { list = await call("GET", "/protocols"); } catch (err) { return; }
  const sel = $("protocol");
  for (const p of list) {
    const opt = document.createElement("option");
    opt.value = p.name;
    opt.textContent = `${p.name} (${p.trials} trials, ${Math.round(p.total_duration_s / 60)} min)`;
    sel.append(opt);
  }
}

function metric(m, key, scale = 1, digits = 1) {
  return m && m[key] !== null && m[key] !== undefined ? (m[key] * scale).toFixed(digits) : "–";
}

async function refreshTrials() {
  let page;
  try { page = await call("GET", "/trials?limit=50"); } catch (err) { return; }
  const body = $("trials").querySelector("tbody");
  body.replaceChildren();
  for (const t of page.trials) {
    const tr = document.createElement("tr");
    tr.dataset.id = t.id;
    tr.dataset.status = t.status;
    const cells = [t.id.slice(0, 8), t.status, t.created_at.replace("T", " ").slice(0, 19),
      t.protocol_name || "", metric(t.metrics, "steady_apex_m", 1000), metric(t.metrics, "hop_frequency_hz", 1, 3)];
    for (const [i, text] of cells.entries()) {
      const td = document.createElement("td");
      td.textContent = text;
      if (i === 1) td.className = "status-" + t.status;
      if (i === 0) td.title = t.error ? `${t.id}\n${t.error}` : t.id;
      tr.append(td);
    }
    const link = document.createElement("td");
    if (t.mcap_url && t.status !== "running") {
      const a = document.createElement("a");
      a.href = t.mcap_url;
      a.textContent = "MCAP";
      a.download = t.id + ".mcap";
      link.append(a);
    }
    tr.append(link);
    body.append(tr);
  }
}

// -- calibration -----------------------------------------------------------------------------
// The curves the stimulation code inverts, drawn from GET /calibrations/{id}: the latest one
// unless the operator picks another; beside them, which calibration and code the loop uses (from
// the status), marked when it is not the one shown.

let calibrationShown = null;   // the run id plotted
let calibrationPicked = false; // the operator chose one: new calibrations do not replace it
let stimulationInUse = null;   // {code, calibration_id} from the loop's status
const calPlots = {};
const fromZero = (u, lo, hi) => [0, (hi > 0 ? hi : 1) * 1.05];  // forces and ripple start at 0

function calPlot(id, xLabel, series, axes) {
  const el = $(id);
  const opts = {
    width: Math.max(280, el.clientWidth - 2), height: 200,
    legend: { show: true },
    scales: { x: { time: false }, y: { range: fromZero }, ...(axes.scales || {}) },
    axes: [{ label: xLabel }, ...axes.y],
    series: [{ label: xLabel }, ...series],
  };
  calPlots[id] = new uPlot(opts, [[], ...series.map(() => [])], el);
}

function makeCalibrationPlots() {
  const dots = (stroke) => ({ stroke, width: 1.5, points: { show: true, size: 7, fill: stroke } });
  calPlot("plot-ff", "rate (pps)",
    [{ label: "plateau force (N)", ...dots("#2f5d8a") },
     { label: "ripple (%)", scale: "ripple", dash: [4, 4], ...dots("#c07a14") }],
    { scales: { ripple: { range: fromZero } },
      y: [{ label: "plateau force (N)", size: 60 },
          { label: "ripple (%)", scale: "ripple", side: 1, size: 50, grid: { show: false } }] });
  calPlot("plot-rec", "amplitude (V)", [{ label: "force (N)", ...dots("#2f5d8a") }],
    { y: [{ label: "force (N)", size: 60 }] });
}

function showFigures(c) {
  const ms = (s) => fmt(s * 1000, 1) + " ms";
  const rows = [
    ["twitch time to peak", ms(c.twitch.time_to_peak_s)],
    ["twitch half relaxation", ms(c.twitch.half_relaxation_s)],
    ["twitch peak force", fmt(c.twitch.peak_force_n, 3) + " N"],
    ["model fit RMS error", c.model_fit ? fmt(c.model_fit.rms_error_n, 4) + " N" : "not fitted"],
    ["pulse width", c.pulse_width_us + " µs"],
    ["force–frequency amplitude", fmt(c.amplitude_v, 1) + " V"],
    ["recruitment rate", fmt(c.recruitment_rate_pps, 0) + " pps"],
    ["rig", c.rig || "?"],
    ["created", c.created.replace("T", " ").slice(0, 19)],
  ];
  const body = $("calibration-figures").querySelector("tbody");
  body.replaceChildren();
  for (const [name, value] of rows) {
    const tr = document.createElement("tr");
    for (const text of [name, value]) {
      const td = document.createElement("td");
      td.textContent = text;
      tr.append(td);
    }
    body.append(tr);
  }
}

async function showCalibration(id) {
  let c;
  try { c = await call("GET", "/calibrations/" + encodeURIComponent(id)); } catch (err) { say(err.message); return; }
  const ff = c.force_frequency, rec = c.recruitment;
  calPlots["plot-ff"].setData([ff.map((p) => p.rate_pps), ff.map((p) => p.plateau_force_n),
    ff.map((p) => p.ripple * 100)]);
  calPlots["plot-rec"].setData([rec.map((p) => p.amplitude_v), rec.map((p) => p.force_n)]);
  $("plot-ff").dataset.points = ff.length;
  $("plot-rec").dataset.points = rec.length;
  showFigures(c);
  calibrationShown = c.run_id;
  $("calibration-id").textContent = c.source === "default" ? `${c.run_id} (shipped default)` : c.run_id;
  $("calibration").dataset.calibrationId = c.run_id;
  showStimulationInUse(stimulationInUse);
}

async function refreshCalibrations() {
  let list;
  try { list = await call("GET", "/calibrations"); } catch (err) { return; }
  const sel = $("calibration-select");
  const key = list.map((c) => c.run_id).join("\n");
  if (sel.dataset.key !== key) {
    const keep = sel.value;
    sel.replaceChildren();
    for (const c of list) {
      const opt = document.createElement("option");
      opt.value = c.run_id;
      opt.textContent = `${c.run_id} (${c.source === "default" ? "default preparation" : c.created.replace("T", " ").slice(0, 16)})`;
      sel.append(opt);
    }
    sel.dataset.key = key;
    sel.value = keep;
  }
  const picked = calibrationPicked && list.some((c) => c.run_id === sel.value);
  const want = picked ? sel.value : (list.length ? list[0].run_id : null);
  if (want !== null && want !== calibrationShown) {
    sel.value = want;
    await showCalibration(want);
  }
}

function showStimulationInUse(stim) {
  stimulationInUse = stim || null;
  const el = $("calibration-in-use");
  el.textContent = stim ? `${stim.code} code, calibration ${stim.calibration_id}` : "– (no loop)";
  el.dataset.calibrationId = stim ? stim.calibration_id : "";
  el.dataset.loop = stim ? "reported" : "none";
  const differs = !!stim && calibrationShown !== null && stim.calibration_id !== calibrationShown;
  el.classList.toggle("differs", differs);
  el.title = differs ? "the loop's trials use another calibration than the one shown" : "";
}

// -- live traces -----------------------------------------------------------------------------

const plots = [];

function makePlots() {
  for (const el of document.querySelectorAll(".plot")) {
    const opts = {
      width: Math.max(300, el.clientWidth - 2), height: 120,
      legend: { show: false },
      scales: { x: { time: false } },
      axes: [{ }, { label: el.dataset.label, size: 60 }],
      series: [{}, { label: el.dataset.label, stroke: "#2f5d8a", width: 1.5 }],
    };
    if (el.dataset.field === "phase") opts.scales.y = { range: [-0.2, 3.2] };
    plots.push({ el, field: el.dataset.field, xs: [], ys: [], samples: 0,
      plot: new uPlot(opts, [[], []], el) });
  }
}

let redraw = false;

function onBatch(msg) {
  const fields = msg.fields;
  const it = fields.indexOf("time_s");
  for (const p of plots) {
    const iy = fields.indexOf(p.field);
    for (const row of msg.ticks) {
      const t = row[it];
      if (p.xs.length && t < p.xs[p.xs.length - 1]) { p.xs = []; p.ys = []; } // a new trial
      p.xs.push(t);
      p.ys.push(row[iy]);
      p.samples += 1;
    }
    const cut = p.xs.length ? p.xs[p.xs.length - 1] - WINDOW_S : 0;
    let drop = 0;
    while (drop < p.xs.length && p.xs[drop] < cut) drop++;
    if (drop) { p.xs.splice(0, drop); p.ys.splice(0, drop); }
    p.el.dataset.samples = p.samples;
  }
  $("telemetry").textContent = `${msg.dropped + msg.ring_lost} lost`;
  redraw = true;
}

function draw() {
  if (redraw) {
    for (const p of plots) p.plot.setData([p.xs, p.ys]);
    redraw = false;
  }
  requestAnimationFrame(draw);
}

function connectTelemetry() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  const ws = new WebSocket(`${scheme}//${location.host}${API}/telemetry?rate_hz=${RATE_HZ}`);
  ws.onopen = () => { $("telemetry").textContent = "on"; };
  ws.onmessage = (ev) => { const msg = JSON.parse(ev.data); if (msg.type === "batch") onBatch(msg); };
  ws.onclose = () => { $("telemetry").textContent = "off"; setTimeout(connectTelemetry, 1000); };
}

// -- wiring ----------------------------------------------------------------------------------

function wire() {
  const saved = sessionStorage.getItem("hilctl-token");
  if (saved) $("token").value = saved;
  $("token").addEventListener("change", () => sessionStorage.setItem("hilctl-token", token()));

  $("estop").addEventListener("click", () => act("e-stop sent", () => call("POST", "/estop")).then(refreshStatus));
  $("recover").addEventListener("click", () => act("recovered", () => call("POST", "/recover")).then(refreshStatus));
  $("trial-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const protocol = $("protocol").value;
    const body = protocol ? { protocol } : {
      initial_height_m: Number($("initial_height_m").value), duration_s: Number($("duration_s").value),
    };
    const out = await act("trial started", () => call("POST", "/trials", body));
    if (out) say(`trial ${out.id.slice(0, 8)} ${out.status}` + (out.tick !== null && out.tick !== undefined ? ` at tick ${out.tick}` : ""), true);
    refreshStatus(); refreshTrials();
  });
  $("stop").addEventListener("click", async () => {
    const id = $("active-trial").dataset.id;
    if (!id) { say("no trial is running"); return; }
    await act("trial stopped", () => call("POST", `/trials/${id}/stop`));
    refreshStatus(); refreshTrials();
  });
  $("calibration-select").addEventListener("change", () => {
    calibrationPicked = true;
    refreshCalibrations();
  });
  $("params-form").addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const changes = changedParams();
    if (!Object.keys(changes).length) { say("no parameter changed"); return; }
    const out = await act("applied", () => call("PATCH", "/params", changes));
    if (out) { say(`applied at tick ${out.tick}`, true); loadParams(); }
  });
}

wire();
makePlots();
makeCalibrationPlots();
requestAnimationFrame(draw);
connectTelemetry();
loadProtocols();
loadParams();
refreshStatus();
refreshTrials();
refreshCalibrations();
setInterval(refreshStatus, 500);
setInterval(refreshTrials, 2000);
setInterval(refreshCalibrations, 10000);  // calibrations are made rarely (hilctl protocol run)
setInterval(() => { if (!$("params").querySelector("input.changed")) loadParams(); }, 5000);
