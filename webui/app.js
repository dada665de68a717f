// The lab page: WebSocket telemetry into live plots (plot.js), REST commands, roles, recordings.
// SI units on the wire; the page shows mm and degrees.
"use strict";

const WINDOW_S = 15; // plot history, s
const MAX_POINTS = 200 * WINDOW_S;
const DEG = 180 / Math.PI;
//: the plotted telemetry columns and their display scale (SI -> mm, degrees)
const PLOTTED = { t: 1, d: 1000, d_measured: 1000, d_ref: 1000, theta: DEG, theta_ref: DEG,
  tau: 1, alpha: DEG, alpha_measured: DEG, d_twin: 1000, theta_twin: DEG,
  alpha_twin: DEG };
const noColumns = () => Object.fromEntries(Object.keys(PLOTTED).map((k) => [k, []]));

const app = {
  token: localStorage.getItem("fbb-token"), // the driver's lease, shared by this browser's tabs
  teacher: sessionStorage.getItem("fbb-teacher"),
  role: "observer",
  stripSeen: 1, // -1 while the beam is turned over (the strip shows it as seen)
  state: null,
  ws: null,
  buf: noColumns(),
  replay: null,
  plots: [], // a LinePlot (plot.js) per PLOTS entry
  plotDirty: false,
  received: 0, // telemetry samples received since the page opened
  gainsBuilt: "",
  sliding: false, // the reference slider is being dragged
  presets: null, // GET /api/presets (teacher)
  editing: null, // the preset being edited: { name, base, fresh }
  shownResults: null, // the recording whose results the panel shows
};

// say, errorText and request come from common.js (shared with the calibration page).
function api(method, path, body, token = app.token || app.teacher) {
  return request(method, path, body, token);
}

async function command(method, path, body) {
  try {
    return await api(method, path, body);
  } catch (err) {
    if (err.status === 422 && err.body && err.body.field) {
      showError(err.body.field, pageMessage(err.body, err.message));
    } else say(err.message);
    if (err.status === 401 || err.status === 403) refreshRole();
    return null;
  }
}

// -- units, labels and messages next to their field ----------------------------------
// SI on the wire; the page shows mm, degrees and mm/s.
const PAGE_UNITS = { m: [1000, "mm"], rad: [DEG, "deg"], "m/s": [1000, "mm/s"] };
const FIELD_LABELS = { d: "reference", release: "release point", target: "target point",
  mode: "mode", velocity: "push", end: "end", drop_d: "drop position" };

function pageUnit(unit) { return PAGE_UNITS[unit] || [1, unit || ""]; }
function fmt(v) { return String(Number(v.toPrecision(6))); }
function short(v) { return String(Number(v.toPrecision(3))); } // a range's ends, for reading

function fieldLabel(name) {
  if (name.startsWith("gains.")) {
    const g = app.state && app.state.limits.gains[name.slice(6)];
    return (g && g.label) || name.slice(6);
  }
  return FIELD_LABELS[name] || name;
}

// A server's 422 as the page says it: the field's label, a range in the page's units.
function pageMessage(body, fallback) {
  if (!body || !body.field || !body.message) return fallback;
  const label = fieldLabel(body.field);
  if (body.range) {
    const [k, u] = pageUnit(body.range.unit);
    return `${label}: must be within [${fmt(body.range.min * k)}, ${fmt(body.range.max * k)}] ${u}`.trim();
  }
  const prefix = `${body.field}: `;
  return `${label}: ${body.message.startsWith(prefix) ? body.message.slice(prefix.length) : body.message}`;
}

// A message next to the control it is about (its data-error-for); else in the status line.
function showError(fieldName, text) {
  const el = document.querySelector(`#controls [data-error-for="${CSS.escape(fieldName)}"]`);
  if (!el) { say(text); return; }
  el.textContent = text;
  const input = document.querySelector(`#controls [data-field="${CSS.escape(fieldName)}"]`);
  if (input) input.classList.add("invalid");
}

function clearControlErrors() {
  for (const el of document.querySelectorAll("#controls .field-error")) el.textContent = "";
  for (const el of document.querySelectorAll("#controls .invalid")) el.classList.remove("invalid");
}

// The number typed into `input` in SI units, within [lo, hi] (SI); null, with a message
// next to the field, when it is empty, not a number or out of range.
function readNumber(input, fieldName, lo, hi, unit) {
  const [k, u] = pageUnit(unit);
  const label = fieldLabel(fieldName);
  const text = input.value.trim();
  if (text === "" || !Number.isFinite(Number(text))) {
    showError(fieldName, `${label}: enter a number${u ? ` in ${u}` : ""}`);
    return null;
  }
  const si = Number(text) / k;
  const tol = 1e-9 * Math.max(1, Math.abs(lo), Math.abs(hi)); // mm -> m rounding at a limit
  if (si < lo - tol || si > hi + tol) {
    showError(fieldName, `${label}: must be within [${fmt(lo * k)}, ${fmt(hi * k)}] ${u}`.trim());
    return null;
  }
  return Math.min(hi, Math.max(lo, si));
}

