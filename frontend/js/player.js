// The frame views and the shared timeline: the context clip, then every branch's
// generated frames (and their ground truth) played in sync, side by side, as a wipe
// between two of them, or as their difference.

import { drawInspector } from "./inspector.js";

const MAGMA = [[0, 0, 4], [59, 15, 112], [181, 54, 122], [251, 135, 97], [252, 253, 191]];

function lut() {
  const out = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {
    const t = (i / 255) * (MAGMA.length - 1);
    const a = Math.min(MAGMA.length - 2, Math.floor(t)), f = t - a;
    for (let c = 0; c < 3; c++) out[i * 3 + c] = MAGMA[a][c] + f * (MAGMA[a + 1][c] - MAGMA[a][c]);
  }
  return out;
}
const DIFF_LUT = lut();

function el(tag, cls, text) {
  const e = document.createElement(tag);
  if (cls) e.className = cls;
  if (text !== undefined) e.textContent = text;
  return e;
}

/** "∞ dB (identical)" for an identical frame, else the PSNR. */
export function formatPsnr(h) {
  if (!h || h.mse === undefined || h.mse === null) return "";
  if (h.mse === 0 || h.psnr_db === null || h.psnr_db === undefined) return "PSNR ∞ dB · identical";
  return `PSNR ${h.psnr_db.toFixed(1)} dB`;
}

export class Player {
  constructor({ views, scrubber, track, trackCtx, trackRecv, playButton, frameLabel, timeLabel, onIndex, inspector }) {
    Object.assign(this, { views, scrubber, track, trackCtx, trackRecv, playButton, frameLabel, timeLabel, onIndex, inspector });
    this.context = []; // ImageBitmaps
    this.size = { width: 128, height: 64 };
    this.rollout = null; // {branches, frames, gen: [][], truth: [][], genH: [][], truthH: [][], streaming}
    this.mode = "grid";
    this.showTruth = true;
    this.pick = ["b0", "b1"];
    this.wipe = 0.5;
    this.index = 0;
    this.playing = true;
    this.follow = false;
    this.acc = 0;
    this.last = performance.now();
    this.tiles = [];
    this.pixelCache = new WeakMap();
    this.scratch = document.createElement("canvas");
    this.draws = 0;
    // Attention overlay: which map to draw over generated frames (when frames carry one).
    this.attention = { on: false, kind: "temporal", layer: 0, head: 0 };
    // The clicked image-token cell whose attention the inspector shows: {branch, row, col}.
    this.inspect = null;
    scrubber.addEventListener("input", () => { this.follow = false; this.seek(+scrubber.value); });
    playButton.addEventListener("click", () => this.toggle());
    window.addEventListener("resize", () => this.fit());
    const tick = (now) => { this.tick(now); requestAnimationFrame(tick); };
    requestAnimationFrame(tick);
  }

  get K() { return this.context.length; }
  get F() { return this.rollout ? this.rollout.frames : 0; }
  get total() { return this.K + this.F; }

  /** Future steps for which every branch has its generated frame. */
  get complete() {
    if (!this.rollout) return 0;
    return Math.min(...this.rollout.gen.map((g) => g.filter(Boolean).length));
  }

  /** Last timeline index that can be shown. */
  get lastAvailable() { return this.K + this.complete - 1; }

  setContext(frames, size) {
    this.context = frames;
    this.size = size;
    this.views.style.setProperty("--aspect", `${size.width} / ${size.height}`);
    this.rollout = null;
    this.index = 0;
    this.clearInspect();
    this.layout();
  }

  /** Forget the inspected cell (a new context or rollout has other branches and frames). */
  clearInspect() {
    this.inspect = null;
    if (this.inspector) this.inspector.drawn = null;
  }

