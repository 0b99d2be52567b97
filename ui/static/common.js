// Shared by both views: WebSocket URL and the clock-sync handshake.
"use strict";

function wsUrl(path) {
  const proto = location.protocol === "https:" ? "wss:" : "ws:";
  const token = new URLSearchParams(location.search).get("token");
  return proto + "//" + location.host + path + (token ? "?token=" + encodeURIComponent(token) : "");
}

// Maps performance.now() (the time base of requestAnimationFrame) onto the session clock.
// NTP-style: each ping records the client send/receive times around the server's time; the
// sample with the smallest round trip gives the offset (its error is at most half that RTT).
class ClockSync {
  constructor(ws) {
    this.ws = ws;
    this.best = null; // {offset, rtt}
    this.sent = new Map();
    this.nextId = 1;
  }
  ping() {
    const id = this.nextId++;
    const t = performance.now();
    this.sent.set(id, t);
    this.ws.send(JSON.stringify({type: "sync", id: id, client_t: t}));
  }
  burst(n) {
    for (let i = 0; i < n; i++) setTimeout(() => this.ping(), i * 30);
  }
  onReply(msg) {
    const t0 = this.sent.get(msg.id);
    if (t0 === undefined) return;
    this.sent.delete(msg.id);
    const t1 = performance.now();
    const rtt = t1 - t0;
    const offset = msg.server_t - (t0 + t1) / 2000; // seconds
    if (this.best === null || rtt < this.best.rtt) this.best = {offset: offset, rtt: rtt};
  }
  get ready() { return this.best !== null; }
  toSession(perfMs) { return perfMs / 1000 + this.best.offset; }
}
