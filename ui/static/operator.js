// The operator's view: session state and controls, health, EEG, averages, decoder, Q-maps,
// learning curves. Controls go to the session's pause/resume/abort; there is no robot command.
"use strict";

const $ = (id) => document.getElementById(id);
const ws = new WebSocket(wsUrl("/ws/operator"));
const model = {};
window.errloopOperator = model;
const COLOURS = ["#4fc3f7", "#ffb74d", "#81c784", "#e57373", "#ba68c8", "#fff176"];

ws.onclose = () => { document.body.dataset.connection = "closed"; $("message").textContent = "disconnected"; };
ws.onopen = () => { document.body.dataset.connection = "open"; };
ws.onmessage = (ev) => {
  const msg = JSON.parse(ev.data);
  model[msg.type] = msg;
  const handler = HANDLERS[msg.type];
  if (handler) handler(msg);
};

// ------------------------------------------------------------------ controls
let pendingAction = null;
for (const btn of document.querySelectorAll("header button[data-action]")) {
  btn.addEventListener("click", () => {
    pendingAction = btn.dataset.action;
    $("confirm-text").textContent = pendingAction[0].toUpperCase() + pendingAction.slice(1) + " the session?";
    $("confirm").classList.add("open");
  });
}
$("confirm-yes").addEventListener("click", () => {
  ws.send(JSON.stringify({type: "control", action: pendingAction, confirmed: true}));
  $("confirm").classList.remove("open");
});
$("confirm-no").addEventListener("click", () => { pendingAction = null; $("confirm").classList.remove("open"); });

const HANDLERS = {
  state(m) {
    $("phase").textContent = m.phase; $("trial").textContent = m.trial;
    $("iteration").textContent = m.iteration; $("control").textContent = m.control;
    document.body.dataset.control = m.control;
    $("btn-start").disabled = !m.awaiting_start;
    $("btn-pause").disabled = m.control !== "running";
    $("btn-resume").disabled = m.control !== "paused";
    $("btn-abort").disabled = m.control === "aborted";
  },
  control(m) { $("message").textContent = m.action + " → " + m.state; },
  error(m) { $("message").textContent = m.error; },
  health(m) {
    const body = $("health").querySelector("tbody");
    body.innerHTML = "";
    for (const [name, fields] of Object.entries(m.devices)) {
      const tr = document.createElement("tr");
      const cond = fields.condition || fields.link || "";
      const parts = Object.entries(fields).filter(([k]) => k !== "t" && k !== "condition")
        .map(([k, v]) => k + "=" + (typeof v === "number" ? +v.toFixed(3) : v));
      tr.innerHTML = "<td>" + name + "</td><td class='" + (cond === "ok" || cond === "" ? "good" : "bad") + "'>" +
        (cond || "ok") + "</td><td>" + parts.join(" ") + "</td>";
      body.appendChild(tr);
    }
    const d = m.display_latency;
    $("display-latency").textContent = d ? "command → drawn: median " + d.median_ms + " ms, max " + d.max_ms + " ms (n=" + d.n + ")" : "";
  },
  decisions(m) {
    const body = $("decisions").querySelector("tbody");
    body.innerHTML = "";
    for (const d of m.latest.slice(0, 12)) {
      const tr = document.createElement("tr");
      tr.innerHTML = "<td>" + d.trial + "</td><td class='" + (d.is_error ? "bad'>error" : "good'>correct") +
        "</td><td>" + d.score + "</td><td>" + d.delay + "</td><td>" + (d.latency * 1000).toFixed(1) + "</td>";
      body.appendChild(tr);
    }
  },
  eeg(m) { drawTraces($("eeg"), m); },
  averages(m) { drawAverages($("averages"), m); },
  qmaps(m) { drawQmaps($("qmaps"), m); },
  curves(m) { drawCurves($("curves"), m); },
};

// ------------------------------------------------------------------ drawing
function clear(c) {
  const g = c.getContext("2d");
  g.fillStyle = "#0c0c0c"; g.fillRect(0, 0, c.width, c.height);
  g.font = "11px sans-serif";
  return g;
}

function drawTraces(c, m) {
  const g = clear(c);
  const n = m.channels.length, w = c.width, h = c.height, left = 40;
  const lane = h / n;
  const t0 = -m.seconds;
  for (let ch = 0; ch < n; ch++) {
    const y = m.data[ch];
    const mid = lane * (ch + 0.5);
    let mean = 0; for (const v of y) mean += v; mean /= y.length || 1;
    let spread = 1e-9; for (const v of y) spread = Math.max(spread, Math.abs(v - mean));
    g.fillStyle = "#888"; g.fillText(m.channels[ch], 2, mid + 4);
    g.strokeStyle = m.channels[ch] === "FCz" ? "#ffb74d" : "#4fc3f7"; g.lineWidth = 1;
    g.beginPath();
    for (let i = 0; i < y.length; i++) {
      const x = left + (m.t[i] - t0) / m.seconds * (w - left);
      const v = mid - (y[i] - mean) / spread * lane * 0.45;
      if (i === 0) g.moveTo(x, v); else g.lineTo(x, v);
    }
    g.stroke();
  }
}