  startRollout(started) {
    const n = started.branches.length, F = started.frames;
    const grid = () => Array.from({ length: n }, () => new Array(F).fill(null));
    this.rollout = { branches: started.branches, frames: F, gen: grid(), truth: grid(), genH: grid(), truthH: grid(), streaming: true };
    this.clearInspect();
    this.pick = [`b0`, n > 1 ? `b1` : started.branches[0].truth ? `t0` : `b0`];
    this.follow = true;
    this.playing = true;
    this.index = Math.max(0, this.K - 1);
    this.layout();
  }

  finishRollout() {
    if (!this.rollout) return;
    this.rollout.streaming = false;
    if (this.follow) { this.follow = false; this.index = this.K; }
    this.updateTrack();
  }

  addFrame(h, bitmap) {
    const r = this.rollout;
    if (!r || h.branch >= r.branches.length || h.index >= r.frames) return;
    if (h.layer === "truth") { r.truth[h.branch][h.index] = bitmap; r.truthH[h.branch][h.index] = h; }
    else { r.gen[h.branch][h.index] = bitmap; r.genH[h.branch][h.index] = h; }
    if (this.follow) this.index = Math.max(this.index, this.lastAvailable);
    this.updateTrack();
  }

  setMode(mode) { this.mode = mode; this.layout(); }
  setShowTruth(v) { this.showTruth = v; this.layout(); }
  setPick(a, b) { this.pick = [a, b]; this.render(); }

  /** Sources for wipe/difference: generated and truth of each branch. */
  sources() {
    if (!this.rollout) return [];
    const out = [];
    for (const b of this.rollout.branches) {
      out.push({ key: `b${b.index}`, label: b.name, colour: b.colour });
      if (b.truth) out.push({ key: `t${b.index}`, label: `${b.name} · truth`, colour: b.colour });
    }
    return out;
  }

  toggle() { this.playing = !this.playing; if (this.playing && this.index >= this.lastAvailable && !(this.rollout && this.rollout.streaming)) this.index = 0; this.updateButton(); }
  play() { this.playing = true; this.updateButton(); }
  pause() { this.playing = false; this.updateButton(); }
  step(d) { this.follow = false; this.pause(); this.seek(this.index + d); }
  seek(i) {
    const max = this.rollout ? this.lastAvailable : this.K - 1;
    this.index = Math.max(0, Math.min(max, i));
    this.render();
  }
  home() { this.step(-1e9); }
  end() { this.step(1e9); }

  updateButton() {
    this.playButton.classList.toggle("playing", this.playing);
    this.playButton.setAttribute("aria-label", this.playing ? "Pause" : "Play");
  }

  tick(now) {
    const dt = Math.min(250, now - this.last);
    this.last = now;
    if (this.playing && !this.follow && this.total > 0) {
      this.acc += dt;
      while (this.acc >= 100) {
        this.acc -= 100;
        const last = this.rollout ? this.lastAvailable : this.K - 1;
        if (this.index < last) this.index++;
        else if (!(this.rollout && this.rollout.streaming)) this.index = 0;
      }
    } else {
      this.acc = 0;
    }
    this.render();
  }

