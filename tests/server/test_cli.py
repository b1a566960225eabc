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
from srvutil import WAIT, run_cli, speechlike, start_server, wav_bytes
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from harness import astop
from lipstream import __version__, cli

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
        # Without it, or with a subscriber's token, publishing is refused.
        code, _, err = await run_cli(*args, **pipes)
        assert code == 1 and err is not None and b"401" in err, err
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
