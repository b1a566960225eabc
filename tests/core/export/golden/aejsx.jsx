// lipstream: mouth key images -> After Effects time remap (ExtendScript, ES3).
// Made by `lipstream analyze --format aejsx`.
//
// BEFORE RUNNING: open the composition and select ONE layer whose source holds
// the three key images at source frames 0 (closed), 1 (partly open), 2 (open):
// an image-sequence footage layer or a precomp. Then File > Scripts > Run Script File.
// Keys are placed at comp time START + frame / FPS (edit START to move them).

(function () {
    var TITLE = "lipstream mouth keys";
    var SOUND_FILE = "/audio/hello.wav";
    var FPS = 24;
    var START = 0;
    // [frame, key image] at every change of key image
    var KEYS = [
        [0, 2], [3, 0], [8, 1], [13, 2], [15, 0], [17, 2], [19, 0]
    ];
    var HOW_TO = "Select first: open the composition and select the ONE mouth layer " +
        "(a precomp or an image sequence holding the key images at frames " +
        "0 = closed, 1 = partly open, 2 = open), then run this script again.";

    var comp = app.project ? app.project.activeItem : null;
    if (comp === null || !(comp instanceof CompItem)) {
        alert("No composition is active.\n\n" + HOW_TO, TITLE);
        return;
    }
    if (comp.selectedLayers.length !== 1) {
        alert(comp.selectedLayers.length + " layers are selected.\n\n" + HOW_TO, TITLE);
        return;
    }
    var layer = comp.selectedLayers[0];
    if (!layer.canSetTimeRemapEnabled) {
        alert("Layer \"" + layer.name + "\" cannot be time-remapped.\n\n" + HOW_TO, TITLE);
        return;
    }
    var src = layer.source;
    var imageDuration = (src && src.frameDuration) ? src.frameDuration : comp.frameDuration;

    app.beginUndoGroup(TITLE);
    layer.timeRemapEnabled = true;
    var remap = layer.property("ADBE Time Remapping");
    while (remap.numKeys > 0) {
        remap.removeKey(remap.numKeys);
    }
    var i;
    for (i = 0; i < KEYS.length; i++) {
        remap.setValueAtTime(START + KEYS[i][0] / FPS, KEYS[i][1] * imageDuration);
    }
    for (i = 1; i <= remap.numKeys; i++) {
        remap.setInterpolationTypeAtKey(i, KeyframeInterpolationType.HOLD,
            KeyframeInterpolationType.HOLD);
    }
    app.endUndoGroup();
    alert(KEYS.length + " hold keyframes set on \"" + layer.name + "\" from " +
        SOUND_FILE + ".", TITLE);
})();
