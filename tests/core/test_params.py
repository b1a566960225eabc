"""Bad settings are refused with a message naming the value."""

from __future__ import annotations

import pytest

from lipstream.core.errors import InvalidInput
from lipstream.core.params import Params, make_params, scale_frames
from lipstream.core.session import SessionConfig


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"sample_rate": 11025}, "sample_rate=11025"),
        ({"sample_rate": 16000.0}, "sample_rate=16000.0"),
        ({"fps": 23}, "fps=23"),
        ({"gender": "robot"}, "gender='robot'"),
        ({"filter": "magic"}, "filter='magic'"),
        ({"lookahead_ms": -5}, "lookahead_ms=-5"),
        ({"lookahead_ms": float("nan")}, "lookahead_ms=nan"),
        ({"tau1": 2.0}, "tau1=2.0"),
        ({"smoothing": 4}, "smoothing=4"),
        ({"lpc_order": 2}, "lpc_order=2"),
        ({"power": "loud"}, "power='loud'"),
        ({"bogus": 1}, "bogus"),
    ],
)
def test_bad_settings(kw: dict[str, object], needle: str) -> None:
    with pytest.raises(InvalidInput, match=needle.replace("(", r"\(").replace(".", r"\.")):
        make_params(**kw)


def test_bad_encoding() -> None:
    with pytest.raises(InvalidInput, match="encoding='u8'"):
        SessionConfig(encoding="u8")


def test_telephony_cutoff_follows_nyquist() -> None:
    assert make_params(sample_rate=8000).lpc_cutoff_hz == 4000.0
    assert make_params(sample_rate=48000).lpc_cutoff_hz == 5000.0


def test_lookahead_frames() -> None:
    assert make_params(lookahead_ms=0).lookahead_frames == 0
    assert make_params(lookahead_ms=42, fps=24).lookahead_frames == 1
    assert make_params(lookahead_ms=84, fps=24).lookahead_frames == 2
    assert make_params(lookahead_ms=42, fps=60).lookahead_frames == 2


def test_frame_constants_scale_with_fps() -> None:
    assert scale_frames(5, 24) == 5
    assert scale_frames(5, 60) == 12
    assert scale_frames(9, 30) == 11
    assert scale_frames(1, 12) == 1


def test_paper_profile() -> None:
    p = Params.paper()
    assert (p.power, p.smoothing, p.filter) == ("fixed", 9, "reference")
