// The playground page: camera frames and spoken commands over /v1/stream, typed commands over
// POST /v1/plan?stream=true, the streamed chain of thought and the plan drawn on the road.
// One command at a time, as in the car: a new one cancels the one in flight.

import { Session } from "./session.js";
import { drawBev, drawCamera, segmentSpeeds } from "./draw.js";

const $ = (id) => document.getElementById(id);

const state = {
  image: null, // the frame shown (ImageBitmap)
  frameBytes: null, // the latest frame's bytes, sent again after a reconnect
  wav: null, // the picked WAV's bytes
  command: null, // {id, kind: "mic" | "wav" | "text", item, abort?}
  recorder: null,
  waypoints: [],
  seq: 0,
  retryMs: 1000,
  retry: null, // the pending reconnection
};

const clock = () => performance.now() / 1000; // the frames' and commands' clock, seconds

// ---------------------------------------------------------------- status and errors

function setStatus(text, kind) {
  const s = $("status");
  s.textContent = text;
  s.dataset.state = kind;
}

function showError(message) {
  const e = $("error");
  e.textContent = message;
  e.hidden = false;
}

function clearError() {
  $("error").hidden = true;
  $("error").textContent = "";
}

function apiKey() {
  return $("api-key").value.trim();
}

// ---------------------------------------------------------------- the session

const session = new Session({
  open(info) {
    state.retryMs = 1000;
    setStatus(`connected · model ${info.model}`, "open");
    if (state.frameBytes) session.sendFrame(state.frameBytes, clock());
    updateButtons();
  },
  event: onServerEvent,
  close(code, reason) {
    if (state.command && state.command.kind !== "text") finishCommand(state.command, "error");
    stopRecorder();
    const why = reason || (code === 1006 ? "connection failed (wrong or missing API key?)" : `code ${code}`);
    setStatus(`disconnected: ${why} · retrying in ${Math.round(state.retryMs / 1000)} s`, "closed");
    clearTimeout(state.retry);
    state.retry = setTimeout(() => session.connect(apiKey()), state.retryMs);
    state.retryMs = Math.min(state.retryMs * 2, 15000);
    updateButtons();
  },
});

function onServerEvent(event) {
  const current = state.command;
  const mine = current && event.id === current.id;
  switch (event.type) {
    case "accepted":
      if (mine) setItem(current, "accepted");
      break;
    case "token":
      if (mine) {
        setItem(current, "generating");
        $("cot").textContent += event.text;
      }
      break;
    case "plan":
      if (mine) {
        showPlan(event);
        finishCommand(current, "done");
      }
      break;
    case "cancelled":
      markById(event.id, "cancelled");
      if (mine) finishCommand(current, "cancelled");
      break;
    case "error":
      // A cancel that crossed the command's end: nothing was left to stop.
      if (!mine && event.code === "unknown_command") break;
      showError(`${event.code}: ${event.message}`);
      if (event.id) markById(event.id, "error");
      if (mine) {
        stopRecorder();
        finishCommand(current, "error");
      }
      break;
    default:
      break;
  }
}

// ---------------------------------------------------------------- commands

function egoState() {
  const raw = $("ego-speed").value.trim();
  if (raw === "") return null;
  const v = Number(raw);
  if (!Number.isFinite(v) || v < 0 || v > 70) throw new Error("ego speed must be a number from 0 to 70 m/s");
  return { speed_mps: v, acceleration_mps2: 0, yaw_rate_rps: 0 };
}

/** A new command: cancels the current one, clears the outputs, lists it. */
function beginCommand(kind, label) {
  // A spoken command preempts the one in flight on the server by itself; a typed one goes over
  // HTTP, so the session's command must be cancelled explicitly.
  cancelCurrent(kind === "text");
  clearError();
  const id = `c${++state.seq}`;
  const item = document.createElement("li");
  item.dataset.id = id;
  item.textContent = `${id} · ${label}`;
  $("commands").prepend(item);
  const command = { id, kind, item };
  state.command = command;
  setItem(command, "sent");
  $("cot").textContent = "";
  resetPlan();
  updateButtons();
  return command;
}

// A command's progress; events may arrive after the page moved it on (`accepted` after the
// microphone opened), so progress never goes back.
const PROGRESS = ["sent", "accepted", "listening", "thinking", "generating"];

