// The attention inspector: for one clicked image-token cell of a generated frame, where
// its query looked. The server sends the captured weights as a rows x cols grey matrix
// (one row per query token of the frame, each row scaled to its own maximum), so a row
// gives the relative weights and the pose tokens' share of it.
//
// Rows and columns by block (S = n + 2 tokens per frame: phi, v, then n image tokens):
// - fusion: query = the cell's token; keys = phi, v, the n image tokens of the frame;
// - internal: query = the step that predicts the cell's token; key j holds token j-1 of
//   the new frame, so keys 1, 2 are the new pose and key 3 + m image token m (m < the
//   cell: only what was generated before it);
// - temporal: query = the cell's position; keys = the window frames, oldest first.
//
// Fusion and temporal weights belong to the next-frame module's input, the frame before
// the one generated (so the caller draws that frame); internal ones to the new frame.

const MAGMA = [[0, 0, 4], [59, 15, 112], [181, 54, 122], [251, 135, 97], [252, 253, 191]];

function magma(t) {
  const x = Math.max(0, Math.min(1, t)) * (MAGMA.length - 1);
  const a = Math.min(MAGMA.length - 2, Math.floor(x)), f = x - a;
  return MAGMA[a].map((v, c) => Math.round(v + f * (MAGMA[a + 1][c] - v)));
}

const pct = (v) => `${(100 * v).toFixed(1)}%`;

/** The keys of one query row: pose weights, image-grid weights (null = not visible), window weights. */
export function queryRow(matrix, grid, kind, cell) {
  const n = grid.h * grid.w;
  const q = 2 + cell.row * grid.w + cell.col;
  if (q >= matrix.rows) return null;
  const row = Array.from(matrix.data.subarray(q * matrix.cols, (q + 1) * matrix.cols));
  const total = row.reduce((a, b) => a + b, 0) || 1;
  if (kind === "temporal") return { kind, window: row.map((v) => v / total), total };
  const image = new Array(n).fill(null);
  let pose;
  if (kind === "fusion") {
    pose = [row[0] / total, row[1] / total];
    for (let i = 0; i < n; i++) image[i] = row[2 + i] / total;
  } else {
    pose = [row[1] / total, row[2] / total];
    for (let m = 0; m + 3 < matrix.cols && 3 + m <= q; m++) image[m] = row[3 + m] / total;
  }
  // With equal weights on every visible key: the no-preference share of the pose.
  const visible = kind === "fusion" ? matrix.cols : q + 1;
  return { kind, pose, image, uniform: 2 / visible, total };
}

/** Draw the frame with the clicked query's attention over it; returns the summary text. */
export function drawInspector(canvas, frame, matrix, grid, sel, cell) {
  const ctx = canvas.getContext("2d");
  const r = queryRow(matrix, grid, sel.kind, cell);
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  if (!r) return "No attention for this cell.";
  const W = canvas.width, strip = sel.kind === "temporal" ? 56 : 40;
  const H = canvas.height - strip;
  ctx.imageSmoothingEnabled = false;
  if (frame) ctx.drawImage(frame, 0, 0, W, H);
  const cw = W / grid.w, ch = H / grid.h;
  const where = `token (row ${cell.row + 1}, col ${cell.col + 1})`;
  const what = `${sel.kind} layer ${sel.layer} ${typeof sel.head === "number" ? `head ${sel.head}` : `${sel.head} of heads`}`;
  let text;
  if (sel.kind === "temporal") {
    const L = r.window.length, bw = W / L, max = Math.max(...r.window, 1e-9);
    ctx.fillStyle = "#11151c";
    ctx.fillRect(0, H, W, strip);
    r.window.forEach((v, l) => {
      const [cr, cg, cb] = magma(v / max);
      ctx.fillStyle = `rgb(${cr},${cg},${cb})`;
      const bh = Math.max(2, (strip - 18) * (v / max));
      ctx.fillRect(l * bw + 1, H + strip - 14 - bh, bw - 2, bh);
    });
    ctx.fillStyle = "#c8d0dc";
    ctx.font = "11px sans-serif";
    ctx.fillText(`t−${L}`, 2, H + strip - 3);
    ctx.fillText("t−1", W - 24, H + strip - 3);
    const age = r.window.reduce((a, v, l) => a + v * (L - 1 - l), 0);
    text = `${what}: ${where} (of the input frame t−1) looks over the window's ${L} frames t−${L}..t−1; mean age ${age.toFixed(1)} frames before t−1, ${pct(r.window[L - 1])} on t−1 itself.`;
  } else {
    const vis = r.image.filter((v) => v !== null);
    const max = Math.max(...vis, 1e-9);
    r.image.forEach((v, i) => {
      const x = (i % grid.w) * cw, y = Math.floor(i / grid.w) * ch;
      if (v === null) {
        ctx.fillStyle = "rgba(10,12,16,0.75)"; // not generated yet: invisible to this query
      } else {
        const [cr, cg, cb] = magma(v / max);
        ctx.fillStyle = `rgba(${cr},${cg},${cb},0.62)`;
      }
      ctx.fillRect(x, y, cw, ch);
    });
    // The pose tokens as two bars under the frame, on the same scale as the image keys.
    ctx.fillStyle = "#11151c";
    ctx.fillRect(0, H, W, strip);
    const pmax = Math.max(max, ...r.pose);
    ["phi", "v"].forEach((name, j) => {
      const [cr, cg, cb] = magma(r.pose[j] / pmax);
      ctx.fillStyle = `rgb(${cr},${cg},${cb})`;
      ctx.fillRect(8 + j * (W / 2), H + 8, Math.max(2, (W / 2 - 80) * (r.pose[j] / pmax)), strip - 16);
      ctx.fillStyle = "#c8d0dc";
      ctx.font = "11px sans-serif";
      ctx.fillText(`${name} ${pct(r.pose[j])}`, W / 2 - 66 + j * (W / 2), H + strip / 2 + 4);
    });
    const share = r.pose[0] + r.pose[1];
    const of = sel.kind === "fusion" ? " of the input frame t−1" : "";
    text = `${what}: ${where}${of} puts ${pct(share)} of its attention on the pose tokens (phi ${pct(r.pose[0])}, v ${pct(r.pose[1])}); equal weights would give ${pct(r.uniform)}.`;
  }
  ctx.strokeStyle = "#27e0ff";
  ctx.lineWidth = 2;
  ctx.strokeRect(cell.col * cw + 1, cell.row * ch + 1, cw - 2, ch - 2);
  return text;
}
