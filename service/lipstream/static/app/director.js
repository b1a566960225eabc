// Director console (/director): live microphone or a WAV file, a scrolling plot of what the
// engine decides, settings applied to the running stream, playback in sync, exports.
// State for tests is on window.lipstreamDirector.
import { KEYS, LipstreamClient, MouthScheduler, VISEMES, encodeWav, visemeOf } from "/js/lipstream/lipstream.js";
import { kv, label } from "/app/ui.js";

const $ = (id) => document.getElementById(id);

/** Formats of POST /v1/analyze?format=…, their buttons, and what each download's name
 * ends with (`hello.wav` → `hello.rhubarb.tsv`, `hello.csv`): the extension says the
 * format, and a tool's name only where two formats share an extension. */
export const EXPORTS = [
  ["json", "lipstream JSON", "lipstream.json"],
  ["rhubarb-tsv", "Rhubarb TSV", "rhubarb.tsv"],
  ["rhubarb-json", "Rhubarb JSON", "rhubarb.json"],
  ["rhubarb-xml", "Rhubarb XML", "rhubarb.xml"],
  ["moho", "Moho switch (.dat)", "dat"],
  ["aejsx", "After Effects script", "jsx"],
  ["csv", "CSV", "csv"],
];
const WINDOW_S = 6; // seconds shown by the scrolling plot (half that on a narrow screen)
const NARROW_PX = 560; // plot narrower than this: show WINDOW_S / 2
const KEEP_S = 60; // seconds of plot data kept
const TAKE_MAX_S = 600; // longest microphone take kept for export
const KEY_COLOURS = ["#5b6c8f", "#e0a458", "#c2413b"];
const VISEME_COLOURS = Object.fromEntries(
  VISEMES.map((v, i) => [v, `hsl(${(i * 360) / VISEMES.length} 45% ${v === "silent" ? 88 : 62}%)`]),
);
// The engine settings these controls set (`start.tuning`, PROTOCOL.md §Tuning). The page's
// values are placeholders: the first `started` echoes the engine's defaults into them.
const TUNING_KEYS = ["tau1", "tau2", "alpha", "smoothing"];

const LIP_COLOUR = "#b8474f";
const WAVE_COLOUR = "#4a6d7c";
const NOW_COLOUR = "#e03030";

const state = {
  frames: [], // {t, dur, key, lip, viseme, thresholds, session, raw}
  wave: [], // {t, min, max} per 10 ms block
  started: null,
  sessions: 0,
  restarts: 0,
  tuningSupported: null, // null = not known yet; true once a `started` echoes `tuning`
  tuningEdited: false, // the user changed a tuning control (then the page sends them all)
  exports: [],
  status: "idle", // the client's status ("connecting", "streaming", "done: N frames", …)
  notice: "", // a refusal or error shown next to the status until the next change
  source: null, // "mic" | "file": what the current (or last) stream played
  exportSource: null, // "mic" | "file": what the export buttons analyse
  plot: null, // what drawPlot drew last: view and lip-height traces (one per session)
};
window.lipstreamDirector = state;

// Every stream of the page runs on one AudioContext, so all sessions share one clock: a
// later session's frames plot after an earlier one's, never on top of them.
let audio = null;
let client = null; // the current stream's client (kept after it stops, for late frames)
let live = false; // the current client is streaming (the plot scrolls)
let viewEnd = 0; // the plot's right edge, on the audio clock (frozen when not live)
let fileBuf = null; // ArrayBuffer of the loaded WAV
let fileName = null;
let take = []; // microphone take at the session rate, for export
let takeSamples = 0;
let takeName = null;
const fpsOf = new Map(); // session id → fps, for the duration of its frames
const scheduler = new MouthScheduler();

function status(text) {
  state.status = text;
  $("status-text").textContent = text;
}

/** A refusal or an error, shown beside the status (and kept when the status changes). */
function notice(text) {
  state.notice = text;
  $("notice").textContent = text;
}

// --- settings --------------------------------------------------------------------------------

/** The tuning controls as `start.tuning`; undefined until the user changed one (then
 * all four are sent, so the session's settings are exactly what the controls show). */
function tuning() {
  if (!state.tuningEdited || state.tuningSupported === false) return undefined;
  const t = {};
  for (const k of TUNING_KEYS) {
    const v = Number($(k).value);
    if ($(k).value !== "" && Number.isFinite(v)) t[k] = v;
  }
  return Object.keys(t).length ? t : undefined;
}

