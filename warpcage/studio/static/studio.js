// warpcage studio: the page is a client of the JSON API in docs/STUDIO.md. Plain JS, nothing fetched but the API.
"use strict";

const TOKEN = new URLSearchParams(location.search).get("token") || "";
const $ = (id) => document.getElementById(id);
const DISPLAY = 384; // sketch canvas size on the page, CSS pixels (longest side)

let state = null; // GET /api/state
let view = null; // orbit: azimuth, elevation, distance, target, fov (degrees, world units)
let viewCamera = null; // camera JSON of the last full-size view render
let cage = null; // GET /api/cage
let lastJob = { id: null, status: null };
let previewVersion = -1;

// ------------------------------------------------------------------------------------------- API
async function api(method, path, body) {
  const headers = { "X-Warpcage-Token": TOKEN };
  let payload;
  if (body instanceof Blob) {
    headers["Content-Type"] = body.type;
    payload = body;
  } else if (body !== undefined) {
    headers["Content-Type"] = "application/json";
    payload = JSON.stringify(body);
  }
  const response = await fetch(path, { method, headers, body: payload });
  if (!response.ok) {
    let message = `${response.status} ${response.statusText}`;
    try { message = (await response.json()).error || message; } catch (_) { /* not JSON */ }
    throw new Error(message);
  }
  return response;
}
const getJSON = async (path) => (await api("GET", path)).json();

function showError(error) {
  const text = String(error && error.message ? error.message : error).split("\n")[0];
  $("error").textContent = text;
  $("error").hidden = false;
}
function clearError() { $("error").hidden = true; $("error").textContent = ""; }
function say(text) { $("status").textContent = text; }

// Run an async UI action: one-line errors in the page, never an unhandled rejection.
function action(fn) {
  return async (...args) => {
    try { clearError(); await fn(...args); } catch (error) { showError(error); }
  };
}

// ------------------------------------------------------------------------------------------- state
async function refreshState() {
  state = await getJSON("/api/state");
  const s = state.scene;
  $("scene-info").textContent = `${s.path} — ${s.splats.toLocaleString()} splats — project ${state.project}`;
  $("up").value = state.settings.up;
  $("iterations").value = state.settings.iterations;
  $("control").value = state.settings.control;
  $("faces").value = state.settings.faces;
  $("selection-info").textContent = state.selection ? `${state.selection.count.toLocaleString()} splats selected` : "whole scene";
  $("cage-info").textContent = state.cage ? `cage V=${state.cage.vertices} F=${state.cage.faces}` : "no cage yet";
  const box = state.settings.pin_box;
  document.querySelectorAll(".pin").forEach((input, i) => { input.value = box ? box[i] : ""; });
  $("pin-info").textContent = box ? `${state.cage && state.cage.pinned !== null ? state.cage.pinned : 0} cage vertices pinned` : "no pins";
  const m = state.deformed && state.deformed.metrics;
  if (m) say(`last deformation: IoU ${(+m.iou_before).toFixed(3)} → ${(+m.iou_after).toFixed(3)}`);
  renderKeys();
  if (state.cage) cage = await getJSON("/api/cage"); else cage = null;
  drawOverlay();
}

// ------------------------------------------------------------------------------------------- view
function defaultView() {
  const fov = 45;
  const distance = state.scene.radius / Math.sin((0.8 * fov * Math.PI) / 360);
  return { azimuth: 0, elevation: 15, distance, target: state.scene.center.slice(), fov };
}

function posesForMode() {
  const mode = $("compare").value;
  const hasAfter = !!state.deformed;
  if (mode === "deformed") return [hasAfter ? "deformed" : "rest"];
  if (mode === "frame") return [state.animation ? "frame" : "rest"];
  if (mode === "rest" || !hasAfter) return ["rest"];
  return ["rest", "deformed"];
}

let viewBusy = false;
let viewPending = null;
function requestView(quality) {
  viewPending = viewPending === "full" ? "full" : quality;
  if (!viewBusy) pumpView();
}
async function pumpView() {
  viewBusy = true;
  $("view").dataset.busy = "1";
  try {
    while (viewPending) {
      const quality = viewPending;
      viewPending = null;
      await renderView(quality);
    }
  } catch (error) {
    showError(error);
  } finally {
    viewBusy = false;
    $("view").dataset.busy = "0";
  }
}