function drawAverages(c, m) {
  $("avg-title").textContent = "Running averages at " + m.channel + " (error n=" + m.n_error + ", correct n=" + m.n_correct + ")";
  const g = clear(c), w = c.width, h = c.height;
  const series = [[m.error, "#e57373"], [m.correct, "#81c784"]].filter((s) => s[0]);
  let lim = 1e-9;
  for (const [y] of series) for (const v of y) lim = Math.max(lim, Math.abs(v));
  const a = m.axis, x = (t) => (t - a[0]) / (a[a.length - 1] - a[0]) * (w - 10) + 5;
  const yv = (v) => h / 2 - v / lim * (h / 2 - 12);
  g.strokeStyle = "#444"; g.beginPath(); g.moveTo(0, h / 2); g.lineTo(w, h / 2); g.moveTo(x(0), 0); g.lineTo(x(0), h); g.stroke();
  g.fillStyle = "#888"; g.fillText("0 s", x(0) + 3, h - 4); g.fillText("±" + lim.toFixed(1) + " µV", 4, 12);
  for (const [y, col] of series) {
    g.strokeStyle = col; g.lineWidth = 2; g.beginPath();
    y.forEach((v, i) => (i ? g.lineTo(x(a[i]), yv(v)) : g.moveTo(x(a[i]), yv(v))));
    g.stroke();
  }
}

function heat(v, lo, hi) {
  const s = hi > lo ? (v - lo) / (hi - lo) : 0.5;
  const r = Math.round(255 * Math.min(1, 2 * s)), b = Math.round(255 * Math.min(1, 2 * (1 - s)));
  return "rgb(" + r + "," + Math.round(80 + 80 * (1 - Math.abs(2 * s - 1))) + "," + b + ")";
}

function drawQmaps(c, m) {
  const g = clear(c), w = c.width, h = c.height;
  const k = m.maps.length || 1, pw = w / k;
  let radius = 1; for (const [x, y] of m.cells) radius = Math.max(radius, Math.abs(x) + Math.abs(y));
  const step = Math.min(pw, h - 20) / (2 * radius + 1);
  m.maps.forEach((map, j) => {
    const cx = pw * j + pw / 2, cy = (h + 14) / 2;
    const lo = Math.min(...map.values), hi = Math.max(...map.values);
    g.fillStyle = "#ccc";
    const guessed = m.guessed && m.guessed[0] === map.target[0] && m.guessed[1] === map.target[1];
    g.fillText("target (" + map.target.join(",") + ")" + (guessed ? " — guessed" : "") + "  [" + lo.toFixed(1) + ", " + hi.toFixed(1) + "]", pw * j + 6, 12);
    m.cells.forEach(([x, y], i) => {
      const px = cx + x * step, py = cy - y * step;
      g.fillStyle = heat(map.values[i], lo, hi);
      g.beginPath(); g.moveTo(px, py - step / 2); g.lineTo(px + step / 2, py); g.lineTo(px, py + step / 2); g.lineTo(px - step / 2, py); g.closePath(); g.fill();
      const [nx, ny] = map.greedy[i];
      g.strokeStyle = "#000"; g.lineWidth = 1.5; g.beginPath(); g.moveTo(px, py);
      g.lineTo(px + (nx - x) * step * 0.35, py - (ny - y) * step * 0.35); g.stroke();
      if (x === map.target[0] && y === map.target[1]) { g.strokeStyle = "#0f0"; g.lineWidth = 2; g.strokeRect(px - step / 4, py - step / 4, step / 2, step / 2); }
    });
  });
}

function drawCurves(c, m) {
  const g = clear(c), w = c.width, h = c.height;
  const phases = Object.keys(m.steps);
  let n = 1, top = 4;
  for (const p of phases) { n = Math.max(n, m.steps[p].length); for (const v of m.steps[p]) top = Math.max(top, v); }
  const x = (i) => 30 + i / Math.max(1, n - 1) * (w - 40), y = (v) => h - 16 - v / top * (h - 30);
  g.strokeStyle = "#444"; g.beginPath(); g.moveTo(30, 4); g.lineTo(30, h - 16); g.lineTo(w, h - 16); g.stroke();
  g.fillStyle = "#888"; g.fillText(String(top), 2, 12); g.fillText("iteration", w - 50, h - 3);
  phases.forEach((p, j) => {
    const col = COLOURS[j % COLOURS.length];
    g.strokeStyle = col; g.fillStyle = col; g.lineWidth = 2; g.beginPath();
    m.steps[p].forEach((v, i) => (i ? g.lineTo(x(i), y(v)) : g.moveTo(x(i), y(v))));
    g.stroke(); g.fillText(p, 40 + 110 * j, 14);
  });
}
