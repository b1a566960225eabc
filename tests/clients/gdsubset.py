"""Runs chosen functions of a GDScript file as Python, for the Godot tests.

Godot cannot run here, so the addon's message-building code is translated line by line
into Python and executed. Only the small subset of GDScript that those functions use is
understood: ``func``/``static func``, ``var`` (typed or not), ``if``/``elif``/``else``,
``for x in y``, ``match`` on literal patterns, ``return``, literals and expressions that
read the same in both languages. Anything else is left as it is and fails loudly when
Python compiles or runs it, so a test never passes on code it did not understand.

Godot's built-ins are stood in for by the few Python equivalents below (``GDict``,
``GArray``, ``Signal``, ``typeof`` with the ``TYPE_*`` values of Godot 4's
``Variant.Type``, ``JSON`` whose ``parse_string`` gives every number as a float, as
Godot 4's does). Member variables the functions assign become module globals.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from typing import Any

_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_WORDS = {"true": "True", "false": "False", "null": "None"}
#: Godot 4 ``Variant.Type`` values of the types the addon's messages hold.
TYPES = {
    "TYPE_NIL": 0,
    "TYPE_BOOL": 1,
    "TYPE_INT": 2,
    "TYPE_FLOAT": 3,
    "TYPE_STRING": 4,
    "TYPE_DICTIONARY": 27,
    "TYPE_ARRAY": 28,
}


class GDict(dict[Any, Any]):
    """A Godot Dictionary: insertion-ordered, with the methods the addon calls."""

    def is_empty(self) -> bool:
        return not self

    def has(self, key: object) -> bool:
        return key in self

    def size(self) -> int:
        return len(self)

    def duplicate(self) -> GDict:
        return GDict(self)


class GArray(list[Any]):
    """A Godot Array, with the methods the addon calls."""

    def has(self, value: object) -> bool:
        return value in self

    def size(self) -> int:
        return len(self)

    def is_empty(self) -> bool:
        return not self

    def pop_front(self) -> Any:
        return self.pop(0) if self else None


class Signal:
    """Records every ``emit``."""

    def __init__(self) -> None:
        self.calls: list[tuple[Any, ...]] = []

    def emit(self, *args: Any) -> None:
        self.calls.append(args)


def typeof(v: object) -> int:
    if v is None:
        return TYPES["TYPE_NIL"]
    for kind, name in (
        (bool, "TYPE_BOOL"),
        (int, "TYPE_INT"),
        (float, "TYPE_FLOAT"),
        (str, "TYPE_STRING"),
        (dict, "TYPE_DICTIONARY"),
        (list, "TYPE_ARRAY"),
    ):
        if isinstance(v, kind):
            return TYPES[name]
    raise TypeError(f"typeof({v!r}): no Godot type for {type(v).__name__}")


def roundf(x: float) -> float:
    """Godot's roundf: half away from zero (Python's round() is half to even)."""
    return math.copysign(math.floor(abs(x) + 0.5), x)


class _Json:
    """Godot 4's JSON.parse_string: objects → Dictionary, and every number a float."""

    @staticmethod
    def parse_string(text: str) -> Any:
        try:
            return json.loads(text, parse_int=float, object_hook=GDict, parse_constant=_no_constant)
        except ValueError:
            return None  # Godot prints an error and returns null


def _no_constant(name: str) -> Any:
    raise ValueError(name)


def builtins() -> dict[str, Any]:
    """The Godot globals the translated code may use, as Python."""
    out: dict[str, Any] = {
        "typeof": typeof,
        "roundf": roundf,
        "absf": abs,
        "JSON": _Json,
        "int": int,
        "str": str,
        "float": float,
    }
    out.update(TYPES)
    return out


def _outside_strings(line: str, fix: Callable[[str], str]) -> str:
    """Apply ``fix`` to the parts of ``line`` that are not string literals, and cut the
    line at a ``#`` comment outside them."""
    out, pos = [], 0
    for m in [*_STRING.finditer(line), None]:
        part = line[pos : m.start() if m else len(line)]
        if "#" in part:
            return "".join([*out, fix(part.split("#", 1)[0])])
        out.append(fix(part))
        if m is None:
            break
        out.append(m.group(0))
        pos = m.end()
    return "".join(out)


def _expr(code: str) -> str:
    def fix(part: str) -> str:
        return re.sub(r"\b(true|false|null)\b", lambda m: _WORDS[m.group(1)], part)

    return _outside_strings(code, fix).rstrip()


