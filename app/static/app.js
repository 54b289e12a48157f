// TIMR Studio landing page: library, runs with live progress (SSE), a frame viewer with
// box drawing, run form, keyframes and corrections. Plain JS, no external requests.
"use strict";

const ACTIVE = new Set(["queued", "running"]);
const TERMINAL = ["done", "error", "cancelled", "interrupted"];
const MAX_STREAMS = 3; // browsers allow ~6 connections per host over HTTP/1.1

const state = {
  videos: [],
  runs: [],
  video: null, // the selected video
  run: null, // the selected run id
  frame: 0,
  runBoxes: new Map(), // run id -> Map(frame index -> [x, y, w, h])
  keyframes: new Map(), // frame -> box, for the selected video
  streams: new Map(), // run id -> EventSource
  drawing: null, // {x0, y0, x1, y1} in image pixels while dragging
  image: new Image(),
};

const $ = (id) => document.getElementById(id);

function el(tag, props = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else node.setAttribute(k, v);
  }
  for (const c of children) node.append(c instanceof Node ? c : document.createTextNode(String(c)));
  return node;
}

async function api(method, path, body) {
  const opts = { method, headers: {} };
  if (body !== undefined) {
    opts.headers["Content-Type"] = "application/json";
    opts.body = JSON.stringify(body);
  }
  const res = await fetch(path, opts);
  if (res.status === 401) { // token mode, session expired or logged out: log in again
    window.location.assign(`/login?next=${encodeURIComponent(window.location.pathname)}`);
    throw new Error("not logged in");
  }
  if (res.status === 204) return null;
  const data = await res.json().catch(() => ({ detail: res.statusText }));
  if (!res.ok) {
    const err = new Error(data.detail || `${res.status} ${res.statusText}`);
    err.status = res.status;
    throw err;
  }
  return data;
}

function fmtBytes(n) {
  const units = ["B", "KB", "MB", "GB"];
  let i = 0;
  while (n >= 1024 && i < units.length - 1) { n /= 1024; i++; }
  return `${n.toFixed(i ? 1 : 0)} ${units[i]}`;
}

function say(id, text, error = false) {
  const node = $(id);
  node.textContent = text;
  node.className = error ? "error" : "muted";
}

// ------------------------------------------------------------------ videos

async function refreshVideos() {
  state.videos = await api("GET", "/api/videos");
  const body = $("videos").querySelector("tbody");
  body.replaceChildren();
  for (const v of state.videos) body.append(videoRow(v));
  const ready = state.videos.filter((v) => v.state === "ready");
  const waiting = state.videos.find((v) => v.id === state.awaiting);
  if (waiting && waiting.state !== "processing") { // the upload of this tab finished
    state.awaiting = null;
    if (waiting.state === "ready") {
      say("upload-status", `added ${waiting.name} (${waiting.frames} frames)`);
      selectVideo(waiting.id);
    } else {
      say("upload-status", `${waiting.name}: ${waiting.error}`, true);
    }
  }
  if (!state.video && ready.length) selectVideo(ready[0].id);
  clearTimeout(state.videoPoll); // uploads being processed: watch their progress
  if (state.videos.some((v) => v.state === "processing")) {
    state.videoPoll = setTimeout(refreshVideos, 1000);
  }
}

function videoRow(v) {
  const remove = el("td", {}, el("button", { type: "button", onclick: () => deleteVideo(v) }, "delete"));
  if (v.state !== "ready") { // processing (with progress) or failed (with the reason)
    const pct = v.progress === null || v.progress === undefined ? "" : ` ${Math.round(100 * v.progress)} %`;
    const what = v.state === "processing" ? `processing…${pct}` : `failed: ${v.error}`;
    return el("tr", { class: `video-${v.state}` },
      el("td", {}, v.name),
      el("td", { colspan: 4, class: v.state === "failed" ? "error" : "muted" }, what),
      remove);
  }
  const exports = el("td");
  for (const f of ["otb", "got10k", "csv", "json"]) {
    exports.append(el("a", { href: `/api/videos/${v.id}/track?format=${f}` }, f));
  }
  return el("tr", { class: state.video && state.video.id === v.id ? "selected" : "" },
    el("td", {}, el("a", { href: "#", onclick: (e) => { e.preventDefault(); selectVideo(v.id); } }, v.name)),
    el("td", {}, v.frames),
    el("td", {}, `${v.width}×${v.height}, ${fmtBytes(v.size_bytes)}`),
    el("td", {}, v.fps ? v.fps.toFixed(2) : "–"),
    exports,
    remove,
  );
}

