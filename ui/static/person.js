// The person's view: video, grid, target (green), cursor (red). Read-only: the page only
// syncs clocks, asks for the next video frame and reports when a cursor change was drawn.
"use strict";

const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const state = {layout: null, scene: null, frame: null, dirty: true, pending: null,
               drawnSeq: 0, recordedSeq: 0, frames: 0};
window.errloopPerson = state;

const ws = new WebSocket(wsUrl("/ws/person"));
ws.binaryType = "arraybuffer";
const sync = new ClockSync(ws);

function reportVisibility() {
  ws.send(JSON.stringify({type: "visibility", visible: document.visibilityState === "visible"}));
}
ws.onopen = () => { sync.burst(12); setInterval(() => sync.burst(4), 10000); reportVisibility(); };
// A hidden page draws nothing (no animation frames): the operator is told.
document.addEventListener("visibilitychange", reportVisibility);
ws.onclose = () => { document.body.dataset.connection = "closed"; };
ws.onmessage = (ev) => {
  if (typeof ev.data !== "string") { onFrame(ev.data); return; }
  const msg = JSON.parse(ev.data);
  if (msg.type === "sync") sync.onReply(msg);
  else if (msg.type === "hello") {
    canvas.width = msg.size[0]; canvas.height = msg.size[1];
    fit();
    document.body.dataset.connection = "open";
  } else if (msg.type === "layout") { state.layout = msg; state.dirty = true; }
  else if (msg.type === "scene") {
    const previous = state.scene;
    state.scene = msg;
    if (previous !== null && msg.cursor_seq !== previous.cursor_seq) {
      state.pending = {seq: msg.cursor_seq};
    }
    state.dirty = true;
  } else if (msg.type === "recorded") {
    state.recordedSeq = msg.seq;
    document.body.dataset.recordedSeq = String(msg.seq);
  }
  schedule();
};

async function onFrame(buffer) {
  const view = new DataView(buffer);
  const t = view.getFloat64(0, true);
  const index = view.getUint32(8, true);
  const blob = new Blob([buffer.slice(12)], {type: "image/jpeg"});
  try {
    const bitmap = await createImageBitmap(blob);
    if (state.frame) state.frame.bitmap.close();
    state.frame = {bitmap: bitmap, t: t, index: index};
    state.frames++;
    state.dirty = true;
    schedule();
  } finally {
    ws.send(JSON.stringify({type: "frame_ack", index: index}));
  }
}

// Scale the canvas to the largest size that fits the window at the video's aspect ratio.
function fit() {
  const k = Math.min(window.innerWidth / canvas.width, window.innerHeight / canvas.height);
  canvas.style.width = Math.floor(canvas.width * k) + "px";
  canvas.style.height = Math.floor(canvas.height * k) + "px";
}
window.addEventListener("resize", fit);

let scheduled = false;
function schedule() {
  if (!scheduled) { scheduled = true; requestAnimationFrame(draw); }
}

function draw(ts) {
  scheduled = false;
  if (!state.dirty) return;
  state.dirty = false;
  render();
  const s = state.scene;
  document.body.dataset.cursor = s && s.cursor ? s.cursor.join(",") : "";
  document.body.dataset.target = s && s.target ? s.target.join(",") : "";
  document.body.dataset.grid = state.layout ? state.layout.grid : "";
  document.body.dataset.frames = String(state.frames);
  if (state.pending && sync.ready) {
    // The cursor is now on the canvas and goes out with this animation frame. ts (the
    // frame's begin time) can precede the message's arrival, so the report is the end of
    // drawing inside the requestAnimationFrame callback, on the session clock.
    const t = sync.toSession(performance.now());
    ws.send(JSON.stringify({type: "drawn", seq: state.pending.seq, t: t,
                            frame_t: sync.toSession(ts)}));
    state.drawnSeq = state.pending.seq;
    document.body.dataset.drawnSeq = String(state.pending.seq);
    state.pending = null;
  } else if (state.pending) {
    state.dirty = true; // keep trying until the clock is synchronised
    schedule();
  }
}

function cellPixel(cell) {
  const L = state.layout;
  for (let i = 0; i < L.cells.length; i++) {
    if (L.cells[i][0] === cell[0] && L.cells[i][1] === cell[1]) return L.pixels[i];
  }
  return null;
}

function render() {
  const w = canvas.width, h = canvas.height;
  if (state.frame) ctx.drawImage(state.frame.bitmap, 0, 0, w, h);
  else { ctx.fillStyle = "#202020"; ctx.fillRect(0, 0, w, h); }
  const L = state.layout, s = state.scene;
  if (!L) return;
  const r = Math.max(5, Math.min(w, h) / 40);
  ctx.lineWidth = 3;
  ctx.strokeStyle = "rgba(255,255,255,0.85)";
  ctx.beginPath();
  for (const [a, b] of L.edges) {
    ctx.moveTo(L.pixels[a][0], L.pixels[a][1]);
    ctx.lineTo(L.pixels[b][0], L.pixels[b][1]);
  }
  ctx.stroke();
  ctx.fillStyle = "rgba(255,255,255,0.9)";
  for (const p of L.pixels) { ctx.beginPath(); ctx.arc(p[0], p[1], r * 0.5, 0, 2 * Math.PI); ctx.fill(); }
  if (!s) return;
  if (s.target) {
    const p = cellPixel(s.target);
    if (p) { ctx.fillStyle = "#00d000"; ctx.beginPath(); ctx.arc(p[0], p[1], r * 1.4, 0, 2 * Math.PI); ctx.fill(); }
  }
  if (s.cursor) {
    const p = cellPixel(s.cursor);
    if (p) { ctx.fillStyle = "#ff1010"; ctx.beginPath(); ctx.arc(p[0], p[1], r, 0, 2 * Math.PI); ctx.fill(); }
  }
}