// -- WebSocket ------------------------------------------------------------------------
function connect(delay = 500) {
  const proto = location.protocol === "https:" ? "wss" : "ws";
  const ws = new WebSocket(`${proto}://${location.host}/ws`);
  app.ws = ws;
  ws.onopen = () => {
    setBadge("conn", "connected", "on");
    if (app.token) ws.send(JSON.stringify({ type: "auth", id: "auth", token: app.token }));
    delay = 500;
  };
  ws.onclose = () => {
    setBadge("conn", "offline: reconnecting", "off");
    setTimeout(() => connect(Math.min(delay * 2, 8000)), delay);
  };
  ws.onmessage = (ev) => {
    const msg = JSON.parse(ev.data);
    if (msg.type === "telemetry") onTelemetry(msg.samples);
    else if (msg.type === "state") onState(msg);
    else if (msg.type === "event") onEvent(msg);
    else if (msg.type === "error") showError(msg.field || "", pageMessage(msg, msg.message));
    else if (msg.type === "ack" && msg.id === "auth") {
      setRole(msg.result.role === "observer" && app.teacher ? "teacher" : msg.result.role);
    }
  };
}

function setBadge(id, text, cls = "") {
  const el = $(id);
  el.textContent = text;
  el.className = `badge ${cls}`;
}

function onTelemetry(samples) {
  const b = app.buf;
  for (const s of samples) {
    for (const k in PLOTTED) b[k].push(s[k] == null ? null : s[k] * PLOTTED[k]);
  }
  app.received += samples.length;
  const extra = b.t.length - MAX_POINTS;
  if (extra > 0) for (const k in b) b[k].splice(0, extra);
  const last = samples[samples.length - 1];
  if (last) drawStrip(last);
  if (!app.replay) app.plotDirty = true; // a replay shows the recording: nothing new to draw
}

function onEvent(msg) {
  const kind = msg.kind;
  if (kind === "safety" || kind === "error") say(`${kind}: ${msg.message}`);
  else if (kind !== "plan" && kind !== "physics") say(msg.message, "info");
  if (kind === "driver" || kind === "preset") refreshRole();
  if (kind === "preset") loadHandout();
  if (kind === "recording") loadRecordings();
}

function onState(st) {
  const switched = app.state && app.state.preset !== st.preset;
  app.state = st;
  if (switched) loadRecordings(); // another exercise: its own results, not the last one's
  setBadge("mode", `mode ${st.mode || "?"}${st.phase ? " / " + st.phase : ""}`);
  const ok = !st.safety || st.safety.ok;
  setBadge("safety", ok ? "safe" : `stopped: ${st.safety.reason}`, ok ? "on" : "off");
  if (!st.loop_running) setBadge("safety", `loop down: ${st.loop_failure}`, "off");
  $("preset-title").textContent = st.preset_title ? `— ${st.preset_title}` : "";
  $("rig").textContent = rigLabel(st);
  $("goal").textContent = st.preset_goal ? `Goal: ${st.preset_goal}` : "";
  for (const el of document.querySelectorAll(".sim-only")) el.hidden = st.rig !== "sim";
  const frame = $("viser");
  $("viser-note").textContent = st.viser_note || ""; // "the 3D view is starting", or why not
  $("viser-note").hidden = !st.viser_note;
  if (st.viser_port && !frame.src) frame.src = viewUrl(st.viser_port);
  const slider = $("ref-slider");
  slider.min = Math.round(st.limits.d_min * 1000);
  slider.max = Math.round(st.limits.d_max * 1000);
  if (!app.sliding && st.reference) { // every page shows the reference the loop has
    slider.value = Math.round(st.reference.d * 1000);
    $("ref-value").textContent = `${slider.value} mm`;
  }
  buildModes(st);
  buildGains(st);
  syncGains(st);
  $("mode-hint").textContent = modeHint(st);
  // the round entry's wait: the simulated and emulated rigs' hand places the ball
  $("tip-entry").hidden = !(st.mode === "balance_round" && st.phase === "wait_ball" && hasHands(st));
  enableControls();
  $("rec-start").disabled = !!st.recording || !canCommand();
  $("rec-stop").disabled = !st.recording || !canCommand();
}

// -- roles ----------------------------------------------------------------------------
function canCommand() { return app.role === "driver" || app.role === "teacher"; }

function setRole(role) {
  app.role = role;
  if (role !== "driver" && app.token && role !== "teacher") {
    app.token = null;
    localStorage.removeItem("fbb-token");
  }
  setBadge("role", role, role === "observer" ? "" : "on");
  $("driver-btn").textContent = role === "driver" ? "Release driver" : "Request driver";
  enableControls();
  $("teacher-tools").hidden = !app.teacher;
  $("login-form").hidden = !!app.teacher;
}

// Controls work for the driver (and teacher); a mode button only when the loop may go there.
function enableControls() {
  const allowed = (app.state && app.state.allowed_modes) || null;
  for (const el of document.querySelectorAll("#controls button, #controls input, #controls select")) {
    let off = !canCommand() || el.dataset.locked === "1";
    if (el.dataset.mode && allowed) off = off || !allowed.includes(el.dataset.mode);
    el.disabled = off;
  }
}

// The simulated and emulated rigs place the ball themselves; on hardware a person does.
function hasHands(st) { return st.rig === "sim" || st.rig === "emulated"; }

