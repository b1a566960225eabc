// AudioWorklet processor: collects the input (mixed to mono) into fixed-size chunks and
// posts each to the main thread with the AudioContext frame of its first sample.
//
// Loaded by LipstreamClient with audioWorklet.addModule(new URL("./capture-worklet.js",
// import.meta.url)). Output is silence; the node is connected to the destination only so
// that the graph keeps pulling it.
//
// Messages posted: {samples: Float32Array (transferred), frame: int}. `frame` counts
// samples at the context rate since the context started (the worklet global
// `currentFrame`), so the main thread can stamp audio with the context clock.

class LipstreamCapture extends AudioWorkletProcessor {
  constructor(options) {
    super();
    const n = (options && options.processorOptions && options.processorOptions.chunkFrames) || 1024;
    this.chunkFrames = n;
    this.buf = new Float32Array(n);
    this.fill = 0;
    this.bufFrame = 0;
    this.running = true;
    this.port.onmessage = (e) => {
      if (e.data === "flush") this.flush();
      else if (e.data === "stop") {
        this.flush();
        this.running = false;
      }
    };
  }

  flush() {
    if (this.fill === 0) return;
    const out = this.buf.slice(0, this.fill);
    this.port.postMessage({ samples: out, frame: this.bufFrame }, [out.buffer]);
    this.fill = 0;
  }

  process(inputs) {
    if (!this.running) return false;
    const input = inputs[0];
    if (!input || input.length === 0) return true; // nothing connected (yet)
    const len = input[0].length;
    const chans = input.length;
    for (let i = 0; i < len; i++) {
      let v = 0;
      for (let c = 0; c < chans; c++) v += input[c][i];
      if (this.fill === 0) this.bufFrame = currentFrame + i;
      this.buf[this.fill++] = v / chans;
      if (this.fill === this.chunkFrames) this.flush();
    }
    return true;
  }
}

registerProcessor("lipstream-capture", LipstreamCapture);
