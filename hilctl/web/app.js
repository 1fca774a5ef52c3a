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
// The banner says what the loop is doing now, in words: idle (with the last trial's outcome and
// apex), running (tick and time), or a fault (what, at which tick, that the rig is safe, and the
// Recover button); beside it, the protocol run going now, if any.

function fmt(v, digits = 1) { return v === null || v === undefined ? "–" : Number(v).toFixed(digits); }

const TICK_HZ = 2000;
const FAULT_WORDS = {
  sensor: "a sensor or drive stopped answering",
  over_range: "the load cell went over range",
  vcm_range: "the VCM command left its travel",
  vcm_slew: "the VCM command moved faster than its slew limit",
  non_finite: "the model produced a non-finite value",
  estop: "emergency stop",
  overruns: "too many overruns (ticks that missed their deadline)",
  recorder: "the recorder fell behind",
  safe_state_write_failed: "the safe-state command could not be written",
};
let lastStatus = null;
let trialsById = new Map();   // id -> the trial as GET /trials gives it (its metrics)

function faultWords(f) {
  if (typeof f !== "object" || f === null) return String(f);
  // the words the loop gave the fault (its `text`: the reason, the driver flags by name, the
  // preparation's fatigue, the detail); the page's own words for a loop that gives none
  if (f.text) return `${f.text} at tick ${f.tick ?? "?"}`;
  const what = FAULT_WORDS[f.reason] || (f.reason || "unknown fault").replaceAll("_", " ");
  // the detail without the words it repeats: "the recorder fell behind (tick ring full): ..."
  const rest = f.detail && f.detail.startsWith(what) ? f.detail.slice(what.length).trim() : f.detail;
  const detail = rest ? ` (${rest})` : "";
  return `${what}${detail} at tick ${f.tick ?? "?"}`;
}

function recoverHint(s) {
  // a recorder fault leaves the trial's file unfinished: `hilctl recover` rebuilds what it holds
  const last = s.last_trial || {};
  const fault = [...(s.faults || []), ...(last.faults || [])].find((f) => f && f.reason === "recorder");
  if (!fault) return "";
  const command = fault.recover || `hilctl recover ${last.out || "TRIAL.mcap"}`;
  return ` Its file is unfinished: run \`${command}\` to rebuild it.`;
}

function apexText(trial) {
  const m = trial && trial.metrics;
  if (!m) return "";
  const apex = m.steady_apex_m ?? m.max_apex_m;
  return apex === null || apex === undefined ? "" : `, steady apex ${(apex * 1000).toFixed(1)} mm`;
}

function bannerOf(s) {
  const faults = s.faults || [];
  const last = s.last_trial;
  const running = s.loop_trial || (s.active_trial && s.active_trial.status === "running" ? s.active_trial : null);
  if (s.state === "unavailable" && !running) {
    return ["unavailable", "Loop unavailable" + (s.loop_error ? `: ${s.loop_error}` : "")];
  }
  if (s.state === "fault") {
    const words = faults.length ? faults.map(faultWords).join("; ") : "fault latched";
    return ["fault", `FAULT: ${words}. Rig safe: stimulation off, VCM held.` +
      recoverHint(s) + " Press Recover to clear it."];
  }
  if (s.state === "active" || running) {
    const id = (running && running.id) || "";
    // the telemetry's latest tick when it is ahead: a busy loop answers status late
    const tick = Math.max(s.tick ?? 0, trace.lastTick ?? 0);
    const busy = s.state === "unavailable" ? " (the loop is busy and answers status late)" : "";
    return ["running", `Running trial ${id.slice(0, 8)}: tick ${tick}, ${(tick / TICK_HZ).toFixed(1)} s${busy}`];
  }
  if (!last) return ["idle", "Idle: no trial run yet"];
  const known = trialsById.get(last.id);
  // the registry's word once it has one, the loop's until then (it finishes the row last)
  const outcome = known && !["queued", "running"].includes(known.status) ? known.status : last.status;
  return ["idle", `Idle: last trial ${String(last.id).slice(0, 8)} ${outcome}` +
    ` after ${fmt(last.ticks / TICK_HZ, 1)} s${apexText(known)}.` + recoverHint(s)];
}

