// Copied from clients/js/src by clients/js/tools/build.mjs: edit the source, not this copy.
// lipstream browser client: stream audio to a lipstream service, get mouth states back.
//
//   import { LipstreamClient } from "/js/lipstream/lipstream.js";   // no build step
//   const client = new LipstreamClient({ onMouth: (m, t) => draw(m.key, t.playTime) });
//   await client.startMicrophone();          // or streamFile(file) / streamNode(anyNode)
//   // or WebRTC (WHIP): const pub = await publishWebRTC(micStream, { room, onMouth });
//
// Theory of operation
// -------------------
// Audio: source node → AudioWorklet ("lipstream-capture", chunks of `chunkFrames` at the
// context rate, each stamped with its context frame) → per-session Resampler to the
// session's `sampleRate` → s16le (or f32le) bytes → WebSocket binary messages.
//
// Sessions: one WebSocket is one protocol session (PROTOCOL.md §Publish). A session's
// sample 0 is the first audio sample sent on it; its context time is `t0`. A mouth frame
// then describes context time `t0 + sample / sampleRate` (`audioTime`), whatever the
// network did. If the connection drops, audio captured while disconnected is not sent
// (live audio cannot wait), and the client reconnects with backoff; the new session gets
// its own t0, so audio times stay exact across reconnects. `restart(settings)` ends the
// current session (its last frames still arrive) and starts a new one with new settings:
// protocol v1 fixes settings at `start`, so that is how settings change mid-stream.
//
// Playback in sync: audio played through `client.output` (a DelayNode) is heard
// `playbackDelay` seconds late: the announced algorithmic latency plus one capture chunk
// plus `extraDelayMs` for the network. Render a frame when the context clock reaches
// `playTime = audioTime + playbackDelay` and the mouth matches the voice.
//
// Mouth messages are asked for in JSON (`format: "json"`): no decoder library needed at
// run time. Binary frames (msgpack) are refused with an error, as they are never asked for.

import { Resampler, encodePcm, SAMPLE_WIDTH } from "./resample.js";

export { Resampler, encodePcm, encodeWav, floatToS16le, floatToF32le, s16leToFloat } from "./resample.js";

/** The eight viseme shapes, then `silent` (frames' `viseme` field, when the engine sends it). */
export const VISEMES = Object.freeze([
  "closed",
  "strongly_spread",
  "spread",
  "tightly_spread",
  "neutral",
  "strongly_rounded",
  "rounded",
  "tightly_rounded",
  "silent",
]);

/** Key images: 0 closed, 1 partly open, 2 open (PROTOCOL.md §mouth). */
export const KEYS = Object.freeze(["closed", "partly_open", "open"]);

/**
 * The viseme name of a mouth frame, or null when the frame carries none.
 * Accepts a name ("rounded") or an index into VISEMES.
 */
export function visemeOf(frame) {
  const v = frame && frame.viseme;
  if (typeof v === "string") return VISEMES.includes(v) ? v : null;
  if (Number.isInteger(v)) return VISEMES[v] ?? null;
  return null;
}

/** A stand-in viseme from the key image, for frames without `viseme`. */
export function visemeFromKey(frame) {
  if (!frame) return "silent";
  if (frame.key === 0) return frame.lip_height === 0 ? "silent" : "closed";
  return frame.key === 2 ? "spread" : "neutral";
}

/** ws(s)://<this page's host><path>: the service that served the page. */
export function defaultUrl(path) {
  const loc = globalThis.location;
  if (!loc) throw new Error("no page location: pass url explicitly");
  return `${loc.protocol === "https:" ? "wss:" : "ws:"}//${loc.host}${path}`;
}

/** Close codes after which reconnecting would fail the same way (client mistakes). */
const NO_RETRY = new Set([4400, 4409, 4422, 4413, 4429, 1009]);
const WORKLET_URL = new URL("./capture-worklet.js", import.meta.url);

function query(params) {
  const q = Object.entries(params)
    .filter(([, v]) => v !== undefined && v !== null && v !== "")
    .map(([k, v]) => `${encodeURIComponent(k)}=${encodeURIComponent(v)}`)
    .join("&");
  return q ? `?${q}` : "";
}

/** Backoff schedule for reconnects: 250 ms doubling up to `maxMs`. */
function backoffMs(attempt, maxMs) {
  return Math.min(maxMs, 250 * 2 ** Math.min(attempt, 10));
}