// What to do next, under the mode buttons: after a stop the way back to a running exercise.
function modeHint(st) {
  if (!st.loop_running) return "The control loop is not running: ask your teacher.";
  if (st.mode === "stop") {
    const why = st.safety && st.safety.reason ? ` (${st.safety.reason})` : "";
    const sim = st.rig === "sim" ? "; on the simulator it also puts a fallen ball back" : "";
    return `Stopped${why}. Press hold to re-arm the rig${sim}. Then choose a mode.`;
  }
  if (st.mode === "calibrate" && st.measuring) {
    return "The teacher is measuring the ball's friction (the beam tilts, the ball rolls): the controls return when it finishes.";
  }
  if (st.mode === "calibrate") {
    return "The teacher is calibrating the camera (the ball is off the beam): the controls return when it finishes.";
  }
  if (st.mode === "balance_round" && st.phase === "present") {
    return "The beam turns upright to present the right end's tip (the ball is off the beam).";
  }
  if (st.mode === "balance_round" && st.phase === "wait_ball") {
    const how = !hasHands(st) ? "Put the ball on the tip by hand"
      : "Press Place the ball on the tip";
    return `${how}: balancing starts when the camera sees it there.`;
  }
  const next = st.limits.modes.find((m) => m !== "hold" && m !== "stop");
  if (st.mode === "hold" && next === "balance_round" && st.rig === "sim") {
    return "The ball is off the tip: press Reset ball to put it back there and balance it.";
  }
  if (st.mode === "hold" && next) {
    return `The beam is level and the ball is not controlled: press ${next.replace("_", " ")}.`;
  }
  return "";
}

// Ask the server which role our token has; the ack answers (the WebSocket is authoritative).
function refreshRole() {
  if (app.token && app.ws && app.ws.readyState === WebSocket.OPEN) {
    app.ws.send(JSON.stringify({ type: "auth", id: "auth", token: app.token }));
  } else {
    setRole(app.teacher ? "teacher" : "observer");
  }
}

$("driver-btn").onclick = async () => {
  if (app.role === "driver") {
    await command("DELETE", "/api/driver");
    app.token = null;
    localStorage.removeItem("fbb-token");
    setRole(app.teacher ? "teacher" : "observer");
    return;
  }
  try {
    const name = $("driver-name").value.trim();
    localStorage.setItem("fbb-name", name);
    const res = await api("POST", "/api/driver", name ? { name } : undefined, null);
    app.token = res.token;
    localStorage.setItem("fbb-token", res.token);
    if (app.ws && app.ws.readyState === WebSocket.OPEN) {
      app.ws.send(JSON.stringify({ type: "auth", id: "auth", token: res.token }));
    }
    setRole("driver");
  } catch (err) {
    say(err.message);
  }
};

$("stop-btn").onclick = () => command("POST", "/api/stop", { reason: "STOP pressed on the page" });

$("login-form").onsubmit = async (ev) => {
  ev.preventDefault();
  try {
    const res = await api("POST", "/api/login", { password: $("password").value }, null);
    app.teacher = res.token;
    sessionStorage.setItem("fbb-teacher", res.token);
    $("password").value = "";
    setRole(app.role === "driver" ? "driver" : "teacher");
    loadPresets();
  } catch (err) {
    say(err.message);
  }
};

$("revoke").onclick = () => api("DELETE", "/api/driver", undefined, app.teacher).catch((e) => say(e.message));
$("preset-activate").onclick = async () => {
  const button = $("preset-activate");
  const name = $("preset-select").value;
  button.disabled = true; // a revolve preset with parameters not shipped plans its turns first
  say(`activating ${name}...`, "info");
  try {
    const res = await api("POST", `/api/presets/${encodeURIComponent(name)}/activate`, undefined, app.teacher);
    if (res.warning) say(res.warning); // e.g. the revolve is disabled, and why
  } catch (e) {
    say(e.message);
  } finally {
    button.disabled = false;
  }
};

async function loadPresets(select) {
  const res = await api("GET", "/api/presets");
  app.presets = res;
  const sel = $("preset-select");
  const want = select || sel.value || res.active;
  sel.innerHTML = "";
  for (const [name, p] of Object.entries(res.presets)) {
    sel.add(new Option(`${p.title} (${name})`, name, false, name === want));
  }
  updateExportLink();
  if (app.teacher) for (const e of res.errors) say(`preset skipped: ${e}`);
}

// -- teacher: preset editor, export, import -------------------------------------------
function updateExportLink() {
  const name = $("preset-select").value;
  $("preset-export").href = `/api/presets/${encodeURIComponent(name)}.toml`;
  $("preset-export").download = `${name}.toml`;
}
$("preset-select").onchange = updateExportLink;

