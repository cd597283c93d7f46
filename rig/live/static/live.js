// zcam live: the page. It paints the frames the server sends over the WebSocket (binary: a
// 4-byte little-endian header length, the JSON header, the preview's gray levels, its
// saturation bits), acknowledges each once painted, shows the state messages (JSON), and sends
// requests to the API with the session's token. Everything it shows comes from the server; a
// refusal is shown with the server's reason.
"use strict";

const token = document.querySelector('meta[name="zcam-token"]').content;
const $ = (id) => document.getElementById(id);
const fixed = (v, n) => (v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(n));

const live = {
  painted: [],        // per frame, epoch ms: captured, encoded, received, drawn, painted (benchmarks/live.py)
  history: [],        // {gap, x, y, width} of the frames with a point source
  runRows: new Map(), // "kind index sequence" -> the run table's row
  state: null,
  paintTimes: [],
};
window.zcamLive = live;

function say(text, ok) {
  const box = $("message");
  box.textContent = text;
  box.className = ok ? "ok" : "refused";
}

async function api(path, body) {
  let reply;
  try {
    const response = await fetch(path, {
      method: "POST",
      headers: { "Content-Type": "application/json", "X-Zcam-Token": token },
      body: JSON.stringify(body),
    });
    reply = await response.json();
  } catch (error) {
    say(`request failed: ${error}`, false);
    return;
  }
  if (reply.ok) say(reply.text, true);
  else say(`refused: ${reply.error}`, false);
}

// --- the WebSocket -------------------------------------------------------------------------

let socket = null;

function connect() {
  socket = new WebSocket(`ws://${location.host}/ws?token=${token}`);
  socket.binaryType = "arraybuffer";
  socket.onopen = () => {
    document.body.dataset.connected = "yes";
    $("connection").textContent = "connected";
    sendView();
  };
  socket.onclose = () => {
    document.body.dataset.connected = "no";
    $("connection").textContent = "disconnected";
    setTimeout(connect, 1000);
  };
  socket.onmessage = (event) => {
    if (typeof event.data !== "string") showFrame(event.data);
    else {
      const message = JSON.parse(event.data);
      if (message.type === "state") showState(message.state);
      else say(`server: ${message.error}`, false);
    }
  };
}

function sendView() {
  if (!socket || socket.readyState !== WebSocket.OPEN) return;
  const ratio = window.devicePixelRatio || 1;
  const box = $("frame-box");
  socket.send(JSON.stringify({
    view: {
      max_cols: Math.round(box.clientWidth * ratio),
      max_rows: Math.round(window.innerHeight * 0.7 * ratio),
      contrast: $("contrast").value,
    },
  }));
}

// --- frames --------------------------------------------------------------------------------

function showFrame(buffer) {
  const received = performance.timeOrigin + performance.now();
  const length = new DataView(buffer).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, length)));
  let drawn = received;
  try {
    const [rows, cols] = header.preview_shape;
    const gray = new Uint8Array(buffer, 4 + length, rows * cols);
    const bits = new Uint8Array(buffer, 4 + length + rows * cols);
    paint(gray, bits, rows, cols, header.stats.saturated_px > 0);
    drawOverlay(header);
    showFigures(header);
    drawn = performance.timeOrigin + performance.now();
  } finally {
    requestAnimationFrame(() => painted(header, received, drawn)); // the ack, whatever happened
  }
}

function painted(header, received, drawn) {
  const now = performance.timeOrigin + performance.now();
  live.painted.push({
    seq: header.seq, captured: header.captured * 1000, encoded: header.encoded * 1000,
    received, drawn, painted: now, capture_s: header.capture_s, camera_fps: header.camera_fps,
  });
  if (live.painted.length > 2000) live.painted.shift();
  live.paintTimes.push(now);
  while (live.paintTimes.length && live.paintTimes[0] < now - 5000) live.paintTimes.shift();
  if (header.run === null) $("latency-ms").textContent = (now - header.captured * 1000).toFixed(0);
  document.body.dataset.frames = String(live.painted.length);
  if (socket && socket.readyState === WebSocket.OPEN) socket.send(JSON.stringify({ ack: header.seq }));
}