/**
 * Publisher: captures audio, streams it, hands mouth frames to `onMouth(frame, times)`.
 *
 * Options (all optional):
 *   url            publish endpoint (default: this page's host, /v1/publish)
 *   room, token    room to publish into; JWT when auth is on (sent as ?token=)
 *   sampleRate     session rate, one of the protocol's (default 16000; with "opus":
 *                  48000 or 16000, the rate the server decodes to)
 *   encoding       "s16le" (default), "f32le", or "opus": the audio encoded by WebCodecs'
 *                  AudioEncoder (20 ms packets at `bitrate`, default 32000), one packet per
 *                  message (PROTOCOL.md §Audio, Opus); where the browser has no
 *                  AudioEncoder for Opus, the client falls back to "s16le" (`encoding`
 *                  then says which it uses: see opusSupported())
 *   fps, lookaheadMs, gender, filter, outputs    the `start` settings (server defaults)
 *   tuning         extra object sent as `start.tuning` (only if the server accepts it)
 *   mouths         true: ask for one `mouths` message per audio message instead of one
 *                  `mouth` per frame (PROTOCOL.md §Mouths; servers from before it refuse
 *                  it); onMouth still gets one frame at a time, the same frames
 *   chunkFrames    capture chunk at the context rate (default 1024, ~21 ms at 48 kHz)
 *   playbackDelay  true: client.output delays audio by the announced latency (default true)
 *   extraDelayMs   network margin added to the playback delay (default 40)
 *   reconnect      true (default): reconnect after a dropped connection
 *   maxBackoffMs   longest wait between reconnect attempts (default 4000)
 *   audioContext   an AudioContext to use (default: one is made on first use)
 * Callbacks: onMouth(frame, {audioTime, playTime, session}), onStarted(msg),
 *   onEnded(msg), onError(msg), onStatus(text), onAudio(samples, sample, session)
 *   — the last gets what was sent: Float32Array at the session rate and its first
 *   sample's position — and, with "opus", onPacket(bytes, timestamp, session): each
 *   Opus packet as it goes to the socket (or its queue while connecting), in order, and
 *   its AudioEncoder timestamp (µs): the bitstream the server decodes.
 */
export class LipstreamClient {
  constructor(options = {}) {
    this.options = options;
    this.settings = {
      sampleRate: 16000,
      encoding: "s16le",
      fps: undefined,
      lookaheadMs: undefined,
      gender: undefined,
      filter: undefined,
      outputs: undefined,
      tuning: undefined,
      mouths: undefined,
      ...pick(options, ["sampleRate", "encoding", "fps", "lookaheadMs", "gender", "filter", "outputs", "tuning", "mouths"]),
    };
    this.bitrate = options.bitrate ?? 32000;
    this.chunkFrames = options.chunkFrames ?? 1024;
    this.playbackDelayOn = options.playbackDelay ?? true;
    this.extraDelayMs = options.extraDelayMs ?? 40;
    this.reconnectOn = options.reconnect ?? true;
    this.maxBackoffMs = options.maxBackoffMs ?? 4000;
    this.ctx = options.audioContext ?? null;
    this.session = null; // the live session (see _newSession)
    this.started = null; // the last `started` message
    this.latencyMs = null; // announced algorithmic latency of the live session
    this.reconnects = 0;
    this._attempt = 0;
    this._stopping = false;
    this._capture = null; // AudioWorkletNode
    this._sources = [];
    this._retryTimer = null;
    this.output = null; // DelayNode for in-sync playback (made with the context)
  }

  // --- audio graph ---------------------------------------------------------------------

  /** The AudioContext (made on first use; call from a user gesture in real pages). */
  async audioContext() {
    if (!this.ctx) this.ctx = new AudioContext();
    if (this.ctx.state === "suspended") await this.ctx.resume();
    if (!this.output) {
      this.output = this.ctx.createDelay(5);
      this.output.connect(this.ctx.destination);
    }
    return this.ctx;
  }

  async _captureNode() {
    if (this._capture) return this._capture;
    const ctx = await this.audioContext();
    await ctx.audioWorklet.addModule(WORKLET_URL);
    const node = new AudioWorkletNode(ctx, "lipstream-capture", {
      numberOfInputs: 1,
      numberOfOutputs: 1,
      outputChannelCount: [1],
      processorOptions: { chunkFrames: this.chunkFrames },
    });
    node.port.onmessage = (e) => this._onChunk(e.data.samples, e.data.frame);
    node.connect(ctx.destination); // silent; keeps the node pulled
    this._capture = node;
    return node;
  }