// One editor input: `field` is the API's field name, so a 422 lands next to it.
function field(parent, label, fieldName, value, kind = "number") {
  const wrap = document.createElement("label");
  wrap.className = "field";
  wrap.append(`${label} `);
  let input;
  if (kind === "select") {
    input = document.createElement("select");
    for (const [v, text] of [["", "not checked"], ["true", "true"], ["false", "false"]]) {
      input.add(new Option(text, v, false, String(value ?? "") === v));
    }
  } else {
    input = document.createElement("input");
    input.type = kind;
    if (kind === "checkbox") input.checked = !!value;
    else input.value = value ?? "";
    if (kind === "number") input.step = "any";
  }
  input.dataset.field = fieldName;
  const err = document.createElement("small");
  err.className = "field-error";
  err.dataset.errorFor = fieldName;
  wrap.append(input, err);
  parent.append(wrap);
  return input;
}

function openEditor(name, fresh) {
  const base = structuredClone(app.presets.presets[name]);
  const target = fresh ? `${name}-copy` : name;
  app.editing = { base, fresh };
  $("editor-title").textContent = fresh ? `New preset from ${name}` : `Edit ${name}`;
  const box = $("editor-fields");
  box.innerHTML = "";
  const head = document.createElement("fieldset");
  head.innerHTML = "<legend>Preset</legend>";
  field(head, "name", "name", target, "text").readOnly = !fresh;
  field(head, "title", "title", fresh ? `${base.title} (copy)` : base.title, "text");
  // the lab's model beside the rig: the plots' "model" traces, the 3D view's ghost
  field(head, "model beside the rig (twin)", "twin", base.twin !== false, "checkbox");
  const ref = document.createElement("fieldset");
  ref.innerHTML = "<legend>Reference, m</legend>";
  for (const k of ["min", "max", "d"]) field(ref, k, `reference.${k}`, base.reference[k]);
  const gains = document.createElement("fieldset");
  gains.innerHTML = "<legend>Parameters (value, range, locked)</legend>";
  for (const [g, spec] of Object.entries(base.gains)) {
    const row = document.createElement("div");
    row.className = "gain-row";
    row.append(Object.assign(document.createElement("b"), { textContent: g }));
    if (typeof spec.value === "boolean") {
      field(row, "on", `gains.${g}.value`, spec.value, "checkbox");
    } else {
      for (const k of ["value", "min", "max"]) field(row, k, `gains.${g}.${k}`, spec[k]);
      row.append(Object.assign(document.createElement("small"), { textContent: spec.unit || "" }));
    }
    field(row, "locked", `gains.${g}.locked`, spec.locked, "checkbox");
    gains.append(row);
  }
  const crit = document.createElement("fieldset");
  crit.innerHTML = "<legend>Success criteria (empty: not checked)</legend>";
  for (const [c, kind] of Object.entries(app.presets.criteria_kinds)) {
    const label = `${c.replaceAll("_", " ")} (${kind.compare === "equal" ? "must be" : kind.compare}${kind.unit === "bool" ? "" : ", " + kind.unit})`;
    field(crit, label, `criteria.${c}`, base.criteria?.[c], kind.unit === "bool" ? "select" : "number");
  }
  box.append(head, ref, gains, crit);
  clearErrors();
  $("preset-editor").hidden = false;
  $("preset-editor").scrollIntoView({ block: "nearest" });
}

function readEditor() {
  const out = structuredClone(app.editing.base);
  out.criteria = {};
  for (const input of $("editor-fields").querySelectorAll("[data-field]")) {
    const path = input.dataset.field.split(".");
    let value;
    if (input.type === "checkbox") value = input.checked;
    else if (input.type === "text") value = input.value.trim();
    else if (input.tagName === "SELECT") {
      if (input.value === "") continue;
      value = input.value === "true";
    } else if (input.value.trim() === "") {
      if (path[0] === "criteria") continue;
      value = null; // the server names the field: "must be a number"
    } else value = Number(input.value);
    let node = out;
    for (const key of path.slice(0, -1)) node = node[key] ??= {};
    node[path[path.length - 1]] = value;
  }
  return out;
}

function clearErrors() {
  for (const el of document.querySelectorAll("#preset-editor .field-error")) el.textContent = "";
  for (const el of document.querySelectorAll("#preset-editor .invalid")) el.classList.remove("invalid");
}

// Show a 422 next to its field (the API's `field`, e.g. "gains.kp.max"); else below the form.
function showFieldError(fieldName, message) {
  let name = fieldName;
  let target = null;
  while (name && !(target = document.querySelector(`#preset-editor [data-error-for="${CSS.escape(name)}"]`))) {
    name = name.includes(".") ? name.slice(0, name.lastIndexOf(".")) : "";
  }
  if (!target) { $("editor-error").textContent = message; return; }
  target.textContent = message.startsWith(`${fieldName}: `) ? message.slice(fieldName.length + 2) : message;
  const input = document.querySelector(`#preset-editor [data-field="${CSS.escape(name)}"]`);
  if (input) { input.classList.add("invalid"); input.focus(); }
}

