"""FrameTrack: frames kept in arrays give back the very frames (and JSON dicts) put in."""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core import sets
from lipstream.core.analyze import analyze_samples
from lipstream.core.frames import Frame, FrameTrack


@pytest.mark.parametrize(
    ("filt", "outputs"),
    [
        ("streaming", frozenset({"viseme"})),
        ("streaming", frozenset({"viseme", "mouth_form"})),
        ("reference", frozenset({"viseme", "mouth_form"})),
        ("eq2", None),
    ],
)
def test_a_track_gives_back_the_engines_frames(
    natural_speech: tuple[np.ndarray, int], filt: str, outputs: frozenset[str] | None
) -> None:
    x, sr = natural_speech
    kept = frozenset() if outputs is None else outputs
    frames = analyze_samples(x, sr, filter=filt, outputs=kept).frames
    assert len(frames) > 20
    track = FrameTrack(sets.VISEMES)
    track.extend(frames[:7])
    track.extend(frames[7:])
    assert len(track) == len(frames)
    assert list(track) == list(frames)
    assert track[-1] == frames[-1] and track[3:9] == list(frames[3:9])
    assert track.dicts(5, 40) == [f.to_dict() for f in frames[5:40]]
    assert track.dicts(len(frames) - 3, len(frames) + 100) == [f.to_dict() for f in frames[-3:]]
    with pytest.raises(IndexError):
        track[len(frames)]


def test_a_track_refuses_fields_it_would_lose() -> None:
    track = FrameTrack(sets.VISEMES)
    with pytest.raises(ValueError, match="oculus"):
        track.extend([Frame(0, 0, 0.0, 1, 0.5, {"viseme": "spread", "oculus": {}})])
    track.extend([Frame(0, 0, 0.0, 1, 0.5, {"viseme": None})])
    with pytest.raises(ValueError, match="every frame of a FrameTrack has the fields"):
        track.extend([Frame(1, 666, 1 / 24, 0, 0.0, {})])
    with pytest.raises(ValueError, match="every frame of a FrameTrack has the fields"):
        track.extend([Frame(1, 666, 1 / 24, 0, 0.0, {"viseme": None, "mouth_form": 0.5})])
    assert track[0].extra == {"viseme": None}
    forms = FrameTrack(sets.VISEMES)
    forms.extend([Frame(0, 0, 0.0, 1, 0.5, {"viseme": "rounded", "mouth_form": -0.6123})])
    assert forms[0].extra == {"viseme": "rounded", "mouth_form": -0.6123}
