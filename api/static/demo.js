// Live demo: a local video (or the webcam) -> canvas -> JPEG -> one WebSocket to /v1/stream
// (session created in-band by an `init` message, realtime mode) -> boxes drawn on the canvas.
// Several boxes drawn before Start make a several-target session (`init` with `boxes`); a box
// drawn while tracking is sent with the next frame as an `add_target` message, and the remove
// control of a target in the list below the video sends a `remove_target` message.
// Wire format (docs/api.md): binary [u32 big-endian header length][UTF-8 JSON header][JPEG].

const MAX_SEND_WIDTH = 640;   // frames wider than this are scaled down before encoding
const JPEG_QUALITY = 0.85;
const MAX_IN_FLIGHT = 2;      // one being tracked, one waiting: keeps the server busy, latency low
const MIN_BOX_SIDE = 8;       // video pixels; smaller drags are treated as clicks
// A start the server refuses for now (503 overloaded, 429 too_many_sessions, no connection) is
// tried again: never sooner than its retry_after_s, plus full jitter over an exponential ceiling
// (as the Python client does), until RETRY_DEADLINE_MS after Start was pressed.
const RETRYABLE_CODES = new Set(["overloaded", "too_many_sessions", "state_store_unavailable"]);
const RETRY_BASE_MS = 250;
const RETRY_MAX_MS = 4000;
const RETRY_DEADLINE_MS = 30000;

const $ = (id) => document.getElementById(id);
const video = $("video");
const view = $("view");
const ctx = view.getContext("2d");
const capture = document.createElement("canvas");
const captureCtx = capture.getContext("2d");

// Everything the page knows; exposed as window.trackerDemo for debugging and the browser test.
const demo = {
  phase: "empty",         // empty -> select -> starting -> tracking -> finished | stopped | error
  source: null,           // "file" | "webcam"
  box: null,              // the box drawn last, video pixels [x, y, w, h]
  boxes: [],              // every box drawn before Start: {box, label}
  pendingAdd: null,       // a box drawn while tracking, sent with the next frame: {box, label}
  colours: new Map(),     // target id -> its colour, in the order the targets appeared
  removed: new Set(),     // ids of the targets removed in this session (ids are never reused)
  sendScale: 1,
  sessionId: null,
  ws: null,
  seq: 0,
  inFlight: new Map(),    // seq -> {sentAt, tsMs, bitmap}
  shownFrame: null,       // ImageBitmap of the frame the latest result belongs to
  lastSentTime: -1,
  results: [],            // {seq, tsMs, box: [x, y, w, h] in video pixels, confidence, state, rttMs,
                          //  serverMs, targets: [{id, label, box, confidence, state}]}; box,
                          //  confidence and state are the first target's (null, 0, "none"
                          //  once every target was removed)
  last: null,
  dropped: 0,
  errors: [],
  resultTimes: [],        // performance.now() of recent results, for the FPS readout
  retries: 0,             // tries of the current start that the server refused for now
  retryStartedAt: 0,      // performance.now() when Start was pressed
  retryTimer: null,
};
window.trackerDemo = demo;

function setPhase(phase) {
  demo.phase = phase;
  document.body.dataset.phase = phase;
  $("start-button").disabled = !(phase === "select" && demo.boxes.length > 0);
  $("clear-button").disabled = !(phase === "select" && demo.boxes.length > 0);
  $("stop-button").disabled = !(phase === "starting" || phase === "tracking");
  $("file-input").disabled = phase === "starting" || phase === "tracking";
  $("webcam-button").disabled = phase === "starting" || phase === "tracking";
}

function hint(text, isError = false) {
  const el = $("hint");
  el.textContent = text;
  el.classList.toggle("error", isError);
}

// ---------------------------------------------------------------- sources

function forget(seq) {
  const entry = demo.inFlight.get(seq);
  demo.inFlight.delete(seq);
  return entry;
}

function showFrame(bitmap) {
  if (demo.shownFrame) demo.shownFrame.close();
  demo.shownFrame = bitmap || null;
}