  /** Build the tiles for the current mode and rollout. */
  layout() {
    this.views.replaceChildren();
    this.tiles = [];
    this.views.dataset.mode = this.mode;
    const r = this.rollout;
    const add = (spec) => {
      const tile = el("div", "tile");
      const head = el("div", "tile-head");
      const sw = el("span", "swatch");
      sw.style.background = spec.colour || "#8c96a8";
      const name = el("span", "name", spec.title);
      const flag = el("span", "flag");
      const metric = el("span", "metric");
      head.append(sw, name, flag, metric);
      const canvas = el("canvas");
      canvas.width = this.size.width;
      canvas.height = this.size.height;
      const label = el("span", "overlay-label");
      tile.append(head, canvas, label);
      const t = { ...spec, tile, canvas, ctx: canvas.getContext("2d"), metric, flag, label };
      if (spec.kind === "wipe") {
        const right = el("span", "overlay-label right");
        tile.append(right);
        t.right = right;
        const divider = el("div");
        divider.style.cssText = "position:absolute;top:31px;bottom:0;width:2px;margin-left:-1px;background:#fff;box-shadow:0 0 0 1px rgba(0,0,0,.5);pointer-events:none";
        tile.append(divider);
        t.divider = divider;
        tile.classList.add("wipe");
        const setWipe = (e) => { const b = canvas.getBoundingClientRect(); this.wipe = Math.max(0, Math.min(1, (e.clientX - b.left) / b.width)); };
        canvas.addEventListener("pointerdown", (e) => { canvas.setPointerCapture(e.pointerId); setWipe(e); });
        canvas.addEventListener("pointermove", (e) => { if (e.buttons) setWipe(e); });
      }
      if (spec.kind === "gen") {
        // With attention on, a click picks the image-token cell to inspect.
        canvas.addEventListener("click", (e) => {
          const h = this.rollout && this.rollout.genH[spec.branch].find((x) => x && x._grid);
          if (!this.attention.on || !h) return;
          const b = canvas.getBoundingClientRect();
          const col = Math.min(h._grid.w - 1, Math.floor(((e.clientX - b.left) / b.width) * h._grid.w));
          const row = Math.min(h._grid.h - 1, Math.floor(((e.clientY - b.top) / b.height) * h._grid.h));
          this.inspect = { branch: spec.branch, row: Math.max(0, row), col: Math.max(0, col) };
          this.render();
        });
      }
      if (spec.kind === "diff") {
        const legend = el("span", "diff-legend");
        legend.append(el("span", "", "0"), el("i"), el("span", "", "≥64"));
        tile.append(legend);
      }
      this.views.append(tile);
      this.tiles.push(t);
    };
    let cols = 1, rows = 1;
    if (!r) {
      add({ kind: "context", title: "Context" });
    } else if (this.mode === "grid") {
      const truth = this.showTruth && r.branches.some((b) => b.truth);
      for (const b of r.branches) add({ kind: "gen", branch: b.index, title: b.name, colour: b.colour });
      if (truth) for (const b of r.branches) add({ kind: "truth", branch: b.index, title: `${b.name} · truth`, colour: b.colour });
      if (r.branches.length === 1) { cols = truth ? 2 : 1; rows = 1; }
      else { cols = r.branches.length; rows = truth ? 2 : 1; }
      if (r.branches.length > 4) { cols = Math.ceil(r.branches.length / 2); rows = truth ? 4 : 2; }
    } else {
      add({ kind: this.mode, title: this.mode === "wipe" ? "Wipe" : "Difference |A − B|" });
    }
    this.views.style.setProperty("--cols", cols);
    this.rows = rows;
    this.cols = cols;
    this.fit();
    this.updateTrack();
    this.render();
  }

  /** Keep the tiles within the window's height on wide screens. */
  fit() {
    if (window.innerWidth <= 900) { this.views.style.maxWidth = ""; return; }
    const avail = Math.max(200, window.innerHeight - 370);
    const aspect = this.size.width / this.size.height;
    const perRow = avail / (this.rows || 1) - 32;
    this.views.style.maxWidth = `${Math.round((this.cols || 1) * perRow * aspect + 10 * ((this.cols || 1) - 1))}px`;
  }

  updateTrack() {
    const total = Math.max(1, this.total);
    this.trackCtx.style.width = `${(this.K / total) * 100}%`;
    this.trackRecv.style.left = `${(this.K / total) * 100}%`;
    this.trackRecv.style.width = `${(this.complete / total) * 100}%`;
    this.scrubber.max = String(Math.max(0, this.total - 1));
  }

  /** The image of source `key` (`b1`, `t0`) at future index k, and its header. */
  source(key, k) {
    const r = this.rollout;
    const b = +key.slice(1);
    if (!r || b >= r.branches.length) return [null, null];
    return key[0] === "t" ? [r.truth[b][k], r.truthH[b][k]] : [r.gen[b][k], r.genH[b][k]];
  }

