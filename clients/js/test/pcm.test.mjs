// Unit tests of PCM conversion and the WAV writer (node --test clients/js/test/).
import { test } from "node:test";
import assert from "node:assert/strict";

import { encodePcm, encodeWav, floatToF32le, floatToS16le, s16leToFloat } from "../src/resample.js";

const i16 = (bytes) => Array.from(new Int16Array(bytes.buffer.slice(bytes.byteOffset, bytes.byteOffset + bytes.byteLength)));

test("s16le: scale 32768, round, clip, little-endian", () => {
  const b = floatToS16le(Float32Array.from([0, 0.5, -0.5, 1, -1, 2, -2, 1 / 32768, 0.49 / 32768, NaN]));
  assert.equal(b.length, 20);
  assert.deepEqual(i16(b), [0, 16384, -16384, 32767, -32768, 32767, -32768, 1, 0, 0]);
  // Byte order is little-endian whatever the platform: 16384 = 0x4000 → 00 40.
  assert.deepEqual(Array.from(b.subarray(2, 4)), [0x00, 0x40]);
});

test("s16le round-trips every int16 value exactly (s / 32768 and back)", () => {
  const all = new Int16Array(65536);
  for (let i = 0; i < 65536; i++) all[i] = i - 32768;
  const bytes = new Uint8Array(all.buffer);
  const back = floatToS16le(s16leToFloat(bytes));
  assert.deepEqual(back, bytes);
});

test("f32le: little-endian floats, clipped, NaN → 0", () => {
  const b = floatToF32le(Float32Array.from([0.25, -3, NaN, Infinity]));
  const v = new DataView(b.buffer);
  assert.deepEqual([0, 1, 2, 3].map((i) => v.getFloat32(4 * i, true)), [0.25, -1, 0, 1]);
});

test("encodePcm picks the encoding and refuses others by name", () => {
  assert.equal(encodePcm(new Float32Array(3), "s16le").length, 6);
  assert.equal(encodePcm(new Float32Array(3), "f32le").length, 12);
  assert.throws(() => encodePcm(new Float32Array(3), "ulaw"), /encoding="ulaw"/);
});

test("s16leToFloat refuses half samples", () => {
  assert.throws(() => s16leToFloat(new Uint8Array(3)), /3 bytes/);
});

test("encodeWav writes a mono 16-bit PCM RIFF header and the samples", () => {
  const buf = encodeWav(Float32Array.from([0, 0.5, -0.5]), 16000);
  const v = new DataView(buf);
  const tag = (o) => String.fromCharCode(...new Uint8Array(buf, o, 4));
  assert.equal(tag(0), "RIFF");
  assert.equal(tag(8), "WAVE");
  assert.equal(v.getUint16(20, true), 1);
  assert.equal(v.getUint16(22, true), 1);
  assert.equal(v.getUint32(24, true), 16000);
  assert.equal(v.getUint16(34, true), 16);
  assert.equal(tag(36), "data");
  assert.equal(v.getUint32(40, true), 6);
  assert.deepEqual(Array.from(new Int16Array(buf, 44)), [0, 16384, -16384]);
});
