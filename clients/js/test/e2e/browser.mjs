// Shared by the browser tests: launch Debian's Chromium (never a downloaded browser) with a
// WAV file as its microphone. The scripts here are driven by tests/e2e/ (pytest), which
// starts `lipstream serve`, makes the WAV and checks the results they write.
import { mkdtempSync, mkdirSync, rmSync, writeFileSync } from "node:fs";
import { tmpdir } from "node:os";
import { join } from "node:path";

/** Parsed `--name value` arguments; null when run without them (e.g. by `node --test test/`). */
export function args() {
  const a = process.argv.slice(2);
  if (!a.length) return null;
  const out = {};
  for (let i = 0; i < a.length; i += 2) out[a[i].replace(/^--/, "")] = a[i + 1];
  return out;
}

/**
 * Chromium with `wav` as its microphone: a persistent context whose profile is a fresh
 * directory under `profileParent` (default: the system's temporary directory; the tests
 * pass their artifacts/ directory, inside the clone), removed again by `close()`. Its
 * XDG_CONFIG_HOME, XDG_CACHE_HOME and XDG_RUNTIME_DIR are in the profile too: whatever
 * the profile, Chromium keeps its crash reporter's settings in
 * $XDG_CONFIG_HOME/chromium/Crash Reports, dconf its state in $XDG_CACHE_HOME/dconf
 * (~/.config and ~/.cache by default), and PulseAudio's client makes its runtime
 * directory in $XDG_RUNTIME_DIR (a new /tmp/pulse-* otherwise).
 */
export async function launch(wav, { executablePath = "/usr/bin/chromium", profileParent = tmpdir() } = {}) {
  let chromium;
  try {
    ({ chromium } = await import("playwright-core"));
  } catch {
    throw new Error("playwright-core is not installed: run npm ci --prefix clients/js");
  }
  mkdirSync(profileParent, { recursive: true });
  const userDataDir = mkdtempSync(join(profileParent, "lipstream-chromium-"));
  const remove = () => rmSync(userDataDir, { recursive: true, force: true, maxRetries: 5 });
  let ctx;
  try {
    const xdg = { XDG_CONFIG_HOME: "xdg-config", XDG_CACHE_HOME: "xdg-cache", XDG_RUNTIME_DIR: "xdg-run" };
    const env = { ...process.env };
    for (const [name, dir] of Object.entries(xdg)) {
      env[name] = join(userDataDir, dir);
      mkdirSync(env[name], { mode: 0o700 }); // a runtime directory must be the user's alone
    }
    ctx = await chromium.launchPersistentContext(userDataDir, { ...options(wav, executablePath), env });
  } catch (err) {
    remove();
    throw err;
  }
  const close = ctx.close.bind(ctx);
  ctx.close = async (...a) => {
    try {
      await close(...a);
    } finally {
      remove(); // the browser has exited: nothing writes to its profile any more
    }
  };
  ctx.userDataDir = userDataDir;
  return ctx;
}

function options(wav, executablePath) {
  return {
    executablePath,
    headless: true,
    acceptDownloads: true,
    viewport: { width: 1280, height: 1000 },
    args: [
      "--headless",
      "--no-sandbox",
      "--disable-gpu",
      "--disable-quic",
      "--no-first-run",
      "--disable-background-networking",
      "--disable-component-update",
      "--disable-sync",
      "--use-fake-ui-for-media-stream",
      "--use-fake-device-for-media-stream",
      // %noloop: play the file once, then silence (the trailing-silence check needs it).
      `--use-file-for-fake-audio-capture=${wav}%noloop`,
      "--autoplay-policy=no-user-gesture-required",
      // WebRTC to the service on 127.0.0.1 (its host candidates are loopback only).
      "--allow-loopback-in-peer-connection",
    ],
  };
}

/** Log page errors and console errors; they are collected into the results. */
export function watchPage(page, name, log) {
  page.on("pageerror", (e) => log.push(`${name} pageerror: ${e.message}`));
  page.on("console", (m) => {
    if (m.type() === "error") log.push(`${name} console: ${m.text()}`);
  });
}

/** Poll `fn` in the page until it returns truthy (a hang guard bounds it, not a timing check). */
export async function until(page, fn, arg, what, timeoutMs = 45000) {
  try {
    await page.waitForFunction(fn, arg, { timeout: timeoutMs, polling: 100 });
  } catch (err) {
    throw new Error(`gave up waiting for ${what}: ${err.message.split("\n")[0]}`);
  }
}

export function writeResults(dir, name, obj) {
  mkdirSync(dir, { recursive: true });
  writeFileSync(join(dir, name), JSON.stringify(obj, null, 1));
}

/**
 * What a reader sees of the page's layout: the page's width against the window's (no
 * horizontal scrolling), every row of the given key/value tables as text with whether
 * it is clipped or sticks out of its panel, and any element that sticks out of its panel
 * (text running into the next one).
 */
export async function layout(page, tables) {
  return page.evaluate((sels) => {
    const out = (el) => {
      const s = el.closest("section")?.getBoundingClientRect();
      const r = el.getBoundingClientRect();
      return !!s && r.width > 0 && (r.right > s.right + 1 || r.left < s.left - 1);
    };
    const rows = [];
    for (const sel of sels) {
      for (const tr of document.querySelectorAll(`${sel} tr`)) {
        const cells = [...tr.cells];
        rows.push({
          table: sel,
          text: cells.map((c) => c.innerText),
          clipped: cells.some((c) => c.scrollWidth > c.clientWidth + 1 || out(c)),
        });
      }
    }
    const name = (el) => el.id || `${el.tagName.toLowerCase()}.${el.className}`;
    return {
      width: window.innerWidth,
      scrollWidth: document.documentElement.scrollWidth,
      rows,
      outside: [...document.querySelectorAll("section *")].filter(out).map(name).slice(0, 20),
    };
  }, tables);
}

