// Browser test of the director console (/director), driven by tests/e2e/test_browser.py:
//
//   node director.mjs --base http://127.0.0.1:PORT --wav speech.wav --out DIR --artifacts DIR
//
// Loads the WAV, plays it (streamed, played back delayed), changes gender, fps, τ1 and
// smoothing while it plays (recording each session's `started`), has a value refused,
// checks the plot and the layout at 1280 and 390 px, types a setting and clicks Stop,
// plays the file a second time on the same page (the plot then shows two sessions), then
// clicks every export button and saves what downloads, and records a microphone take and
// exports it. Writes DIR/director.json and screenshots; pytest parses the files and asserts.
import { join } from "node:path";

import { args, launch, layout, until, watchPage, writeResults } from "./browser.mjs";

const a = args();
if (!a) {
  console.log("director.mjs is driven by tests/e2e/test_browser.py (pytest); nothing to do without --base");
  process.exit(0);
}
const log = [];
const shot = (page, name) => page.screenshot({ path: join(a.artifacts, name), fullPage: true });

/** Set a control and fire its change event in one step inside the page, so that no
 * `started` (which shows the session's settings in the controls) can land in between. */
async function setControl(page, id, value) {
  await page.evaluate(([i, v]) => {
    const el = document.getElementById(i);
    el.value = v;
    el.dispatchEvent(new Event("change"));
  }, [id, value]);
}

/** The plot as drawn in one animation frame: pixel counts by colour, the lip-height
 * pixels of each canvas column inside the lip lane, and the page's own account of what
 * it drew (view, lanes, one trace per session). */
function readPlot(page) {
  return page.evaluate(
    () =>
      new Promise((resolve) =>
        // Runs after the page's own frame callback (registered earlier), in the same frame.
        requestAnimationFrame(() => {
          const c = document.getElementById("plot");
          const d = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
          const p = window.lipstreamDirector.plot;
          const dpr = c.width / p.width;
          const [la, lb] = p.lanes.lip.map((v) => Math.round(v * dpr));
          let lip = 0;
          let wave = 0;
          let keyOpen = 0;
          const lipCols = new Array(c.width).fill(0);
          const near = (i, rgb, tol) => Math.abs(d[i] - rgb[0]) < tol && Math.abs(d[i + 1] - rgb[1]) < tol && Math.abs(d[i + 2] - rgb[2]) < tol;
          for (let i = 0; i < d.length; i += 4) {
            const row = Math.floor(i / 4 / c.width);
            if (near(i, [0xb8, 0x47, 0x4f], 12)) {
              lip++;
              if (row > la && row < lb) lipCols[(i / 4) % c.width]++;
            }
            if (near(i, [0x4a, 0x6d, 0x7c], 12)) wave++;
            if (near(i, [0xc2, 0x41, 0x3b], 6)) keyOpen++;
          }
          const traces = p.traces.map((t) => ({
            session: t.session,
            n: t.points.length,
            x0: t.points[0][0] * dpr,
            x1: t.points[t.points.length - 1][0] * dpr,
            increasing: t.points.every((q, k) => k === 0 || q[0] > t.points[k - 1][0]),
          }));
          resolve({ lip, wave, keyOpen, lipCols, traces, width: c.width, height: c.height, dpr, cssWidth: c.clientWidth, cssHeight: c.clientHeight, windowS: p.windowS });
        }),
      ),
  );
}

const text = (page, id) => page.evaluate((i) => document.getElementById(i)?.innerText ?? null, id);

