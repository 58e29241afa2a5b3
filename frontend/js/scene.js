// The scene page: loads the scene (context clip, map), lets the user draw or pick
// paths, runs rollouts over the websocket, and plays, compares and exports them.

import { Client, socketUrl } from "./protocol.js";
import { MapView } from "./map.js";
import { Player } from "./player.js";
import * as P from "./paths.js";
import { encodeReplay, decodeReplay } from "./permalink.js";

const $ = (id) => document.getElementById(id);
const app = $("app");
const sceneId = app.dataset.scene;
// The server assigns the same colours to branches by index (protocol BRANCH_COLOURS).
const COLOURS = ["#4c9aff", "#ff8b3d", "#36c98e", "#e05cf0", "#f5c542", "#ff5c7a", "#5ce1e6", "#b0b7c3"];
const PRESET_NAMES = { straight: "Straight", left: "Curve left", right: "Curve right", "wide-left": "Wide left", "wide-right": "Wide right", lane: "Lane change", stop: "Stop", recorded: "Recorded" };

const state = {
  scene: null,
  generators: [],
  generator: app.dataset.generator,
  limits: { max_frames: 640, max_branches: 8 },
  paths: [],
  nextPathId: 1,
  speed: 10,
  horizon: 40,
  context: null,
  rollout: null,
  replay: decodeReplay(location.hash),
};
const stats = { frames: 0, rollouts: 0, done: null, errors: [], started: null };
window.__dw = { ready: false, state, stats };

const player = new Player({
  views: $("views"), scrubber: $("scrubber"), track: $("track"), trackCtx: $("track-ctx"), trackRecv: $("track-recv"),
  playButton: $("play"), frameLabel: $("frame-label"), timeLabel: $("time-label"),
  onIndex: (k) => { if (map.cursor !== k) { map.cursor = k; map.draw(); } },
  inspector: { box: $("attention-inspector"), canvas: $("inspector-canvas"), info: $("inspector-info") },
});
window.__dw.player = player;
const map = new MapView($("map"), { onStroke: addStroke });
const client = new Client(socketUrl());

// ---------- helpers ----------
function gen() {
  return state.generators.find((g) => g.id === state.generator) || state.generators[0];
}

function setStatus(text, kind = "") {
  $("status").className = `status ${kind}`;
  $("status-text").textContent = text;
}

function fmtSpeed(v) {
  return `${v.toFixed(1).replace(/\.0$/, "")} m/s · ${Math.round(v * 3.6)} km/h`;
}

function maxPaths() {
  const g = gen();
  const lim = Math.min(state.limits.max_branches || 8, g ? g.max_branches : 8);
  return lim - ($("drive-itself").checked ? 1 : 0);
}

/** A grey PNG's values as {rows, cols, data} (one byte per cell), decoded without colour management. */
async function greyMatrix(bytes) {
  const bitmap = await createImageBitmap(new Blob([bytes], { type: "image/png" }), { colorSpaceConversion: "none", premultiplyAlpha: "none" });
  const c = document.createElement("canvas");
  c.width = bitmap.width; c.height = bitmap.height;
  const x = c.getContext("2d", { willReadFrequently: true });
  x.drawImage(bitmap, 0, 0);
  const rgba = x.getImageData(0, 0, c.width, c.height).data;
  const data = new Uint8Array(c.width * c.height);
  for (let i = 0; i < data.length; i++) data[i] = rgba[4 * i];
  return { rows: c.height, cols: c.width, data };
}

function bitmapFromBytes(bytes) {
  return createImageBitmap(new Blob([bytes], { type: "image/png" }));
}

async function loadImage(url) {
  const res = await fetch(url);
  if (!res.ok) throw new Error(`${url}: ${res.status} ${(await res.json().catch(() => ({}))).error || ""}`);
  return createImageBitmap(await res.blob());
}

// ---------- paths ----------
function recomputePath(p) {
  if (p.kind === "drawn") {
    const r = P.strokeToPath(p.stroke, state.speed, state.horizon);
    p.points = r.points;
    p.stopsAt = r.stopsAt;
    p.poly = r.poly;
    p.drawnLength = P.polylineLength(r.poly);
  } else if (p.kind === "fixed") {
    // Replayed drawn paths keep their exact points.
    p.points = p.points.slice(0, state.horizon);
    p.stopsAt = null;
  } else if (p.preset === "recorded") {
    const rec = (state.scene && state.scene.recorded_future) || [];
    p.points = rec.slice(0, state.horizon).map((q) => ({ x: q.x, y: q.y, yaw: q.yaw }));
    p.stopsAt = null;
    while (p.points.length && p.points.length < state.horizon) p.points.push({ ...p.points[p.points.length - 1] });
  } else {
    p.points = P.preset(p.preset, state.speed, state.horizon);
    p.stopsAt = null;
  }
  p.offRoad = new Set();
  p.collisions = new Set();
}