  /** Stream any Web Audio node of this client's context (connects it to the capture). */
  async streamNode(node) {
    const cap = await this._captureNode();
    node.connect(cap);
    this._sources.push(node);
    this._stopping = false;
    if (!this.session) this._newSession();
    return node;
  }

  /** Stream the microphone (getUserMedia). Returns the MediaStream. */
  async startMicrophone(constraints = {}) {
    const ctx = await this.audioContext();
    const stream = await navigator.mediaDevices.getUserMedia({
      audio: { echoCancellation: false, noiseSuppression: false, autoGainControl: false, ...constraints },
    });
    this.mediaStream = stream;
    await this.streamNode(ctx.createMediaStreamSource(stream));
    return stream;
  }

  /**
   * Stream an audio file (File, Blob or ArrayBuffer) in real time, playing it through
   * `output` (delayed, so mouth and voice line up) unless `play: false`. Resolves with the
   * `ended` message once the file has played and the server has flushed its last frames.
   */
  async streamFile(file, { play = true } = {}) {
    const ctx = await this.audioContext();
    const data = file instanceof ArrayBuffer ? file.slice(0) : await file.arrayBuffer();
    const buffer = await ctx.decodeAudioData(data);
    const src = ctx.createBufferSource();
    src.buffer = buffer;
    if (play) src.connect(this.output);
    await this.streamNode(src);
    const done = new Promise((resolve) => {
      this._onFileEnded = resolve;
    });
    src.onended = () => {
      // The worklet may still hold a partial chunk: flush it, then end the session.
      this._capture.port.postMessage("flush");
      setTimeout(() => this.end(), 50);
    };
    src.start();
    this.fileSource = src;
    return done;
  }

  /** Seconds by which `output` delays audio: latency + one chunk + network margin. */
  get playbackDelay() {
    if (!this.playbackDelayOn || this.latencyMs == null || !this.ctx) return 0;
    return this.latencyMs / 1000 + this.chunkFrames / this.ctx.sampleRate + this.extraDelayMs / 1000;
  }

  // --- sessions --------------------------------------------------------------------------

  _startMessage() {
    const s = this.settings;
    const msg = { type: "start", v: 1, sample_rate: s.sampleRate, encoding: s.encoding, format: "json" };
    if (s.fps != null) msg.fps = s.fps;
    if (s.lookaheadMs !== undefined) msg.lookahead_ms = s.lookaheadMs;
    if (s.gender != null) msg.gender = s.gender;
    if (s.filter != null) msg.filter = s.filter;
    if (s.outputs != null) msg.outputs = s.outputs;
    if (s.tuning != null && Object.keys(s.tuning).length) msg.tuning = s.tuning;
    if (s.mouths) msg.mouths = true; // only when set, like tuning
    return msg;
  }

  _newSession() {
    if (this.settings.encoding === "opus" && !opusEncoderAvailable()) this.settings.encoding = "s16le";
    const o = this.options;
    const url = (o.url ?? defaultUrl("/v1/publish")) + query({ room: o.room, token: o.token });
    const ws = new WebSocket(url);
    const sess = {
      ws,
      id: null,
      t0: null,
      sent: 0, // samples sent (session rate)
      queue: [], // bytes waiting for the socket to open
      resampler: null,
      sampleRate: this.settings.sampleRate,
      encoding: this.settings.encoding,
      opus: null, // the session's AudioEncoder (encoding "opus")
      opusFrames: 0, // samples given to it (at the context rate)
      ending: false,
      ended: false,
    };
    this.session = sess;
    this._status("connecting");
    ws.onopen = () => {
      ws.send(JSON.stringify(this._startMessage()));
      for (const b of sess.queue) ws.send(b);
      sess.queue = [];
    };
    ws.onmessage = (e) => this._onMessage(sess, e.data);
    ws.onclose = (e) => this._onClose(sess, e);
    return sess;
  }

  _onChunk(samples, frame) {
    const sess = this.session;
    if (!sess || sess.ending) return;
    const ws = sess.ws;
    if (ws.readyState > WebSocket.OPEN) return; // closing: live audio is dropped
    if (sess.encoding === "opus") {
      this._sendOpus(sess, samples, frame);
      return;
    }
    if (!sess.resampler) {
      sess.resampler = new Resampler(Math.round(this.ctx.sampleRate), sess.sampleRate);
      sess.t0 = frame / this.ctx.sampleRate;
    }
    const out = sess.resampler.push(samples);
    this._send(sess, out);
  }

