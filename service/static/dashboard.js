// The dashboard: one multiplexed event stream (browsers allow ~6 connections per host), and a GET of the
// bake whose event arrived, so the page never has to interpret event payloads beyond the bake id.
"use strict";

const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);
const bakes = new Map();          // id -> status object as GET /v1/bakes/{id} returns it
let tenantGeneration = 0;         // bumped on a token change, so answers fetched for the old tenant are dropped
const tokenInput = document.getElementById("token");
tokenInput.value = localStorage.getItem("probebake.token") || "";
tokenInput.addEventListener("change", () => {
  localStorage.setItem("probebake.token", tokenInput.value.trim());
  tenantGeneration += 1;
  bakes.clear();
  render();
  refreshAll();
  restartStream();
});

function headers(extra = {}) {
  const t = tokenInput.value.trim();
  return t ? { ...extra, Authorization: `Bearer ${t}` } : extra;
}

async function api(path, options = {}) {
  const res = await fetch(path, { ...options, headers: headers(options.headers || {}) });
  if (!res.ok) {
    let detail = `${res.status} ${res.statusText}`;
    try {
      const p = await res.json();
      detail = [`${res.status}`, p.title, p.detail].filter(Boolean).join(" ");
    } catch (_) { /* not problem+json */ }
    throw new Error(detail);
  }
  return res;
}

// ---- rendering -------------------------------------------------------------------------------------

function el(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") e.className = v; else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else e.setAttribute(k, v);
  }
  for (const c of children) e.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return e;
}

function stageRow(stage) {
  const total = stage.total || 0;
  const frac = total > 0 ? Math.min(1, stage.done / total) : 0;
  const complete = total > 0 && stage.done >= total;
  return el("div", { class: "stage" + (complete ? " complete" : ""), "data-stage": stage.name },
    el("span", {}, stage.name),
    el("div", { class: "bar" }, el("div", { style: `width:${(100 * frac).toFixed(1)}%` })),
    el("span", { class: "muted" }, `${stage.done}/${total}`));
}

function bakeRow(b) {
  const actions = el("td", { class: "actions" });
  if (!TERMINAL.has(b.status)) {
    actions.append(el("button", { class: "cancel", onclick: () => cancel(b.id) }, "cancel"));
  }
  if (b.status === "succeeded") {
    actions.append(el("button", { class: "download", onclick: () => download(b.id) }, "volume"));
    actions.append(el("button", { class: "report", onclick: () => showReport(b.id) }, "report"));
  }
  const status = el("td", { class: `status status-${b.status}` }, b.status);
  if (b.error) status.append(el("div", { class: "error" }, typeof b.error === "string" ? b.error : JSON.stringify(b.error)));
  return el("tr", { "data-bake": b.id },
    el("td", { class: "mono" }, b.id),
    status,
    el("td", {}, ...(b.stages || []).map(stageRow)),
    el("td", { class: "muted" }, b.created ? new Date(b.created).toLocaleString() : ""),
    actions);
}

function render() {
  const tbody = document.querySelector("#bakes tbody");
  const rows = [...bakes.values()].sort((a, b) => String(b.created).localeCompare(String(a.created)));
  tbody.replaceChildren(...rows.map(bakeRow));
  document.getElementById("empty").hidden = rows.length > 0;
}

// ---- data ------------------------------------------------------------------------------------------

async function refreshAll() {
  const generation = tenantGeneration;
  try {
    const res = await api("/v1/bakes");
    const body = await res.json();
    if (generation !== tenantGeneration) return;
    const list = Array.isArray(body) ? body : (body.items || body.bakes || []);
    for (const b of list) bakes.set(b.id, b);
    render();
  } catch (e) {
    if (generation === tenantGeneration) setFormError(`listing bakes: ${e.message}`);
  }
}

async function refreshBake(id) {
  const generation = tenantGeneration;
  try {
    const res = await api(`/v1/bakes/${encodeURIComponent(id)}`);
    const status = await res.json();
    if (generation !== tenantGeneration) return;
    bakes.set(id, status);
    render();
  } catch (_) { /* a bake of another tenant or deleted: ignore */ }
}

async function cancel(id) {
  try { await api(`/v1/bakes/${encodeURIComponent(id)}/cancel`, { method: "POST" }); }
  catch (e) { setFormError(`cancel: ${e.message}`); }
  refreshBake(id);
}

async function download(id) {
  try {
    const res = await api(`/v1/bakes/${encodeURIComponent(id)}/volume`);
    const url = URL.createObjectURL(await res.blob());
    const a = el("a", { href: url, download: `${id}.lpv` });
    document.body.append(a); a.click(); a.remove();
    setTimeout(() => URL.revokeObjectURL(url), 10000);
  } catch (e) { setFormError(`download: ${e.message}`); }
}

