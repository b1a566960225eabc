// Browser test of the demo's three paths, driven by tests/e2e/test_browser_webrtc.py:
//
//   node webrtc.mjs --base http://127.0.0.1:PORT --wav speech.wav --duration 14 --path webrtc --out DIR
//
// A watcher tab subscribes to the room; the speaker tab opens the demo with ?path=PATH
// (webrtc: WHIP with the browser's Opus; opus: Opus over the WebSocket by WebCodecs;
// pcm: PCM over the WebSocket) and ?measure=1 (speech onsets stamped as captured, and
// the first open frame after each pause stamped as it arrives), starts the fake
// microphone (the WAV once, then silence), waits for the frames of the whole file, then
// clicks Stop (WHIP: DELETE) and waits for `ended`. Writes DIR/webrtc-PATH.json, the audio
// sent (the page's ?record=1: webrtc-PATH-sent.wav, WebSocket paths) and, with --packets 1
// (?packets=1), the Opus packets sent (webrtc-PATH-packets.json, Opus and WHIP).
import { mkdirSync, writeFileSync } from "node:fs";
import { join } from "node:path";

import { encodeWav } from "../../src/resample.js";

import { args, launch, until, watchPage, writeResults } from "./browser.mjs";

const a = args();
if (!a) {
  console.log("webrtc.mjs is driven by tests/e2e/test_browser_webrtc.py (pytest); nothing to do without --base");
  process.exit(0);
}
const duration = Number(a.duration);
const room = `rtc-${a.path}`;
const log = [];
const ctx = await launch(a.wav);
try {
  const watcher = await ctx.newPage();
  watchPage(watcher, "watcher", log);
  await watcher.goto(`${a.base}/?room=${room}&watch=1`);
  await until(watcher, (r) => new RegExp(`watching room ${r}`).test(window.lipstreamDemo.watchStatus || ""), room, "the watcher to subscribe");

  const page = await ctx.newPage();
  watchPage(page, "speaker", log);
  // --packets 1: the page keeps the Opus packets it sends (WHIP: through an
  // RTCRtpScriptTransform on the sender; off by default, so the latency is the plain path's).
  const keep = a.packets === "1" ? "&packets=1" : "";
  await page.goto(`${a.base}/?room=${room}&path=${a.path}&measure=1&record=1${keep}&bitrate=${a.bitrate ?? 32000}`);
  await page.click("#mic-start");
  await until(page, () => window.lipstreamDemo.started !== null, null, "started", 60000);
  await until(
    page,
    (d) => {
      const f = window.lipstreamDemo.frames;
      return f.length && f[f.length - 1].time > d;
    },
    duration + 0.5,
    "the frames of the whole file",
    (duration + 60) * 1000,
  );
  await page.screenshot({ path: join(a.artifacts, `webrtc-${a.path}.png`), fullPage: true });
  await page.click("#mic-stop");
  await until(page, () => !!window.lipstreamDemo.ended, null, "ended");
  await until(watcher, (r) => window.lipstreamDemo.watchFrames.length > 0, room, "room frames");
  const res = await page.evaluate(() => {
    const d = window.lipstreamDemo;
    return {
      path: d.path,
      pathText: document.getElementById("path").textContent,
      started: d.started,
      ended: d.ended,
      error: d.error ?? null,
      frames: d.frames.map(({ audioTime, arrival, ...f }) => f),
      onsets: d.onsets,
      openArrivals: d.openArrivals,
    };
  });
  // The room's frames until its `ended` (the watcher keeps no `ended`; wait for the count).
  await until(watcher, (n) => window.lipstreamDemo.watchFrames.length >= n, res.frames.length, "every frame in the room");
  const watchFrames = await watcher.evaluate(() => window.lipstreamDemo.watchFrames);
  // The WebSocket paths: the audio the client sent (Opus: what went into the encoder, at
  // the context's rate; PCM: the 16 kHz samples), sample 0 being the session's.
  const sent = await page.evaluate(() => (window.lipstreamDemo.sent ?? []).flatMap((c) => Array.from(c)));
  if (sent.length) {
    mkdirSync(a.out, { recursive: true });
    // Opus: the context's rate (the encoder resamples to Opus's 48 kHz itself).
    const rate = a.path === "opus" ? await page.evaluate(() => window.lipstreamDemo.client.ctx.sampleRate) : 16000;
    writeFileSync(join(a.out, `webrtc-${a.path}-sent.wav`), Buffer.from(encodeWav(Float32Array.from(sent), rate)));
  }
  // The Opus packets the page sent, in order (WebSocket: what its AudioEncoder handed to
  // the socket; WHIP: what Chromium's encoder handed to RTP, through the sender's
  // RTCRtpScriptTransform), base64, with their timestamps: the bitstream the server decoded.
  const packets = await page.evaluate(() =>
    (window.lipstreamDemo.packets ?? []).map(({ data, ...m }) => {
      let bin = "";
      for (const b of data) bin += String.fromCharCode(b);
      return { data: btoa(bin), ...m };
    }),
  );
  const tapped = await page.evaluate(() => window.lipstreamDemo.tapped ?? null);
  if (packets.length) {
    mkdirSync(a.out, { recursive: true });
    writeFileSync(join(a.out, `webrtc-${a.path}-packets.json`), JSON.stringify(packets));
  }
  writeResults(a.out, `webrtc-${a.path}.json`, { ...res, watchFrames, sent: sent.length, packets: packets.length, tapped, log });
} finally {
  await ctx.close();
}
