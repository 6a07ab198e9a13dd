// A driving session over /v1/stream (protocol: proto/ws.md). One command at a time: a new
// command_start cancels the one in flight on the server, which answers `cancelled` for it.

const PING_INTERVAL_MS = 10000;

export class Session {
  /** handlers: {open(sessionEvent), event(serverEvent), close(code, reason)} */
  constructor(handlers) {
    this.handlers = handlers;
    this.ws = null;
    this.key = "";
    this.pinger = null;
    this.info = null;
  }

  get isOpen() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN && this.info !== null;
  }

  /** (Re)connects; `key` is the server's API key, carried as the `bearer.<key>` subprotocol. */
  connect(key) {
    this.key = key || "";
    this.close();
    const url = new URL("/v1/stream", location.href);
    url.protocol = location.protocol === "https:" ? "wss:" : "ws:";
    const protocols = this.key ? ["echovla", `bearer.${this.key}`] : ["echovla"];
    let ws;
    try {
      ws = new WebSocket(url, protocols);
    } catch (e) {
      this.handlers.close(0, `cannot open the WebSocket: ${e.message}`);
      return;
    }
    ws.binaryType = "arraybuffer";
    this.ws = ws;
    this.info = null;
    ws.onmessage = (m) => {
      if (typeof m.data !== "string") return;
      let event;
      try {
        event = JSON.parse(m.data);
      } catch {
        return;
      }
      if (event.type === "session") {
        this.info = event;
        this.handlers.open(event);
      } else if (event.type !== "pong") {
        this.handlers.event(event);
      }
    };
    ws.onclose = (e) => {
      if (this.ws !== ws) return;
      clearInterval(this.pinger);
      this.ws = null;
      this.info = null;
      this.handlers.close(e.code, e.reason);
    };
    this.pinger = setInterval(() => this.sendJson({ type: "ping" }), PING_INTERVAL_MS);
  }

  close() {
    clearInterval(this.pinger);
    if (this.ws) {
      const ws = this.ws;
      this.ws = null;
      ws.close(1000);
    }
  }

  sendJson(message) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(JSON.stringify(message));
      return true;
    }
    return false;
  }

  sendBinary(bytes) {
    if (this.ws && this.ws.readyState === WebSocket.OPEN) {
      this.ws.send(bytes);
      return true;
    }
    return false;
  }

  /** A camera frame: its announcement, then its bytes. */
  sendFrame(bytes, timestamp) {
    return this.sendJson({ type: "frame", timestamp }) && this.sendBinary(bytes);
  }

  /** Whole messages below the server's limit. */
  sendAudio(bytes) {
    const max = (this.info && this.info.limits && this.info.limits.max_message_bytes) || 1 << 20;
    for (let at = 0; at < bytes.byteLength; at += max) {
      if (!this.sendBinary(bytes.slice(at, Math.min(at + max, bytes.byteLength)))) return false;
    }
    return true;
  }
}