function resetTracking() {
  cancelRetry();
  closeSocket();
  demo.box = null;
  demo.boxes = [];
  demo.pendingAdd = null;
  demo.colours = new Map();
  demo.removed = new Set();
  demo.seq = 0;
  for (const entry of demo.inFlight.values()) if (entry.bitmap) entry.bitmap.close();
  demo.inFlight.clear();
  showFrame(null);
  demo.lastSentTime = -1;
  demo.results = [];
  demo.last = null;
  demo.dropped = 0;
  demo.errors = [];
  demo.resultTimes = [];
  demo.sessionId = null;
  updateStats();
}

function stopWebcam() {
  if (video.srcObject) {
    for (const track of video.srcObject.getTracks()) track.stop();
    video.srcObject = null;
  }
}

function sizeCanvases() {
  view.width = video.videoWidth;
  view.height = video.videoHeight;
  demo.sendScale = Math.min(1, MAX_SEND_WIDTH / video.videoWidth);
  capture.width = Math.round(video.videoWidth * demo.sendScale);
  capture.height = Math.round(video.videoHeight * demo.sendScale);
}

$("file-input").addEventListener("change", (event) => {
  const file = event.target.files[0];
  if (!file) return;
  resetTracking();
  stopWebcam();
  demo.source = "file";
  if (video.src) URL.revokeObjectURL(video.src);
  video.src = URL.createObjectURL(file);
  video.load();
  hint(`Loading ${file.name}…`);
});

video.addEventListener("loadeddata", () => {
  if (demo.source !== "file") return;
  sizeCanvases();
  video.pause();
  video.currentTime = 0;
  setPhase("select");
  hint("Drag a box around the object on this first frame, then press Start tracking.");
});

video.addEventListener("error", () => {
  if (demo.source === "file") {
    hint("This browser cannot decode that video; try an .mp4 (H.264) or .webm file.", true);
    setPhase("error");
  }
});

$("webcam-button").addEventListener("click", async () => {
  resetTracking();
  if (video.src) { URL.revokeObjectURL(video.src); video.removeAttribute("src"); }
  try {
    video.srcObject = await navigator.mediaDevices.getUserMedia({ video: true, audio: false });
  } catch (err) {
    hint(`No webcam: ${err.message}`, true);
    return;
  }
  demo.source = "webcam";
  await video.play();
  sizeCanvases();
  setPhase("select");
  hint("Drag a box around the object (the box is taken on the frame shown when you press Start).");
});

$("speed").addEventListener("change", () => {
  if (demo.source === "file") video.playbackRate = Number($("speed").value);
});

// ---------------------------------------------------------------- drawing the box

function canvasPoint(event) {
  const rect = view.getBoundingClientRect();
  const x = (event.clientX - rect.left) * (view.width / rect.width);
  const y = (event.clientY - rect.top) * (view.height / rect.height);
  return [Math.max(0, Math.min(view.width, x)), Math.max(0, Math.min(view.height, y))];
}

// Each drag adds a box (a target); while tracking, the box is added as a new target.
let dragStart = null;
let dragBox = null;
view.addEventListener("mousedown", (event) => {
  if (demo.phase !== "select" && demo.phase !== "tracking") return;
  dragStart = canvasPoint(event);
  dragBox = null;
});
view.addEventListener("mousemove", (event) => {
  if (!dragStart) return;
  const [x, y] = canvasPoint(event);
  dragBox = [Math.min(x, dragStart[0]), Math.min(y, dragStart[1]),
             Math.abs(x - dragStart[0]), Math.abs(y - dragStart[1])];
});
window.addEventListener("mouseup", () => {
  if (!dragStart) return;
  dragStart = null;
  const box = dragBox;
  dragBox = null;
  if (!box || box[2] < MIN_BOX_SIDE || box[3] < MIN_BOX_SIDE) return;
  const label = $("label-input").value.trim() || null;
  $("label-input").value = "";
  demo.box = box;
  const [x, y, w, h] = box.map(Math.round);
  if (demo.phase === "tracking") {
    demo.pendingAdd = { box, label };
    hint(`Adding target ${label || ""} ${x},${y},${w},${h} on the next frame…`);
    return;
  }
  if (demo.phase !== "select") return;
  demo.boxes.push({ box, label });
  setPhase("select");
  const n = demo.boxes.length;
  hint(`Box ${n}: ${x},${y},${w},${h}. Press Start tracking, or drag another box (${n} so far).`);
});