function addPath(p) {
  if (state.paths.length >= maxPaths()) {
    setStatus(`At most ${maxPaths()} paths: remove one first`, "error");
    return null;
  }
  p.id = state.nextPathId++;
  recomputePath(p);
  state.paths.push(p);
  pathsChanged();
  return p;
}

function addStroke(stroke) {
  const n = state.paths.filter((p) => p.kind === "drawn").length + 1;
  addPath({ kind: "drawn", name: `Drawn ${n}`, stroke });
}

function addPreset(kind) {
  if (kind === "recorded" && !(state.scene && state.scene.recorded_future.length)) return;
  addPath({ kind: "preset", preset: kind, name: PRESET_NAMES[kind] });
}

function pathsChanged() {
  state.paths.forEach((p, i) => { p.colour = COLOURS[i % COLOURS.length]; });
  renderPathList();
  syncMap();
  scheduleCheck();
}

function syncMap() {
  map.paths = state.paths.map((p) => ({ points: p.points, poly: p.kind === "drawn" ? p.poly : null, colour: p.colour, offRoad: p.offRoad, collisions: p.collisions }));
  map.draw();
}

function renderPathList() {
  const ul = $("path-list");
  ul.replaceChildren();
  $("path-count").textContent = String(state.paths.length);
  if (!state.paths.length) {
    const li = document.createElement("li");
    li.className = "empty-li";
    li.textContent = "Draw on the map or pick a preset";
    ul.append(li);
  }
  for (const p of state.paths) {
    const li = document.createElement("li");
    li.dataset.path = String(p.id);
    const sw = document.createElement("span");
    sw.className = "swatch";
    sw.style.background = p.colour;
    const name = document.createElement("span");
    name.className = "name";
    name.textContent = p.name;
    const meta = document.createElement("span");
    meta.className = "meta";
    const len = P.polylineLength([{ x: 0, y: 0 }, ...p.points]);
    meta.textContent = `${len.toFixed(0)} m · ${(p.points.length / P.FPS).toFixed(1)} s`;
    li.append(sw, name);
    const warn = document.createElement("span");
    warn.className = "warn";
    if (p.collisions.size) warn.textContent = "collides";
    else if (p.offRoad.size) warn.textContent = "off road";
    else if (p.stopsAt !== null && p.stopsAt !== undefined) warn.textContent = "stops at end";
    else if (p.drawnLength && p.drawnLength > len + 2) {
      warn.textContent = `uses ${len.toFixed(0)} of ${p.drawnLength.toFixed(0)} m`;
      warn.title = "The horizon at this speed covers only part of the drawing: raise the speed or the horizon";
      warn.style.color = "var(--muted)";
    }
    if (warn.textContent) li.append(warn);
    li.append(meta);
    const del = document.createElement("button");
    del.title = `Remove ${p.name}`;
    del.setAttribute("aria-label", `Remove ${p.name}`);
    del.textContent = "×";
    del.addEventListener("click", () => { state.paths = state.paths.filter((q) => q !== p); pathsChanged(); });
    li.append(del);
    ul.append(li);
  }
  $("generate").disabled = !state.scene || (!state.paths.length && !$("drive-itself").checked);
}

let checkTimer = null;
function scheduleCheck() {
  clearTimeout(checkTimer);
  checkTimer = setTimeout(checkPaths, 200);
}

async function checkPaths() {
  const scene = state.scene;
  if (!scene || !scene.has_world) { updateWarning(); return; }
  await Promise.all(state.paths.map(async (p) => {
    const points = P.toWire(p.points);
    try {
      const res = await fetch(scene.urls.check, { method: "POST", headers: { "content-type": "application/json" }, body: JSON.stringify({ context_frames: state.context, points }) });
      const j = await res.json();
      if (!res.ok) { p.checkError = j.error; return; }
      p.checkError = null;
      p.offRoad = new Set(j.off_road);
      p.collisions = new Set(j.collisions);
    } catch (e) { p.checkError = String(e); }
  }));
  renderPathList();
  syncMap();
  updateWarning();
}

