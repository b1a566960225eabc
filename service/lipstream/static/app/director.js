// Director console (/director): live microphone or a WAV file, a scrolling plot of what the
// engine decides, settings applied to the running stream, playback in sync, exports.
// State for tests is on window.lipstreamDirector.
import { KEYS, LipstreamClient, MouthScheduler, VISEMES, encodeWav, visemeOf } from "/js/lipstream/lipstream.js";

const $ = (id) => document.getElementById(id);

/** Formats of POST /v1/analyze?format=… and the file extension of each download. */
export const EXPORTS = [
  ["json", "lipstream JSON", "json"],
  ["rhubarb-tsv", "Rhubarb TSV", "tsv"],
  ["rhubarb-json", "Rhubarb JSON", "json"],
  ["rhubarb-xml", "Rhubarb XML", "xml"],
  ["moho", "Moho switch (.dat)", "dat"],
  ["aejsx", "After Effects script", "jsx"],
  ["csv", "CSV", "csv"],
];
const WINDOW_S = 6; // seconds shown by the scrolling plot
const KEEP_S = 60; // seconds of plot data kept
const TAKE_MAX_S = 600; // longest microphone take kept for export
const KEY_COLOURS = ["#5b6c8f", "#e0a458", "#c2413b"];
const VISEME_COLOURS = Object.fromEntries(
  VISEMES.map((v, i) => [v, `hsl(${(i * 360) / VISEMES.length} 45% ${v === "silent" ? 88 : 62}%)`]),
);
// The engine settings these controls set (`start.tuning`, PROTOCOL.md §Tuning). The page's
// values are placeholders: the first `started` echoes the engine's defaults into them.
const TUNING_KEYS = ["tau1", "tau2", "alpha", "smoothing"];

const state = {
  frames: [], // {t, dur, key, lip, viseme, thresholds, raw}
  wave: [], // {t, min, max} per 10 ms block
  started: null,
  sessions: 0,
  restarts: 0,
  tuningSupported: null, // null = not known yet; true once a `started` echoes `tuning`
  tuningEdited: false, // the user changed a tuning control (then the page sends them all)
  exports: [],
  status: "idle",
  source: null, // "mic" | "file"
};
window.lipstreamDirector = state;

let client = null;
let fileBuf = null; // ArrayBuffer of the loaded WAV
let fileName = "take";
let take = []; // microphone take at the session rate, for export
let takeSamples = 0;
const scheduler = new MouthScheduler();