async function deleteVideo(v) {
  if (!confirm(`Delete "${v.name}" with all its runs?`)) return;
  await api("DELETE", `/api/videos/${v.id}`);
  if (state.video && state.video.id === v.id) {
    state.video = null;
    $("viewer").hidden = true;
  }
  await Promise.all([refreshVideos(), refreshRuns()]);
}

function upload(event) {
  event.preventDefault();
  const file = $("upload-file").files[0];
  if (!file) return;
  const form = new FormData();
  form.append("file", file);
  if ($("upload-name").value) form.append("name", $("upload-name").value);
  const xhr = new XMLHttpRequest();
  const bar = $("upload-progress");
  bar.hidden = false;
  bar.value = 0;
  xhr.upload.onprogress = (e) => { if (e.lengthComputable) bar.value = e.loaded / e.total; };
  xhr.upload.onload = () => say("upload-status", "checking…");
  xhr.onload = async () => {
    bar.hidden = true;
    let data = {};
    try { data = JSON.parse(xhr.responseText); } catch (_) { /* not JSON */ }
    if (xhr.status === 201) { // on disk; decoded in the background (see the list)
      say("upload-status", `${data.name}: processing…`);
      $("upload-form").reset();
      state.awaiting = data.id;
      await refreshVideos();
    } else {
      say("upload-status", data.detail || `upload failed (${xhr.status})`, true);
    }
  };
  xhr.onerror = () => { bar.hidden = true; say("upload-status", "upload failed (connection)", true); };
  say("upload-status", "uploading…");
  xhr.open("POST", "/api/videos");
  xhr.send(form);
}

// ------------------------------------------------------------------ viewer

async function selectVideo(id) {
  const v = state.videos.find((x) => x.id === id);
  if (!v || v.state !== "ready") return;
  state.video = v;
  state.frame = 0;
  $("viewer").hidden = false;
  $("viewer-title").textContent = `${v.name} — ${v.frames} frames, ${v.width}×${v.height}`;
  const canvas = $("frame-canvas");
  canvas.width = v.width;
  canvas.height = v.height;
  $("frame-slider").max = String(v.frames - 1);
  $("run-frame").max = String(v.frames - 1);
  const annotations = await api("GET", `/api/videos/${v.id}/annotations`);
  state.keyframes = new Map(annotations.map((a) => [a.frame, a.box]));
  const first = state.keyframes.get(0) || v.init_box;
  if (first) setBoxInputs(first);
  const selected = state.runs.find((r) => r.id === state.run);
  if (!selected || selected.video_id !== v.id) selectRun(null);
  showFrame(0);
  refreshVideos();
}

function showFrame(index) {
  const v = state.video;
  if (!v) return;
  state.frame = Math.max(0, Math.min(v.frames - 1, index));
  $("frame-slider").value = String(state.frame);
  $("frame-label").textContent = `${state.frame} / ${v.frames - 1}`;
  $("run-frame").value = String(state.frame);
  state.image.onload = draw;
  state.image.src = `/api/videos/${v.id}/frames/${state.frame}.jpg`;
}

function strokeBox(ctx, box, colour, dashed = false) {
  if (!box) return;
  ctx.save();
  ctx.strokeStyle = colour;
  ctx.lineWidth = Math.max(1.5, state.video.width / 400);
  if (dashed) ctx.setLineDash([6, 4]);
  ctx.strokeRect(box[0], box[1], box[2], box[3]);
  ctx.restore();
}

function draw() {
  const canvas = $("frame-canvas");
  const ctx = canvas.getContext("2d");
  if (state.image.complete && state.image.naturalWidth) ctx.drawImage(state.image, 0, 0);
  const boxes = state.run && state.runBoxes.get(state.run);
  strokeBox(ctx, boxes && boxes.get(state.frame), "#00e5ff");
  strokeBox(ctx, state.keyframes.get(state.frame), "#ffd400");
  const d = state.drawing;
  const pending = d ? normalised(d) : boxInputs();
  if (pending.every(Number.isFinite)) strokeBox(ctx, pending, "#ffffff", true);
}

function normalised(d) {
  return [Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.abs(d.x1 - d.x0), Math.abs(d.y1 - d.y0)];
}

function imagePoint(event) {
  const canvas = $("frame-canvas");
  const rect = canvas.getBoundingClientRect();
  return [(event.clientX - rect.left) * (canvas.width / rect.width),
    (event.clientY - rect.top) * (canvas.height / rect.height)];
}

function setBoxInputs(box) {
  ["box-x", "box-y", "box-w", "box-h"].forEach((id, i) => { $(id).value = box[i].toFixed(1); });
}