  /** Opus over the WebSocket: the context-rate chunk through WebCodecs' AudioEncoder. */
  _sendOpus(sess, samples, frame) {
    const rate = Math.round(this.ctx.sampleRate);
    if (!sess.opus) {
      sess.t0 = frame / this.ctx.sampleRate;
      sess.opus = new AudioEncoder({
        output: (chunk) => {
          const bytes = new Uint8Array(chunk.byteLength);
          chunk.copyTo(bytes);
          if (sess.ws.readyState === WebSocket.OPEN) sess.ws.send(bytes);
          else if (sess.queue.length < 256) sess.queue.push(bytes);
          else return; // dropped: not part of the stream
          this.options.onPacket?.(bytes, chunk.timestamp, sess);
        },
        error: (e) => this._error({ type: "error", code: "client", message: `Opus encoder: ${e.message}` }),
      });
      sess.opus.configure({ codec: "opus", sampleRate: rate, numberOfChannels: 1, bitrate: this.bitrate, opus: { frameDuration: 20000 } });
    }
    if (sess.opus.state !== "configured") return;
    if (this.options.onAudio) this.options.onAudio(samples, sess.opusFrames, sess);
    const data = new AudioData({
      format: "f32",
      sampleRate: rate,
      numberOfFrames: samples.length,
      numberOfChannels: 1,
      timestamp: Math.round((sess.opusFrames * 1e6) / rate),
      data: samples,
    });
    sess.opusFrames += samples.length;
    sess.sent = Math.floor((sess.opusFrames * sess.sampleRate) / rate);
    sess.opus.encode(data);
    data.close();
  }

  _send(sess, out) {
    if (!out.length) return;
    const bytes = encodePcm(out, sess.encoding);
    if (this.options.onAudio) this.options.onAudio(out, sess.sent, sess);
    sess.sent += out.length;
    if (sess.ws.readyState === WebSocket.OPEN) sess.ws.send(bytes);
    else if (sess.queue.length < 256) sess.queue.push(bytes);
  }

  _onMessage(sess, data) {
    if (typeof data !== "string") {
      this._error({ type: "error", code: "client", message: "binary mouth frame received; the client asks for JSON" });
      return;
    }
    let msg;
    try {
      msg = JSON.parse(data);
    } catch {
      return;
    }
    switch (msg.type) {
      case "started":
        sess.id = msg.session;
        this._attempt = 0;
        if (sess === this.session) {
          this.started = msg;
          this.latencyMs = msg.latency_ms;
          if (this.output) this.output.delayTime.value = this.playbackDelay;
          this._status("streaming");
        }
        this.options.onStarted?.(msg);
        break;
      case "mouth":
        this._onMouth(sess, msg);
        break;
      case "mouths": // every frame of one audio message: handed on one at a time, as mouth
        for (const frame of msg.frames ?? []) this._onMouth(sess, { type: "mouth", session: msg.session, ...frame });
        break;
      case "ended":
        sess.ended = true;
        this.options.onEnded?.(msg);
        if (sess === this.session && this._onFileEnded) {
          const f = this._onFileEnded;
          this._onFileEnded = null;
          f(msg);
        }
        break;
      case "error":
        sess.error = msg;
        this._error(msg);
        break;
      default:
        break; // fields and messages we do not know are ignored (PROTOCOL.md §Versioning)
    }
  }

  _onMouth(sess, msg) {
    const audioTime = sess.t0 == null ? null : sess.t0 + msg.sample / sess.sampleRate;
    const playTime = audioTime == null ? null : audioTime + this.playbackDelay;
    this.options.onMouth?.(msg, { audioTime, playTime, session: msg.session });
  }

  _onClose(sess, e) {
    if (sess !== this.session) return; // an old session (restart) finished
    this.session = null;
    const retry =
      this.reconnectOn && !this._stopping && !sess.ending && !NO_RETRY.has(e.code) && this._sources.length > 0;
    if (!retry) {
      this._status(sess.error ? `failed: ${sess.error.code}` : "closed");
      return;
    }
    const wait = backoffMs(this._attempt++, this.maxBackoffMs);
    this._status(`reconnecting in ${wait} ms (close ${e.code})`);
    this._retryTimer = setTimeout(() => {
      this._retryTimer = null;
      if (!this._stopping && !this.session) {
        this.reconnects++;
        this._newSession();
      }
    }, wait);
  }