  pixels(bitmap) {
    let d = this.pixelCache.get(bitmap);
    if (!d) {
      const c = this.scratch;
      c.width = bitmap.width; c.height = bitmap.height;
      const x = c.getContext("2d", { willReadFrequently: true });
      x.drawImage(bitmap, 0, 0);
      d = x.getImageData(0, 0, c.width, c.height).data;
      this.pixelCache.set(bitmap, d);
    }
    return d;
  }

  render() {
    const i = this.index;
    const K = this.K;
    const inContext = i < K;
    const k = i - K;
    this.scrubber.value = String(i);
    if (document.activeElement !== this.scrubber) this.scrubber.max = String(Math.max(0, this.total - 1));
    const t = inContext ? (i - K + 1) / 10 : (k + 1) / 10;
    this.frameLabel.textContent = inContext ? `context ${i + 1}/${K}` : `frame ${k + 1}/${this.F}`;
    this.timeLabel.textContent = `t = ${t >= 0 ? "+" : "−"}${Math.abs(t).toFixed(1)} s`;
    this.updateButton();
    for (const tile of this.tiles) this.renderTile(tile, inContext, i, k);
    this.renderInspector(inContext ? null : k);
    if (this.onIndex) this.onIndex(inContext ? null : k);
  }

  /** The inspector panel for the clicked cell at future index k (hidden without one). */
  renderInspector(k) {
    const ins = this.inspector;
    if (!ins || !ins.box) return;
    const c = this.inspect;
    const a = this.attention;
    const r = this.rollout;
    const shown = !!(c && a.on && r && c.branch < r.branches.length);
    ins.box.hidden = !shown;
    if (!shown) return;
    const h = k !== null ? r.genH[c.branch][k] : null;
    const m = h && h._matrix && h._matrix[`${a.kind}/${a.layer}/${a.head}`];
    if (!m) {
      ins.drawn = null;
      ins.canvas.getContext("2d").clearRect(0, 0, ins.canvas.width, ins.canvas.height);
      ins.info.textContent = k === null ? "Step into the generated frames to inspect them." : "This frame carries no attention for the selected block, layer and head: generate again with Overlay on.";
      return;
    }
    // Temporal and fusion weights of frame k were computed on the frame before it (the
    // last input of the next-frame module); internal ones inside frame k itself.
    const input = a.kind === "internal" ? r.gen[c.branch][k] : k > 0 ? r.gen[c.branch][k - 1] : this.context[this.K - 1];
    if (ins.drawn && ins.drawn.m === m && ins.drawn.input === input && ins.drawn.row === c.row && ins.drawn.col === c.col) return;
    ins.drawn = { m, input, row: c.row, col: c.col };
    ins.info.textContent = drawInspector(ins.canvas, input, m, h._grid, a, c);
    this.draws++;
  }

