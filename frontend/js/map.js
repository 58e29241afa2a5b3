// The bird's-eye canvas: the map around the ego (heading up), the past path, the
// paths (drawn with mouse, pen or touch through pointer events, or from presets), the
// predicted path of drive-itself, and the playback position on each path.

const EGO_LENGTH = 4.5, EGO_WIDTH = 1.9;

export class MapView {
  /**
   * @param {HTMLCanvasElement} canvas
   * @param {{onStroke: (pts: {x:number,y:number}[]) => void}} opts
   */
  constructor(canvas, opts) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.opts = opts;
    this.info = null; // MapInfo from the scene API, or a synthetic one without a world
    this.image = null;
    this.past = [];
    this.paths = []; // {points, colour, name, offRoad: Set, collisions: Set, stopsAt}
    this.predicted = []; // {points, colour}
    this.cursor = null; // future frame index to mark, or null
    this.stroke = null;
    this.enabled = true;
    this.resize();
    new ResizeObserver(() => this.resize()).observe(canvas);
    canvas.addEventListener("pointerdown", (e) => this.down(e));
    canvas.addEventListener("pointermove", (e) => this.move(e));
    canvas.addEventListener("pointerup", (e) => this.up(e));
    canvas.addEventListener("pointercancel", () => { this.stroke = null; this.draw(); });
    canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  }

  /** Use the scene's map (or, for real data without a world, a plain grid). */
  setMap(info, image) {
    this.info = info || { width: 640, height: 640, metres_per_px: 0.25, ego_px: [320, 480] };
    this.image = image || null;
    this.draw();
  }

  resize() {
    const dpr = window.devicePixelRatio || 1;
    const w = Math.max(1, Math.round(this.canvas.clientWidth * dpr));
    if (this.canvas.width !== w || this.canvas.height !== w) {
      this.canvas.width = w;
      this.canvas.height = w;
    }
    this.draw();
  }

  /** Ego metres to canvas pixels. */
  toPx(p) {
    const i = this.info;
    const k = this.canvas.width / i.width;
    return [(i.ego_px[0] - p.y / i.metres_per_px) * k, (i.ego_px[1] - p.x / i.metres_per_px) * k];
  }

  /** Canvas CSS pixels (event offsets) to ego metres. */
  toEgo(offsetX, offsetY) {
    const i = this.info;
    const col = (offsetX / this.canvas.clientWidth) * i.width;
    const row = (offsetY / this.canvas.clientHeight) * i.height;
    return { x: (i.ego_px[1] - row) * i.metres_per_px, y: (i.ego_px[0] - col) * i.metres_per_px };
  }

  /** Metres per CSS pixel (for the scale bar). */
  metresPerCssPx() {
    return this.info ? (this.info.width * this.info.metres_per_px) / this.canvas.clientWidth : 0.25;
  }

  down(e) {
    if (!this.enabled || !this.info || (e.pointerType === "mouse" && e.button !== 0)) return;
    e.preventDefault();
    this.canvas.setPointerCapture(e.pointerId);
    this.stroke = { id: e.pointerId, pts: [this.toEgo(e.offsetX, e.offsetY)] };
    this.draw();
  }

  move(e) {
    if (!this.stroke || e.pointerId !== this.stroke.id) return;
    // Coalesced events give pens and fast mice their full resolution.
    const evs = e.getCoalescedEvents ? e.getCoalescedEvents() : [e];
    for (const c of evs.length ? evs : [e]) this.stroke.pts.push(this.toEgo(c.offsetX, c.offsetY));
    this.draw();
  }

  up(e) {
    if (!this.stroke || e.pointerId !== this.stroke.id) return;
    const pts = this.stroke.pts;
    this.stroke = null;
    this.draw();
    if (pts.length >= 2) this.opts.onStroke(pts);
  }

  line(points, colour, width, dash = []) {
    if (points.length < 2) return;
    const c = this.ctx;
    c.save();
    c.strokeStyle = colour;
    c.lineWidth = width;
    c.lineJoin = c.lineCap = "round";
    c.setLineDash(dash);
    c.beginPath();
    points.forEach((p, i) => { const [x, y] = this.toPx(p); i ? c.lineTo(x, y) : c.moveTo(x, y); });
    c.stroke();
    c.restore();
  }

  car(pose, fill, stroke, scale = 1) {
    const c = this.ctx;
    const [x, y] = this.toPx(pose);
    const k = (this.canvas.width / this.info.width) / this.info.metres_per_px;
    c.save();
    c.translate(x, y);
    c.rotate(-(pose.yaw || 0)); // yaw is CCW in the ego frame; canvas y points down
    c.fillStyle = fill;
    c.strokeStyle = stroke;
    c.lineWidth = 1.5 * (window.devicePixelRatio || 1);
    const L = EGO_LENGTH * k * scale, W = EGO_WIDTH * k * scale;
    c.beginPath();
    c.roundRect ? c.roundRect(-W / 2, -L / 2, W, L, W * 0.25) : c.rect(-W / 2, -L / 2, W, L);
    c.fill();
    c.stroke();
    c.fillStyle = stroke;
    c.beginPath();
    c.moveTo(0, -L / 2 - 4 * scale); c.lineTo(-W * 0.3, -L / 2 + W * 0.35); c.lineTo(W * 0.3, -L / 2 + W * 0.35);
    c.fill();
    c.restore();
  }

  draw() {
    const c = this.ctx, w = this.canvas.width, h = this.canvas.height;
    c.clearRect(0, 0, w, h);
    if (!this.info) return;
    const dpr = window.devicePixelRatio || 1;
    if (this.image) {
      c.imageSmoothingEnabled = true;
      c.drawImage(this.image, 0, 0, w, h);
      c.fillStyle = "rgba(8,10,14,.18)";
      c.fillRect(0, 0, w, h);
    } else {
      c.fillStyle = "#0f141a";
      c.fillRect(0, 0, w, h);
      c.strokeStyle = "rgba(255,255,255,.06)";
      c.lineWidth = 1;
      for (let m = -200; m <= 200; m += 10) {
        const [x0, y0] = this.toPx({ x: -200, y: m }), [x1, y1] = this.toPx({ x: 200, y: m });
        c.beginPath(); c.moveTo(x0, y0); c.lineTo(x1, y1); c.stroke();
        const [a0, b0] = this.toPx({ x: m, y: -200 }), [a1, b1] = this.toPx({ x: m, y: 200 });
        c.beginPath(); c.moveTo(a0, b0); c.lineTo(a1, b1); c.stroke();
      }
    }
    // Past path.
    this.line(this.past, "rgba(220,225,235,.55)", 3 * dpr, [2 * dpr, 5 * dpr]);
    for (const p of this.past) {
      const [x, y] = this.toPx(p);
      c.fillStyle = "rgba(220,225,235,.8)";
      c.beginPath(); c.arc(x, y, 1.8 * dpr, 0, Math.PI * 2); c.fill();
    }
    // Paths: outline for contrast, colour, a tick every second, warnings.
    const start = [{ x: 0, y: 0 }];
    for (const p of this.paths) {
      // The whole drawing, faint; the part the horizon covers, solid.
      if (p.poly) this.line(p.poly, `${p.colour}66`, 3 * dpr, [4 * dpr, 4 * dpr]);
      const pts = start.concat(p.points);
      this.line(pts, "rgba(0,0,0,.55)", 6 * dpr);
      this.line(pts, p.colour, 3.5 * dpr);
      p.points.forEach((q, i) => {
        const bad = p.offRoad && p.offRoad.has(i);
        const hit = p.collisions && p.collisions.has(i);
        if ((i + 1) % 10 !== 0 && !bad && !hit) return;
        const [x, y] = this.toPx(q);
        c.fillStyle = hit ? "#ff5c7a" : bad ? "#f5c542" : p.colour;
        c.strokeStyle = "rgba(0,0,0,.6)";
        c.lineWidth = 1.5 * dpr;
        c.beginPath(); c.arc(x, y, (hit || bad ? 3.2 : 3.6) * dpr, 0, Math.PI * 2); c.fill(); c.stroke();
      });
    }
    for (const p of this.predicted) {
      this.line(start.concat(p.points), p.colour, 3 * dpr, [6 * dpr, 5 * dpr]);
    }
    // The live stroke.
    if (this.stroke) this.line(this.stroke.pts, "#ffffff", 3 * dpr);
    // The ego at the end of the context, with a halo so it is easy to find.
    const [ex, ey] = this.toPx({ x: 0, y: 0 });
    c.fillStyle = "rgba(76,154,255,.22)";
    c.beginPath(); c.arc(ex, ey, 16 * dpr, 0, Math.PI * 2); c.fill();
    this.car({ x: 0, y: 0, yaw: 0 }, "rgba(76,154,255,.9)", "#ffffff", 1.3);
    // Playback position on each path.
    if (this.cursor !== null) {
      for (const p of this.paths.concat(this.predicted)) {
        const i = Math.min(this.cursor, p.points.length - 1);
        if (i < 0) continue;
        const q = p.points[i];
        const prev = i > 0 ? p.points[i - 1] : { x: 0, y: 0 };
        const yaw = q.yaw !== undefined ? q.yaw : Math.atan2(q.y - prev.y, q.x - prev.x);
        this.car({ x: q.x, y: q.y, yaw: Math.hypot(q.x - prev.x, q.y - prev.y) > 0.01 ? yaw : 0 }, p.colour, "#000000", 0.9);
      }
    }
  }
}