function showBanner(s) {
  const [state, text] = bannerOf(s);
  const banner = $("banner");
  if (banner.dataset.state !== state && $("message").classList.contains("ok")) say("", true);  // "trial started" was news then, not now
  banner.dataset.state = state;
  if (state !== "running") trace.lastTick = null;  // the next trial counts from its own tick 0
  $("banner-text").textContent = text;
  $("recover").hidden = state !== "fault";
}

async function refreshStatus() {
  let s;
  try { s = await call("GET", "/status"); } catch (err) { return; }
  lastStatus = s;
  const badge = $("state");
  badge.textContent = s.state;
  badge.dataset.state = s.state;
  const t = s.timing || {};
  $("late").textContent = fmt((t.lateness_us || {}).p999);
  $("tet").textContent = fmt((t.tet_us || {}).p99);
  showBanner(s);
  showRun(s.protocol_run || null);
  const active = s.active_trial;
  $("active-trial").textContent = active ? `${active.id.slice(0, 8)} (${active.status})` : "none";
  $("active-trial").dataset.id = active ? active.id : "";
  showStimulationInUse(s.stimulation);
}

// -- the protocol run ------------------------------------------------------------------------

let runShown = null;  // the id of the run in the panel

function duration(s) {
  if (s === null || s === undefined) return "–";
  const t = Math.max(0, Math.round(s));
  const m = Math.floor(t / 60), sec = t % 60;
  return m ? `${m} min ${String(sec).padStart(2, "0")} s` : `${sec} s`;
}

