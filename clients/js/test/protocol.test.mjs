// The client against the golden messages of protocol/examples/ (no browser, no server):
// the start message with tuning, and started/subscribed with their v1 additions
// (tuning, worker), which reach the callbacks and client.started as the server sent them.
import { test } from "node:test";
import assert from "node:assert/strict";
import { readFileSync } from "node:fs";

import { LipstreamClient, LipstreamSubscriber } from "../src/lipstream.js";

const EXAMPLES = new URL("../../../protocol/examples/", import.meta.url);
const text = (name) => readFileSync(new URL(name, EXAMPLES), "utf8");
const golden = (name) => JSON.parse(text(name));

/** Stands in for the browser's WebSocket: records what is sent, opens nothing. */
class FakeWebSocket {
  static CONNECTING = 0;
  static OPEN = 1;
  static last = null;
  constructor(url) {
    this.url = url;
    this.readyState = FakeWebSocket.CONNECTING;
    this.sent = [];
    FakeWebSocket.last = this;
  }
  send(data) {
    this.sent.push(data);
  }
  close() {}
}

function withFakeWebSocket(fn) {
  const saved = globalThis.WebSocket;
  globalThis.WebSocket = FakeWebSocket;
  try {
    return fn();
  } finally {
    globalThis.WebSocket = saved;
  }
}

test("tuning goes out as start.tuning, as in c2s-start-tuning.json", () => {
  const want = golden("c2s-start-tuning.json");
  const client = new LipstreamClient({ sampleRate: 16000, fps: 24, lookaheadMs: null, tuning: want.tuning });
  assert.deepEqual(client._startMessage(), want);
  // No tuning (or an empty one): no field, so that servers from before tuning accept it.
  assert.equal("tuning" in new LipstreamClient({ tuning: {} })._startMessage(), false);
  assert.equal("tuning" in new LipstreamClient()._startMessage(), false);
});

test("started with tuning and worker reaches onStarted and client.started whole", () => {
  for (const name of ["s2c-started.json", "s2c-started-offline.json"]) {
    const want = golden(name);
    assert.ok(Object.keys(want.tuning).length > 0 && Number.isInteger(want.worker), name);
    const seen = [];
    withFakeWebSocket(() => {
      const client = new LipstreamClient({ url: "ws://test/v1/publish", onStarted: (m) => seen.push(m) });
      const sess = client._newSession();
      client._onMessage(sess, text(name));
      assert.deepEqual(client.started, want, name);
      assert.equal(client.started.worker, want.worker, name);
      assert.deepEqual(client.started.tuning, want.tuning, name);
      assert.equal(client.latencyMs, want.latency_ms, name);
      assert.equal(sess.id, want.session, name);
    });
    assert.deepEqual(seen, [want], name);
  }
});

test("the subscriber hands subscribed (worker) and a relayed started (tuning, worker) to its callbacks", () => {
  const subscribed = [];
  const started = [];
  withFakeWebSocket(() => {
    const sub = new LipstreamSubscriber({
      url: "ws://test/v1/subscribe",
      room: "stage-1",
      reconnect: false,
      onSubscribed: (m) => subscribed.push(m),
      onStarted: (m) => started.push(m),
    });
    const ws = FakeWebSocket.last;
    assert.equal(ws.url, "ws://test/v1/subscribe?room=stage-1&format=json");
    ws.onmessage({ data: text("s2c-subscribed.json") });
    ws.onmessage({ data: text("s2c-started.json") });
    assert.equal(sub.latencyMs, golden("s2c-started.json").latency_ms);
  });
  assert.deepEqual(subscribed, [golden("s2c-subscribed.json")]);
  assert.equal(subscribed[0].worker, 1);
  assert.deepEqual(started, [golden("s2c-started.json")]);
  assert.equal(started[0].tuning.smoothing, 5);
});

/** What onMouth gets for one golden server message, on a session whose t0 is 2 s. */
function mouthsOf(name) {
  const seen = [];
  withFakeWebSocket(() => {
    const client = new LipstreamClient({ url: "ws://test/v1/publish", onMouth: (m, t) => seen.push([m, t]) });
    const sess = client._newSession();
    sess.t0 = 2.0;
    client._onMessage(sess, text(name));
  });
  return seen;
}

test("mouths: asked for as in c2s-start-mouths.json, and each frame of s2c-mouths.json reaches onMouth as a mouth", () => {
  const want = golden("c2s-start-mouths.json");
  const opts = { sampleRate: 16000, fps: 24, lookaheadMs: null, outputs: want.outputs, mouths: true };
  assert.deepEqual(new LipstreamClient(opts)._startMessage(), want);
  assert.equal("mouths" in new LipstreamClient()._startMessage(), false); // old servers refuse it
  const batch = golden("s2c-mouths.json");
  const seen = mouthsOf("s2c-mouths.json");
  assert.ok(batch.frames.length >= 2);
  assert.deepEqual(
    seen.map(([m]) => m),
    batch.frames.map((f) => ({ type: "mouth", session: batch.session, ...f })),
  );
  assert.deepEqual(
    seen.map(([, t]) => t.audioTime),
    batch.frames.map((f) => 2.0 + f.sample / 16000),
  );
  // the same frame as a mouth message gives the same callback
  const single = mouthsOf("s2c-mouth.json");
  assert.deepEqual(single[0][0], golden("s2c-mouth.json"));
  assert.deepEqual(single, seen.slice(0, 1));
});
