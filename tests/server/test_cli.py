"""The command line: --version, help that explains every option, `lipstream token`
against a real server with auth on."""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
from pathlib import Path

import pytest
from srvutil import WAIT, run_cli, speechlike, start_server, wav_bytes, ws_url
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from harness import LIPSTREAM, START, aspawn, astop, await_line
from lipstream import __version__, cli
from lipstream.server.app import App

SECRET = "a test secret of at least thirty-two bytes"


def _env() -> dict[str, str]:
    """This environment without LIPSTREAM_ settings."""
    return {k: v for k, v in os.environ.items() if not k.startswith("LIPSTREAM_")}


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as done:
        cli.main(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out.strip() == f"lipstream {__version__}"


def _parsers() -> dict[str, argparse.ArgumentParser]:
    top = cli.build_parser()
    (sub,) = [a for a in top._actions if isinstance(a, argparse._SubParsersAction)]
    return {"": top, **sub.choices}


@pytest.mark.parametrize("command", sorted(_parsers()))
def test_every_option_is_explained_without_markup(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = _parsers()[command]
    unexplained = [a.dest for a in parser._actions if not a.help]
    for a in parser._actions:  # the commands: each one explained instead
        if isinstance(a, argparse._SubParsersAction):
            unexplained.remove(a.dest)
            unexplained += [c.dest for c in a._choices_actions if not c.help]
    assert not unexplained, f"lipstream {command}: options without help: {unexplained}"
    with pytest.raises(SystemExit):
        cli.main([*command.split(), "--help"])
    text = capsys.readouterr().out
    assert "``" not in text and ":mod:" not in text and ":func:" not in text, text


def test_filter_help_explains_eq2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        cli.main(["stream", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "eq2 (the paper's baseline, its Eq. 2" in text
    assert "key is the drawing to show" in text  # what key / lip_height / viseme mean


async def test_token_is_accepted_by_a_server_with_auth_on(tmp_path: Path) -> None:
    env = {"LIPSTREAM_AUTH_SECRET": SECRET}
    p, port = await start_server("--log-level", "warning", env=env)
    try:
        url = f"ws://127.0.0.1:{port}"
        pipes = {"stdout": asyncio.subprocess.PIPE, "stderr": asyncio.subprocess.PIPE}
        code, out, err = await run_cli(
            "token", "--room", "stage", "--role", "publish", env={**_env(), **env}, **pipes
        )
        assert code == 0 and out is not None, err
        token = out.decode().strip()
        wav = tmp_path / "a.wav"
        wav.write_bytes(wav_bytes(speechlike(seconds=0.5), 16000))
        args = ["stream", str(wav), "--url", url, "--room", "stage"]
        code, out, err = await run_cli(*args, "--token", token, **pipes)
        assert code == 0 and out is not None and json.loads(out)["frames"], err
        # Without it, or with a subscriber's token, publishing is refused: the user's
        # input (no --token), so rc 2, with the server's reason.
        code, _, err = await run_cli(*args, **pipes)
        assert code == 2 and err is not None and b"HTTP 401 unauthorized: " in err, err
        code, sub, _ = await run_cli(
            "token", "--room", "stage", "--role", "subscribe", env={**_env(), **env}, **pipes
        )
        assert code == 0 and sub is not None
        with pytest.raises(InvalidStatus) as refused:
            async with connect(f"{url}/v1/publish?room=stage&token={sub.decode().strip()}"):
                pass
        assert refused.value.response.status_code == 403
        async with connect(
            f"{url}/v1/subscribe?room=stage&token={sub.decode().strip()}", open_timeout=WAIT
        ) as ws:
            assert json.loads(await ws.recv())["type"] == "subscribed"
        p.send_signal(signal.SIGTERM)
        assert await asyncio.wait_for(p.wait(), WAIT) == 0
    finally:
        await astop(p)


async def test_token_without_a_secret_says_where_to_set_it() -> None:
    code, out, err = await run_cli(
        "token",
        "--room",
        "r",
        "--role",
        "publish",
        env=_env(),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    assert code == 2 and out == b"" and err is not None
    assert b"LIPSTREAM_AUTH_SECRET" in err
    code, _, err = await run_cli(
        "token",
        "--room",
        "r",
        "--role",
        "publish",
        "--ttl",
        "-5",
        env={**_env(), "LIPSTREAM_AUTH_SECRET": SECRET},
        stderr=asyncio.subprocess.PIPE,
    )
    assert code == 2 and err is not None and b"--ttl=-5.0" in err


# --- what a new user trips over ------------------------------------------------


async def test_subscribe_prints_subscribed_while_it_waits(app: App) -> None:
    """The help says "every message": the server's ``subscribed`` is the first line, so a
    user sees the subscription is open before anyone publishes."""
    p = await aspawn(
        *LIPSTREAM,
        "subscribe",
        "--url",
        ws_url(app),
        "--room",
        "waiting",
        stdout=asyncio.subprocess.PIPE,
    )
    try:
        assert p.stdout is not None
        m, _ = await await_line(p.stdout, r"^\{.*\}$", START)
        first = json.loads(m.group(0))
        assert first["type"] == "subscribed" and first["room"] == "waiting", first
        assert first["format"] == "json" and first["v"] == 1
    finally:
        await astop(p)


_PIPES = {"stdout": asyncio.subprocess.PIPE, "stderr": asyncio.subprocess.PIPE}


@pytest.mark.parametrize("command", ["stream", "subscribe"])
async def test_a_refused_handshake_shows_the_servers_reason(
    app: App, command: str, tmp_path: Path
) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=0.2), 16000))
    first = [str(wav)] if command == "stream" else []
    code, out, err = await run_cli(
        command, *first, "--url", ws_url(app), "--room", "bad room!", **_PIPES
    )
    assert err is not None
    text = err.decode()
    assert code == 2, text
    assert out == b"" and "Traceback" not in text and len(text.strip().splitlines()) == 1, text
    # The status, the code and the server's message, which names the bad value.
    assert "HTTP 400" in text and "malformed" in text and "room='bad room!'" in text, text


async def test_vmc_shows_the_servers_reason_for_a_refused_subscription(app: App) -> None:
    code, _, err = await run_cli(
        "vmc", "--url", ws_url(app), "--room", "bad room!", "--to", "127.0.0.1:39539", **_PIPES
    )
    assert err is not None
    text = err.decode()
    assert code == 2 and "Traceback" not in text, text
    assert "HTTP 400 malformed: room='bad room!' must match" in text, text


@pytest.mark.parametrize("command", ["stream", "subscribe"])
@pytest.mark.parametrize("url", ["http://127.0.0.1:8765", "https://example.org", "127.0.0.1:1"])
async def test_a_url_that_is_not_a_websocket_url_is_a_usage_error(
    command: str, url: str, tmp_path: Path
) -> None:
    wav = tmp_path / "a.wav"
    wav.write_bytes(wav_bytes(speechlike(seconds=0.2), 16000))
    first = [str(wav)] if command == "stream" else []
    code, _, err = await run_cli(command, *first, "--url", url, "--room", "r", **_PIPES)
    assert err is not None
    text = err.decode()
    assert code == 2, text
    assert len(text.strip().splitlines()) == 1 and repr(url) in text and "ws://" in text, text
    if url.startswith("http"):
        assert "did you mean 'ws" in text, text


async def test_token_never_shows_pyjwts_short_key_warning() -> None:
    """A 20-character secret (allowed before: 16+) is refused in one line, rc 2; the
    shortest allowed one signs without PyJWT's InsecureKeyLengthWarning."""
    args = ("token", "--room", "r", "--role", "publish")
    code, out, err = await run_cli(
        *args, env={**_env(), "LIPSTREAM_AUTH_SECRET": "x" * 20}, **_PIPES
    )
    assert err is not None and code == 2 and out == b"", err
    assert b"auth.secret" in err and b"32 bytes" in err and b"Warning" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    code, out, err = await run_cli(
        *args,
        env={**_env(), "LIPSTREAM_AUTH_SECRET": "x" * 32, "PYTHONWARNINGS": "always"},
        **_PIPES,
    )
    assert code == 0 and out and err == b"", err
