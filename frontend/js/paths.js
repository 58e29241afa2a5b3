// Path geometry in the ego frame of the last context frame: x metres forward, y metres
// left. A path sent to the server has one point per future frame (10 Hz).

export const FPS = 10;

/** Length of a polyline [{x, y}], metres. */
export function polylineLength(pts) {
  let s = 0;
  for (let i = 1; i < pts.length; i++) s += Math.hypot(pts[i].x - pts[i - 1].x, pts[i].y - pts[i - 1].y);
  return s;
}

/** Drop points closer than `minStep` metres to the previous kept one (pointer jitter). */
export function dedupe(pts, minStep = 0.15) {
  const out = [];
  for (const p of pts) {
    const q = out[out.length - 1];
    if (!q || Math.hypot(p.x - q.x, p.y - q.y) >= minStep) out.push({ x: p.x, y: p.y });
  }
  return out;
}

/** Smooth a hand-drawn stroke: a moving average (ends pinned), then Chaikin corner cutting. */
export function smooth(pts, radius = 2, chaikin = 2) {
  if (pts.length < 3) return pts.map((p) => ({ x: p.x, y: p.y }));
  let out = pts.map((p, i) => {
    if (i === 0 || i === pts.length - 1) return { x: p.x, y: p.y };
    const r = Math.min(radius, i, pts.length - 1 - i);
    let sx = 0, sy = 0;
    for (let j = i - r; j <= i + r; j++) { sx += pts[j].x; sy += pts[j].y; }
    return { x: sx / (2 * r + 1), y: sy / (2 * r + 1) };
  });
  for (let it = 0; it < chaikin; it++) {
    const next = [out[0]];
    for (let i = 0; i < out.length - 1; i++) {
      const a = out[i], b = out[i + 1];
      next.push({ x: 0.75 * a.x + 0.25 * b.x, y: 0.75 * a.y + 0.25 * b.y });
      next.push({ x: 0.25 * a.x + 0.75 * b.x, y: 0.25 * a.y + 0.75 * b.y });
    }
    next.push(out[out.length - 1]);
    out = next;
  }
  return out;
}

/**
 * Points every `spacing` metres along a polyline (the first one `spacing` after its
 * start), `count` of them; past the end the car stays at the last point (it stops).
 * Returns { points, stopsAt } where stopsAt is the first frame index at the end, or null.
 */
export function resample(poly, spacing, count) {
  const points = [];
  let stopsAt = null;
  if (poly.length === 0) return { points, stopsAt };
  let seg = 0, segStart = 0; // arc length at poly[seg]
  const segLen = (i) => Math.hypot(poly[i + 1].x - poly[i].x, poly[i + 1].y - poly[i].y);
  for (let k = 0; k < count; k++) {
    const s = spacing * (k + 1);
    while (seg < poly.length - 1 && segStart + segLen(seg) < s) { segStart += segLen(seg); seg++; }
    if (seg >= poly.length - 1) {
      const last = poly[poly.length - 1];
      points.push({ x: last.x, y: last.y });
      if (stopsAt === null) stopsAt = k;
      continue;
    }
    const L = segLen(seg) || 1e-9;
    const t = Math.min(1, Math.max(0, (s - segStart) / L));
    const a = poly[seg], b = poly[seg + 1];
    points.push({ x: a.x + t * (b.x - a.x), y: a.y + t * (b.y - a.y) });
  }
  return { points, stopsAt };
}

/** A stroke drawn on the map (ego metres) as a path of `frames` points at `speed` m/s. */
export function strokeToPath(stroke, speed, frames) {
  let pts = dedupe(stroke);
  // Paths start at the car: prepend it unless the stroke already starts there.
  if (!pts.length || Math.hypot(pts[0].x, pts[0].y) > 0.3) pts.unshift({ x: 0, y: 0 });
  else pts[0] = { x: 0, y: 0 };
  const poly = smooth(pts);
  const spacing = Math.max(0.05, speed) / FPS;
  return { poly, ...resample(poly, spacing, frames) };
}

const smoothstep = (t) => (t <= 0 ? 0 : t >= 1 ? 1 : t * t * (3 - 2 * t));

/** Signed yaw rates (left positive), rad/s: about a 40 m radius at 10 m/s, 100 m for the wide curves. */
const CURVE_YAW_RATES = new Map([["left", 0.25], ["right", -0.25], ["wide-left", 0.1], ["wide-right", -0.1]]);

/**
 * Preset paths: straight, left, right and their wide twins (constant yaw rate), lane (left
 * lane change), stop.
 */
export function preset(kind, speed, frames) {
  const v = Math.max(0, speed);
  const out = [];
  const w = CURVE_YAW_RATES.get(kind);
  const brake = Math.max(v / 3, 2.0); // m/s^2: stop within about 3 s
  for (let k = 1; k <= frames; k++) {
    const t = k / FPS;
    let x, y;
    if (w !== undefined) {
      x = (v / Math.abs(w)) * Math.sin(Math.abs(w) * t);
      y = Math.sign(w) * (v / Math.abs(w)) * (1 - Math.cos(Math.abs(w) * t));
    } else switch (kind) {
      case "lane":
        x = v * t;
        y = 3.5 * smoothstep(t / 3.0);
        break;
      case "stop": {
        const tStop = v / brake;
        const tt = Math.min(t, tStop);
        x = v * tt - 0.5 * brake * tt * tt;
        y = 0;
        break;
      }
      default:
        x = v * t;
        y = 0;
    }
    out.push({ x, y });
  }
  return out;
}

/** Highest speed between consecutive points (from the car at the origin), m/s, and where. */
export function maxSpeed(points) {
  let best = 0, at = -1, px = 0, py = 0;
  points.forEach((p, i) => {
    const v = Math.hypot(p.x - px, p.y - py) * FPS;
    if (v > best) { best = v; at = i; }
    px = p.x; py = p.y;
  });
  return { speed: best, at };
}

/** Points as sent: rounded to the centimetre. */
export function toWire(points) {
  return points.map((p) => ({ x: Math.round(p.x * 100) / 100, y: Math.round(p.y * 100) / 100 }));
}