const objectUrls = {};
// Show a blob in an <img>; resolves once the picture is decoded (so what is counted as rendered is on screen).
async function setImage(img, blob) {
  const previous = objectUrls[img.id];
  objectUrls[img.id] = URL.createObjectURL(blob);
  img.src = objectUrls[img.id];
  try { await img.decode(); } catch (_) { /* a replaced src aborts the decode: the newer image follows */ }
  if (previous) URL.revokeObjectURL(previous);
}

async function renderView(quality) {
  const box = $("view").getBoundingClientRect();
  const aspect = box.height / Math.max(box.width, 1);
  let width = quality === "full" ? Math.min(Math.round(box.width), 800) : Math.min(Math.round(box.width / 4), 160);
  width = Math.max(width, 32);
  const height = Math.max(Math.round(width * aspect), 24);
  const poses = posesForMode();
  const frame = +$("scrub").value;
  const images = [$("view-a"), $("view-b")];
  const mode = $("compare").value;
  $("view").className = `mode-${poses.length > 1 ? mode : "single"}`;
  for (let i = 0; i < poses.length; i++) {
    const response = await api("POST", "/api/render", {
      view, width, height, pose: poses[i], frame, format: quality === "full" ? "png" : "jpeg",
    });
    if (quality === "full" && i === 0) viewCamera = JSON.parse(response.headers.get("X-Warpcage-Camera"));
    await setImage(images[i], await response.blob());
  }
  $("view").dataset.rendered = String(+($("view").dataset.rendered || 0) + 1);
  $("view").dataset.quality = quality;
  $("view").dataset.shown = `${poses.length > 1 ? mode : "single"}:${poses.join("+")}`; // what is on screen, for scripts and tests
  drawOverlay();
}

function project(camera, p) {
  const m = camera.world_to_camera;
  const x = m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3];
  const y = m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3];
  const z = m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3];
  if (z <= 1e-6) return null;
  return [camera.fx * x / z + camera.cx, camera.fy * y / z + camera.cy];
}

let lassoPoints = null;
function drawOverlay() {
  const canvas = $("view-overlay");
  const box = canvas.getBoundingClientRect();
  canvas.width = Math.max(1, Math.round(box.width));
  canvas.height = Math.max(1, Math.round(box.height));
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (lassoPoints && lassoPoints.length > 1) {
    ctx.strokeStyle = "#ffd24e";
    ctx.setLineDash([4, 3]);
    ctx.beginPath();
    lassoPoints.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    ctx.stroke();
    ctx.setLineDash([]);
  }
  if (!$("show-cage").checked || !cage || !viewCamera || $("compare").value === "side") return;
  const showDeformed = posesForMode().includes("deformed") && cage.deformed;
  const vertices = showDeformed ? cage.deformed : cage.vertices;
  const sx = canvas.width / viewCamera.width;
  const sy = canvas.height / viewCamera.height;
  const pixels = vertices.map((v) => project(viewCamera, v));
  ctx.strokeStyle = "rgba(78, 161, 255, 0.8)";
  ctx.lineWidth = 1;
  ctx.beginPath();
  for (const face of cage.faces) {
    for (let k = 0; k < 3; k++) {
      const a = pixels[face[k]];
      const b = pixels[face[(k + 1) % 3]];
      if (!a || !b) continue;
      ctx.moveTo(a[0] * sx, a[1] * sy);
      ctx.lineTo(b[0] * sx, b[1] * sy);
    }
  }
  ctx.stroke();
  ctx.fillStyle = "#ff6b6b";
  for (const index of cage.pinned) {
    const p = pixels[index];
    if (p) ctx.fillRect(p[0] * sx - 2, p[1] * sy - 2, 4, 4);
  }
}