$("clear-button").addEventListener("click", () => {
  demo.boxes = [];
  demo.box = null;
  setPhase("select");
  hint("Boxes cleared: drag a box around each object to follow.");
});

// ---------------------------------------------------------------- render loop

const STATE_COLOURS = { tracking: "#3fb950", initialized: "#3fb950", reinitialized: "#3fb950",
                        uncertain: "#e3b341", lost: "#f85149" };
// One colour per target of a several-target session, in the order the targets appeared.
const TARGET_COLOURS = ["#58a6ff", "#ff7b72", "#d2a8ff", "#3fb950", "#e3b341", "#79c0ff", "#ffa657", "#f778ba"];
const PENDING_COLOUR = "#58a6ff";

function targetColour(id) {
  if (!demo.colours.has(id)) demo.colours.set(id, TARGET_COLOURS[demo.colours.size % TARGET_COLOURS.length]);
  return demo.colours.get(id);
}

function drawBox(box, colour, label) {
  const [x, y, w, h] = box;
  const line = Math.max(2, view.width / 320);
  ctx.lineWidth = line;
  ctx.strokeStyle = colour;
  ctx.strokeRect(x, y, w, h);
  if (!label) return;
  ctx.font = `${Math.max(12, Math.round(view.width / 45))}px system-ui, sans-serif`;
  const textWidth = ctx.measureText(label).width;
  const textHeight = parseInt(ctx.font, 10) + 6;
  const top = y - textHeight >= 0 ? y - textHeight : y + h;
  ctx.fillStyle = colour;
  ctx.fillRect(x - line / 2, top, textWidth + 10, textHeight);
  ctx.fillStyle = "#000";
  ctx.fillText(label, x + 5, top + textHeight - 6);
}

function render() {
  if (video.readyState >= 2 && view.width > 0) {
    // "Boxes on their own frames": show the frame the latest box was computed on, so box and
    // picture always agree; otherwise show the live video, where the box lags by the latency.
    const synced = $("sync-view").checked && demo.shownFrame && demo.phase !== "select";
    ctx.drawImage(synced ? demo.shownFrame : video, 0, 0, view.width, view.height);
    if (demo.last && demo.phase !== "select") {
      const r = demo.last;
      // one target (and never more): coloured by its state; else each target keeps its colour
      if (r.targets.length === 1 && !r.targets[0].label && demo.colours.size <= 1) {
        drawBox(r.box, STATE_COLOURS[r.state] || "#ffffff", `${r.state} ${r.confidence.toFixed(2)}`);
      } else {
        for (const t of r.targets) {
          const name = t.label || t.id;
          drawBox(t.box, targetColour(t.id), `${name} ${t.state} ${t.confidence.toFixed(2)}`);
        }
      }
    } else {
      ctx.setLineDash([8, 6]);
      demo.boxes.forEach((b, i) => drawBox(b.box, TARGET_COLOURS[i % TARGET_COLOURS.length], b.label || ""));
      ctx.setLineDash([]);
    }
    const drawing = dragBox || (demo.pendingAdd && demo.pendingAdd.box);
    if (drawing) {
      ctx.setLineDash([4, 4]);
      drawBox(drawing, PENDING_COLOUR, "");
      ctx.setLineDash([]);
    }
  }
  pump();
  requestAnimationFrame(render);
}
requestAnimationFrame(render);

// ---------------------------------------------------------------- the WebSocket

function streamUrl() {
  const scheme = location.protocol === "https:" ? "wss:" : "ws:";
  return `${scheme}//${location.host}/v1/stream?mode=realtime`;
}

// What the video shows now, scaled to the send size: {jpeg: Blob, bitmap: ImageBitmap}.
async function grabFrame() {
  captureCtx.drawImage(video, 0, 0, capture.width, capture.height);
  const bitmap = await createImageBitmap(capture);
  const jpeg = await new Promise((resolve, reject) => {
    capture.toBlob((blob) => (blob ? resolve(blob) : reject(new Error("JPEG encoding failed"))),
                   "image/jpeg", JPEG_QUALITY);
  });
  return { jpeg, bitmap };
}

