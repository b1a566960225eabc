"""Every kind of bad input, over a real socket: an error message with a code, a clean close,
and the server and every other session carry on."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest
from srvutil import WAIT, make_config, speechlike, start_msg, until_closed, ws_url
from websockets.asyncio.client import connect

from lipstream import client
from lipstream.server.app import App, running

F32 = {"encoding": "f32le"}

CASES: list[tuple[str, list[Any], str, int]] = [
    ("malformed-json", ["{nope"], "malformed", 4400),
    ("not-an-object", ["[1, 2, 3]"], "malformed", 4400),
    ("unknown-type", ['{"type": "dance"}'], "unknown_type", 4400),
    (
        "bad-version",
        ['{"type": "start", "v": 9, "sample_rate": 16000}'],
        "unsupported_version",
        4400,
    ),
    ("audio-before-start", [b"\0\0\0\0"], "bad_state", 4409),
    ("end-before-start", ['{"type": "end"}'], "bad_state", 4409),
    ("second-start", [start_msg(), start_msg()], "bad_state", 4409),
    ("odd-bytes-s16le", [start_msg(), b"\0\0\0"], "bad_audio", 4422),
    ("not-multiple-of-4-f32le", [start_msg(**F32), b"\0" * 6], "bad_audio", 4422),
    (
        "nan-f32le",
        [start_msg(**F32), np.array([0.0, math.nan], "<f4").tobytes()],
        "bad_audio",
        4422,
    ),
    ("inf-f32le", [start_msg(**F32), np.array([math.inf], "<f4").tobytes()], "bad_audio", 4422),
    (
        "nan-in-json",
        ['{"type":"start","v":1,"sample_rate":16000,"lookahead_ms":NaN}'],
        "malformed",
        4400,
    ),
    ("bad-rate", [start_msg(sample_rate=11025)], "bad_settings", 4422),
    ("bad-fps", [start_msg(fps=1000)], "bad_settings", 4422),
    ("bad-gender", [start_msg(gender="robot")], "bad_settings", 4422),
    ("bad-lookahead", [start_msg(lookahead_ms=-5)], "bad_settings", 4422),
    ("bad-encoding", [start_msg(encoding="mulaw")], "bad_settings", 4422),
    ("tuning-not-object", [start_msg(tuning=[1])], "malformed", 4400),
    ("tuning-unknown-name", [start_msg(tuning={"tau9": 0.1})], "bad_settings", 4422),
    ("tuning-top-level-name", [start_msg(tuning={"fps": 30})], "bad_settings", 4422),
    ("tuning-bad-value", [start_msg(tuning={"smoothing": 4})], "bad_settings", 4422),
    ("tuning-bad-type", [start_msg(tuning={"tau1": "high"})], "bad_settings", 4422),
    ("tuning-non-scalar", [start_msg(tuning={"alpha": [0.5]})], "bad_settings", 4422),
    (
        "tuning-too-many-keys",
        [start_msg(tuning={f"k{i}": 0 for i in range(33)})],
        "bad_settings",
        4422,
    ),
    ("oversize-text", ["x" * 8000], "too_big", 1009),
    ("oversize-audio", [start_msg(), b"\0" * ((1 << 18) + 2)], "too_big", 1009),
    ("text-garbage-bytes", ["\x00\x01\x02"], "malformed", 4400),
]


@pytest.mark.parametrize(("name", "sends", "code", "close"), CASES, ids=[c[0] for c in CASES])
async def test_bad_input_gets_an_error_and_a_clean_close(
    app: App, name: str, sends: list[Any], code: str, close: int
) -> None:
    # Another session is streaming all along, and must not notice.
    other = await connect(ws_url(app, "/v1/publish"))
    await other.send(start_msg())
    assert json.loads(await other.recv())["type"] == "started"

    async with connect(ws_url(app, "/v1/publish"), max_size=None) as ws:
        for m in sends:
            await ws.send(m)
        got, close_code = await until_closed(ws)
    err = json.loads(got[-1])
    assert err["type"] == "error" and err["code"] == code, err
    assert close_code == close
    assert "Traceback" not in err["message"] and "Error(" not in err["message"]
    assert app.registry.get_sample_value("lipstream_protocol_errors_total", {"reason": code}) == 1

    x = speechlike(seconds=0.5)
    await other.send(x.tobytes())
    await other.send('{"type":"end"}')
    msgs, other_close = await until_closed(other)
    assert json.loads(msgs[-1])["type"] == "ended" and other_close == 1000
    # And new sessions still work.
    r = await client.stream_samples(ws_url(app), x, 16000)
    assert r.ended is not None


async def test_error_messages_name_the_bad_value(app: App) -> None:
    async with connect(ws_url(app, "/v1/publish")) as ws:
        await ws.send(start_msg(sample_rate=11025))
        got, _ = await until_closed(ws)
    assert "sample_rate=11025" in json.loads(got[-1])["message"]


async def test_capacity_per_client_address() -> None:
    cfg = make_config(limits={"max_sessions": 3, "max_sessions_per_client": 2})
    async with running(cfg) as app:
        a = await connect(ws_url(app, "/v1/publish"))
        b = await connect(ws_url(app, "/v1/subscribe?room=r"))
        async with connect(ws_url(app, "/v1/publish")) as c:
            got, code = await until_closed(c)
        assert json.loads(got[-1])["code"] == "capacity" and code == 1013
        await a.close()
        await a.wait_closed()
        # A slot freed: the next one gets in (the handler's bookkeeping has run once the
        # close handshake completes on the server side; retry until then, bounded).
        for _ in range(50):
            async with connect(ws_url(app, "/v1/publish")) as d:
                await d.send(start_msg())
                first = json.loads(await d.recv())
            if first["type"] == "started":
                break
        assert first["type"] == "started"
        await b.close()


async def test_idle_publisher_is_closed() -> None:
    async with running(make_config(limits={"idle_timeout_s": 0.2})) as app:
        async with connect(ws_url(app, "/v1/publish")) as ws:
            await ws.send(start_msg())
            got, code = await until_closed(ws)
        assert json.loads(got[-1])["code"] == "idle_timeout" and code == 4408


async def test_session_length_limit() -> None:
    async with running(make_config(limits={"max_session_s": 1.0})) as app:
        async with connect(ws_url(app, "/v1/publish")) as ws:
            await ws.send(start_msg())
            await ws.send(speechlike(seconds=0.8).tobytes())
            await ws.send(speechlike(seconds=0.8).tobytes())
            got, code = await until_closed(ws)
        err = json.loads(got[-1])
        assert err["code"] == "session_too_long" and code == 4413
        assert any(isinstance(m, bytes) for m in got)  # the first 0.8 s were analysed


async def test_faster_than_realtime_is_throttled_not_lost() -> None:
    # ratio 2: the client sends as fast as it can, far above twice real time even on a
    # loaded machine, so the throttle must engage (no timing is asserted).
    cfg = make_config(limits={"realtime_ratio": 2.0, "realtime_burst_s": 0.2})
    async with running(cfg) as app:
        x = speechlike(seconds=4.0)
        r = await client.stream_samples(ws_url(app), x, 16000, chunk_samples=1600)
        assert len(r.frames) == 96
        assert (app.registry.get_sample_value("lipstream_throttled_seconds_total") or 0) > 0


async def test_refusals_before_the_handshake(app: App) -> None:
    from websockets.exceptions import InvalidStatus

    for path, status in [
        ("/v1/subscribe", 400),  # no room
        ("/v1/subscribe?room=a%20b", 400),
        ("/v1/publish?color=red", 400),
        ("/v1/subscribe?room=r&format=xml", 400),
        ("/v2/nothing", 404),
    ]:
        with pytest.raises(InvalidStatus) as ei:
            async with connect(ws_url(app, path), open_timeout=WAIT):
                pass
        assert ei.value.response.status_code == status, path
        assert b"Traceback" not in ei.value.response.body