function setupView() {
  const element = $("view");
  let drag = null;
  element.addEventListener("pointerdown", (event) => {
    element.setPointerCapture(event.pointerId);
    drag = { x: event.clientX, y: event.clientY, pan: event.shiftKey || event.button === 2 };
    if ($("mouse-mode").value === "lasso") {
      const box = element.getBoundingClientRect();
      lassoPoints = [[event.clientX - box.left, event.clientY - box.top]];
    }
  });
  element.addEventListener("pointermove", (event) => {
    if (!drag) return;
    if (lassoPoints) {
      const box = element.getBoundingClientRect();
      lassoPoints.push([event.clientX - box.left, event.clientY - box.top]);
      drawOverlay();
      return;
    }
    const dx = event.clientX - drag.x;
    const dy = event.clientY - drag.y;
    drag.x = event.clientX;
    drag.y = event.clientY;
    if (drag.pan && viewCamera) {
      const m = viewCamera.world_to_camera;
      const k = (view.distance / viewCamera.fy) * (viewCamera.width / element.getBoundingClientRect().width);
      for (let i = 0; i < 3; i++) view.target[i] -= k * (dx * m[0][i] + dy * m[1][i]);
    } else {
      view.azimuth -= dx * 0.4;
      view.elevation = Math.max(-89, Math.min(89, view.elevation + dy * 0.3));
    }
    requestView("low");
  });
  const release = action(async () => {
    if (!drag) return;
    drag = null;
    if (lassoPoints) {
      const points = lassoPoints;
      lassoPoints = null;
      drawOverlay();
      if (points.length >= 3 && viewCamera) await selectLasso(points);
      return;
    }
    requestView("full");
  });
  element.addEventListener("pointerup", release);
  element.addEventListener("pointercancel", release);
  element.addEventListener("contextmenu", (event) => event.preventDefault());
  let wheelTimer = null;
  element.addEventListener("wheel", (event) => {
    event.preventDefault();
    view.distance *= Math.exp(event.deltaY * 0.001);
    requestView("low");
    clearTimeout(wheelTimer);
    wheelTimer = setTimeout(() => requestView("full"), 200);
  }, { passive: false });
  element.addEventListener("keydown", (event) => {
    const steps = { ArrowLeft: [5, 0], ArrowRight: [-5, 0], ArrowUp: [0, 5], ArrowDown: [0, -5] };
    if (!(event.key in steps)) return;
    event.preventDefault();
    view.azimuth += steps[event.key][0];
    view.elevation = Math.max(-89, Math.min(89, view.elevation + steps[event.key][1]));
    requestView("full");
  });
  $("compare").addEventListener("change", () => requestView("full"));
  $("wipe").addEventListener("input", () => { $("view-b").style.clipPath = `inset(0 0 0 ${$("wipe").value}%)`; });
  $("wipe").addEventListener("pointerdown", (event) => event.stopPropagation());
  $("show-cage").addEventListener("change", drawOverlay);
  $("view-b").style.clipPath = "inset(0 0 0 50%)";
  window.addEventListener("resize", () => requestView("full"));
}

async function selectLasso(points) {
  const box = $("view").getBoundingClientRect();
  const sx = viewCamera.width / box.width;
  const sy = viewCamera.height / box.height;
  const loop = points.map(([x, y]) => [x * sx, y * sy]);
  const result = await (await api("PUT", "/api/selection", { lasso: { camera: viewCamera, loops: [loop] } })).json();
  say(`selected ${result.count.toLocaleString()} splats; press Rebuild cage to wrap them`);
  await refreshState();
}

// ------------------------------------------------------------------------------------------- sketch
const sketch = {
  camera: null, // the sketch view (camera JSON)
  mask: document.createElement("canvas"), // white where the object is, transparent elsewhere, sketch pixels
  backdrop: null, // ImageBitmap of the rest render from the sketch view
  loops: null, // outline loops being dragged, sketch pixels
  undo: [],
  scale: 1,
};

function sketchContext() { return sketch.mask.getContext("2d", { willReadFrequently: true }); }

function sizeSketch(camera) {
  sketch.camera = camera;
  sketch.mask.width = camera.width;
  sketch.mask.height = camera.height;
  sketch.scale = DISPLAY / Math.max(camera.width, camera.height);
  const canvas = $("sketch");
  canvas.width = Math.round(camera.width * sketch.scale);
  canvas.height = Math.round(camera.height * sketch.scale);
  canvas.style.width = `${canvas.width}px`;
  canvas.style.height = `${canvas.height}px`;
}