async function frameMessage(header, jpegBlob) {
  const headerBytes = new TextEncoder().encode(JSON.stringify(header));
  const jpegBytes = new Uint8Array(await jpegBlob.arrayBuffer());
  const message = new Uint8Array(4 + headerBytes.length + jpegBytes.length);
  new DataView(message.buffer).setUint32(0, headerBytes.length, false);  // big-endian
  message.set(headerBytes, 4);
  message.set(jpegBytes, 4 + headerBytes.length);
  return message.buffer;
}

function closeSocket() {
  if (demo.ws) {
    const ws = demo.ws;
    demo.ws = null;
    if (ws.readyState === WebSocket.OPEN) ws.send(JSON.stringify({ type: "close" }));
    ws.close(1000);
  }
}

$("start-button").addEventListener("click", () => {
  if (!demo.boxes.length) return;
  setPhase("starting");
  demo.retries = 0;
  demo.retryStartedAt = performance.now();
  openStream();
});

function openStream() {
  demo.retryTimer = null;
  hint(demo.retries ? `Opening the stream (attempt ${demo.retries + 1})…` : "Opening the stream…");
  const key = $("api-key").value.trim();
  // Browsers cannot set headers on a WebSocket: the key travels as a subprotocol.
  const ws = key ? new WebSocket(streamUrl(), ["tracker.v1", `bearer.${key}`])
                 : new WebSocket(streamUrl());
  ws.binaryType = "arraybuffer";
  demo.ws = ws;
  ws.addEventListener("open", async () => {
    const s = demo.sendScale;
    const scaled = demo.boxes.map((b) => b.box.map((v) => v * s));
    const header = demo.boxes.length === 1 && !demo.boxes[0].label
      ? { type: "init", box: scaled[0] }
      : { type: "init", boxes: scaled, labels: demo.boxes.map((b) => b.label) };
    const preset = $("preset").value;
    if (preset) header.config = { preset };
    const tsMs = demo.source === "file" ? video.currentTime * 1000 : performance.now();
    demo.lastSentTime = video.currentTime;
    const frame = await grabFrame();
    const message = await frameMessage(header, frame.jpeg);
    demo.inFlight.set(0, { sentAt: performance.now(), tsMs, bitmap: frame.bitmap });
    ws.send(message);
  });
  ws.addEventListener("message", (event) => onMessage(ws, event));
  ws.addEventListener("close", (event) => {
    if (demo.ws !== ws) return;  // closed by the page itself (stop, end, a retry scheduled)
    demo.ws = null;
    // 1013 try again later; 1006 no connection at all (refused, or the server went away)
    if (demo.phase === "starting" && (event.code === 1013 || event.code === 1006)) {
      retryStart(`stream closed ${event.code}`, 0);
    } else if (demo.phase === "tracking" || demo.phase === "starting") {
      const why = event.reason ? `: ${event.reason}` : "";
      hint(`The stream closed (${event.code}${why}).`, event.code !== 1000);
      setPhase(event.code === 1000 ? "stopped" : "error");
    }
  });
}

// The server refused the start for now: open the stream again later, or give up at the deadline.
function retryStart(why, retryAfterS) {
  releaseFrame(0);
  const attempt = demo.retries + 1;
  const ceiling = Math.min(RETRY_MAX_MS, RETRY_BASE_MS * 2 ** (attempt - 1));
  const delay = (retryAfterS || 0) * 1000 + Math.random() * ceiling;
  if (performance.now() + delay - demo.retryStartedAt > RETRY_DEADLINE_MS) {
    hint(`The server is still busy (${why}); gave up after ${attempt} tries.`, true);
    setPhase("error");
    return;
  }
  demo.retries = attempt;
  hint(`Server busy (${why}): retrying in ${(delay / 1000).toFixed(1)} s (attempt ${attempt + 1})…`);
  demo.retryTimer = setTimeout(openStream, delay);
  updateStats();
}

function cancelRetry() {
  if (demo.retryTimer !== null) clearTimeout(demo.retryTimer);
  demo.retryTimer = null;
}

$("stop-button").addEventListener("click", () => {
  cancelRetry();
  closeSocket();
  if (demo.source === "file") video.pause();
  setPhase("stopped");
  hint("Stopped. Choose a video again or draw a new box after reloading it.");
});