let image = null; // the ImageData painted into, kept while the preview's size stays
let words = null;

function paint(gray, bits, rows, cols, saturated) {
  const canvas = $("frame");
  const context = canvas.getContext("2d");
  if (canvas.width !== cols || canvas.height !== rows || image === null) {
    canvas.width = cols;
    canvas.height = rows;
    image = context.createImageData(cols, rows);
    words = new Uint32Array(image.data.buffer);
  }
  for (let i = 0; i < gray.length; i++) {
    const v = gray[i];
    words[i] = 0xff000000 | (v << 16) | (v << 8) | v;
  }
  if (saturated) {
    for (let i = 0; i < gray.length; i++) if (bits[i >> 3] & (0x80 >> (i & 7))) words[i] = 0xff0000ff;
  }
  context.putImageData(image, 0, 0);
  $("no-frame").style.display = "none";
}

function drawOverlay(header) {
  const canvas = $("overlay");
  const frame = $("frame");
  const ratio = window.devicePixelRatio || 1;
  const width = Math.round(frame.clientWidth * ratio);
  const height = Math.round(frame.clientHeight * ratio);
  if (canvas.width !== width || canvas.height !== height) {
    canvas.width = width;
    canvas.height = height;
  }
  const context = canvas.getContext("2d");
  context.clearRect(0, 0, canvas.width, canvas.height);
  const source = header.source;
  if (!source) return;
  const scale = canvas.width / (header.preview_shape[1] * header.factor); // display px per frame px
  const at = (x) => (x + 0.5) * scale;
  context.lineWidth = 1.5 * ratio;
  context.strokeStyle = "#5fb3ff";
  context.beginPath();
  context.arc(at(source.x_px), at(source.y_px), source.width_px * scale, 0, 2 * Math.PI);
  context.stroke();
  const arm = 10 * ratio;
  context.beginPath();
  context.moveTo(at(source.x_px) - arm, at(source.y_px));
  context.lineTo(at(source.x_px) + arm, at(source.y_px));
  context.moveTo(at(source.x_px), at(source.y_px) - arm);
  context.lineTo(at(source.x_px), at(source.y_px) + arm);
  context.stroke();
  context.strokeStyle = "#e0b84a";
  context.strokeRect(at(source.peak_x_px) - 4 * ratio, at(source.peak_y_px) - 4 * ratio, 8 * ratio, 8 * ratio);
}

