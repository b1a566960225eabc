// Avatar demo (/): the microphone drives a character's mouth; a room view shows another
// speaker's. State for tests and curious users is on window.lipstreamDemo.
import {
  KEYS,
  LipstreamClient,
  LipstreamSubscriber,
  MouthScheduler,
  VISEMES,
  opusEncoderAvailable,
  publishWebRTC,
  visemeFromKey,
  visemeOf,
} from "/js/lipstream/lipstream.js";
import { kv, label } from "/app/ui.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

const state = {
  frames: [], // every mouth frame received by the publisher (with audioTime)
  watchFrames: [], // every mouth frame received by the room view
  started: null,
  status: "idle",
  observedMs: null,
  visemesSeen: false,
  path: null, // "webrtc", "opus" or "pcm": how this page's audio reaches the service
  onsets: [], // ?measure=1: performance.now() of each speech onset captured (after ≥ 0.5 s quiet)
  openArrivals: [], // ... and of each first open frame (after ≥ 12 closed ones) that came back
};
window.lipstreamDemo = state;

// --- drawings ----------------------------------------------------------------------------

const DEFAULT_KEYS = KEYS.map((_, k) => `/img/mouth/key-${k}.svg`);
let keyImages = [...DEFAULT_KEYS];
const visemeImage = (name) => `/img/mouth/${name}.svg`;

/** The drawings in use, each labelled: the three key images, then the viseme shapes. */
function showChips() {
  const chips = $("chips");
  chips.replaceChildren();
  const heading = (text) => {
    const h = document.createElement("h3");
    h.textContent = text;
    return h;
  };
  const chip = (src, caption, id) => {
    const fig = document.createElement("figure");
    fig.className = "chip";
    fig.dataset.id = id;
    const img = new Image();
    img.src = src;
    img.alt = caption;
    const cap = document.createElement("figcaption");
    cap.textContent = caption;
    fig.append(img, cap);
    return fig;
  };
  chips.append(
    heading("Key images (three key images style)"),
    ...keyImages.map((src, k) => chip(src, `${k} ${label(KEYS[k])}`, `k${k}`)),
    heading("Viseme shapes (eight viseme shapes style)"),
    ...VISEMES.map((v) => chip(visemeImage(v), label(v), v)),
  );
}

function highlightChip(id) {
  for (const fig of $("chips").querySelectorAll(".chip")) fig.classList.toggle("on", fig.dataset.id === id);
}

function setKeyImages(files) {
  const pngs = [...files].filter((f) => f.type === "image/png" || f.name.toLowerCase().endsWith(".png"));
  pngs.sort((a, b) => a.name.localeCompare(b.name));
  pngs.slice(0, 3).forEach((f, k) => {
    keyImages[k] = URL.createObjectURL(f);
  });
  showChips();
  draw($("mouth"), lastFrame);
}

$("png-drop").addEventListener("dragover", (e) => {
  e.preventDefault();
  $("png-drop").classList.add("over");
});
$("png-drop").addEventListener("dragleave", () => $("png-drop").classList.remove("over"));
$("png-drop").addEventListener("drop", (e) => {
  e.preventDefault();
  $("png-drop").classList.remove("over");
  setKeyImages(e.dataTransfer.files);
});
for (const k of [0, 1, 2]) {
  $(`png-${k}`).addEventListener("change", (e) => {
    const f = e.target.files[0];
    if (!f) return;
    keyImages[k] = URL.createObjectURL(f);
    showChips();
  });
}
$("png-reset").addEventListener("click", () => {
  keyImages = [...DEFAULT_KEYS];
  showChips();
});

/** Draw one frame's mouth into `img` in the chosen style. */
function draw(img, frame) {
  const style = $("style").value;
  const key = frame ? frame.key ?? 0 : 0;
  let src;
  let id;
  if (style === "viseme") {
    const v = visemeOf(frame);
    const name = v ?? visemeFromKey(frame);
    if (img.id === "mouth" && frame) {
      $("viseme-note").textContent = v ? "" : "frames carry no viseme yet: shapes derived from the key image";
    }
    src = visemeImage(name);
    id = name;
    img.dataset.viseme = name;
  } else {
    src = keyImages[key];
    id = `k${key}`;
  }
  if (img.getAttribute("src") !== src) img.setAttribute("src", src);
  img.dataset.key = String(key);
  return id;
}

// --- publisher ---------------------------------------------------------------------------

let client = null;
let lastFrame = null;
const scheduler = new MouthScheduler();