const DRAIN_TIMEOUT_MS = 3000;
let drainTimer = null;

video.addEventListener("ended", () => {
  if (demo.phase === "tracking") {
    setPhase("finished");
    hint("End of the video: waiting for the last answers…");
    // Let the answers still in flight arrive, then close (or give up after a while).
    drainTimer = setTimeout(finish, DRAIN_TIMEOUT_MS);
    finishWhenDrained();
  }
});

function finishWhenDrained() {
  if (demo.phase === "finished" && demo.inFlight.size === 0) finish();
}

function finish() {
  clearTimeout(drainTimer);
  if (!demo.ws) return;
  closeSocket();
  hint(`Done: ${demo.results.length} frames tracked, ${demo.dropped} dropped.`);
}

function onMessage(ws, event) {
  if (typeof event.data !== "string") return;
  const message = JSON.parse(event.data);
  switch (message.type) {
    case "hello":
      demo.sessionId = message.session_id || demo.sessionId;
      break;
    case "result":
      onResult(message);
      break;
    case "target_removed":
      demo.removed.add(message.target_id);
      hint(`Target ${message.target_id} removed.`);
      break;
    case "dropped":
      demo.dropped += 1;
      releaseFrame(message.seq);
      break;
    case "error":
      if (demo.phase === "starting" && RETRYABLE_CODES.has(message.code)) {
        closeSocket();  // the init was refused for now: the server closes 1013 after this
        retryStart(message.code, message.retry_after_s);
        break;
      }
      demo.errors.push(message);
      releaseFrame(message.seq);
      hint(`Server: ${message.code}${message.detail ? ` (${message.detail})` : ""}`, true);
      if (demo.phase === "starting") {  // the init frame itself was refused: nothing to track
        setPhase("error");
        closeSocket();
      }
      break;
    default:
      break;  // "bye" and later additions carry nothing to draw
  }
  updateStats();
  finishWhenDrained();
}

function releaseFrame(seq) {
  const entry = forget(seq);
  if (entry && entry.bitmap) entry.bitmap.close();
}

function onResult(message) {
  const sent = forget(message.seq);
  if (sent) showFrame(sent.bitmap);
  const now = performance.now();
  const s = demo.sendScale;
  // A frame tracked before the server applied a removal still lists that target: leave it out,
  // so the box disappears when the user removes it, not a frame or two later.
  const targets = (message.targets || []).filter((t) => !demo.removed.has(t.target_id)).map((t) => ({
    id: t.target_id,
    label: t.label,
    box: [t.box.x / s, t.box.y / s, t.box.w / s, t.box.h / s],
    confidence: Number(t.confidence),
    state: t.state,
  }));
  const first = targets[0] || { box: null, confidence: 0, state: "none" };
  const result = {
    seq: message.seq,
    tsMs: sent ? sent.tsMs : null,
    box: first.box,
    confidence: first.confidence,
    state: first.state,
    targets,
    rttMs: sent ? now - sent.sentAt : null,
    serverMs: message.latency_ms ? message.latency_ms.total : null,
  };
  demo.sessionId = message.session_id || demo.sessionId;
  demo.results.push(result);
  demo.last = result;
  demo.resultTimes.push(now);
  while (demo.resultTimes.length && now - demo.resultTimes[0] > 2000) demo.resultTimes.shift();
  if (demo.phase === "starting") {
    setPhase("tracking");
    hint("Tracking. Press Stop to end the stream.");
    if (demo.source === "file") {
      video.playbackRate = Number($("speed").value);
      video.play();
    }
  }
}

// Send the current frame when the pipeline has room and the video has moved on.
let encoding = false;
async function pump() {
  const ws = demo.ws;
  if (demo.phase !== "tracking" || !ws || ws.readyState !== WebSocket.OPEN || encoding) return;
  if (demo.inFlight.size >= MAX_IN_FLIGHT) return;
  if (demo.source === "file" && (video.paused || video.currentTime === demo.lastSentTime)) return;
  encoding = true;
  try {
    const seq = ++demo.seq;
    const tsMs = demo.source === "file" ? video.currentTime * 1000 : performance.now();
    demo.lastSentTime = video.currentTime;
    const frame = await grabFrame();
    let header = { type: "frame", seq, ts_ms: tsMs };
    if (demo.pendingAdd) {  // a box drawn while tracking: a new target on this frame
      const add = demo.pendingAdd;
      demo.pendingAdd = null;
      header = { type: "add_target", seq, box: add.box.map((v) => v * demo.sendScale) };
      if (add.label) header.label = add.label;
    }
    const message = await frameMessage(header, frame.jpeg);
    if (ws.readyState !== WebSocket.OPEN) { frame.bitmap.close(); return; }
    demo.inFlight.set(seq, { sentAt: performance.now(), tsMs, bitmap: frame.bitmap });
    ws.send(message);
  } finally {
    encoding = false;
  }
}

