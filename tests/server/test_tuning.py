"""Engine settings at start (``start.tuning``, ``/v1/analyze?tau1=``, ``--set``) and the
``worker`` field: each path gives exactly what ``lipstream analyze --set`` gives."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path
from typing import Any

import pytest
import srvutil
from srvutil import ahttp, open_publisher, speechlike, until_closed, wav_bytes, ws_url
from websockets.asyncio.client import connect

from lipstream import client
from lipstream.core.analyze import analyze_samples
from lipstream.core.params import Params
from lipstream.core.protocol import TUNING_FIELDS
from lipstream.server.app import App

TUNED: dict[str, Any] = {"tau1": 0.05, "smoothing": 9, "alpha": 0.3, "quantiser": "level"}


def test_tuning_fields_are_params_minus_the_start_fields() -> None:
    names = {"sample_rate", "fps", "gender", "filter", "lookahead_ms"}
    assert set(TUNING_FIELDS) == set(Params().as_dict()) - names
    assert {"tau1", "tau2", "alpha", "decay", "smoothing", "quantiser"} <= set(TUNING_FIELDS)


async def test_tuned_stream_equals_tuned_analyze_and_started_echoes_it(app: App) -> None:
    x = speechlike(seconds=2.0)
    r = await client.stream_samples(ws_url(app), x, 16000, tuning=TUNED, chunk_samples=777)
    ref = analyze_samples(x, 16000, **TUNED)
    assert r.analyze_json() == ref.to_json()
    # Every tuning field, with its effective value (defaults included).
    assert r.started.tuning == {k: getattr(ref.params, k) for k in TUNING_FIELDS}
    assert r.started.tuning is not None and r.started.tuning["tau1"] == 0.05
    # The settings matter: the untuned stream differs, and so does its echo.
    plain = await client.stream_samples(ws_url(app), x, 16000)
    assert plain.started.tuning is not None and plain.started.tuning["smoothing"] == 5
    assert [m.frame_dict() for m in plain.frames] != [m.frame_dict() for m in r.frames]
    # Smoothing reaches further, so the announced latency grows with it.
    assert r.started.latency_samples is not None and plain.started.latency_samples is not None
    assert r.started.latency_samples > plain.started.latency_samples


async def test_started_and_subscribed_name_the_worker(app: App) -> None:
    async with connect(ws_url(app, "/v1/subscribe?room=t&format=json")) as sub:
        subscribed = json.loads(await sub.recv())
        assert subscribed["type"] == "subscribed" and subscribed["worker"] == 0
        ws = await open_publisher(app)
        await ws.send('{"type":"end"}')
        await until_closed(ws)
    r = await client.stream_samples(ws_url(app), speechlike(seconds=0.2), 16000)
    assert r.started.worker == 0


async def test_bad_tuning_closes_cleanly_and_names_the_value(app: App) -> None:
    for tuning, needle in [
        ({"smoothing": 4}, "smoothing=4"),
        ({"tau9": 0.1}, "'tau9'"),
        ({"lookahead_ms": 10}, "'lookahead_ms'"),
    ]:
        async with connect(ws_url(app, "/v1/publish")) as ws:
            await ws.send(
                json.dumps({"type": "start", "v": 1, "sample_rate": 16000, "tuning": tuning})
            )
            got, code = await until_closed(ws)
        err = json.loads(got[-1])
        assert (err["code"], code) == ("bad_settings", 4422) and needle in err["message"], err


async def test_analyze_query_takes_tuning_and_outputs(app: App) -> None:
    x = speechlike(seconds=1.5)
    q = "tau1=0.05&smoothing=9&alpha=0.3&quantiser=level&closure_detect=false&outputs=key,viseme"
    status, body, _ = await ahttp(app, f"/v1/analyze?{q}", method="POST", body=wav_bytes(x, 16000))
    assert status == 200, body
    ref = analyze_samples(x / 32768.0, 16000, closure_detect=False, **TUNED).to_json()
    got = json.loads(body)
    assert [f["key"] for f in got["frames"]] == [f["key"] for f in ref["frames"]]
    assert set(got["frames"][0]) == {"frame", "time", "sample", "key", "viseme"}
    assert {k: v for k, v in got.items() if k != "frames"} == {
        k: v for k, v in ref.items() if k != "frames"
    }


@pytest.mark.parametrize(
    ("query", "needle"),
    [
        ("smoothing=4", "smoothing=4"),
        ("tau1=high", "tau1='high'"),
        ("closure_detect=maybe", "closure_detect='maybe'"),
        ("outputs=key,teeth", "teeth"),
        ("tau9=1", "tau9"),
    ],
)
async def test_analyze_query_refusals_name_the_tuning_value(
    app: App, query: str, needle: str
) -> None:
    good = wav_bytes(speechlike(seconds=0.2), 16000)
    status, text, _ = await ahttp(app, f"/v1/analyze?{query}", method="POST", body=good)
    err = json.loads(text)["error"]
    assert status == 400 and err["code"] == "bad_settings" and needle in err["message"], err


async def run_cli(*args: str) -> tuple[int, bytes, bytes]:
    code, out, err = await srvutil.run_cli(
        *args, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    assert out is not None and err is not None
    return code, out, err


async def test_stream_set_equals_analyze_set_and_http(app: App, tmp_path: Path) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=1.0), 16000))
    sets = ["--set", "tau1=0.05", "--set", "smoothing=9", "--set", "quantiser=level"]
    code, streamed, err = await run_cli("stream", str(wav), "--url", ws_url(app), *sets)
    assert code == 0, err
    code, analyzed, err = await run_cli("analyze", str(wav), *sets)
    assert code == 0, err
    assert streamed == analyzed
    status, body, _ = await ahttp(
        app,
        "/v1/analyze?tau1=0.05&smoothing=9&quantiser=level",
        method="POST",
        body=wav.read_bytes(),
    )
    assert status == 200 and body == analyzed
    untuned = (await run_cli("analyze", str(wav)))[1]
    assert untuned != analyzed
    code, _, err = await run_cli("stream", str(wav), "--url", ws_url(app), "--set", "tau1=7")
    assert code == 2 and b"bad_settings" in err and b"tau1=7" in err


@pytest.mark.parametrize(("new", "old"), [("offline", "--offline"), ("reference", "--reference")])
async def test_analyze_filter_is_another_spelling(tmp_path: Path, new: str, old: str) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=0.6), 16000))
    a = await run_cli("analyze", str(wav), "--filter", new)
    b = await run_cli("analyze", str(wav), old)
    assert a[0] == b[0] == 0 and a[1] == b[1] and json.loads(a[1])["filter"] == new
    s = await run_cli("analyze", str(wav), "--filter", "streaming")
    assert s[1] == (await run_cli("analyze", str(wav)))[1]
    code, _, err = await run_cli("analyze", str(wav), "--filter", new, old)
    assert code == 2 and b"not allowed with" in err