function setItem(command, status) {
  const rank = PROGRESS.indexOf(status);
  if (rank >= 0 && PROGRESS.indexOf(command.item.dataset.state) >= rank) return;
  if (rank >= 0 && !PROGRESS.includes(command.item.dataset.state) && command.item.dataset.state) return;
  command.item.dataset.state = status;
  command.item.dataset.status = status;
  const label = command.item.textContent.replace(/ — .*$/, "");
  command.item.textContent = `${label} — ${status}`;
}

function markById(id, status) {
  const item = $("commands").querySelector(`li[data-id="${CSS.escape(id)}"]`);
  if (item && item.dataset.state !== "done") setItem({ item }, status);
}

function finishCommand(command, status) {
  if (command.item.dataset.state !== "cancelled" || status === "cancelled") setItem(command, status);
  if (state.command === command) state.command = null;
  updateButtons();
}

/** Stops the command in flight (`explicit`: the Cancel button; otherwise a newer command). */
function cancelCurrent(explicit) {
  const c = state.command;
  if (!c) return;
  if (c.kind === "text") {
    c.abort.abort();
    finishCommand(c, "cancelled");
  } else {
    stopRecorder();
    // A newer command_start cancels it on the server; the Cancel button says so itself.
    if (explicit) session.sendJson({ type: "cancel", id: c.id });
    setItem(c, "cancelling");
    state.command = null;
  }
  updateButtons();
}

function startWsCommand(kind, label, format) {
  if (!session.isOpen) throw new Error("not connected to the server");
  if (!state.frameBytes) throw new Error("pick a camera image first (or the bundled example)");
  const ego = egoState();
  const command = beginCommand(kind, label);
  const start = { type: "command_start", id: command.id, ...format };
  if (ego) start.ego = ego;
  session.sendJson(start);
  return command;
}

function sendWav() {
  try {
    if (!state.wav) throw new Error("pick a WAV file first");
    const command = startWsCommand("wav", `WAV ${state.wavName}`, { audio_format: "wav" });
    session.sendAudio(state.wav);
    session.sendJson({ type: "command_end", id: command.id, timestamp: clock() });
    setItem(command, "thinking");
  } catch (e) {
    showError(e.message);
  }
}

async function sendText(text) {
  let ego;
  try {
    if (!text.trim()) throw new Error("type a command first");
    ego = egoState();
  } catch (e) {
    showError(e.message);
    return;
  }
  const command = beginCommand("text", `"${text.slice(0, 40)}"`);
  command.abort = new AbortController();
  const body = { prompt: text };
  if (state.frameBytes) body.image = await dataUrl(state.frameBytes, state.frameType);
  if (ego) body.ego = ego;
  const headers = { "Content-Type": "application/json" };
  if (apiKey()) headers.Authorization = `Bearer ${apiKey()}`;
  try {
    const response = await fetch("/v1/plan?stream=true", {
      method: "POST",
      headers,
      body: JSON.stringify(body),
      signal: command.abort.signal,
    });
    if (!response.ok) {
      const err = await response.json().catch(() => null);
      throw new Error(err && err.error ? `${err.error.code}: ${err.error.message}` : `HTTP ${response.status}`);
    }
    setItem(command, "generating");
    for await (const event of sseEvents(response)) {
      if (state.command !== command) return;
      if (event.name === "token") $("cot").textContent += event.data.text;
      else if (event.name === "plan") {
        showPlan(event.data);
        finishCommand(command, "done");
      } else if (event.name === "error") {
        throw new Error(`${event.data.error.code}: ${event.data.error.message}`);
      }
    }
  } catch (e) {
    if (command.abort.signal.aborted) return;
    showError(e.message);
    finishCommand(command, "error");
  }
}

/** The named events of a text/event-stream response. */
async function* sseEvents(response) {
  const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let cut;
    while ((cut = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, cut);
      buffer = buffer.slice(cut + 2);
      let name = "message";
      let data = "";
      for (const line of block.split("\n")) {
        if (line.startsWith("event:")) name = line.slice(6).trim();
        else if (line.startsWith("data:")) data += line.slice(5).trim();
      }
      if (data) yield { name, data: JSON.parse(data) };
    }
  }
}

