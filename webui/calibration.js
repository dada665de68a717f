// The teacher's camera calibration page: live view with the detection mask, detector
// sliders, the 12 marker steps, the fitted homography. Every call is a REST request
// with the teacher's token (the same one the lab page keeps in sessionStorage).
"use strict";

const cal = {
  teacher: sessionStorage.getItem("fbb-teacher"),
  status: null, // GET /api/calibration
  b2: null, // GET /api/calibration/ball-friction
  lab: null, // GET /api/state
  busy: false, // a move/capture is running
  frameUrl: null,
  sliderTimer: null,
  saving: false, // Write to rig config waits for the exercise's plans
};

const tapi = (method, path, body) => request(method, path, body, cal.teacher);

function fmt(x, digits = 1) {
  return x == null ? "-" : Number(x).toFixed(digits);
}

// -- login ---------------------------------------------------------------------------
function showLogin(needed) {
  $("login-card").hidden = !needed;
  $("role").textContent = needed ? "observer" : "teacher";
  $("role").className = needed ? "badge" : "badge on";
}

$("login-form").onsubmit = async (ev) => {
  ev.preventDefault();
  try {
    const res = await request("POST", "/api/login", { password: $("password").value });
    cal.teacher = res.token;
    sessionStorage.setItem("fbb-teacher", res.token);
    $("password").value = "";
    showLogin(false);
    refresh();
  } catch (err) {
    say(err.message);
  }
};

$("stop-btn").onclick = () =>
  request("POST", "/api/stop", { reason: "STOP pressed on the calibration page" }).catch((e) => say(e.message));

// -- state polling -------------------------------------------------------------------
async function refresh() {
  try {
    cal.lab = await request("GET", "/api/state");
    $("mode").textContent = `mode ${cal.lab.mode || "?"}`;
    $("rig").textContent = rigLabel(cal.lab);
    const inUse = cal.lab.b2 == null ? ""
      : `The lab's model uses b2 = ${cal.lab.b2.toExponential(3)} N m s/rad.`;
    const progress = planningProgress(cal.lab.planning);
    // every page: the lab is busy planning (a Write, another teacher's activation)
    $("b2-in-use").textContent = progress ? `${inUse} Planning the exercise for it: ${progress}.` : inUse;
    if (cal.saving) $("b2-saved").textContent = savingText(cal.lab.planning);
  } catch (_) { /* the status call below reports */ }
  if (!cal.teacher) return showObserver();
  try {
    cal.status = await tapi("GET", "/api/calibration");
    showLogin(false);
  } catch (err) {
    if (err.status === 401 || err.status === 403) {
      cal.teacher = null;
      sessionStorage.removeItem("fbb-teacher");
      showLogin(true);
    }
    $("cal-message").textContent = err.message;
    return;
  }
  render();
  try {
    cal.b2 = await tapi("GET", "/api/calibration/ball-friction");
  } catch (err) {
    $("b2-prompt").textContent = err.message;
    return;
  }
  renderB2();
}

// Not logged in as the teacher: the measurement's progress is the teacher's, but every
// page sees (from the lab's state) that one runs and why the lab is in calibrate.
function showObserver() {
  showLogin(true);
  for (const id of ["b2-start-btn", "b2-cancel-btn", "b2-save-btn"]) $(id).disabled = true;
  $("b2-prompt").textContent = cal.lab && cal.lab.measuring
    ? "The teacher is measuring the ball's friction b2: the lab is in calibrate until it ends."
    : "";
  $("b2-hands").textContent = "Log in as the teacher to measure b2.";
}

function render() {
  const s = cal.status;
  const active = Boolean(s && s.active);
  $("start-btn").disabled = active;
  $("finish-btn").disabled = !active || s.finishing;
  $("next-btn").disabled = !active || cal.busy || s.finishing;
  $("fit-btn").disabled = !active || cal.busy || s.steps.some((p) => p.u == null);
  $("save-btn").disabled = !active || !s.result;
  $("beam").textContent = active && s.theta_deg != null ? `beam ${fmt(s.theta_deg)} deg` : "beam ?";
  if (!active) {
    $("cal-message").textContent = "Not calibrating. Start puts the lab in hold (beam level) first.";
    return;
  }
  $("cal-message").textContent = s.finishing ? "Finishing: the beam goes back to level."
    : s.capture ? `Capturing step ${s.capture.step}: ${s.capture.found} detections in ${s.capture.frames} frames`
      : s.step ? `Beam at step ${s.step} (${s.settled ? "settled" : "moving"})` : "Calibrating.";
  const d = s.detection;
  $("detection").textContent = !d ? "no frame yet" : d.found ? `found at u ${fmt(d.u)} px, v ${fmt(d.v)} px` : "nothing found";
  for (const key of Object.keys(s.settings)) {
    const input = $(key);
    if (document.activeElement !== input && !cal.sliderTimer) {
      input.value = s.settings[key];
      $(`${key}-value`).textContent = key === "threshold" ? fmt(s.settings[key], 0) : fmt(s.settings[key], 2);
    }
  }
  renderSteps(s);
  if (s.result) {
    const bold = (text) => Object.assign(document.createElement("b"), { textContent: text });
    $("result-figures").replaceChildren(
      "Reprojection error: RMS ", bold(fmt(s.result.rms_mm, 3)), " mm, max ",
      bold(fmt(s.result.max_mm, 3)), ` mm (fitted ${s.result.date})`,
    );
  }
}