  _endSession(sess) {
    if (!sess || sess.ending) return;
    sess.ending = true;
    if (sess.resampler) this._send(sess, sess.resampler.flush());
    const finish = async () => {
      if (sess.opus && sess.opus.state === "configured") {
        await sess.opus.flush().catch(() => {}); // its last packets go out before `end`
        sess.opus.close();
      }
      if (sess.ws.readyState === WebSocket.OPEN) sess.ws.send(JSON.stringify({ type: "end" }));
    };
    if (sess.ws.readyState === WebSocket.CONNECTING) sess.ws.addEventListener("open", finish);
    else finish();
  }

  /**
   * Apply new settings to the running stream: ends the current session (its remaining
   * frames still arrive) and starts a new one. Protocol v1 fixes settings at `start`.
   */
  restart(patch = {}) {
    Object.assign(this.settings, patch);
    const old = this.session;
    this._endSession(old);
    this.session = null; // _onClose ignores the old one when it closes
    if (this._sources.length) this._newSession();
  }

  /** Send `end`: the server flushes and closes; capture keeps running until stop(). */
  end() {
    const sess = this.session;
    this._endSession(sess);
  }

  /** Stop capturing and streaming; no reconnect. The last frames still arrive. */
  stop() {
    this._stopping = true;
    if (this._retryTimer) clearTimeout(this._retryTimer);
    if (this._capture) this._capture.port.postMessage("flush");
    for (const s of this._sources) {
      try {
        s.disconnect();
      } catch {
        /* already disconnected */
      }
    }
    this._sources = [];
    if (this.mediaStream) for (const t of this.mediaStream.getTracks()) t.stop();
    this.mediaStream = null;
    if (this.fileSource) {
      try {
        this.fileSource.stop();
      } catch {
        /* not started */
      }
    }
    this.fileSource = null;
    setTimeout(() => this.end(), 30); // after the worklet's last chunk
  }

  /** Drop the connection without `end` (for tests of reconnecting). */
  dropConnection() {
    if (this.session) this.session.ws.close(4000, "client dropped the connection");
  }

  _status(text) {
    this.status = text;
    this.options.onStatus?.(text);
  }

  _error(msg) {
    this.lastError = msg;
    this.options.onError?.(msg);
  }
}

/**
 * Subscriber: a room's mouth frames (PROTOCOL.md §Subscribe), JSON, reconnecting.
 * Options: url, room (required), token, reconnect, maxBackoffMs; callbacks onMouth(frame),
 * onStarted, onEnded, onDropped, onStatus, onSubscribed.
 */
export class LipstreamSubscriber {
  constructor(options) {
    if (!options || !options.room) throw new Error("room is required");
    this.options = options;
    this.reconnectOn = options.reconnect ?? true;
    this.maxBackoffMs = options.maxBackoffMs ?? 4000;
    this._attempt = 0;
    this._closed = false;
    this.latencyMs = null;
    this._open();
  }

  _open() {
    const o = this.options;
    const url = (o.url ?? defaultUrl("/v1/subscribe")) + query({ room: o.room, format: "json", token: o.token });
    const ws = new WebSocket(url);
    this.ws = ws;
    this._status("connecting");
    ws.onmessage = (e) => {
      if (typeof e.data !== "string") return;
      let msg;
      try {
        msg = JSON.parse(e.data);
      } catch {
        return;
      }
      if (msg.type === "subscribed") {
        this._attempt = 0;
        this._status(`watching room ${msg.room}`);
        o.onSubscribed?.(msg);
      } else if (msg.type === "mouth") o.onMouth?.(msg);
      else if (msg.type === "started") {
        this.latencyMs = msg.latency_ms;
        o.onStarted?.(msg);
      } else if (msg.type === "ended") o.onEnded?.(msg);
      else if (msg.type === "dropped") o.onDropped?.(msg);
    };
    ws.onclose = (e) => {
      if (this._closed || !this.reconnectOn || NO_RETRY.has(e.code)) {
        this._status("closed");
        return;
      }
      const wait = backoffMs(this._attempt++, this.maxBackoffMs);
      this._status(`reconnecting in ${wait} ms`);
      this._timer = setTimeout(() => this._open(), wait);
    };
  }

