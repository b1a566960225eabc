// Runs a lipstream .jsx under a stub of the After Effects scripting objects it uses,
// then prints what it did as JSON: alerts, remap keys {t, v}, hold flags, undo groups.
// usage: node ae_harness.js SCRIPT.jsx SCENARIO   (ok | nocomp | twolayers | noremap)
"use strict";
var fs = require("fs");
var vm = require("vm");

var script = fs.readFileSync(process.argv[2], "utf8");
var scenario = process.argv[3] || "ok";
var SOURCE_FRAME_DURATION = 1 / 25;
var HOLD = 6613;
var log = { alerts: [], keys: [], holds: [], undo: [], remapEnabled: false };

function CompItem() {}
var remap = {
    keys: [],
    get numKeys() { return this.keys.length; },
    removeKey: function (i) { this.keys.splice(i - 1, 1); },
    setValueAtTime: function (t, v) {
        this.keys.push({ t: t, v: v });
        this.keys.sort(function (a, b) { return a.t - b.t; });
    },
    setInterpolationTypeAtKey: function (i, inType, outType) {
        log.holds.push([i, inType === HOLD && outType === HOLD]);
    },
};
var layer = {
    name: "mouth",
    canSetTimeRemapEnabled: scenario !== "noremap",
    source: { frameDuration: SOURCE_FRAME_DURATION },
    set timeRemapEnabled(on) {
        log.remapEnabled = on;
        // After Effects adds keys at the layer's in and out points
        remap.keys = [{ t: 0, v: 0 }, { t: 10, v: 10 }];
    },
    property: function (name) { return name === "ADBE Time Remapping" ? remap : null; },
};
var comp = new CompItem();
comp.frameDuration = 1 / 30;
comp.selectedLayers = scenario === "twolayers" ? [layer, layer] : [layer];

var context = {
    app: {
        project: { activeItem: scenario === "nocomp" ? null : comp },
        beginUndoGroup: function (n) { log.undo.push("begin " + n); },
        endUndoGroup: function () { log.undo.push("end"); },
    },
    CompItem: CompItem,
    KeyframeInterpolationType: { HOLD: HOLD, LINEAR: 6612 },
    alert: function (msg) { log.alerts.push(String(msg)); },
};
vm.runInNewContext(script, context);
log.keys = remap.keys.map(function (k) { return { t: k.t, image: k.v / SOURCE_FRAME_DURATION }; });
process.stdout.write(JSON.stringify(log));
