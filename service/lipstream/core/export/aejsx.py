"""An Adobe After Effects ExtendScript (``.jsx``) that keyframes a mouth layer's time remap.

The Voice Animator paper's plug-in workflow ([VA] in docs/METHOD.md): the animator makes a
layer whose source holds the three key images at source frames 0 (closed),
1 (partly open) and 2 (open) — an image-sequence footage layer or a precomp — selects
it, and runs the script (File › Scripts › Run Script File…).  The script

1. checks that a composition is active and exactly one layer that can be time-remapped
   is selected, and otherwise says in an alert what to select first;
2. enables time remapping and removes the two keys After Effects adds;
3. sets one keyframe per key-image change at comp time ``frame / fps`` (plus the
   layer's ``START`` offset, 0 unless edited) with value ``image × d``, ``d`` the
   source's frame duration (the precomp's or footage's ``frameDuration``; the comp's
   if the source has none — with equal frame rates this is the ``image / comp fps``
   of the plug-in) so that the remapped time lands on that image;
4. makes every keyframe a hold keyframe, all in one undo group.

The script is ES3 (ExtendScript): ``var`` only, no ``let``/``const``, arrow functions,
template literals or trailing commas; strings come from :func:`json.dumps` with
``ensure_ascii``, so no U+2028 breaks a literal.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any, Final

from lipstream.core.export.timeline import Timeline, runs, timeline

TITLE: Final = "lipstream mouth keys"
#: Key images per line of the KEYS array in the script (keeps lines short).
PAIRS_PER_LINE: Final = 12

_TEMPLATE: Final = """\
// lipstream: mouth key images -> After Effects time remap (ExtendScript, ES3).
// Made by `lipstream analyze --format aejsx`.
//
// BEFORE RUNNING: open the composition and select ONE layer whose source holds
// the three key images at source frames 0 (closed), 1 (partly open), 2 (open):
// an image-sequence footage layer or a precomp. Then File > Scripts > Run Script File.
// Keys are placed at comp time START + frame / FPS (edit START to move them).

(function () {{
    var TITLE = {title};
    var SOUND_FILE = {sound};
    var FPS = {fps};
    var START = 0;
    // [frame, key image] at every change of key image
    var KEYS = [
{keys}
    ];
    var HOW_TO = "Select first: open the composition and select the ONE mouth layer " +
        "(a precomp or an image sequence holding the key images at frames " +
        "0 = closed, 1 = partly open, 2 = open), then run this script again.";

    var comp = app.project ? app.project.activeItem : null;
    if (comp === null || !(comp instanceof CompItem)) {{
        alert("No composition is active.\\n\\n" + HOW_TO, TITLE);
        return;
    }}
    if (comp.selectedLayers.length !== 1) {{
        alert(comp.selectedLayers.length + " layers are selected.\\n\\n" + HOW_TO, TITLE);
        return;
    }}
    var layer = comp.selectedLayers[0];
    if (!layer.canSetTimeRemapEnabled) {{
        alert("Layer \\"" + layer.name + "\\" cannot be time-remapped.\\n\\n" + HOW_TO, TITLE);
        return;
    }}
    var src = layer.source;
    var imageDuration = (src && src.frameDuration) ? src.frameDuration : comp.frameDuration;

    app.beginUndoGroup(TITLE);
    layer.timeRemapEnabled = true;
    var remap = layer.property("ADBE Time Remapping");
    while (remap.numKeys > 0) {{
        remap.removeKey(remap.numKeys);
    }}
    var i;
    for (i = 0; i < KEYS.length; i++) {{
        remap.setValueAtTime(START + KEYS[i][0] / FPS, KEYS[i][1] * imageDuration);
    }}
    for (i = 1; i <= remap.numKeys; i++) {{
        remap.setInterpolationTypeAtKey(i, KeyframeInterpolationType.HOLD,
            KeyframeInterpolationType.HOLD);
    }}
    app.endUndoGroup();
    alert(KEYS.length + " hold keyframes set on \\"" + layer.name + "\\" from " +
        SOUND_FILE + ".", TITLE);
}})();
"""


def key_changes(tl: Timeline) -> list[tuple[int, int]]:
    """(frame, key image) at frame 0 and at every frame whose key differs from the last."""
    return [(c.first, int(c.value)) for c in runs([str(k) for k in tl.key_images()])]


def write_aejsx(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """The ExtendScript text."""
    return aejsx(timeline(result), sound_file)


def aejsx(tl: Timeline, sound_file: str | None = None) -> str:
    """:func:`write_aejsx` of a timeline."""
    changes = key_changes(tl)
    rows = [
        ", ".join(f"[{f}, {k}]" for f, k in changes[i : i + PAIRS_PER_LINE])
        for i in range(0, len(changes), PAIRS_PER_LINE)
    ]
    return _TEMPLATE.format(
        title=json.dumps(TITLE),
        sound=json.dumps(sound_file or "the analysed audio"),
        fps=tl.fps,
        keys=",\n".join("        " + r for r in rows),
    )
