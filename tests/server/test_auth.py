"""Auth (off by default): HS256 tokens naming room and role, expiry, Origin allow-list."""

from __future__ import annotations

import jwt
import pytest
from srvutil import WAIT, make_config, speechlike, ws_url
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from lipstream import client
from lipstream.server.app import running
from lipstream.server.auth import make_token

SECRET = "0123456789abcdef-test-secret-of-32+bytes"


async def _status(url: str, **kw: object) -> int:
    with pytest.raises(InvalidStatus) as ei:
        async with connect(url, open_timeout=WAIT, **kw):  # type: ignore[arg-type]
            pass
    return ei.value.response.status_code


async def test_refusals_and_a_valid_token() -> None:
    cfg = make_config(auth={"secret": SECRET, "origins": ("https://studio.example",)})
    async with running(cfg) as app:
        pub = make_token(SECRET, "r1", "publish")
        sub = make_token(SECRET, "r1", "subscribe")
        expired = make_token(SECRET, "r1", "publish", ttl_s=-3600)
        forged = make_token("another-secret-of-32-bytes-or-more", "r1", "publish")
        no_exp = jwt.encode({"room": "r1", "role": "publish"}, SECRET, "HS256")
        cases = [
            (ws_url(app, "/v1/publish?room=r1"), {}, 401),  # no token
            (ws_url(app, f"/v1/publish?room=r1&token={forged}"), {}, 401),
            (ws_url(app, f"/v1/publish?room=r1&token={expired}"), {}, 401),
            (ws_url(app, f"/v1/publish?room=r1&token={no_exp}"), {}, 401),
            (ws_url(app, "/v1/publish?room=r1&token=garbage"), {}, 401),
            (ws_url(app, f"/v1/publish?room=r2&token={pub}"), {}, 403),  # other room
            (ws_url(app, f"/v1/publish?token={pub}"), {}, 403),  # no room named
            (ws_url(app, f"/v1/publish?room=r1&token={sub}"), {}, 403),  # wrong role
            (ws_url(app, f"/v1/subscribe?room=r1&token={pub}"), {}, 403),
            (ws_url(app, f"/v1/subscribe?room=r2&token={sub}"), {}, 403),
            (
                ws_url(app, f"/v1/subscribe?room=r1&token={sub}"),
                {"origin": "https://evil.example"},
                403,
            ),
        ]
        for url, kw, want in cases:
            assert await _status(url, **kw) == want, url
        assert (
            app.registry.get_sample_value(
                "lipstream_protocol_errors_total", {"reason": "unauthorized"}
            )
            == 5
        )
        # Valid tokens work, by query parameter and by Authorization header.
        r = await client.stream_samples(
            ws_url(app), speechlike(seconds=0.3), 16000, room="r1", token=pub
        )
        assert r.ended is not None
        async with connect(
            ws_url(app, "/v1/subscribe?room=r1"),
            additional_headers={"Authorization": f"Bearer {sub}"},
            origin="https://studio.example",  # type: ignore[arg-type]
        ) as ws:
            assert "subscribed" in str(await ws.recv())


async def test_auth_is_off_by_default(app: object) -> None:
    from lipstream.server.app import App

    assert isinstance(app, App) and not app.config.auth.enabled
    r = await client.stream_samples(ws_url(app), speechlike(seconds=0.2), 16000, room="any")
    assert r.ended is not None