function showLatency() {
  const a = state.started?.latency_ms;
  const parts = [a == null ? "–" : `${a.toFixed(1)} ms`];
  if (state.observedMs != null) parts.push(`observed ${state.observedMs.toFixed(0)} ms`);
  $("latency").textContent = parts.join(" · ");
}

/** The path this page takes: ?path= or the selector; "auto" is the best the browser has. */
function choosePath() {
  const want = params.get("path") ?? $("path-choice").value;
  if (want !== "auto") return want;
  if (typeof RTCPeerConnection === "function") return "webrtc";
  return opusEncoderAvailable() ? "opus" : "pcm";
}

const PATH_TEXT = {
  webrtc: "WebRTC (WHIP: the browser's Opus over RTP, frames on a data channel)",
  opus: "Opus over the WebSocket (WebCodecs' AudioEncoder)",
  pcm: "PCM over the WebSocket (16 kHz s16le)",
};

/** ?measure=1: stamp speech onsets as captured (for the capture → frame latency). */
async function watchOnsets(ctx, stream) {
  await ctx.audioWorklet.addModule("/js/lipstream/capture-worklet.js");
  const node = new AudioWorkletNode(ctx, "lipstream-capture", { processorOptions: { chunkFrames: 128 } });
  let quiet = 0;
  const rate = ctx.sampleRate;
  node.port.onmessage = (e) => {
    const x = e.data.samples;
    const now = performance.now();
    for (let i = 0; i < x.length; i++) {
      if (Math.abs(x[i]) > 0.02) {
        if (quiet >= 0.5 * rate) state.onsets.push(now - ((x.length - i) / rate) * 1000);
        quiet = 0;
      } else quiet++;
    }
  };
  ctx.createMediaStreamSource(stream).connect(node);
  node.connect(ctx.destination);
}

let closedRun = 0;
function noteFrame(m, arrival) {
  if (m.key > 0 && closedRun >= 12) state.openArrivals.push(arrival);
  closedRun = m.key > 0 ? 0 : closedRun + 1;
}

async function micStream() {
  return navigator.mediaDevices.getUserMedia({
    audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: false },
  });
}

async function startWebRTC() {
  const ctx = new AudioContext();
  const stream = await micStream();
  if (params.has("measure")) await watchOnsets(ctx, stream);
  client = { ctx, stop: () => {}, mediaStream: stream };
  state.client = client;
  const pub = await publishWebRTC(stream, {
    room: $("room").value.trim() || undefined,
    bitrate: params.has("bitrate") ? Number(params.get("bitrate")) : 32000,
    // ?packets=1 keeps the Opus packets the browser sent (tests decode them as the server
    // did); it puts an RTCRtpScriptTransform on the sender, so it is off unless asked for.
    onPacket: params.has("packets") ? (data, m) => (state.packets ??= []).push({ data, ...m }) : undefined,
    onStatus: (s) => {
      state.status = s;
      $("status").textContent = s;
    },
    onStarted: (m) => {
      state.started = m;
      const { type, v, ...settings } = m;
      kv($("settings"), settings);
      showLatency();
    },
    onMouth: (m, t) => {
      noteFrame(m, t.arrival);
      state.frames.push({ ...m, arrival: t.arrival });
      if (visemeOf(m)) state.visemesSeen = true;
      scheduler.push(m, -Infinity); // shown as it comes: RTP has no capture clock here
    },
    onEnded: (m) => {
      state.ended = m;
    },
    onError: (e) => {
      state.error = e;
      $("status").textContent = `error ${e.code}: ${e.message}`;
    },
  });
  state.publisher = pub;
  state.tapped = pub.tapped;
  client.stop = () => {
    pub.stop();
    for (const t of stream.getTracks()) t.stop();
  };
}