$("preset-edit").onclick = () => openEditor($("preset-select").value, false);
$("preset-duplicate").onclick = () => openEditor($("preset-select").value, true);
$("editor-cancel").onclick = () => { $("preset-editor").hidden = true; };
$("preset-editor").onsubmit = async (ev) => {
  ev.preventDefault();
  clearErrors();
  const body = readEditor();
  const restart = $("editor-restart").checked ? "?restart=true" : "";
  const res = await fetch(`/api/presets/${encodeURIComponent(body.name)}${restart}`, {
    method: "PUT",
    headers: { "content-type": "application/json", authorization: `Bearer ${app.teacher}` },
    body: JSON.stringify(body),
  });
  const data = await res.json().catch(() => null);
  if (res.status === 422 && data && data.field) return showFieldError(data.field, data.message);
  if (!res.ok) { $("editor-error").textContent = errorText(data, res.status); return; }
  say(`preset ${body.name} saved`, "info");
  app.editing = { base: data.preset, fresh: false };
  await loadPresets(body.name);
  $("editor-title").textContent = `Edit ${body.name} (saved)`;
  $("editor-fields").querySelector('[data-field="name"]').readOnly = true;
};

$("import-btn").onclick = async () => {
  $("import-error").textContent = "";
  const file = $("import-file").files[0];
  if (!file) { $("import-error").textContent = "choose a .toml file first"; return; }
  const res = await fetch("/api/presets/import", {
    method: "POST",
    headers: { "content-type": "application/toml", authorization: `Bearer ${app.teacher}` },
    body: await file.text(),
  });
  const data = await res.json().catch(() => null);
  if (!res.ok) { $("import-error").textContent = `${file.name}: ${errorText(data, res.status)}`; return; }
  say(`preset ${data.preset.name} imported`, "info");
  await loadPresets(data.preset.name);
};

// -- controls -------------------------------------------------------------------------
function buildModes(st) {
  const key = st.limits.modes.join(",");
  const box = $("mode-buttons");
  for (const b of box.children) b.className = b.dataset.mode === st.mode ? "active" : "";
  if (box.dataset.key === key) return;
  box.dataset.key = key;
  box.innerHTML = "";
  for (const mode of st.limits.modes) {
    if (mode === "stop") continue;
    const b = document.createElement("button");
    b.type = "button";
    b.textContent = mode.replace("_", " ");
    b.dataset.mode = mode;
    b.className = mode === st.mode ? "active" : "";
    b.onclick = () => setMode(mode);
    box.append(b);
  }
  $("throw-args").hidden = !st.limits.modes.includes("throw");
  $("revolve-args").hidden = !st.limits.modes.includes("revolve");
}

function setMode(mode) {
  clearControlErrors();
  const body = { mode };
  if (mode === "throw") {
    const { d_min: lo, d_max: hi } = app.state.limits;
    body.release = readNumber($("throw-release"), "release", lo, hi, "m");
    body.target = readNumber($("throw-target"), "target", lo, hi, "m");
    if (body.release === null || body.target === null) return null; // said next to the field
  }
  if (mode === "revolve") body.end = $("revolve-end").value;
  return command("POST", "/api/mode", body);
}

function buildGains(st) {
  const gains = st.limits.gains;
  const key = JSON.stringify(gains);
  if (app.gainsBuilt === key) return;
  app.gainsBuilt = key;
  const form = $("gains-form");
  form.innerHTML = "";
  const locked = document.createElement("details");
  locked.className = "locked-gains";
  const entries = Object.entries(gains);
  const nLocked = entries.filter(([, g]) => g.locked).length;
  locked.append(Object.assign(document.createElement("summary"),
    { textContent: `${nLocked} more, fixed by the teacher for this exercise` }));
  const grid = document.createElement("div");
  grid.className = "gain-grid";
  locked.append(grid);
  for (const [name, g] of entries) {
    const parent = g.locked ? grid : form;
    const label = document.createElement("label");
    label.textContent = g.label || name;
    label.htmlFor = `gain-${name}`;
    const input = document.createElement("input");
    input.id = `gain-${name}`;
    input.name = name;
    input.dataset.field = `gains.${name}`;
    const [k, u] = pageUnit(g.unit);
    if (typeof g.value === "boolean") {
      input.type = "checkbox";
      input.onchange = () => { input.dataset.dirty = "1"; };
    } else {
      input.type = "number";
      input.step = "any";
      input.min = fmt(g.min * k);
      input.max = fmt(g.max * k);
      input.oninput = () => { input.dataset.dirty = "1"; };
    }
    input.dataset.locked = g.locked ? "1" : "0";
    const hint = document.createElement("small");
    hint.textContent = typeof g.value === "boolean"
      ? (g.locked ? "locked" : "")
      : `${short(g.min * k)} … ${short(g.max * k)} ${u}${g.locked ? ", locked" : ""}`;
    label.title = `${name}: ${g.help || ""}`; // the API's name and what the gain does
    const err = document.createElement("small");
    err.className = "field-error";
    err.dataset.errorFor = `gains.${name}`;
    parent.append(label, input, hint, err);
  }
  if (nLocked) form.append(locked);
}

// Gain fields show the loop's values (what the driver or the teacher set last), except the
// ones being edited here.
function syncGains(st) {
  for (const input of $("gains-form").querySelectorAll("input")) {
    const g = st.limits.gains[input.name];
    const value = st.gains && st.gains[input.name] != null ? st.gains[input.name] : g.value;
    if (input.dataset.dirty === "1" || document.activeElement === input) continue;
    if (input.type === "checkbox") input.checked = !!value;
    else input.value = fmt(value * pageUnit(g.unit)[0]);
  }
}

