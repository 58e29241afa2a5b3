// Permalinks: the whole rollout request (scene, paths, sampling, seed, generator and
// its checkpoint hash) in the URL hash as base64url JSON, so a link replays it.

function toBase64Url(s) {
  const bytes = new TextEncoder().encode(s);
  let bin = "";
  for (const b of bytes) bin += String.fromCharCode(b);
  return btoa(bin).replace(/\+/g, "-").replace(/\//g, "_").replace(/=+$/, "");
}

function fromBase64Url(s) {
  const b64 = s.replace(/-/g, "+").replace(/_/g, "/") + "===".slice((s.length + 3) % 4);
  const bin = atob(b64);
  const bytes = Uint8Array.from(bin, (c) => c.charCodeAt(0));
  return new TextDecoder().decode(bytes);
}

/** `#r=...` for a replay description. */
export function encodeReplay(r) {
  return `#r=${toBase64Url(JSON.stringify(r))}`;
}

/** The replay in `location.hash`, or null (also when it is malformed). */
export function decodeReplay(hash) {
  const m = /(?:^#|&)r=([A-Za-z0-9_-]+)/.exec(hash || "");
  if (!m) return null;
  try {
    const r = JSON.parse(fromBase64Url(m[1]));
    return r && r.v === 1 ? r : null;
  } catch {
    return null;
  }
}