  close() {
    this._closed = true;
    clearTimeout(this._timer);
    this.ws.close(1000);
  }

  _status(text) {
    this.status = text;
    this.options.onStatus?.(text);
  }
}

/**
 * Holds frames until their time comes: push(frame, when); current(now) → the latest frame
 * with when ≤ now (frames are in order). Bounded: keeps at most `max` pending frames.
 */
export class MouthScheduler {
  constructor(max = 512) {
    this.max = max;
    this.pending = [];
    this.currentFrame = null;
  }

  push(frame, when) {
    this.pending.push([when ?? -Infinity, frame]);
    if (this.pending.length > this.max) this.pending.splice(0, this.pending.length - this.max);
  }

  current(now) {
    while (this.pending.length && this.pending[0][0] <= now) this.currentFrame = this.pending.shift()[1];
    return this.currentFrame;
  }

  clear() {
    this.pending = [];
    this.currentFrame = null;
  }
}

/** True where WebCodecs can encode Opus (checked by the client before an "opus" session). */
export function opusEncoderAvailable() {
  return typeof globalThis.AudioEncoder === "function" && typeof globalThis.AudioData === "function";
}

/** Resolves once ICE gathering is complete (WHIP sends every candidate in the offer). */
function gathered(pc, timeoutMs) {
  if (pc.iceGatheringState === "complete") return Promise.resolve();
  return new Promise((resolve) => {
    const done = () => {
      if (pc.iceGatheringState !== "complete") return;
      pc.removeEventListener("icegatheringstatechange", done);
      clearTimeout(timer);
      resolve();
    };
    const timer = setTimeout(() => {
      pc.removeEventListener("icegatheringstatechange", done);
      resolve(); // send what was gathered
    }, timeoutMs);
    pc.addEventListener("icegatheringstatechange", done);
  });
}

/** The WHIP query of a publisher's settings: `start`'s names (PROTOCOL.md §WHIP). */
function whipQuery(o) {
  const q = {
    room: o.room,
    token: undefined, // sent as Authorization: Bearer
    sample_rate: o.sampleRate,
    fps: o.fps,
    lookahead_ms: o.lookaheadMs,
    gender: o.gender,
    filter: o.filter,
    outputs: Array.isArray(o.outputs) ? o.outputs.join(",") : o.outputs,
    format: "json",
    mouths: o.mouths ? "true" : undefined,
    ...(o.tuning ?? {}),
  };
  return query(q);
}

/**
 * Publish a MediaStream's audio over WebRTC to the service's WHIP endpoint (PROTOCOL.md
 * §WHIP): the browser's own audio pipeline and Opus encoder, its jitter-free RTP, the
 * mouth frames back on a data channel of the same peer connection.
 *
 * Options: url (default this page's origin + /v1/whip), room, token (sent as
 * `Authorization: Bearer`), sampleRate (48000 default, or 16000), fps, lookaheadMs,
 * gender, filter, outputs, tuning, mouths (the `start` settings), bitrate (Opus, bit/s,
 * default 32000), iceServers (default none: the service's host candidates), gatherTimeoutMs.
 * Callbacks as LipstreamClient's: onStarted, onMouth(frame, {arrival, session}), onEnded,
 * onError, onStatus. `arrival` is performance.now() when the frame came. onPacket(bytes,
 * {rtpTimestamp}): each Opus packet the browser's encoder hands to RTP, in order, where the
 * browser has RTCRtpScriptTransform (the packets pass through it unchanged; `tapped` in
 * the result says whether it is on): what the server decodes, for a test to compare with.
 *
 * Resolves, once the peer connection is up, to {pc, channel, location, ended, stop()}:
 * `stop()` DELETEs the session (the server flushes its last frames and sends `ended`),
 * waits for `ended` (at most 3 s) and closes the peer connection; `ended` is a promise
 * of the `ended` (or `error`) message. Rejects with an Error whose `status` and `code`
 * are the server's when the offer is refused.
 */
