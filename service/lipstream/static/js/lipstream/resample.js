// Copied from clients/js/src by clients/js/tools/build.mjs: edit the source, not this copy.
// Sample-rate conversion and PCM encoding for the lipstream browser client.
//
// Pure functions and one small stateful stage (Resampler) with push()/flush(), so the
// same code runs in the browser and under `node --test`. No DOM, no Web Audio here.
//
// Time is integer samples: output sample n of a Resampler describes the instant
// n / outRate seconds after input sample 0 (zero phase: the filter is centred, so the
// resampler adds buffering delay, never a time shift). The client stamps input sample 0
// with its AudioContext time, so every output sample, and every mouth frame the server
// computes from it, maps back to the audio clock exactly.

/** Greatest common divisor of two positive integers. */
export function gcd(a, b) {
  a = Math.abs(a);
  b = Math.abs(b);
  while (b) [a, b] = [b, a % b];
  return a;
}

/** Blackman window on x in [-1, 1] (0 outside). */
function blackman(x) {
  if (x <= -1 || x >= 1) return 0;
  return 0.42 + 0.5 * Math.cos(Math.PI * x) + 0.08 * Math.cos(2 * Math.PI * x);
}

function sinc(x) {
  if (x === 0) return 1;
  const px = Math.PI * x;
  return Math.sin(px) / px;
}

/** Largest number of polyphase tables kept in memory; rarer ratios compute taps per sample. */
const MAX_TABLES = 2048;

/**
 * Streaming windowed-sinc resampler, any rational ratio inRate → outRate.
 *
 * push(Float32Array) → Float32Array of the output samples now decided; flush() → the rest
 * (the input's tail, zero-padded). The output is identical however the input is split
 * (chunk invariance, tested). Buffering delay: `delaySamples` input samples.
 *
 * The low-pass cut-off is `cutoff` × the lower Nyquist frequency (0.9 keeps speech up to
 * 7.2 kHz at 16 kHz out and stops aliasing); taps span `halfWidth` periods of the lower
 * rate on each side, Blackman-windowed; every phase is normalised to unit DC gain.
 */
export class Resampler {
  constructor(inRate, outRate, { halfWidth = 16, cutoff = 0.9 } = {}) {
    for (const [k, v] of [
      ["inRate", inRate],
      ["outRate", outRate],
    ]) {
      if (!Number.isInteger(v) || v <= 0) throw new RangeError(`${k}=${v} must be a positive integer`);
    }
    if (!(cutoff > 0 && cutoff <= 1)) throw new RangeError(`cutoff=${cutoff} not in (0, 1]`);
    this.inRate = inRate;
    this.outRate = outRate;
    const g = gcd(inRate, outRate);
    this.L = outRate / g; // output step numerator: output n sits at input n·M/L
    this.M = inRate / g;
    this.passthrough = this.L === this.M;
    // Filter cut-off in cycles per *input* sample, and half-length in input samples.
    const down = Math.max(1, inRate / outRate);
    this.fc = (0.5 * cutoff) / down;
    this.K = Math.ceil(halfWidth * down);
    this.delaySamples = this.passthrough ? 0 : this.K;
    this._tables = this.L <= MAX_TABLES ? new Array(this.L) : null;
    this.reset();
  }

  /** Start a new stream: forget buffered input and restart sample numbering at 0. */
  reset() {
    // buf holds input samples with global indices bufStart .. bufStart+bufLen-1.
    // Indices < 0 are zeros (the stream starts from silence), as are those past the end
    // on flush().
    this.buf = new Float32Array(4 * this.K + 4096);
    this.bufStart = -(this.K - 1);
    this.bufLen = this.K - 1; // the K-1 leading zeros
    this.inCount = 0; // input samples pushed so far
    this.n = 0; // next output sample number
  }

  /** Taps for phase p (output at input position i + p/L), for input offsets -K+1 .. K. */
  _taps(p) {
    if (this._tables && this._tables[p]) return this._tables[p];
    const K = this.K;
    const frac = p / this.L;
    const taps = new Float64Array(2 * K);
    let sum = 0;
    for (let j = -K + 1; j <= K; j++) {
      const t = j - frac;
      const h = 2 * this.fc * sinc(2 * this.fc * t) * blackman(t / K);
      taps[j + K - 1] = h;
      sum += h;
    }
    for (let j = 0; j < taps.length; j++) taps[j] /= sum;
    if (this._tables) this._tables[p] = taps;
    return taps;
  }

  _append(x) {
    if (this.bufLen + x.length > this.buf.length) {
      const grown = new Float32Array(Math.max(this.buf.length * 2, this.bufLen + x.length));
      grown.set(this.buf.subarray(0, this.bufLen));
      this.buf = grown;
    }
    this.buf.set(x, this.bufLen);
    this.bufLen += x.length;
  }