async function startMic() {
  $("mic-start").disabled = true;
  const path = choosePath();
  state.path = path;
  $("path").textContent = `path: ${PATH_TEXT[path] ?? path}`;
  if (path === "webrtc") {
    try {
      await startWebRTC();
      $("mic-stop").disabled = false;
    } catch (err) {
      $("status").textContent = `WebRTC: ${err.message}`;
      $("mic-start").disabled = false;
    }
    return;
  }
  const monitor = $("monitor").checked;
  client = new LipstreamClient({
    room: $("room").value.trim() || undefined,
    encoding: path === "opus" ? "opus" : "s16le",
    sampleRate: path === "opus" ? 48000 : 16000,
    bitrate: params.has("bitrate") ? Number(params.get("bitrate")) : 32000,
    playbackDelay: true,
    onStatus: (s) => {
      state.status = s;
      $("status").textContent = s;
    },
    onStarted: (m) => {
      state.started = m;
      const { type, v, ...settings } = m;
      kv($("settings"), settings);
      showLatency();
    },
    onMouth: (m, t) => {
      noteFrame(m, performance.now());
      const now = client.ctx.currentTime;
      const observed = (now - t.audioTime) * 1000;
      state.observedMs = state.observedMs == null ? observed : 0.9 * state.observedMs + 0.1 * observed;
      state.frames.push({ ...m, audioTime: t.audioTime });
      if (visemeOf(m)) state.visemesSeen = true;
      if (monitor) scheduler.push(m, t.playTime);
      else scheduler.push(m, -Infinity);
    },
    // ?record=1 keeps the audio sent in the first session (tests compare it with the frames).
    onAudio: params.has("record")
      ? (samples, _sample, sess) => {
          state.sentSession ??= sess;
          if (sess === state.sentSession) (state.sent ??= []).push(samples.slice());
        }
      : undefined,
    // ?packets=1: with Opus, its packets (tests decode them as the server did).
    onPacket: params.has("packets")
      ? (data, timestamp, sess) => {
          state.sentSession ??= sess;
          if (sess === state.sentSession) (state.packets ??= []).push({ data, timestamp });
        }
      : undefined,
    onEnded: (m) => {
      state.ended = m;
    },
    onError: (e) => {
      $("status").textContent = `error ${e.code}: ${e.message}`;
    },
  });
  state.client = client;
  try {
    let stream;
    if (params.has("measure")) {
      // One microphone stream, read by the client and by the onset stamps alike.
      stream = await micStream();
      const ctx = await client.audioContext();
      await watchOnsets(ctx, stream);
      client.mediaStream = stream;
      await client.streamNode(ctx.createMediaStreamSource(stream));
    } else stream = await client.startMicrophone();
    if (client.settings.encoding !== (path === "opus" ? "opus" : "s16le")) {
      $("path").textContent = `path: ${PATH_TEXT.pcm} (no WebCodecs Opus encoder here)`;
      state.path = "pcm";
    }
    if (monitor) client.ctx.createMediaStreamSource(stream).connect(client.output);
    $("mic-stop").disabled = false;
  } catch (err) {
    $("status").textContent = `microphone: ${err.message}`;
    $("mic-start").disabled = false;
  }
}

$("mic-start").addEventListener("click", startMic);
$("mic-stop").addEventListener("click", () => {
  client?.stop();
  $("mic-stop").disabled = true;
  $("mic-start").disabled = false;
});
$("style").addEventListener("change", () => {
  draw($("mouth"), lastFrame);
  draw($("watch-mouth"), watchFrame);
});

// --- room view -----------------------------------------------------------------------------

let subscriber = null;
let watchFrame = null;

function startWatch() {
  const room = $("watch-room").value.trim();
  if (!room) return;
  subscriber?.close();
  subscriber = new LipstreamSubscriber({
    room,
    onStatus: (s) => {
      $("watch-status").textContent = s;
      state.watchStatus = s;
    },
    onStarted: (m) => {
      $("watch-status").textContent = `watching room ${room}: session ${m.session}, latency ${m.latency_ms} ms`;
    },
    onMouth: (m) => {
      watchFrame = m;
      state.watchFrames.push(m);
    },
    onEnded: () => {
      watchFrame = null;
    },
  });
  $("watch-start").disabled = true;
  $("watch-stop").disabled = false;
}

$("watch-start").addEventListener("click", startWatch);
$("watch-stop").addEventListener("click", () => {
  subscriber?.close();
  subscriber = null;
  $("watch-start").disabled = false;
  $("watch-stop").disabled = true;
});

// --- render loop ---------------------------------------------------------------------------

function frameInfo(f) {
  if (!f) return { frame: "–" };
  const o = { frame: f.frame, time: `${f.time.toFixed(3)} s`, key: `${f.key} (${KEYS[f.key]})`, lip_height: f.lip_height };
  o.viseme = visemeOf(f) ?? "(not in frames)";
  return o;
}

let shown = -1;
function tick() {
  if (client?.ctx) {
    const f = scheduler.current(client.ctx.currentTime);
    if (f && f !== lastFrame) {
      lastFrame = f;
      highlightChip(draw($("mouth"), f));
    }
    if (lastFrame && lastFrame.frame !== shown) {
      shown = lastFrame.frame;
      kv($("frame"), frameInfo(lastFrame));
      showLatency();
    }
  }
  draw($("watch-mouth"), watchFrame);
  requestAnimationFrame(tick);
}

showChips();
if (params.get("room")) $("room").value = $("watch-room").value = params.get("room");
if (params.get("style")) $("style").value = params.get("style");
if (params.has("watch")) startWatch();
requestAnimationFrame(tick);