/** The image type by its first bytes (the server reads JPEG, PNG, WebP and BMP). */
function imageType(bytes) {
  const b = new Uint8Array(bytes.slice(0, 12));
  const ascii = (from, to) => String.fromCharCode(...b.subarray(from, to));
  if (b[0] === 0xff && b[1] === 0xd8) return "image/jpeg";
  if (b[0] === 0x89 && ascii(1, 4) === "PNG") return "image/png";
  if (ascii(0, 4) === "RIFF" && ascii(8, 12) === "WEBP") return "image/webp";
  if (ascii(0, 2) === "BM") return "image/bmp";
  return null;
}

function dataUrl(bytes, type) {
  return new Promise((resolve, reject) => {
    const reader = new FileReader();
    reader.onload = () => resolve(reader.result);
    reader.onerror = () => reject(reader.error);
    reader.readAsDataURL(new Blob([bytes], { type }));
  });
}

// ---------------------------------------------------------------- the microphone

async function startRecorder() {
  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    throw new Error("this browser gives no microphone here (it needs https or localhost)");
  }
  if (!session.isOpen) throw new Error("not connected to the server");
  if (!state.frameBytes) throw new Error("pick a camera image first (or the bundled example)");
  egoState(); // a bad ego speed is refused before the microphone opens
  const stream = await navigator.mediaDevices.getUserMedia({
    audio: { channelCount: 1, echoCancellation: false, noiseSuppression: false, autoGainControl: false },
  });
  let ctx;
  let source;
  try {
    // 16 kHz, the model's rate: the browser resamples the microphone.
    ctx = new AudioContext({ sampleRate: 16000 });
    source = ctx.createMediaStreamSource(stream);
  } catch {
    if (ctx) ctx.close();
    ctx = new AudioContext(); // the device's rate; the server resamples
    source = ctx.createMediaStreamSource(stream);
  }
  await ctx.audioWorklet.addModule("/playground/capture-worklet.js");
  const node = new AudioWorkletNode(ctx, "capture");
  const mute = ctx.createGain();
  mute.gain.value = 0;
  source.connect(node).connect(mute).connect(ctx.destination);

  const command = startWsCommand("mic", "microphone", {
    audio_format: "pcm_s16le",
    sample_rate: ctx.sampleRate,
    channels: 1,
  });
  const chunk = Math.round(ctx.sampleRate / 10); // 100 ms per message
  const recorder = { command, stream, ctx, pending: new Float32Array(chunk), filled: 0 };
  node.port.onmessage = (m) => {
    if (state.recorder !== recorder) return;
    let samples = m.data;
    let level = 0;
    for (const s of samples) level = Math.max(level, Math.abs(s));
    $("level").value = level;
    while (samples.length) {
      const n = Math.min(samples.length, chunk - recorder.filled);
      recorder.pending.set(samples.subarray(0, n), recorder.filled);
      recorder.filled += n;
      samples = samples.subarray(n);
      if (recorder.filled === chunk) flush(recorder);
    }
  };
  state.recorder = recorder;
  setItem(command, "listening");
  $("record").setAttribute("aria-pressed", "true");
  $("record").textContent = "■ Stop";
}

function flush(recorder) {
  if (recorder.filled === 0) return;
  const pcm = new Int16Array(recorder.filled);
  for (let i = 0; i < recorder.filled; i++) {
    const s = Math.max(-1, Math.min(1, recorder.pending[i]));
    pcm[i] = s < 0 ? s * 0x8000 : s * 0x7fff;
  }
  recorder.filled = 0;
  session.sendBinary(pcm.buffer);
}

/** Stops the microphone; `send`: the command is complete (else it was cancelled). */
function stopRecorder(send = false) {
  const r = state.recorder;
  if (!r) return;
  state.recorder = null;
  if (send) {
    flush(r);
    session.sendJson({ type: "command_end", id: r.command.id, timestamp: clock() });
    setItem(r.command, "thinking");
  }
  r.stream.getTracks().forEach((t) => t.stop());
  r.ctx.close();
  $("level").value = 0;
  $("record").setAttribute("aria-pressed", "false");
  $("record").textContent = "● Record";
  updateButtons();
}

// ---------------------------------------------------------------- the plan

