// The participant's trial page of a user study: plays the two clips of a trial in sync
// (both filmstrips are loaded before the first frame is drawn, then one clock drives
// both canvases), draws the path on the map with the car moving along it, unlocks the
// answers after one full play, and saves each trial's answers with an idempotency key
// (kept in localStorage, so a retry after a lost reply or a reload never counts twice).
// Nothing here, nor in anything the server sends this page, names a condition.

const root = document.getElementById("study");
const token = root.dataset.token;
const csrf = root.dataset.csrf;
const api = `/study/api/p/${token}`;
const $ = (id) => document.getElementById(id);

// What tests (and curious developers) can read.
const study = (window.__study = { state: null, playedOnce: false, plays: 0, frame: 0, saving: false, saved: 0, lastStatus: null, errors: [] });

const memoryKeys = new Map();
const keyStore = {
  get(k) { try { return localStorage.getItem(k); } catch { return memoryKeys.get(k) ?? null; } },
  set(k, v) { try { localStorage.setItem(k, v); } catch { memoryKeys.set(k, v); } },
  del(k) { try { localStorage.removeItem(k); } catch { memoryKeys.delete(k); } },
};

function randomKey() {
  const b = new Uint8Array(16);
  crypto.getRandomValues(b);
  return Array.from(b, (x) => x.toString(16).padStart(2, "0")).join("");
}

const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

function loadImage(url) {
  return new Promise((resolve, reject) => {
    const img = new Image();
    img.onload = () => resolve(img);
    img.onerror = () => reject(new Error("a video did not load"));
    img.src = url;
  });
}

async function fetchState() {
  for (let attempt = 0; ; attempt++) {
    try {
      const r = await fetch(`${api}/state`, { headers: { accept: "application/json" }, cache: "no-store" });
      if (r.ok) return await r.json();
      if (r.status < 500) throw new Error((await r.json().catch(() => ({}))).error || `HTTP ${r.status}`);
    } catch (e) {
      if (attempt >= 6) throw e;
    }
    await sleep(Math.min(8000, 400 * 2 ** attempt));
  }
}

/** One clock for both clips and the map marker. */
class SyncPlayer {
  constructor({ left, right, frames, fps, leadIn, onFrame, onFirstEnd }) {
    this.strips = [left, right];
    this.canvases = [$("clip-left"), $("clip-right")];
    this.frames = frames;
    this.fps = fps;
    this.leadIn = leadIn;
    this.onFrame = onFrame;
    this.onFirstEnd = onFirstEnd;
    this.ended = false;
    this.raf = 0;
    this.tick = this.tick.bind(this);
  }

  start() {
    this.t0 = performance.now();
    cancelAnimationFrame(this.raf);
    this.raf = requestAnimationFrame(this.tick);
  }

  stop() {
    cancelAnimationFrame(this.raf);
  }

  tick(now) {
    const clipMs = (this.frames / this.fps) * 1000;
    let i = Math.floor(((now - this.t0) / 1000) * this.fps);
    if (i >= this.frames) {
      if (!this.ended) {
        this.ended = true;
        study.plays++;
        this.onFirstEnd();
      }
      i = this.frames - 1;
      // Hold the last frame a moment, then play again.
      if (now - this.t0 > clipMs + 800) {
        this.t0 = now;
        this.ended = false;
        i = 0;
      }
    }
    this.draw(i);
    this.raf = requestAnimationFrame(this.tick);
  }

  draw(i) {
    study.frame = i;
    this.strips.forEach((img, s) => {
      const c = this.canvases[s];
      const fh = img.naturalHeight / this.frames;
      const ctx = c.getContext("2d");
      ctx.imageSmoothingQuality = "high";
      ctx.drawImage(img, 0, i * fh, img.naturalWidth, fh, 0, 0, c.width, c.height);
    });
    this.onFrame(i);
  }
}

let player = null;
let trialStart = 0;

function drawMap(mapImg, meta, i, leadIn) {
  const c = $("map");
  const ctx = c.getContext("2d");
  const s = c.width / meta.size;
  ctx.drawImage(mapImg, 0, 0, c.width, c.height);
  const pts = meta.path;
  if (pts.length) {
    ctx.lineWidth = 3;
    ctx.lineJoin = "round";
    ctx.strokeStyle = "rgba(0,0,0,.55)";
    ctx.beginPath();
    ctx.moveTo(meta.ego[0] * s, meta.ego[1] * s);
    pts.forEach((p) => ctx.lineTo(p[0] * s, p[1] * s));
    ctx.stroke();
    ctx.lineWidth = 2;
    ctx.strokeStyle = "#ff4fd8";
    ctx.stroke();
  }
  const k = i - leadIn;
  const at = k >= 0 && pts.length ? pts[Math.min(k, pts.length - 1)] : meta.ego;
  ctx.fillStyle = "#ffffff";
  ctx.strokeStyle = "#0d1015";
  ctx.lineWidth = 2;
  ctx.beginPath();
  ctx.arc(at[0] * s, at[1] * s, 5, 0, Math.PI * 2);
  ctx.fill();
  ctx.stroke();
}

function buildAnswers(questions) {
  const form = $("answers");
  form.replaceChildren();
  for (const q of questions) {
    const fs = document.createElement("fieldset");
    fs.className = "p-question";
    fs.dataset.question = q.id;
    const lg = document.createElement("legend");
    lg.textContent = q.text;
    fs.append(lg);
    const opts = document.createElement("div");
    opts.className = "p-options";
    for (const [value, label] of [["left", "Left"], ["tie", "No difference"], ["right", "Right"]]) {
      const l = document.createElement("label");
      l.className = "p-option";
      const input = document.createElement("input");
      input.type = "radio";
      input.name = q.id;
      input.value = value;
      input.disabled = true;
      input.addEventListener("change", updateNext);
      const span = document.createElement("span");
      span.textContent = label;
      l.append(input, span);
      opts.append(l);
    }
    fs.append(opts);
    form.append(fs);
  }
}