function updateWarning() {
  const box = $("map-warning");
  const msgs = [];
  let hit = false;
  for (const p of state.paths) {
    if (p.checkError) msgs.push(`${p.name}: ${p.checkError}`);
    const firstHit = Math.min(...p.collisions);
    const firstOff = Math.min(...p.offRoad);
    if (Number.isFinite(firstHit)) { hit = true; msgs.push(`${p.name} hits something at +${((firstHit + 1) / 10).toFixed(1)} s`); }
    else if (Number.isFinite(firstOff)) msgs.push(`${p.name} leaves the road at +${((firstOff + 1) / 10).toFixed(1)} s`);
    const v = P.maxSpeed(p.points);
    if (v.speed > 60) msgs.push(`${p.name} is too fast (${v.speed.toFixed(0)} m/s at point ${v.at})`);
  }
  box.hidden = !msgs.length;
  box.className = `map-warning${hit ? " hit" : ""}`;
  box.textContent = msgs.join(" · ");
}

// ---------- scene ----------
async function loadScene() {
  const g = gen();
  setStatus("Loading scene…", "busy");
  const k = Math.min(g.context.max, state.context || (state.replay && state.replay.c) || g.context.default);
  const res = await fetch(`/api/scenes/${encodeURIComponent(sceneId)}?context=${k}&generator=${encodeURIComponent(g.id)}`);
  const scene = await res.json();
  if (!res.ok) { setStatus(scene.error || `HTTP ${res.status}`, "error"); return; }
  state.scene = scene;
  state.context = scene.context_frames;
  $("context").max = String(scene.max_context);
  $("context").value = String(scene.context_frames);
  $("scene-title").textContent = scene.title;
  $("crumb-title").textContent = scene.title;
  document.title = `${scene.title} · DrivingWorld Explorer`;
  const tags = $("scene-tags");
  tags.replaceChildren();
  const chips = [scene.look && `look: ${scene.look}`, scene.has_world ? "ground truth available" : "real data", `${scene.frame_size.height}×${scene.frame_size.width}`]
    .concat(scene.tags.filter((t) => !t.startsWith("look:")).slice(0, 5)).filter(Boolean);
  for (const t of chips) { const s = document.createElement("span"); s.className = `tag${t === "ground truth available" ? " ok" : ""}`; s.textContent = t; tags.append(s); }
  document.querySelector('[data-preset="recorded"]').disabled = !scene.recorded_future.length;
  if (!state.speedTouched) {
    state.speed = Math.round(Math.min(30, scene.ego_speed) * 2) / 2 || 8;
    $("speed").value = String(state.speed);
    $("speed-out").textContent = fmtSpeed(state.speed);
  }
  const [strip, mapImg] = await Promise.all([
    loadImage(scene.urls.context),
    scene.map ? loadImage(scene.map.url).catch(() => null) : Promise.resolve(null),
  ]);
  const { width, height } = scene.frame_size;
  const frames = await Promise.all(Array.from({ length: scene.context_frames }, (_, i) => createImageBitmap(strip, 0, i * height, width, height)));
  player.setContext(frames, scene.frame_size);
  player.play();
  map.setMap(scene.map, mapImg);
  map.past = scene.past;
  $("map-hint").textContent = scene.map ? "Drag from the car to draw a path" : "No world map for real data: draw on the grid";
  updateScaleBar();
  state.paths.forEach(recomputePath);
  pathsChanged();
  setStatus(`Context · ${scene.context_frames} frames · ${(scene.context_frames / scene.fps).toFixed(1)} s`);
  loadPoseShare().catch((e) => console.error(e));
  loadGpt2().catch((e) => console.error(e));
  window.__dw.ready = true;
}

/** A round-numbered scale bar for the map. */
function updateScaleBar() {
  const mpp = map.metresPerCssPx();
  if (!mpp || !Number.isFinite(mpp)) return;
  const metres = [5, 10, 20, 25, 50, 100].find((m) => m / mpp >= 60) || 100;
  $("map-scale").textContent = `${metres} m`;
  $("map-scale").style.width = `${Math.round(metres / mpp)}px`;
}
window.addEventListener("resize", updateScaleBar);

function applyGeneratorUi() {
  const g = gen();
  if (!g) return;
  const sampling = ["temperature", "top-k", "top-p", "guidance", "seed"];
  for (const id of sampling) $(id).disabled = !g.stochastic;
  $("sampling-note").textContent = g.stochastic ? "" : `${g.name} is deterministic: sampling and seed do not change it.`;
  const di = $("drive-itself");
  di.disabled = !g.supports_drive_itself;
  if (!g.supports_drive_itself) di.checked = false;
  $("drive-itself-badge").textContent = g.supports_drive_itself ? "available" : "not available for this generator";
  $("drive-itself-badge").className = `soon${g.supports_drive_itself ? " on" : ""}`;
  const att = g.attention;
  $("attention-badge").textContent = att ? "available" : "not available";
  $("attention-badge").className = `soon${att ? " on" : ""}`;
  $("attention-note").textContent = att
    ? `Pick a block, layer and head, tick Overlay, then Generate: each frame carries that map over the image-token grid (temporal: how far back each token looks; fusion: attention each image token receives; internal: how much each new token attends to the pose).`
    : `${g.name} does not expose attention. With a world model that does, pick a block, layer and head to overlay its map on the generated frames.`;
  if (att && !att.kinds.includes(player.attention.kind)) player.attention.kind = att.kinds[0];
  for (const b of document.querySelectorAll("#attention-kinds button")) {
    b.disabled = !att || !att.kinds.includes(b.dataset.kind);
    b.classList.toggle("active", !!att && b.dataset.kind === player.attention.kind);
  }
  fillAttentionSelects();
  $("attention-on").disabled = !att;
  $("context").min = String(g.context.min);
  $("horizon").max = String(Math.min(200, g.max_frames, state.limits.max_frames || 640));
}