// Apply sends only the gains edited here, so it never undoes someone else's change.
$("gains-apply").onclick = async () => {
  clearControlErrors();
  const values = {};
  let bad = false;
  const edited = [...$("gains-form").querySelectorAll("input")]
    .filter((i) => i.dataset.locked !== "1" && i.dataset.dirty === "1");
  for (const input of edited) {
    const g = app.state.limits.gains[input.name];
    if (input.type === "checkbox") values[input.name] = input.checked;
    else {
      const v = readNumber(input, `gains.${input.name}`, g.min, g.max, g.unit);
      if (v === null) bad = true;
      else values[input.name] = v;
    }
  }
  if (bad) return null;
  if (!edited.length) { say("no gain changed: edit a value first", "info"); return null; }
  const r = await command("PUT", "/api/gains", values);
  if (r) {
    for (const input of edited) delete input.dataset.dirty;
    say(`gains applied: ${edited.map((i) => fieldLabel(`gains.${i.name}`)).join(", ")}`, "info");
  }
  return r;
};

function setReference(mm) {
  clearControlErrors();
  $("ref-value").textContent = `${mm.toFixed(0)} mm`;
  return command("PUT", "/api/reference", { d: mm / 1000 });
}
$("ref-slider").oninput = () => {
  app.sliding = true; // the state's reference does not move the slider under the hand
  $("ref-value").textContent = `${$("ref-slider").value} mm`;
};
$("ref-slider").onchange = () => {
  app.sliding = false;
  setReference(Number($("ref-slider").value));
};

// Half the flat face (d1 / 2), mm: the strip's ends, from the server's limits.
function halfBeamMm() { return app.state.limits.ball.max * 1000; }
$("beam-strip").onclick = (ev) => {
  if (!canCommand() || !app.state) return;
  const r = $("beam-strip").getBoundingClientRect();
  let mm = app.stripSeen * ((ev.clientX - r.left) / r.width * 2 - 1) * halfBeamMm();
  mm = Math.max(app.state.limits.d_min * 1000, Math.min(app.state.limits.d_max * 1000, mm));
  $("ref-slider").value = Math.round(mm);
  setReference(Math.round(mm));
};

function drawStrip(s) {
  if (!app.state) return;
  // the strip is the beam as seen: after a revolve the face up is the other one, and its
  // d (along the beam) grows to the viewer's left
  const seen = app.stripSeen = Math.cos(s.theta) < 0 ? -1 : 1;
  const pct = (m) => `${50 + (seen * m * 1000 / halfBeamMm()) * 50}%`;
  if (s.d_ref != null) $("strip-ref").style.left = pct(s.d_ref);
  const ball = $("strip-ball");
  const d = s.d != null ? s.d : s.d_measured; // the truth on a simulation, else the camera
  ball.hidden = d == null;
  if (d != null) ball.style.left = pct(Math.max(-0.09, Math.min(0.09, d)));
}

// The open-loop drop (thesis Fig. 5.6): its position's errors show next to its own field.
$("drop-start").onclick = async () => {
  clearControlErrors();
  const { min, max } = app.state.limits.drop;
  const d = readNumber($("drop-d"), "drop_d", min, max, "m");
  if (d === null) return;
  try {
    const reply = await api("POST", "/api/drop", { d });
    say(`drop: the motor goes off in 0.3 s${reply.recording ? `, recorded as ${reply.recording}` : ""}`,
      "info");
    loadRecordings();
  } catch (err) {
    const field = err.body && err.body.field === "d" ? "drop_d" : err.body && err.body.field;
    if (err.status === 422 && field) showError(field, pageMessage(err.body, err.message));
    else say(err.message);
  }
};

$("place-tip").onclick = () => command("POST", "/api/place_tip", { alpha: 0.0 });
$("sim-reset").onclick = () => command("POST", "/api/sim/reset", { d: 0.0 });
$("sim-push-left").onclick = () => command("POST", "/api/sim/push", { velocity: -0.1 });
$("sim-push-right").onclick = () => command("POST", "/api/sim/push", { velocity: 0.1 });

// -- plots ----------------------------------------------------------------------------
const PLOTS = [ // id, title, the y axis's symbol and unit, the traces' columns and names
  ["plot-d", "ball position", "d", "mm",
    [["d_measured", "d camera"], ["d", "d true (sim)"], ["d_ref", "d_ref"],
      ["d_twin", "d model"]]],
  ["plot-theta", "beam angle", "θ", "deg",
    [["theta", "θ"], ["theta_ref", "θ_ref"], ["theta_twin", "θ model"]]],
  ["plot-tau", "motor torque (reported)", "τ", "N m", [["tau", "τ"]]],
  ["plot-alpha", "ball on the rounded end", "α", "deg",
    [["alpha_measured", "α camera"], ["alpha", "α true (sim)"], ["alpha_twin", "α model"]]],
];
//: points drawn per trace: the 15 s window at 40 Hz, about 2 px apart at 1366 px
const MAX_DRAWN = 600;
const X_LABEL = "time since the run's start, s";

function initPlots() {
  app.plots = PLOTS.map(([id, title, axis, unit, traces]) => new LinePlot($(id),
    { title, axis, unit, names: traces.map(([, name]) => name), xLabel: X_LABEL }));
}