/** Show the session's effective tuning (`started.tuning`) in the controls. */
function showTuning(t) {
  for (const k of TUNING_KEYS) if (t && k in t) $(k).value = String(t[k]);
}

function settings() {
  const dflt = $("lookahead-default").checked;
  $("lookahead-out").textContent = dflt ? "default" : `${$("lookahead").value} ms`;
  return {
    gender: $("gender").value,
    fps: Number($("fps").value),
    lookaheadMs: dflt ? null : Number($("lookahead").value),
    tuning: tuning(),
  };
}

function clearRefusal() {
  notice("");
  $("refusal").hidden = true;
  for (const k of TUNING_KEYS) $(k).classList.remove("refused");
}

// A setting typed into a field is committed (`change`) when the field loses focus, which
// a click on Stop, Play or Live microphone does first. That click decides what happens
// next (stop, or a new stream with the settings), so its `change` restarts nothing:
// otherwise Stop would stop a session started a moment before, not the one that ran.
let sourceButtonDown = false;
for (const id of ["stop", "play", "mic"]) {
  $(id).addEventListener("pointerdown", () => {
    if (!$(id).disabled) sourceButtonDown = true;
  });
}
document.addEventListener("pointerup", () => setTimeout(() => (sourceButtonDown = false), 0));
document.addEventListener("pointercancel", () => (sourceButtonDown = false));

function onSettingsChange(e) {
  if (TUNING_KEYS.includes(e?.target?.id)) state.tuningEdited = true;
  clearRefusal();
  const s = settings();
  if (!client || !live || sourceButtonDown) return; // the next stream starts with them
  if (client.session) {
    state.restarts++;
    $("restarts").textContent = `(${state.restarts} restart${state.restarts === 1 ? "" : "s"})`;
  }
  // Also between sessions (the client waiting to reconnect): the next session then
  // starts with these settings instead of the old ones.
  client.restart(s);
}

for (const id of ["gender", "fps", "lookahead", "lookahead-default", ...TUNING_KEYS]) {
  $(id).addEventListener("change", onSettingsChange);
}
$("lookahead").addEventListener("input", () => {
  $("lookahead-default").checked = false;
  settings();
});

// An older server (before start.tuning) refuses the field: disable those controls.
function tuningRefused() {
  state.tuningSupported = false;
  for (const k of TUNING_KEYS) $(k).disabled = true;
  $("tuning-note").textContent =
    "This server does not take start.tuning (it refused the field), so τ1, τ2, α and smoothing are disabled. " +
    "Other changes restart the session with the new settings.";
}

/** A tuning value the engine refused (the message names it): say so, beside the status
 * and the controls, go back to the last accepted values and carry on. */
function settingRefused(message) {
  state.tuningError = message;
  const bad = TUNING_KEYS.filter((k) => new RegExp(`\\b${k}=`).test(message));
  const kept = bad.map((k) => `${k}=${state.goodTuning[k]}`).join(", ");
  const text = `refused: ${message}; kept the last accepted ${kept || "values"}`;
  notice(text);
  $("refusal").textContent = text;
  $("refusal").hidden = false;
  for (const k of bad) $(k).classList.add("refused");
  showTuning(state.goodTuning);
}

// --- streaming -------------------------------------------------------------------------------

function thresholdsOf(m) {
  // Frames may carry the adaptive thresholds (a later engine output); draw whatever is there.
  if (Array.isArray(m.thresholds)) return m.thresholds.filter(Number.isFinite);
  if (m.thresholds && typeof m.thresholds === "object") return Object.values(m.thresholds).filter(Number.isFinite);
  return Object.entries(m)
    .filter(([k, v]) => /thresh|^tau/i.test(k) && Number.isFinite(v))
    .map(([, v]) => v);
}