/** Layer and head choices for the chosen block (internal maps have their own layer count). */
function fillAttentionSelects() {
  const att = gen() && gen().attention;
  const a = player.attention;
  const layers = !att ? 0 : a.kind === "internal" ? (att.internal_layers ?? att.layers) : att.layers;
  for (const [id, n, key] of [["attention-layer", layers, "layer"], ["attention-head", att ? att.heads : 0, "head"]]) {
    const s = $(id);
    const options = Array.from({ length: n }, (_, i) => new Option(String(i), String(i)));
    // Heads can also be reduced: the mean shows the layer as a whole, the max where any head looks.
    if (key === "head" && n > 1) options.push(new Option("mean", "mean"), new Option("max", "max"));
    s.replaceChildren(...options);
    s.disabled = !att;
    if (typeof a[key] === "number" ? a[key] >= n : n <= 1) a[key] = 0;
    s.value = String(a[key]);
  }
}

/** The GPT-2 baseline's full attention matrix over the first frames of this context. */
let gpt2Request = 0;
async function loadGpt2() {
  const g = gen();
  const box = $("gpt2-box");
  const img = $("gpt2-img");
  if (!g || !g.attention || !state.scene || !$("attention-panel").open) { box.hidden = true; return; }
  box.hidden = false;
  const mine = ++gpt2Request;
  const k = Math.min(+$("gpt2-frames").value, state.scene.max_context);
  const q = `context=${k}&generator=${encodeURIComponent(g.id)}&layer=${$("gpt2-layer").value}&head=${$("gpt2-head").value}`;
  let res;
  try {
    res = await fetch(`/api/scenes/${encodeURIComponent(sceneId)}/gpt2-attention.png?${q}`);
  } catch (e) {
    res = { ok: false, status: 0, text: async () => String(e) };
  }
  if (mine !== gpt2Request) return; // a newer request is under way
  if (!res.ok) {
    const body = await res.text();
    let msg = body || `HTTP ${res.status}`;
    try { msg = JSON.parse(body).error || msg; } catch (_) { /* not JSON */ }
    img.hidden = true;
    $("gpt2-note").textContent = msg;
    return;
  }
  const h = (name) => res.headers.get(`x-dw-${name}`);
  // Layer and head choices are the baseline's own (a trained one may differ from the model).
  const indices = (n) => Array.from({ length: n }, (_, i) => String(i));
  const heads = +h("heads");
  for (const [id, names] of [["gpt2-layer", indices(+h("layers"))], ["gpt2-head", indices(heads).concat(heads > 1 ? ["mean", "max"] : [])]]) {
    const sel = $(id);
    if ([...sel.options].map((o) => o.value).join() !== names.join()) {
      const keep = sel.value;
      sel.replaceChildren(...names.map((v) => new Option(v, v)));
      sel.value = names.includes(keep) ? keep : names[0];
    }
  }
  const blob = await res.blob();
  if (mine !== gpt2Request) return;
  if (img.src) URL.revokeObjectURL(img.src);
  img.src = URL.createObjectURL(blob);
  img.hidden = false;
  const pct = (v) => `${(100 * v).toFixed(1)}%`;
  $("gpt2-note").textContent = `${h("frames")} frames x ${h("frame-tokens")} tokens in one sequence; rows are queries, columns keys, each row scaled to its maximum; orange: pose tokens. `
    + `Queries that predict image tokens put ${pct(+h("pose-share"))} of their attention on pose tokens (equal weights: ${pct(+h("uniform"))}). `
    + (h("trained") === "true" ? `Weights: ${h("source")}.` : `Weights: ${h("source")}; train one with train world --arch gpt2 and start serve with --gpt2 FILE.`);
}