// Every `step`-th sample (counted from the first ever received, so the drawn points stay
// the same ones as the window slides), with the times from the run's start.
function decimate(src, total, t0) {
  const n = src.t.length;
  const step = Math.max(1, Math.ceil(n / MAX_DRAWN));
  const first = (step - ((total - n) % step)) % step;
  const out = { t: [] };
  for (const k of Object.keys(src)) if (k !== "t") out[k] = [];
  for (let i = first; i < n; i += step) {
    out.t.push(src.t[i] - t0);
    for (const k in out) if (k !== "t") out[k].push(src[k][i]);
  }
  return out;
}

// Redraws only when something changed: new samples, a replay's cursor, back to live.
function drawPlots() {
  if (!app.plotDirty) return;
  app.plotDirty = false;
  const live = !app.replay;
  const src = live ? app.buf : app.replay.data;
  const t0 = live ? (app.state && app.state.run_start) || 0 : 0;
  const data = decimate(src, live ? app.received : src.t.length, t0);
  const tEnd = data.t.length ? data.t[data.t.length - 1] : 0;
  const [x0, x1] = live ? [Math.max(0, tEnd - WINDOW_S), Math.max(tEnd, WINDOW_S)] : [0, tEnd];
  const cursor = live ? null : app.replay.cursor;
  PLOTS.forEach(([, , , , traces], i) => {
    app.plots[i].setData(data.t, traces.map(([key]) => data[key]), x0, x1, cursor);
  });
  $("plot-d").dataset.points = String(src.t.length);
}
// At most 10 redraws a second, and less when they are slow (software rendering, a busy
// laptop): the plots take at most a quarter of the page's time, so clicks stay prompt.
function plotLoop() {
  const t0 = performance.now();
  drawPlots();
  setTimeout(plotLoop, Math.max(100, 3 * (performance.now() - t0)));
}

// -- recordings and replay ------------------------------------------------------------
$("rec-start").onclick = () => command("POST", "/api/recordings", {}).then(loadRecordings);
$("rec-stop").onclick = () => command("POST", "/api/recordings/stop").then(loadRecordings);

async function loadRecordings() {
  const list = await api("GET", "/api/recordings");
  const ul = $("rec-list");
  ul.innerHTML = "";
  for (const r of list) {
    const li = document.createElement("li");
    const a = document.createElement("a");
    a.href = `/api/recordings/${encodeURIComponent(r.id)}.csv`;
    a.textContent = `${r.id}.csv`;
    a.download = `${r.id}.csv`;
    const meta = document.createElement("a");
    meta.href = `/api/recordings/${encodeURIComponent(r.id)}.json`;
    meta.textContent = "json";
    const play = document.createElement("button");
    play.type = "button";
    play.textContent = "replay";
    play.onclick = () => startReplay(r.id);
    li.append(a, " ", meta, ` ${r.samples ?? "?"} samples${r.active ? " (recording)" : ""} `, play);
    if (r.criteria && r.criteria.length) {
      const badge = document.createElement("button");
      badge.type = "button";
      badge.className = `verdict ${r.passed ? "pass" : "fail"}`;
      badge.textContent = r.passed ? "PASS" : "FAIL";
      badge.title = "show the criteria";
      badge.onclick = () => showResults(r);
      li.append(" ", badge);
    }
    ul.append(li);
  }
  // the results shown are the newest finished run of the exercise now active, never
  // another exercise's table left over from before the teacher switched presets
  const preset = app.state ? app.state.preset : undefined;
  const last = list.find((r) => !r.active && r.preset_name === preset);
  if (last && last.criteria && last.id !== app.shownResults) showResults(last);
  else if (!last && app.shownResults !== null) clearResults();
}

function clearResults() {
  app.shownResults = null;
  $("results-id").textContent = "no finished recording of this exercise yet";
  $("criteria-table").querySelector("tbody").innerHTML = "";
  $("results-verdict").textContent = "";
}

// A criterion's value in the page's units (mm, %, s); null: not measured (e.g. never settled).
function criterionText(value, unit) {
  if (value === null || value === undefined) return "—";
  if (unit === "bool") return value ? "true" : "false";
  if (unit === "m") return `${(value * 1000).toFixed(2)} mm`;
  if (unit === "fraction") return `${(value * 100).toFixed(1)} %`;
  if (unit === "s") return `${value.toFixed(2)} s`;
  return `${Number(value.toPrecision(3))} ${unit}`;
}

function showResults(r) {
  app.shownResults = r.id;
  $("results-id").textContent = `${r.id} (${r.preset_name || "?"})`;
  const kinds = app.presets ? app.presets.criteria_kinds : {};
  const tbody = $("criteria-table").querySelector("tbody");
  tbody.innerHTML = "";
  for (const c of r.criteria) {
    const compare = (kinds[c.name] || {}).compare;
    const sign = compare === "max" ? "≤ " : compare === "min" ? "≥ " : "";
    const tr = document.createElement("tr");
    tr.dataset.criterion = c.name;
    const verdict = c.measurable === false ? "NOT MEASURABLE" : c.pass ? "PASS" : "FAIL";
    for (const text of [c.name.replaceAll("_", " "), sign + criterionText(c.limit, c.unit),
      c.measurable === false ? c.note : criterionText(c.value, c.unit) + (c.source ? " (camera)" : ""),
      verdict]) {
      tr.append(Object.assign(document.createElement("td"), { textContent: text }));
    }
    if (c.note) tr.title = c.note;
    tr.lastChild.className = c.pass ? "pass" : "fail";
    tbody.append(tr);
  }
  $("results-verdict").textContent = r.criteria.length
    ? (r.passed ? "All criteria passed." : "Some criteria failed.")
    : "This exercise has no success criteria.";
}