function makeClient(source) {
  audio ??= new AudioContext();
  let lastEnded = null; // this client's last `ended`
  const c = new LipstreamClient({
    ...settings(),
    audioContext: audio,
    // A file is played back delayed by the latency; live speech is shown as it comes.
    playbackDelay: source === "file",
    onStatus: (s) => {
      if (c !== client) return; // a stream the page has moved on from
      // Nothing more comes; what is scheduled still plays (the mouth follows the voice).
      if ((s === "closed" || s.startsWith("failed")) && live) stopAll({ now: false });
      status(s === "closed" && lastEnded ? `done: ${lastEnded.frames} frames` : s);
    },
    onEnded: (m) => {
      lastEnded = m;
      state.lastEnded = m;
    },
    onStarted: (m) => {
      fpsOf.set(m.session, m.fps);
      // A session already replaced by a restart may still announce itself: its settings
      // are not the current ones (and must not overwrite the controls).
      if (c !== client || (c.session && c.session.id !== m.session)) return;
      state.started = m;
      state.sessions++;
      if (m.tuning) {
        state.tuningSupported = true;
        state.goodTuning = m.tuning; // the last settings the server accepted
        showTuning(m.tuning);
      }
      const { type, v, ...rest } = m;
      kv($("settings"), rest);
      $("latency").textContent = m.latency_ms == null ? "offline" : `${m.latency_ms.toFixed(1)} ms`;
    },
    onMouth: (m, t) => {
      if (t.audioTime == null) return;
      const fps = fpsOf.get(m.session) ?? 24;
      state.frames.push({
        t: t.audioTime,
        dur: 1 / fps,
        key: m.key,
        lip: m.lip_height,
        viseme: visemeOf(m),
        thresholds: thresholdsOf(m),
        session: m.session,
        raw: m,
      });
      if (c === client) scheduler.push(m, t.playTime);
      trim(state.frames);
    },
    onAudio: (samples, sample, sess) => {
      const sr = sess.sampleRate;
      const block = Math.round(sr / 100);
      for (let i = 0; i < samples.length; i += block) {
        let lo = 0;
        let hi = 0;
        for (let j = i; j < Math.min(samples.length, i + block); j++) {
          if (samples[j] < lo) lo = samples[j];
          if (samples[j] > hi) hi = samples[j];
        }
        state.wave.push({ t: sess.t0 + (sample + i) / sr, min: lo, max: hi });
      }
      trim(state.wave);
      if (source === "mic" && c === client && takeSamples < TAKE_MAX_S * sr) {
        take.push(samples.slice());
        takeSamples += samples.length;
        state.takeRate = sr;
      }
    },
    onError: (e) => {
      if (c !== client) return;
      if (e.code === "malformed" && /tuning/.test(e.message)) {
        tuningRefused();
        if (live) c.restart({ tuning: undefined }); // before the refused session's close
        return;
      }
      if (e.code === "bad_settings" && state.goodTuning && TUNING_KEYS.some((k) => e.message.includes(k))) {
        settingRefused(e.message);
        if (live) c.restart(settings());
        return;
      }
      notice(e.code === "bad_settings" ? `refused: ${e.message}` : `error ${e.code}: ${e.message}`);
    },
  });
  return c;
}

function trim(arr) {
  if (!arr.length) return;
  const cut = arr[arr.length - 1].t - KEEP_S;
  let i = 0;
  while (i < arr.length && arr[i].t < cut) i++;
  if (i) arr.splice(0, i);
}

/** Stop the current stream (its last frames still arrive and are plotted). `now`: also
 * close the mouth at once (a click on Stop) rather than let scheduled frames play out. */
function stopAll({ now = true } = {}) {
  sourceButtonDown = false;
  if (client && live) {
    viewEnd = client.ctx?.currentTime ?? viewEnd;
    client.stop();
  }
  live = false;
  if (now) {
    scheduler.clear();
    showMouth(0);
  }
  $("stop").disabled = true;
  $("mic").disabled = false;
  $("play").disabled = !fileBuf;
  showExportSource();
}

/** A new stream from `source`: the page's current client from now on. */
function begin(source) {
  stopAll();
  clearRefusal();
  state.source = source;
  state.exportSource = source;
  state.lastEnded = null;
  client = makeClient(source);
  live = true;
  $("mic").disabled = true;
  $("play").disabled = true;
  $("stop").disabled = false;
  showExportSource();
  return client;
}