async function showReport(id) {
  try {
    const res = await api(`/v1/bakes/${encodeURIComponent(id)}/report`);
    const report = await res.json();
    document.getElementById("report-body").textContent = JSON.stringify(report, null, 2);
    document.getElementById("report-id").textContent = id;
    document.getElementById("report-panel").hidden = false;
  } catch (e) { setFormError(`report: ${e.message}`); }
}

function setFormError(msg) { document.getElementById("form-error").textContent = msg; }

// ---- new bake --------------------------------------------------------------------------------------

document.getElementById("bake-form").addEventListener("submit", async (ev) => {
  ev.preventDefault();
  setFormError("");
  const button = document.getElementById("bake-submit");
  button.disabled = true;
  try {
    const form = new FormData();
    form.append("file", document.getElementById("scene-file").files[0]);
    const settings = document.getElementById("scene-settings").value.trim();
    if (settings) form.append("settings", settings);
    const scene = await (await api("/v1/scenes", { method: "POST", body: form })).json();
    const spacing = Number(document.getElementById("spacing").value);
    const body = {
      scene: scene.id,
      layout: { grid: { min: scene.bounds.min, max: scene.bounds.max, spacing } },
      quality: { preset: document.getElementById("preset").value },
    };
    const bake = await (await api("/v1/bakes", {
      method: "POST", body: JSON.stringify(body), headers: { "Content-Type": "application/json" },
    })).json();
    bakes.set(bake.id, bake);
    render();
  } catch (e) {
    setFormError(e.message);
  } finally {
    button.disabled = false;
  }
});

// ---- the event stream ------------------------------------------------------------------------------

let streamAbort = null;
let lastEventId = null;

function setStream(state) {
  const s = document.getElementById("stream");
  s.textContent = `stream: ${state}`;
  s.dataset.state = state;
}

// Parses text/event-stream (WHATWG): blank line ends an event; `data` lines join with "\n".
function parseEvents(buffer, onEvent) {
  const blocks = buffer.split(/\r\n\r\n|\n\n|\r\r/);
  const rest = blocks.pop();
  for (const block of blocks) {
    const ev = { event: "message", data: [], id: null };
    for (const line of block.split(/\r\n|\n|\r/)) {
      if (!line || line.startsWith(":")) continue;
      const i = line.indexOf(":");
      const field = i < 0 ? line : line.slice(0, i);
      const value = i < 0 ? "" : line.slice(i + 1).replace(/^ /, "");
      if (field === "event") ev.event = value;
      else if (field === "data") ev.data.push(value);
      else if (field === "id") ev.id = value;
    }
    if (ev.data.length || ev.id) onEvent({ ...ev, data: ev.data.join("\n") });
  }
  return rest;
}

function bakeIdOf(data) {
  try {
    let d = JSON.parse(data);
    if (typeof d === "string") d = JSON.parse(d);
    return d.bake_id || d.bake || (d.status && d.id) || null;
  } catch (_) { return null; }
}

async function stream() {
  streamAbort = new AbortController();
  const h = headers({ Accept: "text/event-stream" });
  if (lastEventId) h["Last-Event-ID"] = lastEventId;
  try {
    const res = await fetch("/v1/events", { headers: h, signal: streamAbort.signal });
    if (!res.ok) throw new Error(`${res.status}`);
    setStream("live");
    const reader = res.body.pipeThrough(new TextDecoderStream()).getReader();
    let buffer = "";
    for (;;) {
      const { value, done } = await reader.read();
      if (done) break;
      buffer = parseEvents(buffer + value, (ev) => {
        if (ev.id) lastEventId = ev.id;
        const id = bakeIdOf(ev.data);
        if (id) refreshBake(id);
      });
    }
  } catch (e) {
    if (streamAbort.signal.aborted) return;
  }
  setStream("reconnecting");
  setTimeout(stream, 1000);
}

function restartStream() {
  if (streamAbort) streamAbort.abort();
  lastEventId = null;
  stream();
}

async function health() {
  const h = document.getElementById("health");
  try {
    const res = await fetch("/healthz");
    h.textContent = res.ok ? "healthy" : `unhealthy (${res.status})`;
  } catch (_) { h.textContent = "unreachable"; }
}

health();
refreshAll();
stream();
// Bakes of this tenant started elsewhere reach us by the stream; a slow poll covers a stream gap.
setInterval(refreshAll, 15000);