async function startReplay(id) {
  const text = await (await fetch(`/api/recordings/${encodeURIComponent(id)}.csv`)).text();
  const lines = text.trim().split("\n");
  const head = lines.shift().split(",");
  const col = (name) => head.indexOf(name);
  const num = (v, scale) => (v === "" || v === undefined ? null : Number(v) * scale);
  const data = noColumns();
  for (const line of lines) {
    const cells = line.split(",");
    for (const k in data) data[k].push(num(cells[col(k)], PLOTTED[k]));
  }
  const t0 = data.t[0] || 0;
  data.t = data.t.map((t) => t - t0);
  app.replay = { id, data, cursor: 0 };
  app.plotDirty = true;
  const slider = $("replay-slider");
  slider.max = data.t[data.t.length - 1] || 0;
  slider.value = 0;
  $("replay-bar").hidden = false;
  $("plot-mode").textContent = `replay of ${id} (the 3D view follows)`;
  showView(id, 0);
}

$("replay-slider").oninput = () => {
  if (!app.replay) return;
  app.replay.cursor = Number($("replay-slider").value);
  $("replay-time").textContent = `${app.replay.cursor.toFixed(2)} s`;
  app.plotDirty = true;
  showView(app.replay.id, app.replay.cursor);
};
$("replay-live").onclick = () => {
  app.replay = null;
  $("replay-bar").hidden = true;
  $("plot-mode").textContent = "live, last 15 s";
  app.plotDirty = true;
  showView(null);
};

// -- this page's own 3D view ----------------------------------------------------------
// The frame is square (style.css). The camera's vertical field of view (0.70 rad) takes
// the beam upside down or on end (+-0.11 m) and a throw's ball 0.1 m above it in the top
// 82 % of the frame (below is viser's status sheet in a frame under 576 px); the beam's
// 0.205 m then spans over 60 % of the frame's width.
const VIEW_CAMERA = "initialCameraPosition=0,-0.44,0.03&initialCameraLookAt=0,0,-0.014"
  + "&initialCameraFov=0.70";

// This tab's random name for its 3D view (kept over a reload, so the viser client's URL
// and its cached copy stay the same). It is the path of the view's WebSocket: the
// server knows which viewer is this page's, and the page's replay moves only that one.
function viewerId() {
  let id = sessionStorage.getItem("fbb-viewer");
  if (!/^[0-9a-f]{32}$/.test(id || "")) {
    const bytes = crypto.getRandomValues(new Uint8Array(16));
    id = Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("");
    sessionStorage.setItem("fbb-viewer", id);
  }
  return id;
}

function viewUrl(port) {
  const host = `${location.hostname}:${port}`;
  const ws = `${location.protocol === "https:" ? "wss" : "ws"}://${host}/viewer/${viewerId()}`;
  const query = `hideViserLogo&${VIEW_CAMERA}&websocket=${encodeURIComponent(ws)}`;
  return `${location.protocol}//${host}/?${query}`;
}

// The replay's recording and time for this page's view (null: live); a slider drag sends
// one request at a time, the newest.
const view = { sending: false, next: null };
async function showView(recording, t = 0) {
  if (!$("viser").src) return; // no 3D view on this page
  view.next = { viewer: viewerId(), recording, t };
  if (view.sending) return;
  view.sending = true;
  try {
    while (view.next) {
      const body = view.next;
      view.next = null;
      await api("PUT", "/api/view/replay", body).catch((err) => {
        if (err.status !== 503) say(err.message); // 503: the 3D view is not running
      });
    }
  } finally {
    view.sending = false;
  }
}

// -- handout --------------------------------------------------------------------------
async function loadHandout() {
  const h = await api("GET", "/api/handout");
  if (h.html) { $("handout-body").innerHTML = h.html; return; } // rendered on the server from the handout file
  const p = document.createElement("p");
  p.textContent = `${h.title}: no handout for this exercise.`; // a preset's title is text, never HTML
  $("handout-body").replaceChildren(p);
}

initPlots();
plotLoop();
connect();
loadHandout().catch((e) => say(e.message));
setRole(app.token ? "driver" : app.teacher ? "teacher" : "observer");
$("driver-name").value = localStorage.getItem("fbb-name") || "";
// another tab of this browser took or released the lease: this one follows
window.addEventListener("storage", (ev) => {
  if (ev.key !== "fbb-token") return;
  app.token = ev.newValue;
  if (app.token) refreshRole();
  else setRole(app.teacher ? "teacher" : "observer");
});
loadPresets().then(loadRecordings).catch((e) => say(e.message)); // the criteria's kinds first