function showFigures(header) {
  const stats = header.stats;
  $("frame-seq").textContent = header.seq;
  $("frame-origin").textContent = header.run ? `(run ${header.run.kind} ${header.run.index})` : "(camera)";
  $("stat-min").textContent = fixed(stats.min_adu, 0);
  $("stat-mean").textContent = fixed(stats.mean_adu, 2);
  $("stat-max").textContent = fixed(stats.max_adu, 0);
  $("stat-saturated").textContent = stats.saturated_px;
  $("frame-exposure").textContent = header.exposure_s === null ? "–" : String(header.exposure_s);
  $("frame-stage").textContent = fixed(header.stage_mm, 4);
  $("frame-gap").textContent = fixed(header.gap_mm, 4);
  $("hist-full").textContent = stats.full_scale_adu;
  $("fps-page").textContent = fixed(pageRate(), 1);
  $("fps-camera").textContent = fixed(header.camera_fps, 1);
  if (header.run) $("latency-ms").textContent = "–";
  drawHistogram(stats);
  const source = header.source;
  $("src-x-px").textContent = source ? fixed(source.x_px, 2) : "–";
  $("src-y-px").textContent = source ? fixed(source.y_px, 2) : "–";
  $("src-x-mm").textContent = source ? fixed(source.x_mm, 4) : "–";
  $("src-y-mm").textContent = source ? fixed(source.y_mm, 4) : "–";
  $("src-width-px").textContent = source ? fixed(source.width_px, 2) : "–";
  $("src-width-mm").textContent = source ? fixed(source.width_mm, 4) : "–";
  $("src-sigma").textContent = source ? `${fixed(source.sigma_x_px, 2)}, ${fixed(source.sigma_y_px, 2)}` : "–";
  $("src-peak").textContent = source ? fixed(source.peak_adu, 0) : "–";
  $("src-background").textContent = source ? fixed(source.background_adu, 1) : "–";
  $("src-ratio").textContent = source && source.peak_over_background !== null ? fixed(source.peak_over_background, 1) : "–";
  if (source && header.gap_mm !== null) {
    live.history.push({ gap: header.gap_mm, x: source.x_px, y: source.y_px, width: source.width_px });
    const keep = Math.max(2, Number($("plot-n").value) || 200);
    while (live.history.length > keep) live.history.shift();
    drawSourcePlot();
  }
  if (header.run) addRunRow(header);
}

function pageRate() {
  const times = live.paintTimes;
  if (times.length < 2) return null;
  return (times.length - 1) / ((times[times.length - 1] - times[0]) / 1000);
}

function drawHistogram(stats) {
  const canvas = $("histogram");
  const context = canvas.getContext("2d");
  const { width, height } = canvas;
  context.clearRect(0, 0, width, height);
  const counts = stats.histogram;
  const top = Math.log10(Math.max(...counts) + 1) || 1;
  const barWidth = width / counts.length;
  for (let k = 0; k < counts.length; k++) {
    if (!counts[k]) continue;
    const h = (Math.log10(counts[k] + 1) / top) * (height - 14);
    context.fillStyle = k === counts.length - 1 ? "#ff5c5c" : "#8fb8de";
    context.fillRect(k * barWidth, height - 14 - h, Math.max(1, barWidth), h);
  }
  context.fillStyle = "#8a96a3";
  context.font = "10px sans-serif";
  context.fillText("0", 2, height - 2);
  const full = String(stats.full_scale_adu);
  context.fillText(full, width - context.measureText(full).width - 2, height - 2);
  const half = String(Math.round(stats.full_scale_adu / 2));
  context.fillText(half, width / 2 - context.measureText(half).width / 2, height - 2);
}

function drawSourcePlot() {
  const canvas = $("source-plot");
  const context = canvas.getContext("2d");
  const { width, height } = canvas;
  context.clearRect(0, 0, width, height);
  const points = live.history;
  if (points.length < 1) return;
  const gaps = points.map((p) => p.gap);
  let low = Math.min(...gaps);
  let high = Math.max(...gaps);
  if (high - low < 1e-6) { low -= 0.5; high += 0.5; }
  const panels = [
    { title: "centroid x (blue), y (orange) px", series: [["x", "#5fb3ff"], ["y", "#e0a050"]] },
    { title: "width px", series: [["width", "#6fd08c"]] },
  ];
  const panelHeight = height / panels.length;
  context.font = "10px sans-serif";
  panels.forEach((panel, n) => {
    const top = n * panelHeight + 16;
    const bottom = (n + 1) * panelHeight - 16;
    const values = panel.series.flatMap(([key]) => points.map((p) => p[key]));
    let vLow = Math.min(...values);
    let vHigh = Math.max(...values);
    if (vHigh - vLow < 1e-6) { vLow -= 0.5; vHigh += 0.5; }
    const xOf = (gap) => 40 + ((gap - low) / (high - low)) * (width - 50);
    const yOf = (v) => bottom - ((v - vLow) / (vHigh - vLow)) * (bottom - top);
    context.fillStyle = "#8a96a3";
    context.fillText(panel.title, 40, top - 2);
    context.fillText(vHigh.toFixed(1), 2, top + 8);
    context.fillText(vLow.toFixed(1), 2, bottom);
    context.fillText(`gap ${low.toFixed(3)}`, 40, bottom + 11);
    const right = `${high.toFixed(3)} mm`;
    context.fillText(right, width - context.measureText(right).width - 4, bottom + 11);
    for (const [key, colour] of panel.series) {
      context.fillStyle = colour;
      for (const p of points) context.fillRect(xOf(p.gap) - 1.5, yOf(p[key]) - 1.5, 3, 3);
    }
  });
}