  renderTile(t, inContext, i, k) {
    const ctx = t.ctx;
    const ctxFrame = this.context[Math.min(i, this.K - 1)];
    t.flag.textContent = "";
    t.flag.className = "flag";
    if (t.kind === "context" || inContext) {
      if (ctxFrame) ctx.drawImage(ctxFrame, 0, 0);
      t.metric.textContent = inContext ? "context" : "";
      t.metric.className = "metric";
      t.label.textContent = inContext ? "context" : "";
      if (t.right) t.right.textContent = "";
      if (t.divider) t.divider.style.left = `${this.wipe * 100}%`;
      this.draws++;
      return;
    }
    if (t.kind === "gen" || t.kind === "truth") {
      const [img, h] = this.source(`${t.kind === "truth" ? "t" : "b"}${t.branch}`, k);
      if (img) { ctx.drawImage(img, 0, 0); this.draws++; }
      const gh = this.rollout.genH[t.branch][k];
      const a = this.attention;
      const att = t.kind === "gen" && a.on && gh && gh._attention && gh._attention[`${a.kind}/${a.layer}/${a.head}`];
      if (att) {
        ctx.save();
        ctx.globalAlpha = 0.6;
        ctx.globalCompositeOperation = "screen";
        ctx.imageSmoothingEnabled = true;
        ctx.drawImage(att, 0, 0, this.size.width, this.size.height);
        ctx.restore();
      }
      const c = this.inspect;
      if (c && a.on && c.branch === t.branch && gh && gh._grid) {
        const cw = this.size.width / gh._grid.w, ch = this.size.height / gh._grid.h;
        ctx.strokeStyle = "#27e0ff";
        ctx.lineWidth = 1;
        ctx.strokeRect(c.col * cw + 0.5, c.row * ch + 0.5, cw - 1, ch - 1);
      }
      if (t.kind === "truth") {
        const s = formatPsnr(h);
        t.metric.textContent = s;
        t.metric.className = `metric${h && h.mse === 0 ? " inf" : ""}`;
        t.label.textContent = "truth";
      } else {
        t.metric.textContent = gh ? `${gh.pose_source === "predicted" ? "predicted pose" : "given pose"} · ${gh.ms.toFixed(0)} ms` : "waiting…";
        t.metric.className = "metric";
        t.label.textContent = "generated";
      }
      if (gh && gh.collision) { t.flag.textContent = `hits ${gh.collision}`; t.flag.className = "flag hit"; }
      else if (gh && gh.on_road === false) { t.flag.textContent = "off road"; t.flag.className = "flag off"; }
      return;
    }
    const [a, ha] = this.source(this.pick[0], k);
    const [b, hb] = this.source(this.pick[1], k);
    const label = (key) => (this.sources().find((s) => s.key === key) || { label: key }).label;
    if (t.kind === "wipe") {
      const w = this.size.width;
      const x = Math.round(this.wipe * w);
      if (a) ctx.drawImage(a, 0, 0);
      if (b) { ctx.save(); ctx.beginPath(); ctx.rect(x, 0, w - x, this.size.height); ctx.clip(); ctx.drawImage(b, 0, 0); ctx.restore(); }
      t.divider.style.left = `${this.wipe * 100}%`;
      t.label.textContent = label(this.pick[0]);
      t.right.textContent = label(this.pick[1]);
      t.metric.textContent = "drag to move the divider";
      t.metric.className = "metric";
      this.draws++;
      return;
    }
    if (t.kind === "diff") {
      if (!a || !b) return;
      const pa = this.pixels(a), pb = this.pixels(b);
      const out = ctx.createImageData(this.size.width, this.size.height);
      let sum = 0, sq = 0;
      for (let p = 0; p < pa.length; p += 4) {
        const d = (Math.abs(pa[p] - pb[p]) + Math.abs(pa[p + 1] - pb[p + 1]) + Math.abs(pa[p + 2] - pb[p + 2])) / 3;
        for (let c = 0; c < 3; c++) { const e = pa[p + c] - pb[p + c]; sq += e * e; }
        sum += d;
        const v = Math.min(255, Math.round(d * 4)) * 3;
        out.data[p] = DIFF_LUT[v]; out.data[p + 1] = DIFF_LUT[v + 1]; out.data[p + 2] = DIFF_LUT[v + 2]; out.data[p + 3] = 255;
      }
      ctx.putImageData(out, 0, 0);
      const n = pa.length / 4;
      const mse = sq / (n * 3);
      const psnr = mse === 0 ? "∞ dB · identical" : `${(10 * Math.log10((255 * 255) / mse)).toFixed(1)} dB`;
      t.metric.textContent = `mean |Δ| ${(sum / n).toFixed(1)} · PSNR ${psnr}`;
      t.metric.className = `metric${mse === 0 ? " inf" : ""}`;
      t.label.textContent = `${label(this.pick[0])} vs ${label(this.pick[1])}`;
      this.draws++;
    }
  }
}
