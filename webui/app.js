// The lab page: WebSocket telemetry into plotly plots, REST commands, roles, recordings.
// SI units on the wire; the page shows mm and degrees.
"use strict";

const WINDOW_S = 15; // plot history, s
const MAX_POINTS = 200 * WINDOW_S;
const DEG = 180 / Math.PI;
const $ = (id) => document.getElementById(id);

const app = {
  token: sessionStorage.getItem("fbb-token"),
  teacher: sessionStorage.getItem("fbb-teacher"),
  role: "observer",
  state: null,
  ws: null,
  buf: { t: [], d: [], d_ref: [], theta: [], theta_ref: [], tau: [], alpha: [] },
  replay: null,
  plotDirty: false,
  gainsBuilt: "",
};

// -- messages -------------------------------------------------------------------------
function say(text, kind = "error") {
  const div = document.createElement("div");
  div.className = kind;
  div.textContent = text;
  $("messages").prepend(div);
  setTimeout(() => div.remove(), kind === "error" ? 8000 : 4000);
  while ($("messages").children.length > 4) $("messages").lastChild.remove();
}

function errorText(body, status) {
  if (!body) return `HTTP ${status}`;
  if (typeof body.detail === "string") return body.detail;
  if (body.message) return body.message;
  if (Array.isArray(body.detail) && body.detail.length) {
    const e = body.detail[0];
    return `${(e.loc || []).slice(1).join(".") || "request"}: ${e.msg}`;
  }
  return `HTTP ${status}`;
}

async function api(method, path, body, token = app.token || app.teacher) {
  const headers = { "content-type": "application/json" };
  if (token) headers.authorization = `Bearer ${token}`;
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (_) { data = null; }
  if (!res.ok) {
    const err = new Error(errorText(data, res.status));
    err.status = res.status;
    throw err;
  }
  return data;
}

async function command(method, path, body) {
  try {
    return await api(method, path, body);
  } catch (err) {
    say(err.message);
    if (err.status === 401 || err.status === 403) refreshRole();
    return null;
  }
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
    else if (msg.type === "error") say(msg.message);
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
    b.t.push(s.t);
    b.d.push(s.d == null ? null : s.d * 1000);
    b.d_ref.push(s.d_ref == null ? null : s.d_ref * 1000);
    b.theta.push(s.theta == null ? null : s.theta * DEG);
    b.theta_ref.push(s.theta_ref == null ? null : s.theta_ref * DEG);
    b.tau.push(s.tau);
    b.alpha.push(s.alpha == null ? null : s.alpha * DEG);
  }
  const extra = b.t.length - MAX_POINTS;
  if (extra > 0) for (const k in b) b[k].splice(0, extra);
  const last = samples[samples.length - 1];
  if (last) drawStrip(last);
  app.plotDirty = true;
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
  app.state = st;
  setBadge("mode", `mode ${st.mode || "?"}${st.phase ? " / " + st.phase : ""}`);
  const ok = !st.safety || st.safety.ok;
  setBadge("safety", ok ? "safe" : `stopped: ${st.safety.reason}`, ok ? "on" : "off");
  if (!st.loop_running) setBadge("safety", `loop down: ${st.loop_failure}`, "off");
  $("preset-title").textContent = st.preset_title ? `— ${st.preset_title}` : "";
  for (const el of document.querySelectorAll(".sim-only")) el.hidden = st.rig !== "sim";
  const frame = $("viser");
  if (st.viser_port && !frame.src) {
    const camera = "initialCameraPosition=0.0,-0.32,0.06&initialCameraLookAt=0,0,0";
    frame.src = `${location.protocol}//${location.hostname}:${st.viser_port}/?hideViserLogo&${camera}`;
  }
  const slider = $("ref-slider");
  slider.min = Math.round(st.limits.d_min * 1000);
  slider.max = Math.round(st.limits.d_max * 1000);
  buildModes(st);
  buildGains(st);
  $("rec-start").disabled = !!st.recording || !canCommand();
  $("rec-stop").disabled = !st.recording || !canCommand();
}

// -- roles ----------------------------------------------------------------------------
function canCommand() { return app.role === "driver" || app.role === "teacher"; }