export async function publishWebRTC(mediaStream, options = {}) {
  const track = mediaStream.getAudioTracks()[0];
  if (!track) throw new Error("the MediaStream has no audio track");
  const status = (t) => options.onStatus?.(t);
  const pc = new RTCPeerConnection({ iceServers: options.iceServers ?? [] });
  const sender = pc.addTransceiver(track, { direction: "sendonly", streams: [mediaStream] }).sender;
  const tap = options.onPacket ? tapPackets(sender, options.onPacket) : null;
  const channel = pc.createDataChannel("lipstream");
  let resolveEnded;
  const ended = new Promise((r) => {
    resolveEnded = r;
  });
  channel.onmessage = (e) => {
    let msg;
    try {
      msg = JSON.parse(typeof e.data === "string" ? e.data : new TextDecoder().decode(e.data));
    } catch {
      return;
    }
    const arrival = performance.now();
    if (msg.type === "started") {
      status("streaming");
      options.onStarted?.(msg);
    } else if (msg.type === "mouth") options.onMouth?.(msg, { arrival, session: msg.session });
    else if (msg.type === "mouths") {
      for (const f of msg.frames ?? []) options.onMouth?.({ type: "mouth", session: msg.session, ...f }, { arrival, session: msg.session });
    } else if (msg.type === "ended") {
      options.onEnded?.(msg);
      resolveEnded(msg);
    } else if (msg.type === "error") {
      options.onError?.(msg);
      resolveEnded(msg);
    }
  };
  status("connecting (WebRTC)");
  await pc.setLocalDescription(await pc.createOffer());
  await gathered(pc, options.gatherTimeoutMs ?? 3000);
  const base = options.url ?? `${globalThis.location.origin}/v1/whip`;
  const headers = { "Content-Type": "application/sdp" };
  if (options.token) headers.Authorization = `Bearer ${options.token}`;
  let res;
  try {
    res = await fetch(base + whipQuery(options), { method: "POST", headers, body: pc.localDescription.sdp });
  } catch (err) {
    pc.close();
    tap?.terminate();
    throw err;
  }
  if (res.status !== 201) {
    let e = { code: "http", message: `HTTP ${res.status}` };
    try {
      e = (await res.json()).error;
    } catch {
      /* not JSON */
    }
    pc.close();
    tap?.terminate();
    throw Object.assign(new Error(`${res.status} ${e.code}: ${e.message}`), { status: res.status, code: e.code });
  }
  const location = new URL(res.headers.get("Location"), base).href;
  await pc.setRemoteDescription({ type: "answer", sdp: await res.text() });
  const bitrate = options.bitrate ?? 32000;
  try {
    const p = sender.getParameters();
    if (p.encodings && p.encodings.length) {
      p.encodings[0].maxBitrate = bitrate;
      await sender.setParameters(p);
    }
  } catch {
    /* the browser keeps its own bitrate */
  }
  const del = { method: "DELETE", headers: options.token ? { Authorization: `Bearer ${options.token}` } : {} };
  return {
    pc,
    channel,
    location,
    ended,
    tapped: tap !== null,
    async stop() {
      try {
        await fetch(location, del);
      } catch {
        /* gone already */
      }
      await Promise.race([ended, new Promise((r) => setTimeout(r, 3000))]);
      pc.close();
      tap?.terminate();
      status("closed");
    },
  };
}

// The sender's encoded frames (Opus packets), copied to the page and passed on unchanged.
const TAP_WORKER = `onrtctransform = (e) => {
  const t = e.transformer;
  t.readable
    .pipeThrough(new TransformStream({
      transform(frame, out) {
        const m = frame.getMetadata();
        self.postMessage({ data: frame.data.slice(0), rtpTimestamp: m.rtpTimestamp ?? frame.timestamp });
        out.enqueue(frame);
      },
    }))
    .pipeTo(t.writable);
};`;

/** An RTCRtpScriptTransform on `sender` handing each packet to `onPacket`; its worker,
 * or null where the browser has no RTCRtpScriptTransform. */
function tapPackets(sender, onPacket) {
  if (typeof globalThis.RTCRtpScriptTransform !== "function") return null;
  const url = URL.createObjectURL(new Blob([TAP_WORKER], { type: "text/javascript" }));
  const worker = new Worker(url);
  worker.onmessage = (e) => onPacket(new Uint8Array(e.data.data), { rtpTimestamp: e.data.rtpTimestamp });
  sender.transform = new RTCRtpScriptTransform(worker, {});
  return worker;
}

function pick(obj, keys) {
  const out = {};
  for (const k of keys) if (obj[k] !== undefined) out[k] = obj[k];
  return out;
}

export { SAMPLE_WIDTH };