function addRunRow(header) {
  const run = header.run;
  const key = `${run.kind} ${run.index} ${run.sequence}`;
  if (live.runRows.has(key)) return;
  const row = document.createElement("tr");
  const source = header.source;
  row.dataset.kind = run.kind;
  row.dataset.index = run.index;
  row.dataset.sequence = run.sequence;
  const cells = [
    run.sequence, run.kind, run.index, fixed(header.gap_mm, 4), fixed(header.stats.mean_adu, 2),
    source ? `${fixed(source.x_px, 2)}, ${fixed(source.y_px, 2)}` : "–",
    source ? fixed(source.width_px, 2) : "–",
  ];
  for (const text of cells) {
    const cell = document.createElement("td");
    cell.textContent = text;
    row.appendChild(cell);
  }
  $("run-frames").tBodies[0].appendChild(row);
  live.runRows.set(key, row);
}

// --- state ---------------------------------------------------------------------------------

function showState(state) {
  live.state = state;
  $("profile-name").textContent = state.profile.name;
  showStage(state.stage);
  showCamera(state.camera, state.profile);
  showRun(state.run);
}

function showStage(stage) {
  const words = {
    owner: "this page owns the port (other commands work through it)",
    service: "through zcam stage serve",
    held: "held by a command at work: only stop from here",
    free: "not connected (Connect takes the port)",
    error: "error (Connect tries again)",
    sim: "emulator in this process",
    connecting: "connecting",
  };
  $("stage-mode").textContent = `${stage.port}: ${words[stage.mode] || stage.mode}`;
  $("stage-mode").dataset.mode = stage.mode;
  $("stage-holder").textContent = stage.holder ? `owner: ${stage.holder}` : "";
  $("stage-reading").textContent = fixed(stage.reading_mm, 4);
  $("stage-gap").textContent = fixed(stage.gap_mm, 4);
  $("stage-homed").textContent = stage.homed === null ? "unknown" : stage.homed ? "yes" : "no";
  $("stage-action").textContent = stage.action || "idle";
  $("stage-action").dataset.busy = stage.action ? "yes" : "no";
  const last = $("stage-last");
  last.textContent = stage.last.text;
  last.className = stage.last.ok ? "" : "refused";
  const canMove = ["owner", "service", "sim"].includes(stage.mode) && !stage.action;
  for (const id of ["btn-home", "btn-jog-minus", "btn-jog-plus", "btn-move", "btn-gap"]) $(id).disabled = !canMove;
  $("btn-connect").disabled = !["free", "error"].includes(stage.mode);
  showLimits(stage);
}

function showLimits(stage) {
  const [low, high] = stage.soft_limits_mm;
  const marks = [low, high, stage.home_mm];
  if (stage.reading_mm !== null) marks.push(stage.reading_mm);
  if (stage.target_mm !== null) marks.push(stage.target_mm);
  const left = Math.min(...marks);
  const right = Math.max(...marks);
  const span = right - left || 1;
  const at = (v) => `${(100 * (v - left)) / span}%`;
  const soft = $("limits-soft");
  soft.style.left = at(low);
  soft.style.width = `${(100 * (high - low)) / span}%`;
  const marker = $("limits-marker");
  marker.style.display = stage.reading_mm === null ? "none" : "block";
  if (stage.reading_mm !== null) marker.style.left = at(stage.reading_mm);
  const target = $("limits-target");
  target.style.display = stage.target_mm === null ? "none" : "block";
  if (stage.target_mm !== null) target.style.left = at(stage.target_mm);
  const [gapLow, gapHigh] = stage.soft_limits_gap_mm;
  $("limits-low").textContent = `soft limit ${low} mm (gap ${fixed(gapLow, 3)})`;
  $("limits-high").textContent = `${high} mm (gap ${fixed(gapHigh, 3)}); safe gap ≥ ${stage.min_safe_gap_mm} mm`;
}

