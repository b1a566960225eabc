// The committed copies under service/lipstream/static/ match what tools/build.mjs makes.
import { test } from "node:test";
import assert from "node:assert/strict";
import { existsSync, readFileSync } from "node:fs";

import { outputs } from "../tools/build.mjs";

test("static copies of the client and the default drawings are up to date (run tools/build.mjs)", () => {
  for (const [path, text] of outputs()) {
    assert.ok(existsSync(path), `${path} missing: run node clients/js/tools/build.mjs`);
    assert.equal(readFileSync(path, "utf8"), text, `${path} is stale: run node clients/js/tools/build.mjs`);
  }
});