/** The pose-token share per layer with balanced attention on and off, over this context. */
async function loadPoseShare() {
  const g = gen();
  const box = $("pose-share");
  if (!g || !g.attention || !state.scene || state.context < 2 || !$("attention-panel").open) { box.hidden = true; return; }
  const want = `${g.id}/${sceneId}/${state.context}`;
  if (box.dataset.loaded === want) { box.hidden = false; return; }
  box.dataset.loaded = want;
  const fail = (msg) => {
    if (box.dataset.loaded !== want) return;
    delete box.dataset.loaded; // try again next time
    $("pose-share-table").tBodies[0].replaceChildren();
    $("pose-share-note").textContent = msg;
    box.hidden = false;
  };
  let res, r;
  try {
    res = await fetch(`/api/scenes/${encodeURIComponent(sceneId)}/pose-share?context=${state.context}&generator=${encodeURIComponent(g.id)}`);
    const body = await res.text();
    try { r = JSON.parse(body); } catch (_) { r = { error: body }; }
  } catch (e) {
    return fail(String(e));
  }
  if (box.dataset.loaded !== want) return; // the context or generator changed meanwhile
  if (!res.ok) return fail(r.error || `HTTP ${res.status}`);
  const pct = (v) => `${(100 * v).toFixed(1)}%`;
  const bar = (v, top, cls) => {
    const td = document.createElement("td");
    const b = document.createElement("span");
    b.className = `share-bar ${cls}`;
    b.style.width = `${Math.max(1, Math.round(60 * v / top))}px`;
    td.append(b, document.createTextNode(` ${pct(v)}`));
    return td;
  };
  const top = Math.max(...r.layers.flatMap((l) => [l.with_ba, l.without_ba, l.uniform]), 1e-9);
  const rows = r.layers.map((l) => {
    const tr = document.createElement("tr");
    tr.dataset.kind = l.kind;
    const name = document.createElement("td");
    name.textContent = `${l.kind} ${l.layer}`;
    tr.append(name, bar(l.with_ba, top, "on"), bar(l.without_ba, top, "off"), bar(l.uniform, top, "uniform"));
    return tr;
  });
  $("pose-share-table").tBodies[0].replaceChildren(...rows);
  $("pose-share-note").textContent = `Mean attention that image-token queries pay to the two pose tokens (phi, v), over the ${r.frames} context frames and all heads. `
    + `This model was trained ${r.trained_with_ba ? "with" : "without"} balanced attention; the other column is the same weights with the bias switched at inference.`;
  box.hidden = false;
}

// ---------- rollouts ----------
let rolloutCounter = 0;

function buildRequest() {
  const g = gen();
  return {
    type: "rollout",
    id: `r${Date.now().toString(36)}-${++rolloutCounter}`,
    scene: sceneId,
    generator: g.id,
    context_frames: state.context,
    frames: state.horizon,
    paths: state.paths.map((p) => ({ name: p.name, points: P.toWire(p.points) })),
    drive_itself: $("drive-itself").checked,
    sampling: { temperature: +$("temperature").value, top_k: Math.floor(+$("top-k").value), top_p: +$("top-p").value, guidance: +$("guidance").value },
    seed: Math.floor(+$("seed").value) || 0,
    attention: $("attention-on").checked,
    ...($("attention-on").checked ? { attention_map: { kind: player.attention.kind, layer: player.attention.layer, head: player.attention.head } } : {}),
    ground_truth: true,
  };
}

function generate() {
  if (!state.scene || (!state.paths.length && !$("drive-itself").checked)) return;
  const req = buildRequest();
  if (!client.send(req)) { setStatus("Not connected to the server; retrying…", "error"); return; }
  state.rollout = { id: req.id, req, started: null, done: null, received: 0, times: [], t0: performance.now(), predicted: [] };
  stats.rollouts++;
  map.predicted = [];
  setStatus("Starting…", "busy");
  $("cancel").disabled = false;
  setExports(null);
  history.replaceState(null, "", `${location.pathname}${encodeReplay(replayOf(req))}`);
}

function cancel() {
  if (!state.rollout || state.rollout.done) return;
  client.send({ type: "cancel", id: state.rollout.id });
}

function replayOf(req) {
  const g = gen();
  return {
    v: 1, scene: sceneId, g: req.generator, ck: g.checkpoint || null, c: req.context_frames, f: req.frames, sp: state.speed,
    s: req.seed, sm: [req.sampling.temperature, req.sampling.top_k, req.sampling.top_p, req.sampling.guidance], di: req.drive_itself,
    p: state.paths.map((p) => ({ n: p.name, k: p.kind === "drawn" ? "d" : p.preset, pts: p.kind === "drawn" ? P.toWire(p.points).map((q) => [q.x, q.y]) : undefined })),
  };
}