function showCamera(camera, profile) {
  $("camera-name").textContent = camera.running ? camera.name : `${camera.name} (closed while a run is followed)`;
  $("camera-exposure").textContent = camera.exposure_s === null ? "–" : String(camera.exposure_s);
  $("camera-gain").textContent = camera.gain === null ? "–" : String(camera.gain);
  $("camera-error").textContent = camera.error;
  const [, most] = profile.exposure_range_s;
  $("exposure-range").textContent = `0 < exposure ≤ ${most} s, gain ≥ ${profile.gain_min}`;
  for (const id of ["btn-exposure", "btn-gain"]) $(id).disabled = !camera.running;
  if ($("exposure-s").value === "" && camera.exposure_s !== null) $("exposure-s").value = camera.exposure_s;
  if ($("gain").value === "" && camera.gain !== null) $("gain").value = camera.gain;
}

function showRun(run) {
  const panel = $("run-panel");
  panel.dataset.status = run ? run.status : "none";
  if (!run) {
    $("run-status").textContent = "not following a run";
    $("run-note").textContent = "";
    return;
  }
  $("run-status").textContent = `${run.path}: ${run.status}${run.following ? " (following)" : ""}`;
  $("run-note").textContent = run.note;
  const total = run.n_total || 0;
  $("run-progress").max = Math.max(1, total);
  $("run-progress").value = run.n_done;
  $("run-progress-text").textContent = total ? `${run.n_done} of ${total}` : "";
  $("run-progress-text").dataset.done = String(run.n_done);
  $("run-eta").textContent = run.eta_s === null ? "–" : `${run.eta_s.toFixed(1)} s`;
  $("run-problems").textContent = run.problems.join("; ");
}

// --- controls ------------------------------------------------------------------------------

function number(id) {
  const text = $(id).value.trim();
  return text === "" ? null : Number(text);
}

function wire() {
  $("btn-home").onclick = () => api("/api/stage", { op: "home" });
  $("btn-jog-minus").onclick = () => api("/api/stage", { op: "jog", value: -Math.abs(number("jog-step")) });
  $("btn-jog-plus").onclick = () => api("/api/stage", { op: "jog", value: Math.abs(number("jog-step")) });
  $("btn-move").onclick = () => api("/api/stage", { op: "move", value: number("move-reading") });
  $("btn-gap").onclick = () => api("/api/stage", { op: "gap", value: number("move-gap") });
  $("btn-stop").onclick = () => api("/api/stage", { op: "stop" });
  $("btn-connect").onclick = () => api("/api/stage", { op: "connect" });
  $("btn-exposure").onclick = () => api("/api/camera", { exposure_s: number("exposure-s") });
  $("btn-gain").onclick = () => api("/api/camera", { gain: number("gain") });
  $("btn-follow").onclick = () => {
    live.runRows.clear();
    $("run-frames").tBodies[0].replaceChildren();
    api("/api/run", { op: "follow", path: $("run-path").value });
  };
  $("btn-live").onclick = () => api("/api/run", { op: "live" });
  $("btn-run-stop").onclick = () => api("/api/run", { op: "stop" });
  $("contrast").onchange = sendView;
  window.addEventListener("resize", sendView);
}

wire();
connect();