const ctx = await launch(a.wav, { profileParent: a.artifacts });
try {
  const page = await ctx.newPage();
  watchPage(page, "director", log);
  await page.goto(`${a.base}/director`);
  // An export before anything is loaded only explains itself (a disabled button: no event).
  await page.evaluate(() => document.getElementById("export-json").click());
  const exportHintBefore = await text(page, "export");
  await page.setInputFiles("#file", a.wav);
  await until(page, () => !document.getElementById("play").disabled, null, "the file to load");
  await page.click("#play");
  await until(page, () => window.lipstreamDirector.frames.length >= 40, null, "40 frames");
  const exportHintPlaying = await text(page, "export");
  // A session is on: its settings (the long `tuning` among them) are in the table.
  const layoutPlaying = await layout(page, ["#settings"]);
  await shot(page, "director-1280-playing.png");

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
  const statusAfterRefusal = await text(page, "status");
  await shot(page, "director-refused.png");

  const plot = await readPlot(page);
  const layoutWide = await layout(page, ["#settings"]);
  await shot(page, "director-playing.png");

  // A phone-width screen: nothing wider than the screen, the plot drawn at its real size.
  await page.setViewportSize({ width: 390, height: 844 });
  await page.waitForTimeout(300); // a few frames at the new size (the plot follows its box)
  const layoutPhone = await layout(page, ["#settings"]);
  const plotPhone = await readPlot(page);
  await shot(page, "director-390.png");
  await page.locator("#source").screenshot({ path: join(a.artifacts, "director-390-plot.png") });
  await page.setViewportSize({ width: 1280, height: 1000 });

  // Type a setting (not yet committed), then click Stop: the running session stops.
  const beforeStop = await page.evaluate(() => ({ sessions: window.lipstreamDirector.sessions, session: window.lipstreamDirector.started.session }));
  await page.fill("#tau1", "0.04");
  await page.click("#stop");
  await until(page, () => /done/.test(window.lipstreamDirector.status), null, "the end of the stopped session");
  await page.waitForTimeout(300); // a late `started` of a session begun by the click would show by now
  const afterStop = await page.evaluate(() => ({
    sessions: window.lipstreamDirector.sessions,
    session: window.lipstreamDirector.started.session,
    status: window.lipstreamDirector.status,
    ended: window.lipstreamDirector.lastEnded,
    tau1: document.getElementById("tau1").value,
  }));
  const plotStopped = await readPlot(page);
  await shot(page, "director-stopped.png");

  // A second stream on the same page: its trace starts afresh, nothing joins it to the first.
  await page.click("#play");
  await until(page, (s) => window.lipstreamDirector.started?.session !== s && window.lipstreamDirector.status === "streaming", afterStop.session, "a second session");
  const second = await page.evaluate(() => window.lipstreamDirector.started);
  await until(page, (s) => window.lipstreamDirector.frames.filter((f) => f.session === s).length >= 10, second.session, "10 frames of the second session");
  const plotTwo = await readPlot(page);
  await shot(page, "director-two-sessions.png");
  await page.click("#stop");
  await until(page, () => /done/.test(window.lipstreamDirector.status), null, "the end of the second session");
  await until(page, () => !!window.lipstreamDirector.fileEnded, null, "the file's ended");

  // Every export button: a download (saved) and its status.
  const exports = [];
  const exportAll = async (formats) => {
    for (const format of formats) {
      const k = await page.evaluate(() => window.lipstreamDirector.exports.length);
      const download = page.waitForEvent("download", { timeout: 30000 }).catch(() => null);
      await page.click(`#export-${format}`);
      await until(page, (j) => window.lipstreamDirector.exports.length > j && window.lipstreamDirector.exports[j].status !== null, k, `the ${format} export`);
      const entry = await page.evaluate((j) => window.lipstreamDirector.exports[j], k);
      const d = entry.status === 200 ? await download : null;
      if (d) {
        const path = join(a.artifacts, "exports", d.suggestedFilename());
        await d.saveAs(path);
        exports.push({ ...entry, path, downloaded: d.suggestedFilename() });
      } else {
        exports.push(entry);
      }
    }
  };
  await exportAll(["json", "rhubarb-tsv", "rhubarb-json", "rhubarb-xml", "moho", "aejsx", "csv"]);
  await shot(page, "director-done.png");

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
      frames: s.frames.map((f) => ({ t: f.t, dur: f.dur, key: f.key, lip: f.lip, session: f.session })),
      tuningNote: document.getElementById("tuning-note").textContent,
      legend: [...document.querySelectorAll("#legend .item")].map((e) => ({ group: e.dataset.group, text: e.innerText, colour: getComputedStyle(e.firstChild).backgroundColor })),
    };
  });

  // A microphone take: exported under its own name, not the last file's.
  await page.click("#mic");
  await until(page, () => window.lipstreamDirector.status === "streaming" && window.lipstreamDirector.source === "mic", null, "the microphone session");
  const mic = await page.evaluate(() => window.lipstreamDirector.started.session);
  await until(page, (s) => window.lipstreamDirector.frames.filter((f) => f.session === s).length >= 24, mic, "24 microphone frames");
  await page.click("#stop");
  await until(page, () => /done/.test(window.lipstreamDirector.status), null, "the end of the microphone session");
  const micHint = await text(page, "export-source");
  const fileExports = exports.length;
  await exportAll(["csv"]);
  const micExport = exports.splice(fileExports)[0];
  await shot(page, "director-mic-take.png");

  writeResults(a.out, "director.json", {
    ...d,
    startedLog,
    plot,
    plotPhone,
    plotStopped,
    plotTwo,
    second,
    beforeStop,
    afterStop,
    statusAfterRefusal,
    layoutPlaying,
    layoutWide,
    layoutPhone,
    exportHintBefore,
    exportHintPlaying,
    exports,
    micExport,
    micHint,
    log,
  });
} finally {
  await ctx.close();
}
