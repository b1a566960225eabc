"""The analyze JSON itself, and a CSV with one row per frame.

CSV (RFC 4180 via the :mod:`csv` module, CRLF line ends): a header row, then one row
per frame.  Columns are the frame fields in order of first appearance, with nested
objects flattened to ``parent.child`` (``oculus.aa``, ``arkit.jawOpen``,
``live2d.ParamMouthOpenY``); ``null`` is an empty cell.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, Final

#: The columns every frame has, first even when there are no frames.
CLOCK_COLUMNS: Final[tuple[str, ...]] = ("frame", "time", "sample")


def write_json(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """Compact JSON and a newline: the bytes ``lipstream analyze`` always wrote."""
    return json.dumps(result, separators=(",", ":")) + "\n"


def flatten(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"oculus": {"aa": 1}}`` → ``{"oculus.aa": 1}`` (any depth)."""
    out: dict[str, Any] = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, name + "."))
        else:
            out[name] = v
    return out


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "true" if v else "false"
    return str(v)


def csv_columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """The columns of flattened ``rows``: :data:`CLOCK_COLUMNS`, then each field in order
    of first appearance."""
    columns: dict[str, None] = dict.fromkeys(CLOCK_COLUMNS)
    for r in rows:
        columns.update(dict.fromkeys(r))
    return list(columns)


def csv_lines(rows: Iterable[Sequence[Any]]) -> str:
    """CSV lines (RFC 4180 quoting, CRLF line ends) of rows of values (None: empty)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    for r in rows:
        w.writerow([_cell(v) for v in r])
    return buf.getvalue()


def csv_header(columns: Sequence[str]) -> str:
    """The header line of :func:`write_csv` for ``columns``."""
    return csv_lines([columns])


def csv_body(rows: Iterable[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """The lines of flattened ``rows`` under ``columns`` (a field a row lacks: empty)."""
    return csv_lines([r.get(c) for c in columns] for r in rows)


def write_csv(result: Mapping[str, Any], sound_file: str | None = None) -> str:
    """One CSV row per frame with every field of the frame."""
    rows = [flatten(f) for f in result.get("frames", [])]
    columns = csv_columns(rows)
    return csv_header(columns) + csv_body(rows, columns)
