// Browser test of the avatar demo (/), driven by tests/e2e/test_browser.py:
//
//   node demo.mjs --base http://127.0.0.1:PORT --wav speech.wav --duration 8.0 --out DIR
//
// A watcher tab subscribes to room "e2e"; the speaker tab starts the microphone (the
// fake device plays the WAV once, then silence) and publishes into that room. While it
// runs, the speaker's mouth image is sampled from the DOM with the latest frame's time,
// and each state it takes is recorded as it changes (a MutationObserver in the page: the
// samples, 40 ms apart and slower on a busy machine, can miss a short closure).
// Writes DIR/demo.json (frames received, DOM samples and changes, watcher frames) and
// screenshots.
// Assertions are made by the pytest side, against the server's own analysis.
import { mkdirSync, writeFileSync } from "node:fs";
import { join } from "node:path";

import { encodeWav } from "../../src/resample.js";

import { args, launch, layout, until, watchPage, writeResults } from "./browser.mjs";

const a = args();
if (!a) {
  console.log("demo.mjs is driven by tests/e2e/test_browser.py (pytest); nothing to do without --base");
  process.exit(0);
}
const duration = Number(a.duration);
const log = [];
const ctx = await launch(a.wav, { profileParent: a.artifacts });
try {
  const watcher = await ctx.newPage();
  watchPage(watcher, "watcher", log);
  await watcher.goto(`${a.base}/?room=e2e&watch=1`);
  await until(watcher, () => /watching room e2e/.test(window.lipstreamDemo.watchStatus || ""), null, "the watcher to subscribe");

  const page = await ctx.newPage();
  watchPage(page, "speaker", log);
  // The PCM path (the demo's default is WebRTC where the browser has it: webrtc.mjs).
  await page.goto(`${a.base}/?room=e2e&record=1&path=pcm`);
  await page.evaluate(() => {
    const changes = (window.mouthChanges = []);
    const img = document.getElementById("mouth");
    new MutationObserver(() => {
      const d = window.lipstreamDemo;
      const last = d.frames[d.frames.length - 1];
      if (last) changes.push({ key: Number(img.dataset.key), time: last.time });
    }).observe(img, { attributes: true, attributeFilter: ["data-key"] });
  });
  await page.click("#mic-start");
  await until(page, () => window.lipstreamDemo.started !== null, null, "started");

  // Sample the DOM mouth against the frame clock until the file and 2 s of silence are done.
  const dom = [];
  let shotSpeaking = false;
  let shotViseme = false;
  for (;;) {
    const s = await page.evaluate(() => {
      const d = window.lipstreamDemo;
      const last = d.frames[d.frames.length - 1];
      return { key: Number(document.getElementById("mouth").dataset.key), time: last ? last.time : null, n: d.frames.length };
    });
    if (s.time !== null) dom.push(s);
    if (!shotSpeaking && s.key === 2) {
      await page.screenshot({ path: join(a.artifacts, "demo-speaking.png"), fullPage: true });
      shotSpeaking = true;
    } else if (shotSpeaking && !shotViseme && s.key > 0) {
      await page.selectOption("#style", "viseme");
      await page.screenshot({ path: join(a.artifacts, "demo-viseme-style.png"), fullPage: true });
      await page.selectOption("#style", "key");
      shotViseme = true;
    }
    if (s.time !== null && s.time > duration + 2.0) break;
    if (dom.length > 2000) throw new Error("no end of stream after 2000 samples of the page");
    await page.waitForTimeout(40);
  }
  await page.screenshot({ path: join(a.artifacts, "demo-silence.png"), fullPage: true });
  await watcher.screenshot({ path: join(a.artifacts, "demo-watcher.png"), fullPage: true });

  // What a reader sees: the session and frame tables, and each drawing's label, at 1280
  // and at 390 px (a phone).
  const chips = () =>
    page.evaluate(() =>
      [...document.querySelectorAll("#chips .chip")].map((c) => {
        const cap = c.querySelector("figcaption");
        const r = cap?.getBoundingClientRect();
        return { id: c.dataset.id, caption: cap?.innerText ?? "", visible: !!r && r.width > 0 && r.height > 0, clipped: !!cap && cap.scrollWidth > cap.clientWidth + 1 };
      }),
    );
  const layoutWide = { ...(await layout(page, ["#settings", "#frame"])), chips: await chips() };
  await page.setViewportSize({ width: 390, height: 844 });
  await page.waitForTimeout(200);
  const layoutPhone = { ...(await layout(page, ["#settings", "#frame"])), chips: await chips() };
  await page.screenshot({ path: join(a.artifacts, "demo-390.png"), fullPage: true });
  await page.setViewportSize({ width: 1280, height: 1000 });

  // Drop the connection: the client must reconnect and stream on in a new session.
  const before = await page.evaluate(() => window.lipstreamDemo.started.session);
  await page.evaluate(() => window.lipstreamDemo.client.dropConnection());
  await until(page, (s) => window.lipstreamDemo.started.session !== s && window.lipstreamDemo.status === "streaming", before, "a reconnect");
  const afterFrames = await page.evaluate(() => window.lipstreamDemo.frames.length);
  await until(page, (n) => window.lipstreamDemo.frames.length > n + 5, afterFrames, "frames after the reconnect");

  const demo = await page.evaluate(() => {
    const d = window.lipstreamDemo;
    return {
      started: d.started,
      frames: d.frames,
      status: d.status,
      reconnects: d.client.reconnects,
      latencyText: document.getElementById("latency").textContent,
      settingsText: document.getElementById("settings").textContent,
    };
  });
  // The audio the page sent in its first session, as a 16 kHz WAV for the server to analyse.
  const sent = await page.evaluate(() => window.lipstreamDemo.sent.flatMap((c) => Array.from(c)));
  mkdirSync(a.out, { recursive: true }); // a fresh clone has no artifacts/ yet
  writeFileSync(join(a.out, "demo-sent.wav"), Buffer.from(encodeWav(Float32Array.from(sent), 16000)));
  const watch = await watcher.evaluate(() => ({ frames: window.lipstreamDemo.watchFrames }));
  const domChanges = await page.evaluate(() => window.mouthChanges);
  writeResults(a.out, "demo.json", { ...demo, dom, domChanges, watchFrames: watch.frames, before, layoutWide, layoutPhone, log });
} finally {
  await ctx.close();
}
