"""One settings type for a stream: every door (a ``start`` message, ``/v1/analyze``'s
query, ``/v1/whip``'s query, ``lipstream analyze`` and ``lipstream stream``) reads the
same :class:`~lipstream.core.settings.StreamSettings`, names each of its fields, and
refuses a bad value with the same words."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
from dataclasses import fields
from urllib.parse import urlencode

import pytest

from lipstream.analyze_cmd import settings_from_args
from lipstream.cli import build_parser
from lipstream.core import kernels, labial
from lipstream.core.errors import InvalidInput
from lipstream.core.labial import CompiledLabialStage
from lipstream.core.params import DEFAULT_LOOKAHEAD_MS, OFFLINE, lookahead_reach
from lipstream.core.protocol import START_FIELDS, TUNING_FIELDS, Start, decode_client
from lipstream.core.settings import SETTINGS_FIELDS, StreamSettings
from lipstream.core.streaming import LimitedFilter
from lipstream.core.visemes import VisemeStage
from lipstream.server import http, whip

#: One value per field, none of them the default.
CHOSEN = StreamSettings(
    fps=30,
    gender="female",
    filter="offline",
    lookahead_ms=84.0,
    outputs=("key", "viseme"),
    tuning={"tau1": 0.02, "smoothing": 9, "quantiser": "level"},
)
SCALARS = [f for f in SETTINGS_FIELDS if f not in ("outputs", "tuning")]


def _subparser(name: str) -> argparse.ArgumentParser:
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    parser: argparse.ArgumentParser = sub.choices[name]
    return parser


def _options(name: str) -> set[str]:
    return {s for a in _subparser(name)._actions for s in a.option_strings}


def _cli(command: str, settings: StreamSettings) -> list[str]:
    argv = [command, "a.wav"]
    for k in SCALARS:
        if getattr(settings, k) is not None:
            argv += [f"--{k.replace('_', '-')}", str(getattr(settings, k))]
    argv += ["--outputs", ",".join(settings.outputs)]
    for k, v in settings.tuning.items():
        argv += ["--set", f"{k}={v if isinstance(v, str) else json.dumps(v)}"]
    return argv


def _through_each_door(settings: StreamSettings) -> dict[str, StreamSettings | str]:
    """``settings`` sent through every door, as each reads it (or, for an option with
    choices, argparse's refusal)."""
    wire = json.dumps(Start(16000, settings=settings).to_dict())
    query = urlencode(settings.to_query())
    whip_start = decode_client(whip.parse_query(query).start)
    assert isinstance(whip_start, Start)
    got: dict[str, StreamSettings | str] = {
        "start": decode_client(wire).settings,  # type: ignore[union-attr]
        "/v1/analyze": http.parse_analyze_query(query).settings,
        "/v1/whip": whip_start.settings,
    }
    for command in ("analyze", "stream"):
        argv = _cli(command, settings)
        if command == "stream":
            argv = [*argv, "--url", "ws://127.0.0.1:1"]
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                args = build_parser().parse_args(argv)
        except SystemExit:
            got[f"lipstream {command}"] = err.getvalue()
            continue
        got[f"lipstream {command}"] = settings_from_args(args)
    return got


def test_every_field_is_a_start_field_a_query_parameter_and_an_option() -> None:
    assert [f.name for f in fields(StreamSettings)] == list(SETTINGS_FIELDS)
    analyze_query = set(http._ANALYZE_KNOWN)
    whip_query = set(whip.QUERY_PARAMS)
    for name in SETTINGS_FIELDS:
        assert name in START_FIELDS, name
        if name == "tuning":  # a query parameter per name; --set NAME=VALUE
            assert set(TUNING_FIELDS) <= analyze_query and set(TUNING_FIELDS) <= whip_query
            assert {"--set"} <= _options("analyze") and {"--set"} <= _options("stream")
            continue
        assert name in analyze_query and name in whip_query, name
        flag = f"--{name.replace('_', '-')}"
        assert flag in _options("analyze") and flag in _options("stream"), flag


def test_every_door_reads_the_same_settings() -> None:
    for door, got in _through_each_door(CHOSEN).items():
        assert got == CHOSEN, door
    for door, got in _through_each_door(StreamSettings()).items():
        assert got == StreamSettings(), door


@pytest.mark.parametrize(
    ("bad", "says"),
    [
        ({"fps": 7}, "fps=7 not in"),
        ({"gender": "robot"}, "gender='robot' not in"),
        ({"filter": "magic"}, "filter='magic' not in"),
        ({"lookahead_ms": 2000.0}, "lookahead_ms=2000.0 must be a number in 0..1000"),
        ({"tuning": {"tau1": 7}}, "tau1=7 must be a number in 0..1"),
    ],
)
def test_a_bad_value_is_named_alike_through_each_door(bad: dict[str, object], says: str) -> None:
    settings = StreamSettings(**bad)  # type: ignore[arg-type]
    for door, got in _through_each_door(settings).items():
        if isinstance(got, str):  # --gender and --filter have choices: argparse names it
            (value,) = (str(v) for v in bad.values())
            assert door.startswith("lipstream") and f"invalid choice: {value!r}" in got, got
            continue
        assert got == settings, door
        with pytest.raises(InvalidInput, match=says.replace("(", r"\(")):
            got.check()


def test_unknown_outputs_are_refused_by_the_type_itself() -> None:
    with pytest.raises(InvalidInput, match="outputs='teeth' not in"):
        StreamSettings(outputs=("key", "teeth"))
    with pytest.raises(InvalidInput, match="outputs='teeth' not in"):
        http.parse_analyze_query("outputs=key,teeth")


def test_lookahead_has_one_meaning_per_value() -> None:
    """``None`` is "the default" in the settings (the wire's ``null``, echoed so); the
    engine's Params hold the number of ms it stands for; offline is said by ``filter``."""
    assert StreamSettings().lookahead_ms is None
    assert StreamSettings().params(16000).lookahead_ms == DEFAULT_LOOKAHEAD_MS
    assert StreamSettings(lookahead_ms=0).params(16000).lookahead_ms == 0.0
    assert StreamSettings(filter="offline").params(16000).lookahead_ms == DEFAULT_LOOKAHEAD_MS
    assert Start(16000).to_dict()["lookahead_ms"] is None


def test_the_engine_spells_offline_one_way() -> None:
    """Inside the engine a look-ahead is a number of frames or ``OFFLINE``: ``Params``
    gives the stream's, no stage takes ``None`` for either, and the compiled filter's
    ``-1`` is a named constant."""
    assert StreamSettings().params(16000).lookahead == 1
    assert StreamSettings(lookahead_ms=0).params(16000).lookahead == 0
    assert StreamSettings(filter="offline").params(16000).lookahead is OFFLINE
    assert StreamSettings(filter="reference").params(16000).lookahead == 1
    p = StreamSettings().params(16000)
    for bad in (None, -1, 1.0, True):
        with pytest.raises(ValueError, match="lookahead="):
            LimitedFilter(p, bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="lookahead="):
            VisemeStage(p, bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="lookahead="):
            CompiledLabialStage(labial.default_model(), bad, 24)  # type: ignore[arg-type]
    assert lookahead_reach(1, OFFLINE) == 1 and lookahead_reach(3, 2) == 2
    assert kernels.LOOKAHEAD_OFFLINE == -1