def function_source(text: str, name: str) -> str:
    """The text of ``[static] func NAME`` in a GDScript file, up to the next top-level line."""
    m = re.search(rf"^(?:static )?func {name}\(.*?(?=^\S|\Z)", text, re.S | re.M)
    assert m, f"no func {name} in the script"
    return m.group(0)


def member_names(text: str) -> set[str]:
    """Names of the script's member variables (``var`` / ``@export var`` at top level)."""
    return set(re.findall(r"^(?:@export(?:_\w+)?(?:\(.*?\))? )?var (\w+)", text, re.M))


def constants(text: str) -> dict[str, Any]:
    """The script's ``const NAME := literal`` values (lists become GArray)."""
    out: dict[str, Any] = {}
    for name, value in re.findall(r"^const (\w+)(?:: \w+)? :?= (.+)$", text, re.M):
        v = eval(_expr(value), {"__builtins__": {}})  # literals: a list, a number, ...
        out[name] = GArray(v) if isinstance(v, list) else v
    return out


def translate(source: str, members: set[str]) -> str:
    """One GDScript function → Python source (see the module docstring for the subset)."""
    lines = source.rstrip("\n").split("\n")
    head = re.fullmatch(r"(?:static )?func (\w+)\((.*)\)(?: -> [\w\[\]]+)?:", lines[0])
    assert head, f"cannot read the signature {lines[0]!r}"
    params = []
    for p in filter(None, (x.strip() for x in head.group(2).split(","))):
        pm = re.fullmatch(r"(\w+)(?:: [\w\[\]]+)?(?: :?= (.+))?", p)
        assert pm, f"cannot read the parameter {p!r}"
        params.append(pm.group(1) + (f"={_expr(pm.group(2))}" if pm.group(2) else ""))
    body: list[str] = []
    assigned: set[str] = set()
    # Open match blocks: (indent of the match line, subject variable, arms seen so far).
    matches: list[list[Any]] = []
    for raw in lines[1:]:
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        depth = len(raw) - len(raw.lstrip("\t"))
        code = raw.strip()
        while matches and depth <= matches[-1][0]:
            matches.pop()
        shift = len(matches)
        if matches and depth == matches[-1][0] + 1:  # a pattern arm of the innermost match
            arm = re.fullmatch(r'("(?:[^"\\]|\\.)*"|-?\d+|_):', code)
            assert arm, f"match arm {code!r} is not a literal pattern"
            block = matches[-1]
            cond = "True" if arm.group(1) == "_" else f"{block[1]} == {arm.group(1)}"
            body.append("    " * (depth - shift) + f"{'elif' if block[2] else 'if'} {cond}:")
            block[2] += 1
            continue
        pad = "    " * (depth - shift)
        if mm := re.fullmatch(r"match (.+):", code):
            subject = f"_match{len(body)}"
            body.append(f"{pad}{subject} = {_expr(mm.group(1))}")
            matches.append([depth, subject, 0])
            continue
        if vm := re.fullmatch(r"var (\w+)(?:: [\w\[\]]+)?(?: :?= (.+))?", code):
            code = f"{vm.group(1)} = {vm.group(2) or 'None'}"
        elif am := re.match(r"(\w+) [-+*/]?= ", code):
            assigned.add(am.group(1))
        body.append(pad + _expr(code))
    globals_ = sorted(assigned & members)
    out = [f"def {head.group(1)}({', '.join(params)}):"]
    if globals_:
        out.append(f"    global {', '.join(globals_)}")
    out += body or ["    pass"]
    return "\n".join(out) + "\n"


def load(text: str, names: list[str], env: dict[str, Any]) -> dict[str, Any]:
    """Translate the functions ``names`` of the script ``text`` and execute them in a
    namespace of the Godot built-ins, the script's constants and ``env`` (its member
    variables and the other functions the code calls). Returns the namespace: call
    ``ns[name](...)`` and read the members it assigned from it."""
    ns = {**builtins(), **constants(text), **env}
    members = member_names(text)
    for name in names:
        py = translate(function_source(text, name), members)
        try:
            exec(compile(py, f"<gdscript func {name}>", "exec"), ns)
        except SyntaxError as e:
            raise AssertionError(f"func {name} is outside the subset:\n{py}") from e
    return ns