function applyReplay(r) {
  if (r.g && state.generators.some((g) => g.id === r.g)) state.generator = r.g;
  const g = gen();
  if (r.ck && r.ck !== (g.checkpoint || null)) {
    state.replayWarning = `This link was made with checkpoint ${String(r.ck).slice(0, 12)}; the server has ${g.checkpoint ? g.checkpoint.slice(0, 12) : "none"}.`;
  }
  if (r.f) { state.horizon = r.f; $("horizon").value = String(r.f); }
  if (r.sp !== undefined) { state.speed = r.sp; state.speedTouched = true; $("speed").value = String(r.sp); }
  if (r.s !== undefined) $("seed").value = String(r.s);
  if (r.sm) { $("temperature").value = String(r.sm[0]); $("top-k").value = String(r.sm[1]); $("top-p").value = String(r.sm[2]); $("guidance").value = String(r.sm[3] ?? 1); }
  $("drive-itself").checked = !!r.di;
  state.paths = [];
  for (const p of r.p || []) {
    if (p.k === "d") {
      // Drawn paths replay exactly: their points are stored, not their strokes.
      const pts = p.pts.map(([x, y]) => ({ x, y }));
      const path = { kind: "fixed", name: p.n, points: pts, stopsAt: null, offRoad: new Set(), collisions: new Set(), id: state.nextPathId++ };
      state.paths.push(path);
    } else if (PRESET_NAMES[p.k]) {
      state.paths.push({ kind: "preset", preset: p.k, name: p.n || PRESET_NAMES[p.k], id: state.nextPathId++ });
    }
  }
  state.paths.forEach(recomputePath);
}

function onStarted(m) {
  const r = state.rollout;
  if (!r || m.id !== r.id) return;
  r.started = m;
  stats.started = m;
  player.startRollout(m);
  $("recv-total").textContent = String(m.frames * m.branches.length);
  $("recv-count").textContent = "0";
  fillPickers(m);
  setStatus(`Generating 0/${m.frames}`, "busy");
}

function onFrame(h, bmp) {
  const r = state.rollout;
  if (!r || h.id !== r.id || !r.started || !bmp) return;
  player.addFrame(h, bmp);
  if (h.layer !== "generated") return;
  stats.frames++;
  r.received++;
  const now = performance.now();
  r.times.push(now);
  while (r.times.length && now - r.times[0] > 1500) r.times.shift();
  const span = (now - r.times[0]) / 1000;
  const fps = r.times.length > 1 && span > 0 ? (r.times.length - 1) / span : 0;
  $("fps").textContent = fps ? fps.toFixed(1) : "–";
  $("recv-count").textContent = String(r.received);
  const b = r.started.branches[h.branch];
  if (b && b.kind === "drive_itself") {
    r.predicted[h.index] = h.ego;
    map.predicted = [{ points: r.predicted.filter(Boolean), colour: b.colour }];
  }
  if (!r.done) setStatus(`Generating ${player.complete}/${r.started.frames} · ${fps ? fps.toFixed(1) : "…"} frames/s`, "busy");
}

function onDone(m) {
  const r = state.rollout;
  if (!r || m.id !== r.id) return;
  r.done = m;
  stats.done = m;
  player.finishRollout();
  $("cancel").disabled = true;
  if (m.frames_per_s) $("fps").textContent = m.frames_per_s.toFixed(1);
  const secs = (m.elapsed_ms / 1000).toFixed(1);
  if (m.status === "complete") {
    const psnr = m.branches.map((b) => b.identical_frames === b.frames && b.frames ? "∞" : b.mean_psnr_db ? b.mean_psnr_db.toFixed(1) : null).filter(Boolean);
    const psnrText = psnr.length ? ` · PSNR ${psnr.join(" / ")} dB` : "";
    setStatus(`Done · ${m.frames} frames in ${secs} s${m.frames_per_s ? ` (${m.frames_per_s.toFixed(1)} frames/s)` : ""}${psnrText}`);
  } else {
    setStatus(m.status === "cancelled" ? `Cancelled after ${m.frames} frames` : `Failed after ${m.frames} frames`, m.status === "failed" ? "error" : "");
  }
  if (m.frames > 0 && m.exports && m.exports.gif) setExports(m);
  if (state.replayWarning) setStatus(state.replayWarning, "error");
}

function onError(m) {
  stats.errors.push(m);
  const r = state.rollout;
  if (m.id && r && m.id !== r.id) return;
  const where = m.at ? ` (${m.at})` : "";
  setStatus(`${m.code === "busy" ? "Busy" : "Error"}: ${m.message}${where}`, "error");
  if (r && !r.started) { state.rollout = null; $("cancel").disabled = true; }
}

function onQueued(m) {
  const r = state.rollout;
  if (!r || m.id !== r.id) return;
  setStatus(m.ahead === 0 ? "Queued · next" : `Queued · ${m.ahead} ahead`, "queued");
}

