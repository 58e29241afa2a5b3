// The websocket client (docs/protocol.md): JSON text messages both ways, and one
// binary message per frame: u32 little-endian header length, JSON header, parts.

/** Split a binary frame message into its header and parts ({name, mime, bytes, data}). */
export function parseFrame(buf) {
  const dv = new DataView(buf);
  const n = dv.getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  let at = 4 + n;
  const parts = header.parts.map((p) => {
    const data = new Uint8Array(buf, at, p.bytes);
    at += p.bytes;
    return { ...p, data };
  });
  return { header, parts };
}

/** A reconnecting connection; `on(type, fn)` for hello, queued, started, frame, done, error, open, close. */
export class Client {
  constructor(url) {
    this.url = url;
    this.handlers = new Map();
    this.ws = null;
    this.hello = null;
    this.retry = 0;
    this.closedByUser = false;
  }

  on(type, fn) {
    if (!this.handlers.has(type)) this.handlers.set(type, []);
    this.handlers.get(type).push(fn);
    return this;
  }

  emit(type, msg) {
    for (const fn of this.handlers.get(type) || []) {
      try { fn(msg); } catch (e) { console.error(`handler for ${type} failed`, e); }
    }
  }

  connect() {
    const ws = new WebSocket(this.url);
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    ws.onopen = () => { this.retry = 0; this.emit("open", {}); };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") {
        let msg;
        try { msg = JSON.parse(ev.data); } catch { return; }
        if (msg.type === "hello") this.hello = msg;
        this.emit(msg.type, msg);
      } else {
        try { this.emit("frame", parseFrame(ev.data)); } catch (e) { console.error("bad frame message", e); }
      }
    };
    ws.onclose = (ev) => {
      this.emit("close", ev);
      if (this.closedByUser) return;
      const delay = Math.min(8000, 500 * 2 ** this.retry++);
      setTimeout(() => this.connect(), delay);
    };
  }

  get ready() {
    return this.ws && this.ws.readyState === WebSocket.OPEN;
  }

  send(obj) {
    if (!this.ready) return false;
    this.ws.send(JSON.stringify(obj));
    return true;
  }

  close() {
    this.closedByUser = true;
    if (this.ws) this.ws.close(1000, "bye");
  }
}

/** ws:// or wss:// URL of the server's websocket. */
export function socketUrl() {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  return `${proto}//${location.host}/ws`;
}