function resetPlan() {
  state.waypoints = [];
  $("emotion").textContent = "–";
  delete $("emotion").dataset.emotion;
  $("meta-action").textContent = "–";
  $("plan-notes").textContent = "";
  for (const id of ["model-arousal", "acoustic-arousal"]) {
    $(id).value = 0;
    $(`${id}-value`).textContent = "–";
  }
  $("waypoints").replaceChildren();
  $("checks").textContent = "–";
  delete $("checks").dataset.feasible;
  $("violations").replaceChildren();
  $("timings").tBodies[0].replaceChildren();
  redraw();
}

function showPlan(response) {
  const plan = response.plan || {};
  if (response.text && $("cot").textContent !== response.text) $("cot").textContent = response.text;
  if (plan.emotion) {
    $("emotion").textContent = plan.emotion;
    $("emotion").dataset.emotion = plan.emotion;
  }
  $("meta-action").textContent = plan.meta_action || "–";
  showArousal("model-arousal", plan.arousal);
  showArousal("acoustic-arousal", plan.acoustic_arousal && plan.acoustic_arousal.arousal);

  state.waypoints = plan.waypoints || [];
  const speeds = segmentSpeeds(state.waypoints);
  $("waypoints").replaceChildren(
    ...state.waypoints.map((p, i) => {
      const li = document.createElement("li");
      li.textContent = `t ${p.t.toFixed(1)} s  x ${p.x.toFixed(2)}  y ${p.y.toFixed(2)}  ${speeds[i].toFixed(1)} m/s`;
      return li;
    }),
  );
  // What the parser had to say about the model's text: the model's doing, not an error.
  const notes = [plan.error, ...(plan.warnings || [])].filter(Boolean);
  $("plan-notes").textContent = notes.length ? `parser: ${notes.join("; ")}` : "";
  showChecks(plan.checks);
  showTimings(response);
  redraw();
}

function showArousal(id, value) {
  const ok = typeof value === "number" && Number.isFinite(value);
  $(id).value = ok ? value : 0;
  $(`${id}-value`).textContent = ok ? value.toFixed(2) : "–";
}

function showChecks(checks) {
  const el = $("checks");
  const list = $("violations");
  list.replaceChildren();
  if (!checks) {
    el.textContent = "not reported";
    delete el.dataset.feasible;
    return;
  }
  el.dataset.feasible = String(checks.feasible);
  const from = checks.initial_state === "ego" ? "from the ego state" : "from rest";
  el.textContent = `${checks.feasible ? "feasible" : "infeasible"} (${from})`;
  for (const v of checks.violations || []) {
    const li = document.createElement("li");
    li.textContent = `${v.kind.replaceAll("_", " ")} at waypoint ${v.step} (t ${v.t.toFixed(1)} s): ${v.value.toFixed(2)} > ${v.limit.toFixed(2)} ${v.unit}`;
    list.append(li);
  }
}

const TIMING_LABELS = {
  preprocess_ms: "preprocessing (ms)",
  audio_encoder_ms: "audio encoder (ms)",
  vision_encoder_ms: "vision encoder (ms)",
  prefill_ms: "prefill (ms)",
  ttft_ms: "time to first token (ms)",
  decode_tokens_per_s: "decode (tokens/s)",
  total_ms: "total (ms)",
  prefix_cached_tokens: "prompt tokens from the prefix cache",
  command_end_to_first_token_ms: "end of speech → first token (ms)",
  command_end_to_plan_ms: "end of speech → plan (ms)",
  prefix_tokens: "prompt tokens prefilled before the command",
  chunks_early: "audio chunks encoded while speaking",
  rows_redone: "audio rows prefilled again",
  prompt_tokens: "prompt tokens",
  completion_tokens: "generated tokens",
};

function showTimings(response) {
  const rows = [];
  for (const part of [response.timings, response.latency, response.session, response.usage]) {
    for (const [key, value] of Object.entries(part || {})) {
      if (typeof value !== "number" || !(key in TIMING_LABELS)) continue;
      const tr = document.createElement("tr");
      const name = document.createElement("td");
      const cell = document.createElement("td");
      name.textContent = TIMING_LABELS[key];
      cell.textContent = Number.isInteger(value) ? String(value) : value.toFixed(1);
      tr.append(name, cell);
      rows.push(tr);
    }
  }
  $("timings").tBodies[0].replaceChildren(...rows);
}

