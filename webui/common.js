// Helpers shared by the lab page (app.js) and the calibration page (calibration.js).
"use strict";

const $ = (id) => document.getElementById(id);

// -- messages: one status line under the top bar, its height fixed so nothing moves ------
let sayTimer = 0;
function say(text, kind = "error") {
  const box = $("messages");
  box.textContent = text;
  box.title = text; // the whole text when it is longer than the line
  box.className = kind;
  clearTimeout(sayTimer);
  sayTimer = setTimeout(() => { box.textContent = ""; box.title = ""; box.className = ""; },
    kind === "error" ? 10000 : 5000);
}

// What the header's rig badge says for /api/state (which rig the lab runs on).
function rigLabel(st) {
  if (st.rig === "sim") return "simulated rig";
  if (st.rig === "emulated") return st.rig_config ? `emulated rig: ${st.rig_config}` : "emulated rig (no hardware)";
  return st.rig ? "real rig" : "rig ?";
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

// A JSON request with an optional bearer token; throws an Error with the server's message
// and the HTTP status.
async function request(method, path, body, token) {
  const headers = { "content-type": "application/json" };
  if (token) headers.authorization = `Bearer ${token}`;
  const res = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  let data = null;
  try { data = await res.json(); } catch (_) { data = null; }
  if (!res.ok) {
    const err = new Error(errorText(data, res.status));
    err.status = res.status;
    err.body = data; // a 422's field and range, for a message next to the field
    throw err;
  }
  return data;
}