function setRole(role) {
  app.role = role;
  if (role !== "driver" && app.token && role !== "teacher") {
    app.token = null;
    sessionStorage.removeItem("fbb-token");
  }
  setBadge("role", role, role === "observer" ? "" : "on");
  $("driver-btn").textContent = role === "driver" ? "Release driver" : "Request driver";
  for (const el of document.querySelectorAll("#controls button, #controls input, #controls select")) {
    el.disabled = !canCommand() || el.dataset.locked === "1";
  }
  $("teacher-tools").hidden = !app.teacher;
  $("login-form").hidden = !!app.teacher;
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
    sessionStorage.removeItem("fbb-token");
    setRole(app.teacher ? "teacher" : "observer");
    return;
  }
  try {
    const res = await api("POST", "/api/driver", undefined, null);
    app.token = res.token;
    sessionStorage.setItem("fbb-token", res.token);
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
$("preset-activate").onclick = () =>
  api("POST", `/api/presets/${encodeURIComponent($("preset-select").value)}/activate`, undefined, app.teacher)
    .catch((e) => say(e.message));

async function loadPresets() {
  const res = await api("GET", "/api/presets");
  const sel = $("preset-select");
  sel.innerHTML = "";
  for (const [name, p] of Object.entries(res.presets)) {
    const opt = new Option(`${p.title} (${name})`, name, false, name === res.active);
    sel.add(opt);
  }
  for (const e of res.errors) say(`preset skipped: ${e}`);
}

// -- controls -------------------------------------------------------------------------
function buildModes(st) {
  const key = st.limits.modes.join(",") + "|" + st.mode;
  const box = $("mode-buttons");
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
    b.disabled = !canCommand();
    b.onclick = () => setMode(mode);
    box.append(b);
  }
  $("throw-args").hidden = !st.limits.modes.includes("throw");
}

function setMode(mode) {
  const body = { mode };
  if (mode === "throw") {
    body.release = Number($("throw-release").value) / 1000;
    body.target = Number($("throw-target").value) / 1000;
  }
  return command("POST", "/api/mode", body);
}

function buildGains(st) {
  const gains = st.limits.gains;
  const key = JSON.stringify(gains);
  if (app.gainsBuilt === key) return;
  app.gainsBuilt = key;
  const form = $("gains-form");
  form.innerHTML = "";
  for (const [name, g] of Object.entries(gains)) {
    const label = document.createElement("label");
    label.textContent = name;
    label.htmlFor = `gain-${name}`;
    const input = document.createElement("input");
    input.id = `gain-${name}`;
    input.name = name;
    if (typeof g.value === "boolean") {
      input.type = "checkbox";
      input.checked = g.value;
    } else {
      input.type = "number";
      input.step = "any";
      input.min = g.min;
      input.max = g.max;
      input.value = (st.gains && st.gains[name] != null) ? st.gains[name] : g.value;
    }
    input.dataset.locked = g.locked ? "1" : "0";
    input.disabled = g.locked || !canCommand();
    const hint = document.createElement("small");
    hint.textContent = typeof g.value === "boolean"
      ? `${g.help || ""}${g.locked ? " (locked)" : ""}`
      : `${g.min} … ${g.max} ${g.unit || ""}${g.locked ? " (locked)" : ""}`;
    form.append(label, input, hint);
  }
}

$("gains-apply").onclick = () => {
  const values = {};
  for (const input of $("gains-form").querySelectorAll("input")) {
    if (input.dataset.locked === "1") continue;
    values[input.name] = input.type === "checkbox" ? input.checked : Number(input.value);
  }
  return command("PUT", "/api/gains", values).then((r) => r && say("gains applied", "info"));
};

function setReference(mm) {
  $("ref-value").textContent = `${mm.toFixed(0)} mm`;
  return command("PUT", "/api/reference", { d: mm / 1000 });
}
$("ref-slider").oninput = () => { $("ref-value").textContent = `${$("ref-slider").value} mm`; };
$("ref-slider").onchange = () => setReference(Number($("ref-slider").value));

const HALF_BEAM_MM = 85.25; // d1 / 2
$("beam-strip").onclick = (ev) => {
  if (!canCommand() || !app.state) return;
  const r = $("beam-strip").getBoundingClientRect();
  let mm = ((ev.clientX - r.left) / r.width * 2 - 1) * HALF_BEAM_MM;
  mm = Math.max(app.state.limits.d_min * 1000, Math.min(app.state.limits.d_max * 1000, mm));
  $("ref-slider").value = Math.round(mm);
  setReference(Math.round(mm));
};

function drawStrip(s) {
  const pct = (m) => `${50 + (m * 1000 / HALF_BEAM_MM) * 50}%`;
  if (s.d_ref != null) $("strip-ref").style.left = pct(s.d_ref);
  const ball = $("strip-ball");
  ball.hidden = s.d == null;
  if (s.d != null) ball.style.left = pct(Math.max(-0.09, Math.min(0.09, s.d)));
}

