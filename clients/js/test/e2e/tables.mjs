// Browser test of the session tables' layout, driven by tests/e2e/test_browser.py:
//
//   node tables.mjs --base http://127.0.0.1:PORT --started started.json --out DIR
//
// Loads the demo page (/) and the director console (/director) at 1280 and 390 px wide,
// fills each page's session table (#settings) with a real `started` message through the
// pages' own ui.js (as they do on `started`), and measures every row: how many lines
// its name takes and whether a cell is clipped. No microphone, no session: the layout
// alone. Writes DIR/tables.json and a screenshot of each page at each width.
import { readFileSync } from "node:fs";
import { join } from "node:path";

import { args, launch, writeResults } from "./browser.mjs";

const a = args();
if (!a) {
  console.log("tables.mjs is driven by tests/e2e/test_browser.py (pytest); nothing to do without --base");
  process.exit(0);
}
const { type, v, ...started } = JSON.parse(readFileSync(a.started, "utf-8"));
const out = {};
const ctx = await launch(join(a.out, "none.wav"), { profileParent: a.artifacts });
try {
  const page = await ctx.newPage();
  for (const [name, path] of [["demo", "/"], ["director", "/director"]]) {
    for (const width of [1280, 390]) {
      await page.setViewportSize({ width, height: 900 });
      await page.goto(`${a.base}${path}`);
      out[`${name}-${width}`] = await page.evaluate(async (settings) => {
        const { kv } = await import("/app/ui.js");
        const table = document.getElementById("settings");
        kv(table, settings);
        // Lines of a cell's text: its line boxes' distinct tops (a row is as tall as its
        // tallest cell, so the cell's own height says nothing of the name in it).
        const lines = (el) => {
          const r = document.createRange();
          r.selectNodeContents(el);
          return new Set([...r.getClientRects()].map((q) => Math.round(q.top))).size;
        };
        return {
          width: window.innerWidth,
          scrollWidth: document.documentElement.scrollWidth,
          rows: [...table.rows].map((tr) => ({
            key: tr.cells[0].innerText,
            keyLines: lines(tr.cells[0]),
            clipped: [...tr.cells].some((c) => c.scrollWidth > c.clientWidth + 1),
          })),
        };
      }, started);
      await page.screenshot({ path: join(a.artifacts, `tables-${name}-${width}.png`), fullPage: true });
    }
  }
} finally {
  await ctx.close();
}
writeResults(a.out, "tables.json", out);