function renderSteps(s) {
  const body = $("steps-table").tBodies[0];
  body.innerHTML = "";
  for (const p of s.steps) {
    const tr = document.createElement("tr");
    tr.dataset.step = p.step;
    if (p.step === s.step) tr.className = "current";
    else if (p.u != null) tr.className = "done";
    const cells = [
      `${p.step}/12`, `${p.angle_deg} deg`, `${fmt(p.marker_mm, 0)} mm`,
      p.u == null ? "-" : `${fmt(p.u, 2)}, ${fmt(p.v, 2)}`,
      p.error_mm == null ? "-" : `${fmt(p.error_mm, 3)} mm`,
    ];
    cells.forEach((text, i) => {
      const td = document.createElement("td");
      td.textContent = text;
      if (i === 3) td.className = "pixel";
      tr.append(td);
    });
    const td = document.createElement("td");
    const go = document.createElement("button");
    go.type = "button";
    go.textContent = "Move";
    go.disabled = cal.busy || s.finishing;
    go.onclick = () => moveTo(p.step);
    const cap = document.createElement("button");
    cap.type = "button";
    cap.textContent = "Capture";
    cap.disabled = cal.busy || s.step !== p.step;
    cap.onclick = () => capture(p.step);
    td.append(go, " ", cap);
    tr.append(td);
    body.append(tr);
  }
}

// -- camera view ---------------------------------------------------------------------
async function refreshFrame() {
  if (!cal.teacher || !cal.status || !cal.status.active) return;
  try {
    const res = await fetch("/api/calibration/frame.jpg", { headers: { authorization: `Bearer ${cal.teacher}` } });
    if (!res.ok) return;
    const url = URL.createObjectURL(await res.blob());
    $("cam").src = url;
    if (cal.frameUrl) URL.revokeObjectURL(cal.frameUrl);
    cal.frameUrl = url;
  } catch (_) { /* the next poll tries again */ }
}

// -- actions -------------------------------------------------------------------------
$("start-btn").onclick = async () => {
  try {
    if (cal.lab && !["hold", "stop"].includes(cal.lab.mode)) {
      await tapi("POST", "/api/mode", { mode: "hold" });
    }
    cal.status = await tapi("POST", "/api/calibration/start");
    render();
    refreshFrame();
  } catch (err) {
    $("cal-message").textContent = err.message;
    say(err.message);
  }
};

$("finish-btn").onclick = async () => {
  try {
    await tapi("POST", "/api/calibration/finish");
    refresh();
  } catch (err) {
    say(err.message);
  }
};

// The move's own answer, null if refused: a state poll that was under way may land after
// it and put an older status in cal.status.
async function moveTo(step) {
  $("step-error").textContent = "";
  let moved = null;
  try {
    moved = cal.status = await tapi("POST", "/api/calibration/move", { step });
  } catch (err) {
    $("step-error").textContent = err.message;
  }
  render();
  return moved;
}

async function capture(step) {
  $("step-error").textContent = "";
  cal.busy = true;
  render();
  try {
    cal.status = await tapi("POST", "/api/calibration/capture", { step });
  } catch (err) {
    $("step-error").textContent = err.message;
  }
  cal.busy = false;
  render();
}

$("next-btn").onclick = async () => {
  const next = cal.status.steps.find((p) => p.u == null);
  if (!next) return;
  const moved = await moveTo(next.step);
  if (moved && moved.step === next.step) await capture(next.step);
};

$("fit-btn").onclick = async () => {
  try {
    cal.status = await tapi("POST", "/api/calibration/fit");
    render();
  } catch (err) {
    $("result-figures").textContent = err.message;
  }
};

$("save-btn").onclick = async () => {
  try {
    const res = await tapi("POST", "/api/calibration/save");
    $("saved").textContent = `Saved to ${res.saved.path} (${res.saved.date}); the running rig uses it now.`;
  } catch (err) {
    $("saved").textContent = err.message;
  }
};

for (const input of document.querySelectorAll("input[data-setting]")) {
  input.oninput = () => {
    const key = input.dataset.setting;
    $(`${key}-value`).textContent = key === "threshold" ? fmt(input.value, 0) : fmt(input.value, 2);
    clearTimeout(cal.sliderTimer);
    cal.sliderTimer = setTimeout(async () => {
      cal.sliderTimer = null;
      const error = document.querySelector(`[data-error-for="${key}"]`);
      try {
        cal.status = await tapi("PUT", "/api/calibration/settings", { [key]: Number(input.value) });
        error.textContent = "";
        render();
        refreshFrame();
      } catch (err) {
        error.textContent = err.message;
      }
    }, 150);
  };
}