// ---------- exports ----------
function fillPickers(m) {
  const sources = player.sources();
  for (const [id, i] of [["pick-a", 0], ["pick-b", 1]]) {
    const s = $(id);
    s.replaceChildren(...sources.map((x) => new Option(x.label, x.key)));
    s.value = player.pick[i];
  }
  $("export-branch").replaceChildren(...m.branches.map((b) => new Option(b.name, String(b.index))));
  $("export-branch").disabled = false;
}

function setExports(done) {
  const links = [$("export-gif"), $("export-mp4"), $("export-sbs"), $("export-sbs-mp4"), $("export-json")];
  if (!done) {
    for (const a of links) { a.setAttribute("aria-disabled", "true"); a.removeAttribute("href"); }
    $("copy-link").disabled = true;
    $("export-note").textContent = "";
    return;
  }
  const n = state.rollout.started.branches.length;
  const all = Array.from({ length: n }, (_, i) => i).join(",");
  // MP4 links only when the server can encode them (it reports an mp4 URL).
  const videos = [["gif", "export-gif", "export-sbs"], ["mp4", "export-mp4", "export-sbs-mp4"]];
  const updateOne = () => {
    for (const [ext, one] of videos) {
      if (!done.exports[ext]) continue;
      $(one).href = `${done.exports[ext]}?branches=${$("export-branch").value || 0}`;
      $(one).setAttribute("download", `${sceneId}-branch${$("export-branch").value}.${ext}`);
    }
  };
  updateOne();
  $("export-branch").onchange = updateOne;
  for (const [ext, , sbs] of videos) {
    if (!done.exports[ext]) continue;
    $(sbs).href = `${done.exports[ext]}?branches=${all}`;
    $(sbs).setAttribute("download", `${sceneId}-side-by-side.${ext}`);
  }
  $("export-json").href = done.exports.sidecar;
  $("export-json").setAttribute("download", `${sceneId}-rollout.json`);
  for (const a of links) a.setAttribute("aria-disabled", a.hasAttribute("href") ? "false" : "true");
  if (n < 2) for (const id of ["export-sbs", "export-sbs-mp4"]) $(id).setAttribute("aria-disabled", "true");
  for (const id of ["export-mp4", "export-sbs-mp4"]) $(id).title = done.exports.mp4 ? "" : "MP4 needs ffmpeg on the server";
  $("copy-link").disabled = false;
}

async function copyPermalink() {
  const url = location.href;
  try {
    await navigator.clipboard.writeText(url);
    $("export-note").textContent = "Permalink copied";
  } catch {
    window.prompt("Permalink", url);
  }
}

// ---------- wiring ----------
client.on("hello", (m) => {
  state.limits = m.limits;
  if (!state.generators.length) state.generators = m.generators;
});
// Messages are handled strictly in order; PNG decoding starts at once but a frame is
// shown only after the ones before it, and `done` only after every frame.
let chain = Promise.resolve();
const inOrder = (fn) => (m) => { chain = chain.then(() => fn(m)).catch((e) => console.error(e)); };
client.on("queued", inOrder(onQueued));
client.on("started", inOrder(onStarted));
client.on("frame", ({ header, parts }) => {
  const image = parts.find((p) => p.name === "image");
  const decoding = image ? bitmapFromBytes(image.data) : Promise.resolve(null);
  // Attention maps (generators that have them): decoded alongside, keyed kind/layer/head.
  const maps = parts.filter((p) => p.name === "attention");
  const attention = Promise.all(maps.map((p) => bitmapFromBytes(p.data).then((b) => [`${p.kind}/${p.layer}/${p.head}`, b])));
  // The full weights (one row per query token) behind the inspector.
  const mats = parts.filter((p) => p.name === "attention_matrix");
  const matrices = Promise.all(mats.map((p) => greyMatrix(p.data).then((m) => [`${p.kind}/${p.layer}/${p.head}`, m])));
  inOrder(async () => {
    const bmp = await decoding;
    if (maps.length) {
      header._attention = Object.fromEntries(await attention);
      const first = Object.values(header._attention)[0];
      header._grid = { h: first.height, w: first.width };
    }
    if (mats.length) header._matrix = Object.fromEntries(await matrices);
    onFrame(header, bmp);
  })();
});
client.on("done", inOrder(onDone));
client.on("error", inOrder(onError));
client.on("close", () => { if (state.rollout && !state.rollout.done) setStatus("Connection lost; reconnecting…", "error"); });