function boxInputs() {
  return ["box-x", "box-y", "box-w", "box-h"].map((id) => parseFloat($(id).value));
}

function wireBoxInputs() {
  for (const id of ["box-x", "box-y", "box-w", "box-h"]) $(id).addEventListener("input", draw);
}

function wireCanvas() {
  const canvas = $("frame-canvas");
  canvas.addEventListener("pointerdown", (e) => {
    const [x, y] = imagePoint(e);
    state.drawing = { x0: x, y0: y, x1: x, y1: y };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!state.drawing) return;
    [state.drawing.x1, state.drawing.y1] = imagePoint(e);
    draw();
  });
  canvas.addEventListener("pointerup", () => {
    if (!state.drawing) return;
    const box = normalised(state.drawing);
    state.drawing = null;
    if (box[2] >= 2 && box[3] >= 2) setBoxInputs(box);
    draw();
  });
}

// ------------------------------------------------------------------ runs

function runForm() {
  const body = {
    video_id: state.video.id,
    start_frame: parseInt($("run-frame").value, 10),
    box: boxInputs(),
    mode: $("run-mode").value,
    seed: parseInt($("run-seed").value || "0", 10),
  };
  const max = parseInt($("run-max").value, 10);
  if (max > 0) body.max_frames = max;
  const params = parseParams($("run-params").value);
  if (Object.keys(params).length) body.params = params;
  return body;
}

// "KEY=VALUE, ..." -> {KEY: value}: true/false as booleans, numbers as numbers, the rest as
// text; the server checks names, types and ranges (422 says which).
function parseParams(text) {
  const out = {};
  for (const item of text.split(",").map((s) => s.trim()).filter(Boolean)) {
    const at = item.indexOf("=");
    if (at < 1) throw new Error(`parameters: expected KEY=VALUE, got "${item}"`);
    const key = item.slice(0, at).trim().replaceAll("-", "_");
    const raw = item.slice(at + 1).trim();
    const num = Number(raw);
    out[key] = raw === "true" ? true : raw === "false" ? false
      : raw !== "" && Number.isFinite(num) ? num : raw;
  }
  return out;
}

function paramsText(params) {
  return Object.entries(params || {}).map(([k, v]) => `${k}=${v}`).join(", ");
}

async function startRun(event) {
  event.preventDefault();
  try {
    const run = await api("POST", "/api/runs", runForm());
    say("run-status", `run ${run.id} queued`);
    state.run = run.id;
    await refreshRuns();
  } catch (err) { say("run-status", err.message, true); }
}

async function saveKeyframe() {
  try {
    const frame = parseInt($("run-frame").value, 10);
    const ann = await api("POST", `/api/videos/${state.video.id}/annotations`, { frame, box: boxInputs() });
    state.keyframes.set(ann.frame, ann.box);
    say("run-status", `keyframe saved on frame ${ann.frame}`);
    draw();
  } catch (err) { say("run-status", err.message, true); }
}

async function correctRun() {
  if (!state.run) return;
  try {
    const frame = parseInt($("run-frame").value, 10);
    const run = await api("POST", `/api/runs/${state.run}/correct`, { frame, box: boxInputs() });
    state.keyframes.set(frame, boxInputs());
    say("run-status", `corrected: new run ${run.id} from frame ${frame}`);
    state.run = run.id;
    await refreshRuns();
  } catch (err) { say("run-status", err.message, true); }
}

async function runAction(run, action) {
  try {
    if (action === "delete") {
      await api("DELETE", `/api/runs/${run.id}`);
      if (state.run === run.id) selectRun(null);
    } else {
      const out = await api("POST", `/api/runs/${run.id}/${action}`);
      if (out && out.id !== run.id) state.run = out.id;
    }
  } catch (err) { say("run-status", err.message, true); }
  await refreshRuns();
}

async function selectRun(id) {
  state.run = id;
  $("correct-run").disabled = !id;
  if (!id) { draw(); renderRuns(); return; }
  const run = state.runs.find((r) => r.id === id);
  if (run && (!state.video || state.video.id !== run.video_id)) await selectVideo(run.video_id);
  const data = await api("GET", `/api/runs/${id}/boxes`);
  const boxes = new Map(data.boxes.map((b, i) => [data.start_frame + i, b]));
  state.runBoxes.set(id, boxes);
  renderRuns();
  draw();
}

function progressCell(run) {
  const bar = el("progress", { max: "1", value: String(run.progress) });
  return el("td", {}, bar, ` ${Math.round(run.progress * 100)}%`);
}