function calibration() {
  const num = (id, fallback) => {
    const v = Number($(id).value);
    return Number.isFinite(v) && v > 0 ? v : fallback;
  };
  return {
    focal: num("cal-focal", 0.67),
    cx: num("cal-cx", 0.5),
    horizon: num("cal-horizon", 0.397),
    height_m: num("cal-height", 1.5),
  };
}

function redraw() {
  drawCamera($("camera"), state.image, state.waypoints, calibration());
  drawBev($("bev"), state.waypoints);
  $("camera").dataset.waypoints = String(state.waypoints.length);
  $("bev").dataset.waypoints = String(state.waypoints.length);
}

// ---------------------------------------------------------------- inputs

async function useFrames(files) {
  clearError();
  const sorted = [...files].sort((a, b) => a.name.localeCompare(b.name));
  for (const file of sorted) {
    const bytes = await file.arrayBuffer();
    let image;
    try {
      image = await createImageBitmap(new Blob([bytes], { type: file.type }));
    } catch {
      showError(`${file.name}: the browser cannot read this image`);
      continue;
    }
    state.image = image;
    state.frameBytes = bytes;
    state.frameType = imageType(bytes) || file.type;
    if (session.isOpen) session.sendFrame(bytes, clock());
  }
  redraw();
  updateButtons();
}

function useWav(name, bytes) {
  state.wav = bytes;
  state.wavName = name;
  const player = $("wav-player");
  if (player.src) URL.revokeObjectURL(player.src);
  player.src = URL.createObjectURL(new Blob([bytes], { type: "audio/wav" }));
  player.hidden = false;
  updateButtons();
}

async function useExample() {
  try {
    const [jpg, wav] = await Promise.all(
      ["/playground/example.jpg", "/playground/example.wav"].map(async (url) => {
        const r = await fetch(url);
        if (!r.ok) throw new Error(`${url}: HTTP ${r.status}`);
        return r.blob();
      }),
    );
    await useFrames([new File([jpg], "example.jpg", { type: "image/jpeg" })]);
    useWav("example.wav", await wav.arrayBuffer());
    // The example's car drives 8 m/s (models/echovla-mini/examples/expected.json).
    $("ego-speed").value = "8";
  } catch (e) {
    showError(`the bundled example: ${e.message}`);
  }
}

function updateButtons() {
  const ready = session.isOpen && state.frameBytes !== null;
  $("record").disabled = !ready && !state.recorder;
  $("send-wav").disabled = !ready || !state.wav;
  $("cancel").disabled = !state.command;
}

$("image-file").addEventListener("change", (e) => useFrames(e.target.files));
$("wav-file").addEventListener("change", async (e) => {
  const file = e.target.files[0];
  if (file) useWav(file.name, await file.arrayBuffer());
});
$("use-example").addEventListener("click", useExample);
$("send-wav").addEventListener("click", sendWav);
$("cancel").addEventListener("click", () => cancelCurrent(true));
$("record").addEventListener("click", async () => {
  if (state.recorder) {
    stopRecorder(true);
    return;
  }
  try {
    await startRecorder();
  } catch (e) {
    showError(`microphone: ${e.message}`);
  }
});
$("text-form").addEventListener("submit", (e) => {
  e.preventDefault();
  sendText($("text-command").value);
});
$("key-form").addEventListener("submit", (e) => {
  e.preventDefault();
  clearTimeout(state.retry);
  state.retryMs = 1000;
  session.connect(apiKey());
});
for (const id of ["cal-focal", "cal-cx", "cal-horizon", "cal-height"]) $(id).addEventListener("input", redraw);

const drop = $("drop");
drop.addEventListener("dragover", (e) => {
  e.preventDefault();
  drop.classList.add("over");
});
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  const images = [...e.dataTransfer.files].filter((f) => f.type.startsWith("image/"));
  const wavs = [...e.dataTransfer.files].filter((f) => /\.wav$/i.test(f.name) || f.type.includes("wav"));
  if (images.length) useFrames(images);
  if (wavs.length) wavs[0].arrayBuffer().then((b) => useWav(wavs[0].name, b));
});

redraw();
session.connect("");
useExample();
