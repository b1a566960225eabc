// Build step (no bundler): copy the client modules to the service's static directory and
// draw the default mouth images. Its output is committed, so `lipstream serve` serves
// the demo pages without node installed; test/build.test.mjs fails if they drift.
//
//   node clients/js/tools/build.mjs          (or: npm run build --prefix clients/js)
import { mkdirSync, readdirSync, readFileSync, writeFileSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

import { faceSvg, mouthImages } from "./mouths.mjs";

const here = dirname(fileURLToPath(import.meta.url));
export const SRC = join(here, "..", "src");
export const STATIC = join(here, "..", "..", "..", "service", "lipstream", "static");
export const JS_OUT = join(STATIC, "js", "lipstream");
export const IMG_OUT = join(STATIC, "img");

const BANNER = "// Copied from clients/js/src by clients/js/tools/build.mjs: edit the source, not this copy.\n";

/** Every output file of the build: path → contents. */
export function outputs() {
  const files = new Map();
  for (const name of readdirSync(SRC).filter((n) => n.endsWith(".js")).sort()) {
    files.set(join(JS_OUT, name), BANNER + readFileSync(join(SRC, name), "utf8"));
  }
  for (const [name, svg] of Object.entries(mouthImages())) files.set(join(IMG_OUT, "mouth", `${name}.svg`), svg);
  files.set(join(IMG_OUT, "face.svg"), faceSvg());
  return files;
}

if (process.argv[1] === fileURLToPath(import.meta.url)) {
  for (const [path, text] of outputs()) {
    mkdirSync(dirname(path), { recursive: true });
    writeFileSync(path, text);
    console.log(path);
  }
}
