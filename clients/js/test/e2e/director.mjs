// Browser test of the director console (/director), driven by tests/e2e/test_browser.py:
//
//   node director.mjs --base http://127.0.0.1:PORT --wav speech.wav --out DIR --artifacts DIR
//
// Loads the WAV, plays it (streamed, played back delayed), changes gender, fps, τ1 and
// smoothing while it plays (recording each session's `started`), checks the plot has drawn,
// waits for the end, then clicks every export button and saves what downloads. Writes
// DIR/director.json; pytest parses the files and asserts.
import { join } from "node:path";

import { args, launch, until, watchPage, writeResults } from "./browser.mjs";

const a = args();
if (!a) {
  console.log("director.mjs is driven by tests/e2e/test_browser.py (pytest); nothing to do without --base");
  process.exit(0);
}
const log = [];

/** Set a control and fire its change event in one step inside the page, so that no
 * `started` (which shows the session's settings in the controls) can land in between. */
async function setControl(page, id, value) {
  await page.evaluate(([i, v]) => {
    const el = document.getElementById(i);
    el.value = v;
    el.dispatchEvent(new Event("change"));
  }, [id, value]);
}
const ctx = await launch(a.wav);
try {
  const page = await ctx.newPage();
  watchPage(page, "director", log);
  await page.goto(`${a.base}/director`);
  await page.setInputFiles("#file", a.wav);
  await until(page, () => !document.getElementById("play").disabled, null, "the file to load");
  await page.click("#play");
  await until(page, () => window.lipstreamDirector.frames.length >= 40, null, "40 frames");

  // Settings applied to the running stream (each restarts the session).
  await page.selectOption("#gender", "female");
  await until(page, () => window.lipstreamDirector.started.gender === "female", null, "a session with gender=female");
  await page.selectOption("#fps", "30");
  await until(page, () => window.lipstreamDirector.started.fps === 30, null, "a session with fps=30");
  const fps30Start = await page.evaluate(() => window.lipstreamDirector.frames.length);
  await until(page, (n) => window.lipstreamDirector.frames.length > n + 10, fps30Start, "frames at 30 fps");
  const startedLog = [await page.evaluate(() => window.lipstreamDirector.started)];
  // τ1, then smoothing: each restarts the session with start.tuning, echoed in started.tuning.
  await setControl(page, "tau1", "0.03");
  await until(page, () => window.lipstreamDirector.started.tuning?.tau1 === 0.03, null, "a session with tuning.tau1=0.03");
  startedLog.push(await page.evaluate(() => window.lipstreamDirector.started));
  // (The file plays in real time, so the steps do not wait longer than they must.)
  await setControl(page, "smoothing", "9");
  await until(page, () => window.lipstreamDirector.started.tuning?.smoothing === 9, null, "a session with tuning.smoothing=9");
  startedLog.push(await page.evaluate(() => window.lipstreamDirector.started));
  const n = await page.evaluate(() => window.lipstreamDirector.frames.length);
  await until(page, (k) => window.lipstreamDirector.frames.length > k + 10, n, "frames with smoothing=9");
  // A value the engine refuses: the page shows the refusal and goes back to the last accepted values.
  await setControl(page, "smoothing", "4");
  await until(page, () => !!window.lipstreamDirector.tuningError, null, "the refusal of smoothing=4");
  await until(page, () => window.lipstreamDirector.status === "streaming" && document.getElementById("smoothing").value === "9", null, "streaming again with smoothing=9");
  startedLog.push(await page.evaluate(() => window.lipstreamDirector.started));

  // The plot has drawn: count lip-height-coloured pixels in the canvas.
  const plot = await page.evaluate(() => {
    const c = document.getElementById("plot");
    const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    let lip = 0;
    let wave = 0;
    let keyOpen = 0;
    for (let i = 0; i < d.length; i += 4) {
      const [r, g, b] = [d[i], d[i + 1], d[i + 2]];
      if (Math.abs(r - 0xb8) < 12 && Math.abs(g - 0x47) < 12 && Math.abs(b - 0x4f) < 12) lip++;
      if (Math.abs(r - 0x4a) < 12 && Math.abs(g - 0x6d) < 12 && Math.abs(b - 0x7c) < 12) wave++;
      if (Math.abs(r - 0xc2) < 6 && Math.abs(g - 0x41) < 6 && Math.abs(b - 0x3b) < 6) keyOpen++;
    }
    return { lip, wave, keyOpen, width: c.width, height: c.height };
  });
  await page.screenshot({ path: join(a.artifacts, "director-playing.png"), fullPage: true });

  await until(page, () => !!window.lipstreamDirector.fileEnded, null, "the end of the file", 60000);

  // Every export button: a download (saved) or the server's refusal (recorded).
  const exports = [];
  for (const format of ["json", "rhubarb-tsv", "rhubarb-json", "rhubarb-xml", "moho", "aejsx", "csv"]) {
    const n = await page.evaluate(() => window.lipstreamDirector.exports.length);
    const download = page.waitForEvent("download", { timeout: 30000 }).catch(() => null);
    await page.click(`#export-${format}`);
    await until(page, (k) => window.lipstreamDirector.exports.length > k && window.lipstreamDirector.exports[k].status !== null, n, `the ${format} export`);
    const entry = await page.evaluate((k) => window.lipstreamDirector.exports[k], n);
    if (entry.status === 200) {
      const d = await download;
      const path = join(a.artifacts, "exports", d.suggestedFilename());
      await d.saveAs(path);
      exports.push({ ...entry, path, filename: d.suggestedFilename() });
    } else {
      exports.push(entry);
    }
  }
  await page.screenshot({ path: join(a.artifacts, "director-done.png"), fullPage: true });

  const d = await page.evaluate(() => {
    const s = window.lipstreamDirector;
    return {
      started: s.started,
      sessions: s.sessions,
      restarts: s.restarts,
      tuningSupported: s.tuningSupported,
      tuningError: s.tuningError ?? null,
      controls: Object.fromEntries(["tau1", "tau2", "alpha", "smoothing"].map((k) => [k, document.getElementById(k).value])),
      fileEnded: s.fileEnded,
      frames: s.frames.map((f) => ({ t: f.t, dur: f.dur, key: f.key, lip: f.lip, session: f.raw.session })),
      tuningNote: document.getElementById("tuning-note").textContent,
    };
  });
  writeResults(a.out, "director.json", { ...d, startedLog, plot, exports, log });
} finally {
  await ctx.close();
}