function drawSketch() {
  const canvas = $("sketch");
  const ctx = canvas.getContext("2d");
  ctx.fillStyle = "#000";
  ctx.fillRect(0, 0, canvas.width, canvas.height);
  if (!sketch.camera) {
    ctx.fillStyle = "#9aa0aa";
    ctx.font = "14px sans-serif";
    ctx.fillText("Orbit the view, then press “Use this view for the sketch”.", 12, 24);
    return;
  }
  if (sketch.backdrop) ctx.drawImage(sketch.backdrop, 0, 0, canvas.width, canvas.height);
  const tint = document.createElement("canvas");
  tint.width = canvas.width;
  tint.height = canvas.height;
  const t = tint.getContext("2d");
  t.drawImage(sketch.mask, 0, 0, canvas.width, canvas.height);
  t.globalCompositeOperation = "source-in";
  t.fillStyle = "rgba(78, 161, 255, 0.55)";
  t.fillRect(0, 0, tint.width, tint.height);
  ctx.drawImage(tint, 0, 0);
  if (sketch.loops) {
    ctx.strokeStyle = "#ffd24e";
    ctx.fillStyle = "#ffd24e";
    for (const loop of sketch.loops) {
      ctx.beginPath();
      loop.forEach(([x, y], i) => (i ? ctx.lineTo(x * sketch.scale, y * sketch.scale) : ctx.moveTo(x * sketch.scale, y * sketch.scale)));
      ctx.closePath();
      ctx.stroke();
      for (const [x, y] of loop) ctx.fillRect(x * sketch.scale - 2.5, y * sketch.scale - 2.5, 5, 5);
    }
  }
  if (sketch.stroke && sketch.stroke.length > 1) {
    ctx.strokeStyle = currentTool() === "erase" ? "#ff6b6b" : "#ffffff";
    ctx.beginPath();
    sketch.stroke.forEach(([x, y], i) => (i ? ctx.lineTo(x * sketch.scale, y * sketch.scale) : ctx.moveTo(x * sketch.scale, y * sketch.scale)));
    ctx.stroke();
  }
}

function currentTool() { return document.querySelector("input[name=tool]:checked").value; }

function pushUndo() {
  const ctx = sketchContext();
  sketch.undo.push({ image: ctx.getImageData(0, 0, sketch.mask.width, sketch.mask.height), loops: sketch.loops && JSON.parse(JSON.stringify(sketch.loops)) });
  if (sketch.undo.length > 50) sketch.undo.shift();
}

function fillLoops(loops) {
  const ctx = sketchContext();
  ctx.globalCompositeOperation = "source-over";
  ctx.clearRect(0, 0, sketch.mask.width, sketch.mask.height);
  ctx.fillStyle = "#fff";
  ctx.beginPath();
  for (const loop of loops) loop.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
  ctx.fill("evenodd");
}

function maskCoverage() {
  const data = sketchContext().getImageData(0, 0, sketch.mask.width, sketch.mask.height).data;
  let covered = 0;
  for (let i = 3; i < data.length; i += 4) if (data[i] >= 128) covered++;
  return covered / (data.length / 4);
}

// Upload the sketch: polyline JSON while dragging an outline, else a white-on-black mask PNG.
async function saveSketch() {
  if (!sketch.camera) throw new Error("fix the sketch view first (Use this view for the sketch)");
  let body;
  if (sketch.loops && sketch.loops.length) {
    const json = JSON.stringify({ width: sketch.camera.width, height: sketch.camera.height, loops: sketch.loops });
    body = new Blob([json], { type: "application/json" });
  } else {
    const out = document.createElement("canvas");
    out.width = sketch.mask.width;
    out.height = sketch.mask.height;
    const ctx = out.getContext("2d");
    ctx.fillStyle = "#000";
    ctx.fillRect(0, 0, out.width, out.height);
    ctx.drawImage(sketch.mask, 0, 0);
    body = await new Promise((resolve) => out.toBlob(resolve, "image/png"));
  }
  const result = await (await api("PUT", "/api/sketch", body)).json();
  $("sketch-info").textContent = `saved ${result.file} (${(100 * result.coverage).toFixed(1)} % covered)`;
  $("sketch").dataset.saved = String(+($("sketch").dataset.saved || 0) + 1);
  if (state) state.sketch = result.file;
}

async function saveIfDrawn() {
  const coverage = maskCoverage();
  if (coverage > 0 && coverage < 1) await saveSketch();
  else $("sketch-info").textContent = "the sketch is empty or full: not saved";
}