  /** Outputs whose taps lie inside the buffer, up to (excluding) output number `limit`. */
  _drain(limit) {
    const { K, L, M } = this;
    const out = [];
    const last = this.bufStart + this.bufLen - 1; // highest buffered input index
    while (this.n < limit) {
      const num = this.n * M;
      const i = Math.floor(num / L);
      if (i + K > last) break;
      const taps = this._taps(num - i * L);
      const off = i - K + 1 - this.bufStart;
      let acc = 0;
      for (let j = 0; j < taps.length; j++) acc += this.buf[off + j] * taps[j];
      out.push(acc);
      this.n++;
    }
    // Drop input no future output needs (the next output's first tap onwards is kept).
    const keepFrom = Math.floor((this.n * M) / L) - K + 1;
    const drop = Math.min(Math.max(0, keepFrom - this.bufStart), this.bufLen);
    if (drop > 0) {
      this.buf.copyWithin(0, drop, this.bufLen);
      this.bufLen -= drop;
      this.bufStart += drop;
    }
    return Float32Array.from(out);
  }

  /** Feed input samples (Float32Array, any length); returns the outputs now decided. */
  push(x) {
    if (this.passthrough) {
      this.inCount += x.length;
      this.n += x.length;
      return Float32Array.from(x);
    }
    this._append(x);
    this.inCount += x.length;
    return this._drain(Infinity);
  }

  /** No more input: the remaining outputs (input zero-padded), then reset for a new stream. */
  flush() {
    let out = new Float32Array(0);
    if (!this.passthrough) {
      // Output n describes input position n·M/L; the stream has ceil(inCount·L/M) of them.
      const total = Math.ceil((this.inCount * this.L) / this.M);
      this._append(new Float32Array(this.K + 1));
      out = this._drain(total);
    }
    this.reset();
    return out;
  }
}

// --- PCM ---------------------------------------------------------------------------------

/**
 * Float samples in [-1, 1] → int16 little-endian bytes (Uint8Array, 2 bytes a sample).
 *
 * Scale 32768, round to nearest, clip to [-32768, 32767]: the exact inverse of the usual
 * int16 → float conversion (s / 32768) done by WAV decoders and Web Audio, so int16 audio
 * that went through the browser comes back bit-identical. NaN becomes 0.
 */
export function floatToS16le(samples) {
  const out = new Uint8Array(samples.length * 2);
  const view = new DataView(out.buffer);
  for (let i = 0; i < samples.length; i++) {
    let v = Math.round(samples[i] * 32768);
    if (!(v >= -32768)) v = Number.isNaN(v) ? 0 : -32768;
    else if (v > 32767) v = 32767;
    view.setInt16(2 * i, v, true);
  }
  return out;
}

/** Float samples → float32 little-endian bytes, clipped to [-1, 1]; NaN/±Inf become 0/±1. */
export function floatToF32le(samples) {
  const out = new Uint8Array(samples.length * 4);
  const view = new DataView(out.buffer);
  for (let i = 0; i < samples.length; i++) {
    let v = samples[i];
    if (Number.isNaN(v)) v = 0;
    view.setFloat32(4 * i, Math.max(-1, Math.min(1, v)), true);
  }
  return out;
}

/** Bytes per sample of each wire encoding (PROTOCOL.md §start `encoding`). */
export const SAMPLE_WIDTH = Object.freeze({ s16le: 2, f32le: 4 });

/** Float samples → wire bytes in `encoding` ("s16le" or "f32le"). */
export function encodePcm(samples, encoding = "s16le") {
  if (encoding === "s16le") return floatToS16le(samples);
  if (encoding === "f32le") return floatToF32le(samples);
  throw new RangeError(`encoding=${JSON.stringify(encoding)} not in ["s16le","f32le"]`);
}

/** int16 little-endian bytes → Float32Array (s / 32768). */
export function s16leToFloat(bytes) {
  const u8 = bytes instanceof Uint8Array ? bytes : new Uint8Array(bytes);
  if (u8.length % 2) throw new RangeError(`${u8.length} bytes is not a whole number of s16le samples`);
  const view = new DataView(u8.buffer, u8.byteOffset, u8.byteLength);
  const out = new Float32Array(u8.length / 2);
  for (let i = 0; i < out.length; i++) out[i] = view.getInt16(2 * i, true) / 32768;
  return out;
}

/** A mono 16-bit PCM WAV file (ArrayBuffer) of float samples at `sampleRate`. */
export function encodeWav(samples, sampleRate) {
  const data = floatToS16le(samples);
  const buf = new ArrayBuffer(44 + data.length);
  const v = new DataView(buf);
  const str = (o, s) => {
    for (let i = 0; i < s.length; i++) v.setUint8(o + i, s.charCodeAt(i));
  };
  str(0, "RIFF");
  v.setUint32(4, 36 + data.length, true);
  str(8, "WAVE");
  str(12, "fmt ");
  v.setUint32(16, 16, true);
  v.setUint16(20, 1, true); // PCM
  v.setUint16(22, 1, true); // mono
  v.setUint32(24, sampleRate, true);
  v.setUint32(28, sampleRate * 2, true);
  v.setUint16(32, 2, true);
  v.setUint16(34, 16, true);
  str(36, "data");
  v.setUint32(40, data.length, true);
  new Uint8Array(buf, 44).set(data);
  return buf;
}
