"""docs/SETTINGS.md lists exactly the settings of lipstream.config, and what it says of
each (environment variable, flag, default) is what the code does."""

from __future__ import annotations

import os
import re
from dataclasses import fields
from pathlib import Path
from typing import Any

import pytest

from lipstream import config
from lipstream.cli import build_parser
from lipstream.server.commands import load_serve_config

DOC = Path(__file__).resolve().parents[1] / "docs" / "SETTINGS.md"
ROW = re.compile(
    r"^\| `(?P<key>\w+\.\w+)` \| `(?P<env>\w+)` \| (?P<flag>`--[\w-]+`|—) \| "
    r"(?P<default>[^|]+) \| (?P<meaning>[^|]+(?:\|[^|]+)*) \|$"
)
#: A value, unlike the default, that each documented flag is tried with.
FLAG_VALUES: dict[str, str] = {
    "--host": "0.0.0.0",
    "--port": "9999",
    "--workers": "3",
    "--log-level": "debug",
    "--broker": "redis://example:6379/0",
    "--trusted-proxies": "10.0.0.0/8",
}


def _rows() -> dict[str, dict[str, str]]:
    rows: dict[str, dict[str, str]] = {}
    for line in DOC.read_text(encoding="utf-8").splitlines():
        if line.startswith("| `") and "." in line.split("|")[1]:
            m = ROW.match(line)
            assert m, f"SETTINGS.md row not in the table's form: {line}"
            assert m["key"] not in rows, f"{m['key']} listed twice"
            rows[m["key"]] = {k: v.strip() for k, v in m.groupdict().items()}
    return rows


def _settings() -> dict[str, Any]:
    cfg = config.Config()
    return {
        f"{g}.{f.name}": getattr(getattr(cfg, g), f.name)
        for g in config._GROUPS
        for f in fields(getattr(cfg, g))
    }


def _toml(v: Any) -> str:
    if v is None:
        return "unset"
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, str):
        return f'`"{v}"`'
    if isinstance(v, tuple):
        return "`[" + ", ".join(f'"{x}"' for x in v) + "]`"
    return f"`{v!r}`"


def test_the_doc_lists_exactly_the_settings() -> None:
    assert sorted(_rows()) == sorted(_settings())


def test_each_default_is_the_codes() -> None:
    rows = _rows()
    for key, value in _settings().items():
        assert rows[key]["default"] == _toml(value), key
        assert len(rows[key]["meaning"]) > 10, f"{key} has no meaning written"


def test_each_environment_variable_sets_its_setting() -> None:
    for key, row in _rows().items():
        group, name = key.split(".")
        assert row["env"] == f"{config.ENV_PREFIX}{group.upper()}_{name.upper()}"
        assert config.from_env({row["env"]: "x"}) == {group: {name: "x"}}


def test_each_flag_sets_its_setting_and_every_serve_flag_is_listed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    for var in [v for v in os.environ if v.startswith(config.ENV_PREFIX)]:
        monkeypatch.delenv(var)  # the flags alone, on the defaults
    parser = build_parser()
    serve = next(
        a for a in parser._subparsers._group_actions if "serve" in getattr(a, "choices", {})
    ).choices["serve"]
    serve_flags = {s for a in serve._actions for s in a.option_strings if s.startswith("--")}
    documented = {row["flag"].strip("`"): key for key, row in _rows().items() if row["flag"] != "—"}
    assert set(documented) == serve_flags - {"--help", "--config"}
    for flag, key in documented.items():
        args = parser.parse_args(["serve", flag, FLAG_VALUES[flag]])
        cfg = load_serve_config(args)
        group, name = key.split(".")
        got = getattr(getattr(cfg, group), name)
        shown = ",".join(got) if isinstance(got, tuple) else str(got)
        assert shown == FLAG_VALUES[flag], f"{flag} did not set {key}"


def test_the_config_file_and_the_env_var_naming_it_are_documented() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert "`LIPSTREAM_CONFIG`" in text and "--config FILE" in text