for (const b of document.querySelectorAll("[data-preset]")) b.addEventListener("click", () => addPreset(b.dataset.preset));
for (const b of document.querySelectorAll(".segmented[role=tablist] [data-mode]")) {
  b.addEventListener("click", () => {
    for (const o of document.querySelectorAll("[data-mode]")) o.setAttribute("aria-selected", String(o === b));
    player.setMode(b.dataset.mode);
    $("ab-pick").hidden = b.dataset.mode === "grid";
  });
}
$("pick-a").addEventListener("change", () => player.setPick($("pick-a").value, $("pick-b").value));
$("pick-b").addEventListener("change", () => player.setPick($("pick-a").value, $("pick-b").value));
$("show-truth").addEventListener("change", (e) => player.setShowTruth(e.target.checked));
$("smooth").addEventListener("change", (e) => $("views").classList.toggle("smooth", e.target.checked));
$("generate").addEventListener("click", generate);
$("cancel").addEventListener("click", cancel);
$("clear-paths").addEventListener("click", () => { state.paths = []; pathsChanged(); });
$("straight-vs-curve").addEventListener("click", () => {
  state.paths = [];
  addPreset("straight");
  addPreset("left");
  generate();
});
$("copy-link").addEventListener("click", copyPermalink);
// Attention overlay controls (enabled by applyGeneratorUi when the generator has maps).
for (const b of document.querySelectorAll("#attention-kinds button")) {
  b.addEventListener("click", () => {
    for (const o of document.querySelectorAll("#attention-kinds button")) o.classList.toggle("active", o === b);
    player.attention.kind = b.dataset.kind;
    fillAttentionSelects();
  });
}
$("attention-layer").addEventListener("change", (e) => { player.attention.layer = +e.target.value; });
$("attention-head").addEventListener("change", (e) => { const v = e.target.value; player.attention.head = /^\d+$/.test(v) ? +v : v; });
$("attention-panel").addEventListener("toggle", () => {
  loadPoseShare().catch((e) => console.error(e));
  if ($("gpt2-img").hidden || $("gpt2-box").hidden) loadGpt2().catch((e) => console.error(e));
});
$("gpt2-show").addEventListener("click", () => { loadGpt2().catch((e) => console.error(e)); });
$("attention-on").addEventListener("change", (e) => { player.attention.on = e.target.checked; });
$("drive-itself").addEventListener("change", () => { renderPathList(); });
$("speed").addEventListener("input", (e) => {
  state.speed = +e.target.value;
  state.speedTouched = true;
  $("speed-out").textContent = fmtSpeed(state.speed);
  state.paths.forEach(recomputePath);
  pathsChanged();
});
$("horizon").addEventListener("input", (e) => {
  state.horizon = +e.target.value;
  $("horizon-out").textContent = `${state.horizon} frames · ${(state.horizon / P.FPS).toFixed(1)} s`;
  state.paths.forEach(recomputePath);
  pathsChanged();
});
$("context").addEventListener("change", (e) => {
  const v = Math.max(+e.target.min || 1, Math.min(+e.target.max || 64, Math.floor(+e.target.value || 1)));
  state.context = v;
  loadScene();
});
$("generator").addEventListener("change", (e) => { state.generator = e.target.value; applyGeneratorUi(); loadScene(); });

document.addEventListener("keydown", (e) => {
  const t = e.target;
  if (t instanceof HTMLInputElement && t.type !== "range" && t.type !== "checkbox") return;
  if (t instanceof HTMLSelectElement || t instanceof HTMLTextAreaElement) return;
  const big = e.shiftKey ? 10 : 1;
  switch (e.key) {
    case " ": e.preventDefault(); player.toggle(); break;
    case "ArrowRight": e.preventDefault(); player.step(big); break;
    case "ArrowLeft": e.preventDefault(); player.step(-big); break;
    case "Home": e.preventDefault(); player.home(); break;
    case "End": e.preventDefault(); player.end(); break;
    case "g": case "G": if (!e.ctrlKey && !e.metaKey) generate(); break;
    case "Escape": cancel(); break;
  }
});

async function start() {
  const info = await (await fetch("/api/info")).json();
  state.generators = info.generators;
  state.limits = info.limits;
  $("generator").replaceChildren(...info.generators.map((g) => new Option(`${g.name}${g.checkpoint ? ` (${g.checkpoint.slice(0, 8)})` : ""}`, g.id)));
  if (state.replay) applyReplay(state.replay);
  $("generator").value = state.generator;
  $("horizon-out").textContent = `${state.horizon} frames · ${(state.horizon / P.FPS).toFixed(1)} s`;
  $("speed-out").textContent = fmtSpeed(state.speed);
  applyGeneratorUi();
  renderPathList();
  client.connect();
  await loadScene();
  if (state.replay) {
    // Replay once the socket is open.
    const go = () => (client.ready ? generate() : setTimeout(go, 100));
    go();
  }
}

start().catch((e) => { console.error(e); setStatus(String(e), "error"); });