function renderRuns() {
  const names = new Map(state.videos.map((v) => [v.id, v.name]));
  const body = $("runs").querySelector("tbody");
  body.replaceChildren();
  for (const r of state.runs) {
    const actions = el("td");
    const add = (label, action) => actions.append(
      el("button", { type: "button", onclick: () => runAction(r, action) }, label));
    if (ACTIVE.has(r.status)) add("cancel", "cancel");
    if (r.status === "interrupted" || r.status === "cancelled") add("resume", "resume");
    if (!ACTIVE.has(r.status)) add("re-run", "rerun");
    add("delete", "delete");
    const status = el("td", { class: `status-${r.status}`, title: r.error || "" }, r.status);
    const changed = paramsText(r.params);  // the run's parameter overrides, "" for none
    const downloads = el("td", {},
      el("a", { href: `/api/runs/${r.id}/boxes` }, "boxes"),
      el("a", { href: `/api/runs/${r.id}/boxes?format=otb` }, "otb"),
      el("a", { href: `/api/runs/${r.id}/trace` }, "trace"));
    const row = el("tr", { class: state.run === r.id ? "selected" : "", id: `run-${r.id}` },
      el("td", {}, el("a", { href: "#", onclick: (e) => { e.preventDefault(); selectRun(r.id); } }, r.id)),
      el("td", {}, names.get(r.video_id) || r.video_id),
      status,
      progressCell(r),
      el("td", {}, r.fps ? r.fps.toFixed(2) : "–"),
      el("td", { title: changed ? `parameters: ${changed}` : "" },
        `${r.tracker === "csrt" ? "csrt" : r.mode} / ${r.seed}${changed ? " *" : ""}`),
      el("td", {}, `${r.start_frame}–${r.direction === "backward" ? r.end_frame + 1 : r.end_frame - 1}`),
      downloads,
      actions,
    );
    body.append(row);
  }
}

async function refreshRuns() {
  state.runs = await api("GET", "/api/runs");
  renderRuns();
  // Live progress: stream the running runs (and the selected one), poll the rest.
  const wanted = state.runs.filter((r) => r.status === "running" || (ACTIVE.has(r.status) && r.id === state.run))
    .slice(0, MAX_STREAMS).map((r) => r.id);
  for (const id of wanted) if (!state.streams.has(id)) watch(id);
  for (const [id, es] of state.streams) {
    if (!wanted.includes(id)) { es.close(); state.streams.delete(id); }
  }
}

function watch(id) {
  const es = new EventSource(`/api/runs/${id}/events`);
  state.streams.set(id, es);
  if (!state.runBoxes.has(id)) state.runBoxes.set(id, new Map());
  es.addEventListener("frame", (e) => {
    const d = JSON.parse(e.data);
    state.runBoxes.get(id).set(d.index, d.box);
    const run = state.runs.find((r) => r.id === id);
    if (run) {
      run.progress = d.progress;
      const row = $(`run-${id}`);
      if (row) row.children[3].replaceWith(progressCell(run));
    }
    if (state.run === id && state.frame === d.index) draw();
  });
  for (const kind of TERMINAL) {
    es.addEventListener(kind, () => {
      es.close();
      state.streams.delete(id);
      refreshRuns();
    });
  }
}

// ------------------------------------------------------------------ start

async function init() {
  $("upload-form").addEventListener("submit", upload);
  $("run-form").addEventListener("submit", startRun);
  $("save-keyframe").addEventListener("click", saveKeyframe);
  $("correct-run").addEventListener("click", correctRun);
  $("frame-slider").addEventListener("input", (e) => showFrame(parseInt(e.target.value, 10)));
  $("prev-frame").addEventListener("click", () => showFrame(state.frame - 1));
  $("next-frame").addEventListener("click", () => showFrame(state.frame + 1));
  $("run-frame").addEventListener("change", (e) => showFrame(parseInt(e.target.value, 10)));
  wireCanvas();
  wireBoxInputs();
  try {
    const h = await api("GET", "/api/health");
    $("health").textContent = `v${h.version}`;
    if (h.viser_url) { // the viser debugger, proxied on this origin (/debugger/)
      $("debugger-link").href = h.viser_url;
      $("debugger-link").hidden = false;
      $("debugger-sep").hidden = false;
    }
    const session = await api("GET", "/api/session");
    $("logout-form").hidden = !session.cookie; // token mode, logged in with the cookie
  } catch (err) { $("health").textContent = err.message; }
  await refreshVideos();
  await refreshRuns();
  setInterval(refreshRuns, 3000);
}

document.addEventListener("DOMContentLoaded", init);