function showRun(run) {
  const panel = $("run-panel");
  panel.hidden = !run;
  runShown = run ? run.id : null;
  if (!run) { panel.dataset.state = "none"; return; }
  const p = run.progress;
  panel.dataset.state = run.status;
  $("run-id").textContent = `${run.id} (${run.status})`;
  $("run-stop").disabled = !["running", "queued"].includes(run.status);
  if (!p) {
    $("run-step").textContent = `${run.protocol}: waiting for its first step`;
    $("run-detail").textContent = "–";
    $("run-bar").value = 0;
    return;
  }
  const label = p.label ? ` "${p.label}"` : "";
  $("run-step").textContent = `${run.protocol}: step ${p.step} of ${p.n_steps}, ${p.kind}${label}`;
  const now = p.state === "rest" ? `rest: ${duration(p.rest_remaining_s)} left`
    : (p.trial_id ? `trial ${p.trial_id.slice(0, 8)}` : p.state);
  const eta = p.eta ? `, done at ${p.eta.slice(11, 19)} UTC` : "";
  $("run-detail").textContent = `${now}; ${duration(p.remaining_s)} to go${eta}` +
    (p.message ? `; ${p.message}` : "");
  $("run-bar").max = p.planned_total_s || 1;
  $("run-bar").value = Math.max(0, (p.planned_total_s || 0) - (p.remaining_s || 0));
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

// Units from the name's suffix (the project's convention: units in names), longest first.
const UNITS = [["_m_per_s2", "m/s²"], ["_m_per_s", "m/s"], ["_ms", "ms"], ["_us", "µs"],
  ["_um", "µm"], ["_mm", "mm"], ["_kg", "kg"], ["_hz", "Hz"], ["_pps", "pps"], ["_deg", "°"],
  ["_ticks", "ticks"], ["_s", "s"], ["_n", "N"], ["_v", "V"], ["_m", "m"]];

function unitOf(name) {
  const hit = UNITS.find(([suffix]) => name.endsWith(suffix));
  return hit ? hit[1] : "";
}

function shown(value) {
  // four significant digits: 0.0002727, -2.996, 1.2; integers and words as they are
  if (typeof value !== "number" || Number.isInteger(value)) return value === null ? "" : String(value);
  return String(Number(value.toPrecision(4)));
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
    input.value = shown(value);
    input.dataset.original = input.value;
    input.title = `${name} = ${value}`;
    input.disabled = !live.has(name);
    input.title += input.disabled ? " (fixed for a trial: give it when starting one)" : " (live: applied at a tick boundary)";
    input.addEventListener("input", () => input.classList.toggle("changed", input.value !== input.dataset.original));
    const th = document.createElement("td");
    th.textContent = name;
    const td = document.createElement("td");
    td.append(input);
    const unit = document.createElement("td");
    unit.className = "unit";
    unit.textContent = unitOf(name);
    tr.append(th, td, unit);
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
  trialsById = new Map(page.trials.map((t) => [t.id, t]));
  if (lastStatus) showBanner(lastStatus);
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

// Away from the plot, the legend reads the last point's values (uPlot would show "--"); over
// it, the values of the point under the cursor.
function legendAtRest(u) {
  const n = u.data[0].length;
  if (u.cursor.idx == null && n) u.setLegend({ idx: n - 1 });
}

const legendValue = (digits) => (u, v) => (v === null || v === undefined ? "–" : Number(v).toFixed(digits));

function calPlot(id, xLabel, series, axes) {
  const el = $(id);
  const opts = {
    width: Math.max(280, el.clientWidth - 2), height: 200,
    legend: { show: true },
    hooks: { setData: [legendAtRest], setCursor: [legendAtRest] },
    scales: { x: { time: false }, y: { range: fromZero }, ...(axes.scales || {}) },
    axes: [{ label: xLabel }, ...axes.y],
    series: [{ label: xLabel, value: legendValue(1) }, ...series],
  };
  calPlots[id] = new uPlot(opts, [[], ...series.map(() => [])], el);
}

function makeCalibrationPlots() {
  const dots = (stroke) => ({ stroke, width: 1.5, points: { show: true, size: 7, fill: stroke } });
  calPlot("plot-ff", "rate (pps)",
    [{ label: "plateau force (N)", value: legendValue(3), ...dots("#2f5d8a") },
     { label: "ripple (%)", value: legendValue(1), scale: "ripple", dash: [4, 4], ...dots("#c07a14") }],
    { scales: { ripple: { range: fromZero } },
      y: [{ label: "plateau force (N)", size: 60 },
          { label: "ripple (%)", scale: "ripple", side: 1, size: 50, grid: { show: false } }] });
  calPlot("plot-rec", "amplitude (V)", [{ label: "force (N)", value: legendValue(3), ...dots("#2f5d8a") }],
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
// One buffer of the last WINDOW_S seconds for every trace; the phase is drawn as coloured bands
// behind the height and force traces (with a legend), not as a line of bare numbers.

const PHASE_BANDS = [  // index = the loop's Phase value
  { name: "flight", color: "rgba(47, 93, 138, 0.10)" },
  { name: "stance", color: "rgba(31, 140, 60, 0.22)" },
  { name: "extended flight", color: "rgba(192, 122, 20, 0.22)" },
  { name: "collapsed", color: "rgba(192, 20, 26, 0.25)" },
];
const trace = { xs: [], cols: { y_m: [], force_n: [], stim: [], phase: [] }, samples: 0, lastTick: null };
const plots = [];

function decimalsFor(splits) {
  // enough decimals that neighbouring ticks read differently (0.95, 1.00, 1.05 — not 1, 1, 1)
  const step = splits.length > 1 ? Math.abs(splits[1] - splits[0]) : 0;
  return step > 0 ? Math.min(6, Math.max(0, Math.ceil(-Math.log10(step) + 1e-9))) : 2;
}

// The tick labels drawn, also kept on the plot's element (data-x-ticks, data-y-ticks): the
// canvas holds only pixels, and the browser test reads what the operator reads.
const tickValues = (axis) => (u, splits) => {
  const d = decimalsFor(splits);
  const labels = splits.map((v) => v.toFixed(d));
  const el = u.root.parentElement;
  el.dataset[axis + "Ticks"] = labels.join(" ");
  el.dataset[axis + "Label"] = u.axes[axis === "x" ? 0 : 1].label;
  return labels;
};

function paddedRange(u, lo, hi) {
  // a span of at least 1 % of the level (or 0.01) so a flat trace keeps several readable ticks
  if (lo === null || hi === null || !Number.isFinite(lo) || !Number.isFinite(hi)) return [0, 1];
  const span = Math.max(hi - lo, Math.abs(hi) * 0.01, 0.01);
  const mid = (hi + lo) / 2;
  return [mid - span * 0.6, mid + span * 0.6];
}

function drawPhaseBands(u) {
  const xs = trace.xs, ph = trace.cols.phase;
  if (!xs.length) return;
  const { ctx } = u;
  const { top, height } = u.bbox;
  ctx.save();
  let start = 0;
  for (let i = 1; i <= xs.length; i++) {
    if (i < xs.length && ph[i] === ph[start]) continue;
    const band = PHASE_BANDS[ph[start]];
    if (band) {
      const x0 = u.valToPos(xs[start], "x", true);
      const x1 = u.valToPos(xs[Math.min(i, xs.length - 1)], "x", true);
      ctx.fillStyle = band.color;
      ctx.fillRect(x0, top, Math.max(1, x1 - x0), height);
    }
    start = i;
  }
  ctx.restore();
}

function makePhaseLegend() {
  const el = $("phase-legend");
  el.append("phase: ");
  for (const band of PHASE_BANDS) {
    const item = document.createElement("span");
    item.className = "legend-item";
    const swatch = document.createElement("span");
    swatch.className = "swatch";
    swatch.style.background = band.color;
    item.append(swatch, band.name);
    el.append(item);
  }
}

function makePlots() {
  for (const el of document.querySelectorAll(".plot")) {
    const field = el.dataset.field;
    const opts = {
      width: Math.max(300, el.clientWidth - 2), height: 190,
      legend: { show: false },
      scales: { x: { time: false }, y: { range: field === "stim" ? [0, 1] : paddedRange } },
      axes: [{ label: "time in trial (s)", values: tickValues("x"), labelSize: 20, size: 30 },
        { label: el.dataset.label, size: 70, space: 24, values: tickValues("y") }],
      series: [{}, { label: el.dataset.label, stroke: "#2f5d8a", width: 1.5 }],
      hooks: field === "stim" ? {} : { drawClear: [drawPhaseBands] },
    };
    plots.push({ el, field, plot: new uPlot(opts, [[], []], el) });
  }
}

let redraw = false;

function onBatch(msg) {
  const fields = msg.fields;
  const it = fields.indexOf("time_s"), itick = fields.indexOf("tick");
  const index = Object.fromEntries(Object.keys(trace.cols).map((f) => [f, fields.indexOf(f)]));
  for (const row of msg.ticks) {
    const t = row[it];
    if (trace.xs.length && t < trace.xs[trace.xs.length - 1]) {  // a new trial
      trace.xs = [];
      for (const f in trace.cols) trace.cols[f] = [];
    }
    trace.xs.push(t);
    for (const f in trace.cols) trace.cols[f].push(row[index[f]]);
    trace.samples += 1;
    trace.lastTick = row[itick];
  }
  const cut = trace.xs.length ? trace.xs[trace.xs.length - 1] - WINDOW_S : 0;
  let drop = 0;
  while (drop < trace.xs.length && trace.xs[drop] < cut) drop++;
  if (drop) {
    trace.xs.splice(0, drop);
    for (const f in trace.cols) trace.cols[f].splice(0, drop);
  }
  for (const p of plots) p.el.dataset.samples = trace.samples;
  $("telemetry").textContent = `${msg.dropped + msg.ring_lost} lost`;
  redraw = true;
}

function draw() {
  if (redraw) {
    for (const p of plots) p.plot.setData([trace.xs.slice(), trace.cols[p.field].slice()]);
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
    if (out) say(`started trial ${out.id.slice(0, 8)}` + (out.protocol_run_id ? ` of protocol run ${out.protocol_run_id}` : ""), true);
    refreshStatus(); refreshTrials();
  });
  $("stop").addEventListener("click", async () => {
    const id = $("active-trial").dataset.id;
    if (!id) { say("no trial is running"); return; }
    await act("trial stopped", () => call("POST", `/trials/${id}/stop`));
    refreshStatus(); refreshTrials();
  });
  $("run-stop").addEventListener("click", async () => {
    if (!runShown) { say("no protocol run is going"); return; }
    const out = await act("protocol run stopped",
      () => call("POST", `/protocol-runs/${encodeURIComponent(runShown)}/stop`));
    if (out && out.message) say(out.message, true);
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
makePhaseLegend();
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