$("sim-reset").onclick = () => command("POST", "/api/sim/reset", { d: 0.0 });
$("sim-push-left").onclick = () => command("POST", "/api/sim/push", { velocity: -0.1 });
$("sim-push-right").onclick = () => command("POST", "/api/sim/push", { velocity: 0.1 });

// -- plots ----------------------------------------------------------------------------
const PLOTS = [
  ["plot-d", "ball position d, mm", [["d", "d"], ["d_ref", "d_ref"]]],
  ["plot-theta", "beam angle θ, deg", [["theta", "θ"], ["theta_ref", "θ_ref"]]],
  ["plot-tau", "torque τ, N m", [["tau", "τ"]]],
  ["plot-alpha", "α on the rounded end, deg", [["alpha", "α"]]],
];

function initPlots() {
  for (const [id, title, traces] of PLOTS) {
    Plotly.newPlot(id, traces.map(([, name]) => ({ x: [], y: [], name, mode: "lines", line: { width: 1.5 } })), {
      title: { text: title, font: { size: 12 } },
      margin: { l: 40, r: 8, t: 24, b: 24 },
      showlegend: traces.length > 1,
      legend: { orientation: "h", x: 1, xanchor: "right", y: 1.15 },
      xaxis: { title: { text: "" } },
    }, { displayModeBar: false, responsive: true });
  }
}

function drawPlots() {
  const src = app.replay ? app.replay.data : app.buf;
  if (!app.replay && !app.plotDirty) return;
  app.plotDirty = false;
  for (const [id, , traces] of PLOTS) {
    const layout = {};
    const el = $(id);
    // new arrays each time: Plotly.react skips data arrays it has already seen
    Plotly.react(el, traces.map(([key, name], i) => ({
      ...el.data[i], x: src.t.slice(), y: src[key].slice(), name,
    })), el.layout);
    if (app.replay) {
      const t = app.replay.cursor;
      layout.shapes = [{ type: "line", x0: t, x1: t, yref: "paper", y0: 0, y1: 1, line: { color: "#dc2626" } }];
      Plotly.relayout(el, layout);
    }
  }
  const plotted = $("plot-d");
  plotted.dataset.points = String(src.t.length);
}
setInterval(drawPlots, 100);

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
    ul.append(li);
  }
}

async function startReplay(id) {
  const text = await (await fetch(`/api/recordings/${encodeURIComponent(id)}.csv`)).text();
  const lines = text.trim().split("\n");
  const head = lines.shift().split(",");
  const col = (name) => head.indexOf(name);
  const num = (v, scale) => (v === "" || v === undefined ? null : Number(v) * scale);
  const data = { t: [], d: [], d_ref: [], theta: [], theta_ref: [], tau: [], alpha: [] };
  const scales = { t: 1, d: 1000, d_ref: 1000, theta: DEG, theta_ref: DEG, tau: 1, alpha: DEG };
  for (const line of lines) {
    const cells = line.split(",");
    for (const k in data) data[k].push(num(cells[col(k)], scales[k]));
  }
  const t0 = data.t[0] || 0;
  data.t = data.t.map((t) => t - t0);
  app.replay = { id, data, cursor: 0 };
  const slider = $("replay-slider");
  slider.max = data.t[data.t.length - 1] || 0;
  slider.value = 0;
  $("replay-bar").hidden = false;
  $("plot-mode").textContent = `replay of ${id} (the 3D view replays in its "Replay" panel)`;
}

$("replay-slider").oninput = () => {
  if (!app.replay) return;
  app.replay.cursor = Number($("replay-slider").value);
  $("replay-time").textContent = `${app.replay.cursor.toFixed(2)} s`;
};
$("replay-live").onclick = () => {
  app.replay = null;
  $("replay-bar").hidden = true;
  $("plot-mode").textContent = "live, last 15 s";
  app.plotDirty = true;
};

// -- handout --------------------------------------------------------------------------
async function loadHandout() {
  const h = await api("GET", "/api/handout");
  $("handout-body").innerHTML = h.html || `<p>${h.title}: no handout for this exercise.</p>`;
}

initPlots();
connect();
loadHandout().catch((e) => say(e.message));
loadRecordings().catch((e) => say(e.message));
setRole(app.token ? "driver" : app.teacher ? "teacher" : "observer");
if (app.teacher) loadPresets().catch(() => {});