function status(text) {
  state.status = text;
  $("status").textContent = text;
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

function onSettingsChange(e) {
  if (TUNING_KEYS.includes(e?.target?.id)) state.tuningEdited = true;
  const s = settings();
  if (!client) return;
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

// --- streaming -------------------------------------------------------------------------------

function kv(table, obj) {
  table.replaceChildren();
  for (const [k, v] of Object.entries(obj)) {
    const tr = table.insertRow();
    tr.insertCell().textContent = k;
    tr.insertCell().textContent = Array.isArray(v) ? v.join(", ") : v === null ? "null" : typeof v === "object" ? JSON.stringify(v) : String(v);
  }
}

function thresholdsOf(m) {
  // Frames may carry the adaptive thresholds (a later engine output); draw whatever is there.
  if (Array.isArray(m.thresholds)) return m.thresholds.filter(Number.isFinite);
  if (m.thresholds && typeof m.thresholds === "object") return Object.values(m.thresholds).filter(Number.isFinite);
  return Object.entries(m)
    .filter(([k, v]) => /thresh|^tau/i.test(k) && Number.isFinite(v))
    .map(([, v]) => v);
}

function makeClient(source) {
  const c = new LipstreamClient({
    ...settings(),
    // A file is played back delayed by the latency; live speech is shown as it comes.
    playbackDelay: source === "file",
    onStatus: (s) => status(s === "closed" && state.lastEnded ? `done: ${state.lastEnded.frames} frames` : s),
    onEnded: (m) => {
      state.lastEnded = m;
    },
    onStarted: (m) => {
      // A session already replaced by a restart may still announce itself: its settings
      // are not the current ones (and must not overwrite the controls).
      if (c.session && c.session.id !== m.session) return;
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
      const fps = state.started?.fps ?? 24;
      state.frames.push({ t: t.audioTime, dur: 1 / fps, key: m.key, lip: m.lip_height, viseme: visemeOf(m), thresholds: thresholdsOf(m), raw: m });
      scheduler.push(m, t.playTime);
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
      if (state.source === "mic" && takeSamples < TAKE_MAX_S * sr) {
        take.push(samples.slice());
        takeSamples += samples.length;
        state.takeRate = sr;
      }
    },
    onError: (e) => {
      if (e.code === "malformed" && /tuning/.test(e.message)) {
        tuningRefused();
        setTimeout(() => client.restart({ tuning: undefined }), 0);
        return;
      }
      if (e.code === "bad_settings" && state.goodTuning && TUNING_KEYS.some((k) => e.message.includes(k))) {
        // A value the engine refuses (the message names it): say so, go back to the last
        // accepted values and carry on.
        state.tuningError = e.message;
        $("tuning-note").textContent = `refused: ${e.message}; back to the last accepted values`;
        showTuning(state.goodTuning);
        setTimeout(() => client?.restart(settings()), 0);
        return;
      }
      status(`error ${e.code}: ${e.message}`);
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

function stopAll() {
  client?.stop();
  client = null;
  $("stop").disabled = true;
  $("mic").disabled = false;
  $("play").disabled = !fileBuf;
}

$("mic").addEventListener("click", async () => {
  stopAll();
  state.source = "mic";
  take = [];
  takeSamples = 0;
  client = makeClient("mic");
  $("mic").disabled = true;
  $("play").disabled = true;
  $("stop").disabled = false;
  try {
    await client.startMicrophone();
  } catch (err) {
    status(`microphone: ${err.message}`);
    stopAll();
  }
});

async function loadFile(file) {
  fileBuf = await file.arrayBuffer();
  fileName = file.name.replace(/\.[^.]*$/, "") || "take";
  state.fileName = file.name;
  $("play").disabled = false;
  status(`loaded ${file.name} (${(fileBuf.byteLength / 1024).toFixed(0)} KiB)`);
}

$("file").addEventListener("change", (e) => e.target.files[0] && loadFile(e.target.files[0]));
$("drop").addEventListener("dragover", (e) => e.preventDefault());
$("drop").addEventListener("drop", (e) => {
  e.preventDefault();
  if (e.dataTransfer.files[0]) loadFile(e.dataTransfer.files[0]);
});

$("play").addEventListener("click", async () => {
  if (!fileBuf) return;
  stopAll();
  state.source = "file";
  state.lastEnded = null;
  state.fileEnded = null;
  client = makeClient("file");
  $("play").disabled = true;
  $("stop").disabled = false;
  try {
    const ended = await client.streamFile(fileBuf, { play: true });
    state.fileEnded = ended;
    status(`file done: ${ended.frames} frames`);
  } catch (err) {
    status(`file: ${err.message}`);
  }
  $("play").disabled = false;
  $("stop").disabled = true;
});

$("stop").addEventListener("click", stopAll);

// --- export ----------------------------------------------------------------------------------

function exportBody() {
  if (state.source === "mic" && takeSamples) {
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

async function exportAs(format, ext) {
  const body = exportBody();
  if (!body) {
    $("export-status").textContent = "load a WAV file or record from the microphone first";
    return;
  }
  const s = settings();
  const q = new URLSearchParams({ format, fps: String(s.fps), gender: s.gender });
  if (s.lookaheadMs != null) q.set("lookahead_ms", String(s.lookaheadMs));
  // The same engine settings as the session (PROTOCOL.md §HTTP: tuning names as parameters).
  for (const [k, v] of Object.entries(s.tuning ?? {})) q.set(k, String(v));
  const entry = { format, status: null };
  state.exports.push(entry);
  try {
    const r = await fetch(`/v1/analyze?${q}`, { method: "POST", body, headers: { "Content-Type": "audio/wav" } });
    entry.status = r.status;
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
      return;
    }
    entry.bytes = blob.size;
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = `${fileName}.${format === "json" ? "lipstream" : format}.${ext}`;
    document.body.append(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
    $("export-status").textContent = `${format}: ${blob.size} bytes`;
  } catch (err) {
    entry.error = err.message;
    $("export-status").textContent = `${format}: ${err.message}`;
  }
}

for (const [format, label, ext] of EXPORTS) {
  const b = document.createElement("button");
  b.textContent = label;
  b.id = `export-${format}`;
  b.addEventListener("click", () => exportAs(format, ext));
  $("exports").append(b);
}

// --- plot ------------------------------------------------------------------------------------

const canvas = $("plot");
const g = canvas.getContext("2d");
$("window-s").textContent = String(WINDOW_S);

function drawPlot() {
  const W = canvas.width;
  const H = canvas.height;
  g.clearRect(0, 0, W, H);
  const left = 70;
  const now = client?.ctx ? client.ctx.currentTime : 0;
  const t1 = now;
  const t0 = now - WINDOW_S;
  const x = (t) => left + ((t - t0) / (t1 - t0)) * (W - left);
  const lanes = {
    wave: [6, 0.28 * H],
    lip: [0.31 * H, 0.7 * H],
    key: [0.73 * H, 0.83 * H],
    vis: [0.86 * H, 0.98 * H],
  };
  g.font = "13px system-ui, sans-serif";
  g.fillStyle = "#6b6b6b";
  g.textBaseline = "middle";
  const label = (text, [a, b]) => g.fillText(text, 6, (a + b) / 2);
  label("waveform", lanes.wave);
  label("lip height", lanes.lip);
  label("key", lanes.key);
  label("viseme", lanes.vis);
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
  g.strokeStyle = "#4a6d7c";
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
  g.strokeStyle = "#b8474f";
  g.lineWidth = 2;
  g.beginPath();
  vis.forEach((f, i) => (i ? g.lineTo(x(f.t), ly(f.lip)) : g.moveTo(x(f.t), ly(f.lip))));
  g.stroke();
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
  if (!vis.some((f) => f.viseme)) {
    g.fillStyle = "#aaa";
    g.fillText("frames carry no viseme yet", left + 8, (lanes.vis[0] + lanes.vis[1]) / 2);
  }
  // legend for keys
  g.textBaseline = "top";
  KEYS.forEach((k, i) => {
    g.fillStyle = KEY_COLOURS[i];
    g.fillRect(W - 390 + i * 130, 8, 12, 12);
    g.fillStyle = "#444";
    g.fillText(`${i} ${k.replace("_", " ")}`, W - 374 + i * 130, 7);
  });
  // what is heard now
  const heard = client ? now - client.playbackDelay : now;
  g.strokeStyle = "#e03030";
  g.beginPath();
  g.moveTo(x(heard), 0);
  g.lineTo(x(heard), H);
  g.stroke();
}

function tick() {
  drawPlot();
  if (client?.ctx) {
    const f = scheduler.current(client.ctx.currentTime);
    if (f) {
      const src = `/img/mouth/key-${f.key}.svg`;
      if ($("mouth").getAttribute("src") !== src) $("mouth").setAttribute("src", src);
      $("mouth").dataset.key = String(f.key);
    }
  }
  requestAnimationFrame(tick);
}
settings();
requestAnimationFrame(tick);