// A target's remove control: the server frees it after the frames already sent, and answers
// `target_removed`; the page stops drawing it at once.
function removeTarget(id) {
  const ws = demo.ws;
  if (demo.phase !== "tracking" || !ws || ws.readyState !== WebSocket.OPEN || demo.removed.has(id)) return;
  ws.send(JSON.stringify({ type: "remove_target", target_id: id }));
  demo.removed.add(id);
  const r = demo.last;
  if (r) {
    // drop it from the latest result (what is drawn and listed) without rewriting older ones
    const kept = r.targets.filter((t) => t.id !== id);
    const first = kept[0] || { box: null, confidence: 0, state: "none" };
    demo.last = { ...r, targets: kept, box: first.box, confidence: first.confidence, state: first.state };
  }
  hint(`Removing target ${id}…`);
  updateStats();
}

$("stat-targets").addEventListener("click", (event) => {
  const button = event.target.closest("button[data-remove]");
  if (button) removeTarget(button.dataset.remove);
});

// ---------------------------------------------------------------- readouts

function updateStats() {
  const r = demo.last;
  const state = $("stat-state");
  state.textContent = r ? r.state : "–";
  state.className = `value ${r ? r.state : ""}`;
  $("stat-confidence").textContent = r ? r.confidence.toFixed(2) : "–";
  const times = demo.resultTimes;
  const fps = times.length > 1 ? (times.length - 1) / ((times[times.length - 1] - times[0]) / 1000) : 0;
  $("stat-fps").textContent = times.length > 1 ? fps.toFixed(1) : "–";
  $("stat-latency").textContent = r && r.rttMs !== null ? `${r.rttMs.toFixed(0)} ms` : "–";
  $("stat-server").textContent = r && r.serverMs !== null && r.serverMs !== undefined
    ? `${Number(r.serverMs).toFixed(0)} ms` : "–";
  $("stat-frames").textContent = `${demo.results.length} / ${demo.dropped}`;
  $("stat-session").textContent = demo.sessionId || "–";
  $("stat-retries").textContent = String(demo.retries);
  updateTargetList(r ? r.targets : []);
}

// One list item per live target, kept across results: rebuilding them on every result would
// replace a remove control under the pointer between press and release, and lose the click.
function updateTargetList(targets) {
  const list = $("stat-targets");
  const items = new Map([...list.children].map((item) => [item.dataset.target, item]));
  const wanted = targets.map((t) => items.get(t.id) || targetItem(t));
  if (wanted.length !== list.children.length || wanted.some((item, i) => list.children[i] !== item)) {
    list.replaceChildren(...wanted);
  }
  targets.forEach((t, i) => {
    wanted[i].querySelector(".text").textContent = `${t.label || t.id}: ${t.state} ${t.confidence.toFixed(2)}`;
    wanted[i].querySelector(".remove").disabled = demo.phase !== "tracking";
  });
}

function targetItem(t) {
  const item = document.createElement("li");
  item.dataset.target = t.id;
  const swatch = document.createElement("span");
  swatch.className = "swatch";
  swatch.style.background = targetColour(t.id);
  const text = document.createElement("span");
  text.className = "text";
  const remove = document.createElement("button");
  remove.type = "button";
  remove.className = "remove";
  remove.dataset.remove = t.id;
  remove.title = `Stop tracking ${t.label || t.id}`;
  remove.setAttribute("aria-label", `remove target ${t.label || t.id}`);
  remove.textContent = "×";
  item.append(swatch, text, remove);
  return item;
}

setPhase("empty");
updateStats();
