// Unit tests of the client's resampler (node --test clients/js/test/).
import { test } from "node:test";
import assert from "node:assert/strict";

import { Resampler, gcd } from "../src/resample.js";

const RATES = [
  [48000, 16000],
  [44100, 16000],
  [48000, 22050],
  [16000, 16000],
  [8000, 16000],
  [22050, 48000],
];

function sine(freq, rate, n, amp = 0.5) {
  const x = new Float32Array(n);
  for (let i = 0; i < n; i++) x[i] = amp * Math.sin((2 * Math.PI * freq * i) / rate);
  return x;
}

function concat(parts) {
  const n = parts.reduce((a, p) => a + p.length, 0);
  const out = new Float32Array(n);
  let o = 0;
  for (const p of parts) {
    out.set(p, o);
    o += p.length;
  }
  return out;
}

function runWhole(r, x) {
  return concat([r.push(x), r.flush()]);
}

function runSplit(r, x, sizes) {
  const parts = [];
  let o = 0;
  let k = 0;
  while (o < x.length) {
    const n = sizes[k++ % sizes.length];
    parts.push(r.push(x.subarray(o, o + n)));
    o += n;
  }
  parts.push(r.flush());
  return concat(parts);
}

/** Small seeded PRNG (mulberry32) so the random splits are reproducible. */
function rng(seed) {
  return () => {
    seed = (seed + 0x6d2b79f5) | 0;
    let t = Math.imul(seed ^ (seed >>> 15), 1 | seed);
    t = (t + Math.imul(t ^ (t >>> 7), 61 | t)) ^ t;
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}

test("gcd", () => {
  assert.equal(gcd(48000, 16000), 16000);
  assert.equal(gcd(44100, 16000), 100);
  assert.equal(gcd(7, 5), 1);
});

test("output length is ceil(n · out / in) for every ratio", () => {
  for (const [a, b] of RATES) {
    for (const n of [0, 1, 2, 3, 100, 4799, 4800, 4801]) {
      const y = runWhole(new Resampler(a, b), new Float32Array(n).fill(0.1));
      assert.equal(y.length, Math.ceil((n * b) / a), `${a}->${b} n=${n}`);
    }
  }
});

test("identical output however the input is split (chunk invariance)", () => {
  const rand = rng(1);
  for (const [a, b] of RATES) {
    const x = new Float32Array(a / 4);
    for (let i = 0; i < x.length; i++) x[i] = rand() * 2 - 1;
    const whole = runWhole(new Resampler(a, b), x);
    for (const sizes of [[1], [128], [127, 3, 1000, 1], Array.from({ length: 50 }, () => 1 + Math.floor(rand() * 700))]) {
      const split = runSplit(new Resampler(a, b), x, sizes);
      assert.deepEqual(split, whole, `${a}->${b} sizes=${sizes.slice(0, 4)}`);
    }
  }
});

test("equal rates pass samples through unchanged", () => {
  const x = sine(440, 16000, 1000);
  assert.deepEqual(runWhole(new Resampler(16000, 16000), x), x);
});

test("a tone in the passband keeps its amplitude and phase (zero time shift)", () => {
  for (const [a, b] of RATES) {
    const f = 440;
    const n = a; // one second
    const y = runWhole(new Resampler(a, b), sine(f, a, n));
    const want = sine(f, b, y.length);
    // Compare away from the edges (the filter sees zeros before 0 and after the end).
    let maxErr = 0;
    for (let i = 200; i < y.length - 200; i++) maxErr = Math.max(maxErr, Math.abs(y[i] - want[i]));
    assert.ok(maxErr < 2e-3, `${a}->${b}: max error ${maxErr}`);
  }
});

test("DC gain is exactly 1 inside the signal", () => {
  const y = runWhole(new Resampler(44100, 16000), new Float32Array(44100).fill(0.25));
  for (let i = 100; i < y.length - 100; i++) assert.ok(Math.abs(y[i] - 0.25) < 1e-6, `y[${i}]=${y[i]}`);
});

test("tones above the output Nyquist are removed when downsampling (no aliasing)", () => {
  for (const [a, b] of [
    [48000, 16000],
    [44100, 16000],
  ]) {
    const y = runWhole(new Resampler(a, b), sine(10000, a, a, 0.5)); // 10 kHz > 8 kHz
    let peak = 0;
    for (let i = 200; i < y.length - 200; i++) peak = Math.max(peak, Math.abs(y[i]));
    assert.ok(peak < 0.005, `${a}->${b}: alias peak ${peak}`);
  }
});

test("an impulse lands at its own instant on the output clock", () => {
  // Input impulse at sample 4800 of 48 kHz = 0.1 s; the 16 kHz output peaks at 1600.
  const x = new Float32Array(9600);
  x[4800] = 1;
  const y = runWhole(new Resampler(48000, 16000), x);
  let best = 0;
  for (let i = 1; i < y.length; i++) if (Math.abs(y[i]) > Math.abs(y[best])) best = i;
  assert.equal(best, 1600);
});

test("streaming delay is bounded by delaySamples", () => {
  const r = new Resampler(48000, 16000);
  const got = r.push(new Float32Array(48000)).length;
  // All outputs whose instant is at least delaySamples before the end are out already.
  assert.ok(got >= Math.floor(((48000 - r.delaySamples) * 16000) / 48000), `got ${got}`);
});

test("flush resets: a second stream gives the same output as a fresh resampler", () => {
  const x = sine(300, 44100, 5000);
  const r = new Resampler(44100, 16000);
  const first = runWhole(r, x);
  assert.deepEqual(runWhole(r, x), first);
});

test("bad arguments name the bad value", () => {
  assert.throws(() => new Resampler(0, 16000), /inRate=0/);
  assert.throws(() => new Resampler(48000, 16000.5), /outRate=16000.5/);
  assert.throws(() => new Resampler(48000, 16000, { cutoff: 2 }), /cutoff=2/);
});