async function loadSketchCamera() {
  const camera = await getJSON("/api/sketch-camera");
  if (!camera) { sketch.camera = null; drawSketch(); return; }
  sizeSketch(camera);
  const render = await api("POST", "/api/render", { camera, pose: "rest" });
  sketch.backdrop = await createImageBitmap(await render.blob());
  sketch.loops = null;
  sketch.undo = [];
  sketchContext().clearRect(0, 0, camera.width, camera.height);
  if (state.sketch) await loadMaskFromProject();
  drawSketch();
}

async function loadMaskFromProject() {
  const response = await api("GET", "/api/sketch/mask.png");
  const bitmap = await createImageBitmap(await response.blob());
  const ctx = sketchContext();
  ctx.globalCompositeOperation = "source-over";
  ctx.clearRect(0, 0, sketch.mask.width, sketch.mask.height);
  ctx.drawImage(bitmap, 0, 0, sketch.mask.width, sketch.mask.height);
  const image = ctx.getImageData(0, 0, sketch.mask.width, sketch.mask.height);
  for (let i = 0; i < image.data.length; i += 4) {
    image.data[i + 3] = image.data[i];
    image.data[i] = image.data[i + 1] = image.data[i + 2] = 255;
  }
  ctx.putImageData(image, 0, 0);
}

async function startOutline(source) {
  if (source === "sketch") await saveSketch();
  const outline = await getJSON(`/api/outline?source=${source}&tolerance=1.0`);
  pushUndo();
  sketch.loops = outline.loops;
  fillLoops(sketch.loops);
  document.querySelector("input[name=tool][value=outline]").checked = true;
  drawSketch();
  await saveSketch();
}