function stamp(d) {
  const p = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}${p(d.getMonth() + 1)}${p(d.getDate())}-${p(d.getHours())}${p(d.getMinutes())}${p(d.getSeconds())}`;
}

$("mic").addEventListener("click", async () => {
  take = [];
  takeSamples = 0;
  takeName = `mic-take-${stamp(new Date())}`;
  const c = begin("mic");
  try {
    await c.startMicrophone();
  } catch (err) {
    if (c !== client) return;
    notice(`microphone: ${err.message}`);
    state.exportSource = fileBuf ? "file" : null;
    stopAll();
  }
});

async function loadFile(file) {
  fileBuf = await file.arrayBuffer();
  fileName = file.name.replace(/\.[^.]*$/, "") || "audio";
  state.fileName = file.name;
  state.exportSource = "file";
  $("play").disabled = live;
  status(`loaded ${file.name} (${(fileBuf.byteLength / 1024).toFixed(0)} KiB)`);
  showExportSource();
}

$("file").addEventListener("change", (e) => e.target.files[0] && loadFile(e.target.files[0]));
$("drop").addEventListener("dragover", (e) => {
  e.preventDefault();
  $("drop").classList.add("over");
});
$("drop").addEventListener("dragleave", () => $("drop").classList.remove("over"));
$("drop").addEventListener("drop", (e) => {
  e.preventDefault();
  $("drop").classList.remove("over");
  if (e.dataTransfer.files[0]) loadFile(e.dataTransfer.files[0]);
});

$("play").addEventListener("click", async () => {
  if (!fileBuf) return;
  state.fileEnded = null;
  const c = begin("file");
  try {
    const ended = await c.streamFile(fileBuf, { play: true });
    if (c !== client) return;
    state.fileEnded = ended;
    status(`file done: ${ended.frames} frames`);
  } catch (err) {
    if (c !== client) return;
    notice(`file: ${err.message}`);
  }
  if (c === client) stopAll({ now: false });
});

$("stop").addEventListener("click", () => stopAll());

// --- export ----------------------------------------------------------------------------------

/** What the export buttons analyse: {name (of the downloads), what, ready} or null. */
function exportSource() {
  if (state.exportSource === "mic") {
    const s = takeSamples ? (takeSamples / state.takeRate).toFixed(1) : "0";
    const more = live && state.source === "mic" ? " so far" : "";
    return { name: takeName, what: `the microphone take (${s} s${more})`, ready: takeSamples > 0 };
  }
  if (fileBuf) return { name: fileName, what: `${state.fileName} (${(fileBuf.byteLength / 1024).toFixed(0)} KiB)`, ready: true };
  return null;
}

function exportBody() {
  if (state.exportSource === "mic" && takeSamples) {
    const all = new Float32Array(takeSamples);
    let o = 0;
    for (const c of take) {
      all.set(c, o);
      o += c.length;
    }
    return encodeWav(all, state.takeRate);
  }
  return fileBuf;
}

/** The export hint and buttons follow what there is to export. */
function showExportSource() {
  const src = exportSource();
  const text = src
    ? `Exports ${src.what} with the settings above, as ${src.name}.* files.`
    : "Nothing to export yet: load a WAV file or record from the microphone.";
  if ($("export-source").textContent !== text) $("export-source").textContent = text;
  for (const b of $("exports").children) b.disabled = !src?.ready;
}

async function exportAs(format, suffix) {
  const src = exportSource();
  const body = exportBody();
  if (!src?.ready || !body) {
    showExportSource();
    return;
  }
  const s = settings();
  const q = new URLSearchParams({ format, fps: String(s.fps), gender: s.gender });
  if (s.lookaheadMs != null) q.set("lookahead_ms", String(s.lookaheadMs));
  // The same engine settings as the session (PROTOCOL.md §HTTP: tuning names as parameters).
  for (const [k, v] of Object.entries(s.tuning ?? {})) q.set(k, String(v));
  const entry = { format, status: null, filename: `${src.name}.${suffix}` };
  state.exports.push(entry);
  $("export-status").textContent = `${format}: analysing…`;
  try {
    const r = await fetch(`/v1/analyze?${q}`, { method: "POST", body, headers: { "Content-Type": "audio/wav" } });
    const blob = await r.blob();
    if (!r.ok) {
      let msg = `${r.status}`;
      try {
        msg = JSON.parse(await blob.text()).error.message;
      } catch {
        /* not JSON */
      }
      entry.error = msg;
      $("export-status").textContent = `${format}: ${msg}`;
      entry.status = r.status;
      return;
    }
    entry.bytes = blob.size;
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = entry.filename;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    $("export-status").textContent = `${entry.filename}: ${blob.size} bytes`;
    entry.status = r.status;
  } catch (err) {
    entry.error = err.message;
    $("export-status").textContent = `${format}: ${err.message}`;
    entry.status = 0;
  }
}

for (const [format, text, suffix] of EXPORTS) {
  const b = document.createElement("button");
  b.textContent = text;
  b.id = `export-${format}`;
  b.disabled = true;
  b.addEventListener("click", () => exportAs(format, suffix));
  $("exports").append(b);
}

// --- plot ------------------------------------------------------------------------------------

const canvas = $("plot");
const g = canvas.getContext("2d");

function legend() {
  const el = $("legend");
  const item = (mark, text, group = "line") => {
    const span = document.createElement("span");
    span.className = "item";
    span.dataset.group = group;
    span.append(mark, text);
    return span;
  };
  const swatch = (colour) => {
    const s = document.createElement("span");
    s.className = "swatch";
    s.style.background = colour;
    return s;
  };
  const line = (colour, dashed = false) => {
    const s = document.createElement("span");
    s.className = dashed ? "line dashed" : "line";
    s.style.borderColor = colour;
    return s;
  };
  const title = (text) => {
    const s = document.createElement("span");
    s.className = "title";
    s.textContent = text;
    return s;
  };
  const group = (...children) => {
    const g = document.createElement("span");
    g.className = "group";
    g.append(...children);
    return g;
  };
  el.replaceChildren(
    group(item(line(LIP_COLOUR), "lip height"), item(line("#999", true), "thresholds"), item(line(NOW_COLOUR), "heard now")),
    group(title("key"), ...KEYS.map((k, i) => item(swatch(KEY_COLOURS[i]), `${i} ${label(k)}`, "key"))),
    group(title("viseme"), ...VISEMES.map((v) => item(swatch(VISEME_COLOURS[v]), label(v), "viseme"))),
  );
  el.dataset.items = String(el.querySelectorAll(".item").length);
}

/** Lip-height polylines, one per session: a new session starts a new trace, so no line
 * ever joins the end of one session to the start of the next. */
function traces(frames, x, y) {
  const bySession = new Map();
  for (const f of frames) {
    if (!bySession.has(f.session)) bySession.set(f.session, []);
    bySession.get(f.session).push(f);
  }
  return [...bySession].map(([session, fs]) => ({
    session,
    points: fs.sort((a, b) => a.t - b.t).map((f) => [x(f.t), y(f.lip)]),
  }));
}

/** Size the canvas's pixels to its box (and the screen's pixel ratio): text and lines are
 * drawn at their real size, on a phone as on a desktop. Returns the box in CSS px. */
function fitCanvas() {
  const dpr = window.devicePixelRatio || 1;
  const W = canvas.clientWidth;
  const H = canvas.clientHeight;
  const w = Math.max(1, Math.round(W * dpr));
  const h = Math.max(1, Math.round(H * dpr));
  if (canvas.width !== w || canvas.height !== h) {
    canvas.width = w;
    canvas.height = h;
  }
  g.setTransform(dpr, 0, 0, dpr, 0, 0);
  return [W, H];
}

function drawPlot() {
  const [W, H] = fitCanvas();
  g.clearRect(0, 0, W, H);
  const windowS = W < NARROW_PX ? WINDOW_S / 2 : WINDOW_S;
  if ($("window-s").textContent !== String(windowS)) $("window-s").textContent = String(windowS);
  const left = W < NARROW_PX ? 52 : 70;
  if (live && client?.ctx) viewEnd = client.ctx.currentTime;
  const t1 = viewEnd;
  const t0 = t1 - windowS;
  const x = (t) => left + ((t - t0) / (t1 - t0)) * (W - left);
  const lanes = {
    wave: [6, 0.28 * H],
    lip: [0.31 * H, 0.7 * H],
    key: [0.73 * H, 0.83 * H],
    vis: [0.86 * H, 0.98 * H],
  };
  g.font = "12px system-ui, sans-serif";
  g.fillStyle = "#6b6b6b";
  g.textBaseline = "middle";
  const laneLabel = (text, [a, b]) => g.fillText(text, 6, (a + b) / 2);
  laneLabel(W < NARROW_PX ? "wave" : "waveform", lanes.wave);
  if (W < NARROW_PX) {
    g.fillText("lip", 6, (lanes.lip[0] + lanes.lip[1]) / 2 - 8);
    g.fillText("height", 6, (lanes.lip[0] + lanes.lip[1]) / 2 + 8);
  } else laneLabel("lip height", lanes.lip);
  laneLabel("key", lanes.key);
  laneLabel("viseme", lanes.vis);
  clip(left, W, H);
  // grid: one line a second
  g.strokeStyle = "#eee7dd";
  g.lineWidth = 1;
  for (let s = Math.ceil(t0); s <= t1; s++) {
    g.beginPath();
    g.moveTo(x(s), 0);
    g.lineTo(x(s), H);
    g.stroke();
  }
  // waveform
  const [wa, wb] = lanes.wave;
  const wm = (wa + wb) / 2;
  const wh = (wb - wa) / 2;
  g.strokeStyle = WAVE_COLOUR;
  g.beginPath();
  for (const w of state.wave) {
    if (w.t < t0 || w.t > t1) continue;
    const px = x(w.t);
    g.moveTo(px, wm - w.max * wh);
    g.lineTo(px, wm - w.min * wh + 0.5);
  }
  g.stroke();
  // lip height and thresholds
  const [la, lb] = lanes.lip;
  const ly = (v) => lb - v * (lb - la);
  g.strokeStyle = "#ddd";
  g.strokeRect(left, la, W - left, lb - la);
  const vis = state.frames.filter((f) => f.t + f.dur >= t0 && f.t <= t1);
  g.setLineDash([5, 4]);
  g.strokeStyle = "#999";
  for (const f of vis) {
    for (const th of f.thresholds) {
      g.beginPath();
      g.moveTo(x(f.t), ly(th));
      g.lineTo(x(f.t + f.dur), ly(th));
      g.stroke();
    }
  }
  g.setLineDash([]);
  g.strokeStyle = LIP_COLOUR;
  g.lineWidth = 2;
  const drawn = traces(vis, x, ly);
  for (const { points } of drawn) {
    g.beginPath();
    points.forEach(([px, py], i) => (i ? g.lineTo(px, py) : g.moveTo(px, py)));
    g.stroke();
  }
  g.lineWidth = 1;
  // key track and viseme track
  for (const f of vis) {
    const xa = x(f.t);
    const xb = x(f.t + f.dur);
    g.fillStyle = KEY_COLOURS[f.key] ?? "#000";
    g.fillRect(xa, lanes.key[0], xb - xa + 0.5, lanes.key[1] - lanes.key[0]);
    if (f.viseme) {
      g.fillStyle = VISEME_COLOURS[f.viseme];
      g.fillRect(xa, lanes.vis[0], xb - xa + 0.5, lanes.vis[1] - lanes.vis[0]);
    }
  }
  if (vis.length && !vis.some((f) => f.viseme)) {
    g.fillStyle = "#aaa";
    g.textBaseline = "middle";
    g.fillText("frames carry no viseme", left + 8, (lanes.vis[0] + lanes.vis[1]) / 2);
  }
  if (!vis.length) {
    g.fillStyle = "#999";
    g.textBaseline = "middle";
    g.fillText(state.frames.length ? "no frames in this window" : "play a WAV file or start the microphone", left + 8, (la + lb) / 2);
  }
  // what is heard now
  if (live && client) {
    const heard = t1 - client.playbackDelay;
    g.strokeStyle = NOW_COLOUR;
    g.beginPath();
    g.moveTo(x(heard), 0);
    g.lineTo(x(heard), H);
    g.stroke();
  }
  g.restore();
  state.plot = { t0, t1, left, width: W, height: H, lanes, windowS, traces: drawn };
}

/** Clip what follows to the plot area right of the lane labels (undone by g.restore()). */
function clip(left, W, H) {
  g.save();
  g.beginPath();
  g.rect(left, 0, W - left, H);
  g.clip();
}

function showMouth(key) {
  const src = `/img/mouth/key-${key}.svg`;
  if ($("mouth").getAttribute("src") !== src) $("mouth").setAttribute("src", src);
  $("mouth").dataset.key = String(key);
}

let hintAt = 0;
function tick(now) {
  drawPlot();
  if (audio) {
    const f = scheduler.current(audio.currentTime);
    if (f) showMouth(f.key);
  }
  if (now - hintAt > 500) {
    hintAt = now;
    showExportSource();
  }
  requestAnimationFrame(tick);
}
legend();
settings();
showExportSource();
requestAnimationFrame(tick);