// -- the ball's friction b2 -------------------------------------------------------------
const PHASES = { lift: "taking the ball off", turn: "tilting the beam", place: "placing the ball", record: "recording the ball's roll" };

function renderB2() {
  const s = cal.b2;
  const active = Boolean(s && s.active);
  const finished = Boolean(s && s.number != null && !s.active);
  $("b2-start-btn").disabled = active;
  $("b2-cancel-btn").disabled = !active && !finished;
  $("b2-cancel-btn").textContent = active ? "Cancel" : "Done";
  const fit = s && s.result;
  $("b2-save-btn").disabled = !(fit && fit.b2 != null);
  if (!s || s.number == null) { // none started, or the last one done with
    $("b2-prompt").textContent = "";
    $("b2-hands").textContent = "";
    $("b2-result").textContent = "not measured yet";
    $("b2-releases").hidden = true;
    return;
  }
  const n = s.tilts.length;
  $("b2-prompt").textContent = active
    ? `Release ${s.release} of ${n} (tilt ${fmt(s.tilts[s.release - 1], 3)} rad): ${s.prompt || PHASES[s.phase] || s.phase}`
    : s.ended ? `Stopped: ${s.ended}.`
      : fit ? `All ${n} releases recorded.` : `All ${n} releases recorded: fitting b2...`;
  $("b2-hands").textContent = s.hands === "lab"
    ? `On the ${cal.lab && cal.lab.rig === "sim" ? "simulated" : "emulated"} rig the lab's own hands place and lift the ball: nothing to do but watch.`
    : "Do what the prompt says; the measurement goes on when the camera sees it done.";
  if (!fit) {
    $("b2-result").textContent = active ? "measuring..."
      : s.ended ? "No b2: the measurement stopped before its last release." : "fitting...";
    $("b2-releases").hidden = true;
    return;
  }
  if (fit.error) {
    $("b2-result").textContent = `No b2: ${fit.error}`;
    return;
  }
  const bold = (text) => Object.assign(document.createElement("b"), { textContent: text });
  $("b2-result").replaceChildren(
    "b2 = ", bold(`${fit.b2.toExponential(3)} N m s/rad`), ` ± ${fit.b2_ci.toExponential(1)} (95 %); `,
    `fit RMS residual ${fmt(1e3 * fit.rms_residual, 2)} mm, R² ${fmt(fit.r_squared, 5)}, `,
    `${fit.frames} frames; level offset ${fmt(1e3 * fit.level_offset, 2)} mrad`,
  );
  const body = $("b2-releases").tBodies[0];
  body.replaceChildren(...fit.releases.map((r) => {
    const tr = document.createElement("tr");
    for (const text of [`${r.release}/${n}`, `${fmt(r.tilt, 3)} rad`, r.frames,
      `${fmt(1e3 * r.rms_residual, 2)} mm`, `${fmt(1e3 * r.d_release, 0)} mm`]) {
      tr.append(Object.assign(document.createElement("td"), { textContent: String(text) }));
    }
    return tr;
  }));
  $("b2-releases").hidden = false;
}

$("b2-start-btn").onclick = async () => {
  $("b2-error").textContent = "";
  $("b2-saved").textContent = "";
  const text = $("b2-tilts").value.trim();
  const tilts = text ? text.split(/[\s,]+/).filter(Boolean).map(Number) : null;
  try {
    if (cal.lab && cal.lab.mode !== "hold") await tapi("POST", "/api/mode", { mode: "hold" });
    cal.b2 = await tapi("POST", "/api/calibration/ball-friction/start", tilts ? { tilts } : {});
    renderB2();
  } catch (err) {
    $("b2-error").textContent = err.message;
  }
};

$("b2-cancel-btn").onclick = async () => {
  try {
    await tapi("POST", "/api/calibration/ball-friction/cancel");
    refresh();
  } catch (err) {
    say(err.message);
  }
};

// How far the exercise's planning is (a revolve's turns may take half a minute), from
// the lab's state: "" when none runs or it has not counted its steps yet.
function planningProgress(planning) {
  if (!planning || !planning.total) return "";
  return `${planning.message} (${planning.done}/${planning.total})`;
}

// While Write waits for the exercise's planning for the new b2.
function savingText(planning) {
  const base = "Writing b2 and planning the exercise's manoeuvres for it";
  const progress = planningProgress(planning);
  return progress ? `${base}: ${progress}` : `${base}...`;
}

$("b2-save-btn").onclick = async () => {
  cal.saving = true;
  $("b2-saved").textContent = savingText(null);
  try {
    const res = await tapi("POST", "/api/calibration/ball-friction/save");
    $("b2-saved").textContent = `Written to ${res.saved.path} ([model] b2); the running lab uses b2 = ${res.saved.in_use.toExponential(3)} N m s/rad now.`;
  } catch (err) {
    $("b2-saved").textContent = err.message;
  } finally {
    cal.saving = false;
  }
};

refresh();
setInterval(refresh, 500);
setInterval(refreshFrame, 250);