function chosen() {
  const out = {};
  for (const q of study.state.questions) {
    const el = document.querySelector(`#answers input[name="${CSS.escape(q.id)}"]:checked`);
    if (el) out[q.id] = el.value;
  }
  return out;
}

function updateNext() {
  const all = Object.keys(chosen()).length === study.state.questions.length;
  $("next").disabled = !(study.playedOnce && all) || study.saving;
}

function unlock() {
  study.playedOnce = true;
  document.querySelectorAll("#answers input").forEach((i) => (i.disabled = false));
  $("watch-hint").textContent = "Now answer each question. The videos keep playing.";
  $("answers").classList.add("open");
  updateNext();
}

function showProgress(s) {
  const total = s.total || 1;
  $("progress").max = total;
  $("progress").value = s.answered;
  $("progress-text").textContent = s.status === "finished" ? `${s.total} of ${s.total} done` : `Pair ${Math.min(s.answered + 1, s.total)} of ${s.total}`;
}

async function render(s) {
  study.state = s;
  showProgress(s);
  for (const id of ["trial", "waiting", "done"]) $(id).hidden = true;
  if (player) player.stop();
  if (s.instructions) {
    $("instructions").textContent = s.instructions;
    $("instructions").hidden = s.status !== "trial";
  }
  if (s.status === "finished") {
    $("done").hidden = false;
    if (s.completion_code) {
      $("completion-code").textContent = s.completion_code;
      $("completion").hidden = false;
    }
    return;
  }
  if (s.status !== "trial") {
    $("waiting").hidden = false;
    $("waiting-text").textContent = s.status === "consent" ? "Please reload the page to see the consent form." : s.message || "Please wait.";
    setTimeout(() => fetchState().then(render).catch(fail), 10000);
    return;
  }
  const t = s.trial;
  study.playedOnce = false;
  buildAnswers(s.questions);
  $("comment").value = "";
  $("save-status").textContent = "";
  $("watch-hint").textContent = "Watch both videos to the end; the answers unlock after one full play.";
  $("answers").classList.remove("open");
  $("next").disabled = true;
  $("progress-text").textContent += " · loading…";
  const [left, right, mapImg] = await Promise.all([loadImage(t.left.url), loadImage(t.right.url), loadImage(t.map.url)]);
  showProgress(s);
  for (const [id, side] of [["clip-left", t.left], ["clip-right", t.right]]) {
    const c = $(id);
    c.width = side.width * 2;
    c.height = side.height * 2;
  }
  $("trial").hidden = false;
  const frames = Math.min(t.left.frames, t.right.frames);
  const playhead = $("playhead");
  player = new SyncPlayer({
    left,
    right,
    frames,
    fps: t.fps,
    leadIn: t.lead_in,
    onFrame: (i) => {
      drawMap(mapImg, t.map, i, t.lead_in);
      playhead.style.width = `${((i + 1) / frames) * 100}%`;
      playhead.classList.toggle("context", i < t.lead_in);
    },
    onFirstEnd: () => {
      if (!study.playedOnce) unlock();
    },
  });
  trialStart = performance.now();
  player.start();
}

async function submit() {
  const s = study.state;
  const pos = s.trial.pos;
  const name = `dw-study:${token}:${pos}`;
  let key = keyStore.get(name);
  if (!key) {
    key = randomKey();
    keyStore.set(name, key);
  }
  const body = JSON.stringify({ pos, key, answers: chosen(), comment: $("comment").value.trim(), watch_ms: Math.round(performance.now() - trialStart) });
  study.saving = true;
  updateNext();
  $("save-status").textContent = "Saving…";
  try {
    for (let attempt = 0; ; attempt++) {
      let r = null;
      try {
        r = await fetch(`${api}/answer`, { method: "POST", headers: { "content-type": "application/json", "x-study-csrf": csrf }, body });
      } catch {
        r = null; // network error: the vote may or may not be stored; retry with the same key
      }
      if (r && r.ok) {
        const j = await r.json();
        study.lastStatus = j.status;
        study.saved++;
        keyStore.del(name);
        break;
      }
      if (r && r.status === 409) {
        // Answered already (e.g. in another tab): move on to what the server says is next.
        study.lastStatus = "conflict";
        keyStore.del(name);
        break;
      }
      if (r && r.status >= 400 && r.status < 500) {
        const j = await r.json().catch(() => ({}));
        throw new Error(j.error || `HTTP ${r.status}`);
      }
      if (attempt >= 7) throw new Error("the server does not answer; your answer is kept in this page, try Next again in a moment");
      $("save-status").textContent = `Saving… (retry ${attempt + 1})`;
      await sleep(Math.min(8000, 500 * 2 ** attempt));
    }
    study.saving = false;
    await render(await fetchState());
  } catch (e) {
    study.saving = false;
    $("save-status").textContent = `Not saved: ${e.message}`;
    study.errors.push(String(e.message));
    updateNext();
  }
}

function fail(e) {
  study.errors.push(String(e.message || e));
  $("progress-text").textContent = `Something went wrong: ${e.message || e}. Reload the page to continue where you left off.`;
}

$("next").addEventListener("click", () => submit());
$("replay").addEventListener("click", () => player && player.start());
fetchState().then(render).catch(fail);