function setupSketch() {
  const canvas = $("sketch");
  let dragVertex = null;
  const toSketch = (event) => {
    const box = canvas.getBoundingClientRect();
    return [((event.clientX - box.left) * (canvas.width / box.width)) / sketch.scale,
      ((event.clientY - box.top) * (canvas.height / box.height)) / sketch.scale];
  };
  canvas.addEventListener("pointerdown", (event) => {
    if (!sketch.camera) return;
    canvas.setPointerCapture(event.pointerId);
    const p = toSketch(event);
    if (currentTool() === "outline") {
      if (!sketch.loops) return;
      let best = null;
      let bestDistance = 10 / sketch.scale;
      sketch.loops.forEach((loop, i) => loop.forEach((q, j) => {
        const d = Math.hypot(q[0] - p[0], q[1] - p[1]);
        if (d < bestDistance) { bestDistance = d; best = [i, j]; }
      }));
      if (best) { pushUndo(); dragVertex = best; }
      return;
    }
    sketch.stroke = [p];
  });
  canvas.addEventListener("pointermove", (event) => {
    if (dragVertex) {
      sketch.loops[dragVertex[0]][dragVertex[1]] = toSketch(event);
      fillLoops(sketch.loops);
      drawSketch();
    } else if (sketch.stroke) {
      sketch.stroke.push(toSketch(event));
      drawSketch();
    }
  });
  const finish = action(async () => {
    if (dragVertex) {
      dragVertex = null;
      await saveIfDrawn();
      return;
    }
    if (!sketch.stroke) return;
    const stroke = sketch.stroke;
    sketch.stroke = null;
    if (stroke.length < 3) { drawSketch(); return; }
    pushUndo();
    sketch.loops = null; // a freehand edit leaves outline mode: the mask is the sketch now
    const ctx = sketchContext();
    ctx.globalCompositeOperation = currentTool() === "erase" ? "destination-out" : "source-over";
    ctx.fillStyle = "#fff";
    ctx.beginPath();
    stroke.forEach(([x, y], i) => (i ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
    ctx.closePath();
    ctx.fill("nonzero");
    ctx.globalCompositeOperation = "source-over";
    drawSketch();
    await saveIfDrawn();
  });
  canvas.addEventListener("pointerup", finish);
  canvas.addEventListener("pointercancel", finish);
  document.querySelectorAll("input[name=tool]").forEach((radio) => radio.addEventListener("change", action(async () => {
    if (currentTool() === "outline" && !sketch.loops && sketch.camera) {
      await startOutline(maskCoverage() > 0 ? "sketch" : "silhouette");
    }
  })));
  $("undo").addEventListener("click", action(async () => {
    const last = sketch.undo.pop();
    if (!last) return;
    sketchContext().putImageData(last.image, 0, 0);
    sketch.loops = last.loops;
    drawSketch();
    await saveIfDrawn();
  }));
  $("clear-sketch").addEventListener("click", () => {
    pushUndo();
    sketch.loops = null;
    sketchContext().clearRect(0, 0, sketch.mask.width, sketch.mask.height);
    drawSketch();
  });
  $("template").addEventListener("click", action(() => startOutline("silhouette")));
  $("save-sketch").addEventListener("click", action(saveSketch));
  $("load-sketch").addEventListener("change", action(async () => {
    const file = $("load-sketch").files[0];
    if (!file) return;
    const type = file.name.toLowerCase().endsWith(".json") ? "application/json" : "image/png";
    await api("PUT", "/api/sketch", new Blob([await file.arrayBuffer()], { type }));
    await refreshState();
    pushUndo();
    sketch.loops = null;
    await loadMaskFromProject();
    drawSketch();
    $("sketch-info").textContent = `loaded ${file.name}`;
  }));
  $("use-view").addEventListener("click", action(async () => {
    const box = $("view").getBoundingClientRect();
    const width = +$("sketch-size").value;
    const height = Math.max(16, Math.round((width * box.height) / box.width));
    await api("PUT", "/api/sketch-camera", { view, width, height });
    await refreshState();
    await loadSketchCamera();
    say(`sketch view fixed at ${width}×${height}; draw the silhouette the object should have`);
  }));
}

// ------------------------------------------------------------------------------------------- jobs
function drawCurves(job) {
  const canvas = $("curves");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const n = Math.max(job.iterations, job.loss.length, 1);
  const plot = (values, scale, colour) => {
    if (!values.length) return;
    ctx.strokeStyle = colour;
    ctx.beginPath();
    values.forEach((v, i) => {
      const x = (i / Math.max(n - 1, 1)) * (canvas.width - 4) + 2;
      const y = canvas.height - 2 - (v / scale) * (canvas.height - 4);
      if (i) ctx.lineTo(x, y); else ctx.moveTo(x, y);
    });
    ctx.stroke();
  };
  plot(job.loss, Math.max(...job.loss, 1e-12), "#4ea1ff");
  plot(job.iou, 1, "#7bd88f");
  ctx.fillStyle = "#9aa0aa";
  ctx.fillText("loss", 4, 12);
  ctx.fillStyle = "#7bd88f";
  ctx.fillText("IoU", 36, 12);
}

async function showJob(job) {
  if (!job) return;
  const running = job.status === "running";
  $("cancel").disabled = !running;
  $("deform").disabled = running;
  $("solve").disabled = running;
  $("rebuild-cage").disabled = running;
  const percent = job.iterations ? Math.round((100 * job.iteration) / job.iterations) : (running ? 0 : 100);
  $("progress").setAttribute("aria-valuenow", String(percent));
  $("progress").setAttribute("aria-valuetext", `${job.kind}: ${job.status} ${percent} %`);
  $("progress-fill").style.width = `${percent}%`;
  const iou = job.iou.length ? ` — IoU ${job.iou[job.iou.length - 1].toFixed(3)}` : "";
  $("job-info").textContent = `${job.kind} ${job.status}: ${job.stage}${iou}`;
  drawCurves(job);
  if (job.preview_version !== previewVersion && job.preview_version > 0) {
    previewVersion = job.preview_version;
    const response = await api("GET", "/api/job/preview.png");
    await setImage($("preview"), await response.blob());
    $("preview").hidden = false;
  }
  const changed = job.id !== lastJob.id || job.status !== lastJob.status;
  lastJob = { id: job.id, status: job.status };
  if (changed && !running) {
    if (job.status === "error") showError(`${job.kind} failed: ${job.error}`);
    if (job.status === "cancelled") say(`${job.kind} cancelled; the project keeps the previous result`);
    await refreshState();
    if (job.status === "done" && job.kind === "deform") {
      say(`deformed: IoU ${job.result.iou_before.toFixed(3)} → ${job.result.iou_after.toFixed(3)} in ${job.result.iterations} iterations`);
      if ($("compare").value === "rest") $("compare").value = "wipe";
    }
    if (job.status === "done" && job.kind === "animate") {
      say(`keyframes solved: ${job.result.keys.join(", ")}; scrub the timeline`);
      $("compare").value = "frame";
    }
    $("view").dataset.job = `${job.kind}:${job.status}:${job.id}`;
    requestView("full");
  }
}

function listenToJobs() {
  const source = new EventSource(`/api/events?token=${encodeURIComponent(TOKEN)}`);
  source.onmessage = (event) => { showJob(JSON.parse(event.data)).catch(showError); };
}

async function startJob(path, body) {
  const job = await (await api("POST", path, body)).json();
  lastJob = { id: job.id, status: "running" };
  await showJob(job);
}

// ------------------------------------------------------------------------------------------- timeline, export
function renderKeys() {
  const list = $("keys");
  list.textContent = "";
  for (const key of state.keyframes) {
    const item = document.createElement("li");
    item.textContent = `frame ${key.frame} (${key.sketch})`;
    const remove = document.createElement("button");
    remove.type = "button";
    remove.textContent = "×";
    remove.setAttribute("aria-label", `Delete keyframe ${key.frame}`);
    remove.addEventListener("click", action(async () => {
      await api("DELETE", `/api/keyframes/${key.frame}`);
      await refreshState();
    }));
    item.appendChild(remove);
    list.appendChild(item);
  }
  const scrub = $("scrub");
  scrub.disabled = !state.animation;
  if (state.animation) scrub.max = String(state.animation.frame_range[1]);
}

function setupPanels() {
  $("deform").addEventListener("click", action(async () => {
    if (sketch.camera && maskCoverage() > 0) await saveSketch();
    await startJob("/api/deform", { iterations: +$("iterations").value, control: $("control").value });
  }));
  $("cancel").addEventListener("click", action(async () => { await api("POST", "/api/job/cancel"); }));
  $("rebuild-cage").addEventListener("click", action(() => startJob("/api/cage/rebuild", { faces: +$("faces").value })));
  $("solve").addEventListener("click", action(() => startJob("/api/animate", { iterations: +$("iterations").value })));
  $("add-keyframe").addEventListener("click", action(async () => {
    if (sketch.camera && maskCoverage() > 0) await saveSketch();
    await api("POST", "/api/keyframes", { frame: +$("key-frame").value });
    await refreshState();
    say(`keyframe ${$("key-frame").value} added from the current sketch`);
  }));
  $("scrub").addEventListener("input", () => {
    $("scrub-frame").textContent = `frame ${$("scrub").value}`;
    $("compare").value = "frame";
    requestView("low");
  });
  $("scrub").addEventListener("change", () => requestView("full"));
  $("up").addEventListener("change", action(async () => {
    await api("PUT", "/api/settings", { up: $("up").value });
    await refreshState();
    requestView("full");
  }));
  $("clear-selection").addEventListener("click", action(async () => {
    await api("PUT", "/api/selection", { clear: true });
    await refreshState();
  }));
  $("set-pins").addEventListener("click", action(async () => {
    const values = [...document.querySelectorAll(".pin")].map((input) => input.value.trim());
    const box = values.every((v) => v === "") ? null : values.map(Number);
    await api("PUT", "/api/pins", { box });
    await refreshState();
  }));
  $("export").addEventListener("click", action(async () => {
    const formats = [...document.querySelectorAll(".fmt:checked")].map((box) => box.value);
    const result = await (await api("POST", "/api/export", { formats })).json();
    const list = $("exported");
    list.textContent = "";
    for (const file of result.files) {
      const item = document.createElement("li");
      if (file.endsWith("/")) {
        item.textContent = file;
      } else {
        const link = document.createElement("a");
        link.href = `/api/files/${file}?token=${encodeURIComponent(TOKEN)}`;
        link.textContent = file;
        link.download = file.split("/").pop();
        item.appendChild(link);
      }
      list.appendChild(item);
    }
    say(`exported ${result.files.length} file(s) into ${state.project}/export`);
  }));
}

// ------------------------------------------------------------------------------------------- start
async function start() {
  setupView();
  setupSketch();
  setupPanels();
  drawSketch();
  await refreshState();
  view = state.settings.view && state.settings.view.target ? state.settings.view : defaultView();
  await loadSketchCamera();
  const job = await getJSON("/api/job");
  if (job) await showJob(job);
  listenToJobs();
  requestView("full");
  document.body.dataset.ready = "1";
}

action(start)();
