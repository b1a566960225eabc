"""The config: defaults, TOML file < environment < flags, validation naming the bad value."""

from __future__ import annotations

from pathlib import Path

import pytest

from lipstream.config import Config, ConfigError, describe, load


def test_safe_defaults() -> None:
    c = load(env={})
    assert c == Config()
    assert c.server.host == "127.0.0.1" and c.broker.url == "memory" and not c.auth.enabled


def test_precedence_file_env_flags(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text(
        '[server]\nport = 9000\nhost = "0.0.0.0"\n[limits]\nmax_sessions = 10\n[auth]\norigins = ["https://a"]\n'
    )
    env = {
        "LIPSTREAM_SERVER_PORT": "9001",
        "LIPSTREAM_LIMITS_IDLE_TIMEOUT_S": "2.5",
        "LIPSTREAM_CONFIG": str(f),
    }
    c = load(env=env, overrides={"server": {"port": 9002, "workers": None}})
    assert c.server.port == 9002 and c.server.host == "0.0.0.0"
    assert c.limits.max_sessions == 10
    assert c.limits.idle_timeout_s == 2.5 and c.auth.origins == ("https://a",)


@pytest.mark.parametrize(
    ("env", "needle"),
    [
        ({"LIPSTREAM_SERVER_PORT": "eighty"}, "server.port='eighty'"),
        ({"LIPSTREAM_SERVER_PORT": "70000"}, "server.port=70000"),
        ({"LIPSTREAM_LIMITS_MAX_SESSIONS": "0"}, "limits.max_sessions=0"),
        ({"LIPSTREAM_BROKER_URL": "kafka://x"}, "broker.url='kafka://x'"),
        ({"LIPSTREAM_AUTH_SECRET": "short"}, "auth.secret"),
        ({"LIPSTREAM_SERVR_PORT": "1"}, "LIPSTREAM_SERVR_PORT"),
        ({"LIPSTREAM_SERVER_PORTT": "1"}, "server.portt"),
    ],
)
def test_bad_values_are_named(env: dict[str, str], needle: str) -> None:
    with pytest.raises(ConfigError) as ei:
        load(env=env)
    assert needle in str(ei.value)


def test_secret_is_never_shown() -> None:
    c = load(env={"LIPSTREAM_AUTH_SECRET": "s" * 32})
    assert c.auth.enabled and describe(c)["auth"]["secret"] == "<hidden>"
    with pytest.raises(ConfigError) as ei:
        load(env={"LIPSTREAM_AUTH_SECRET": "tiny"})
    assert "tiny" not in str(ei.value)


def test_bad_file(tmp_path: Path) -> None:
    f = tmp_path / "c.toml"
    f.write_text("[server\n")
    with pytest.raises(ConfigError, match=r"c\.toml"):
        load(file=f, env={})
    with pytest.raises(ConfigError, match="no_such"):
        load(file=tmp_path / "no_such.toml", env={})


def test_the_secret_is_at_least_32_bytes_as_hs256_asks() -> None:
    """RFC 7518 §3.2: an HS256 key at least as long as the hash; PyJWT warns below it."""
    assert load(env={"LIPSTREAM_AUTH_SECRET": "k" * 32}).auth.enabled
    assert load(env={"LIPSTREAM_AUTH_SECRET": "é" * 16}).auth.enabled  # 32 bytes in UTF-8
    for short in ("k" * 20, "k" * 31, "é" * 15):
        with pytest.raises(ConfigError) as ei:
            load(env={"LIPSTREAM_AUTH_SECRET": short})
        assert "auth.secret" in str(ei.value) and "32 bytes" in str(ei.value)
        assert short not in str(ei.value)
