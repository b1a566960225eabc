"""What a client chooses for a stream: :class:`StreamSettings`, and with the transport
:class:`SessionConfig`.

One type per fact that travels: the settings cross the protocol (``start`` /
``started``), the HTTP query (``/v1/analyze``, ``/v1/whip``), both CLI commands
(``analyze``, ``stream``), the Python clients and the engine, and each of them builds
or reads this one value. Their text forms (a query string, ``--set NAME=VALUE``) parse
here too (:meth:`StreamSettings.from_query`, :func:`parse_tuning_value`).

Its own module, apart from the engine (:mod:`lipstream.core.session`, which runs it), so
that what only needs the settings (the Python client writing the analyze JSON of a
stream) loads no compiled stage.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Final, TypeAlias
from urllib.parse import parse_qs

from lipstream.core import sets
from lipstream.core.errors import InvalidInput
from lipstream.core.params import (
    DEFAULT_FPS,
    TOP_LEVEL_PARAMS,
    TUNING_PARAMS,
    Params,
    make_params,
)
from lipstream.core.pcm import ENCODINGS

#: A tuning value: a JSON scalar (the engine checks the type and range of each).
TuningValue: TypeAlias = bool | int | float | str
#: Per-frame outputs a stream may ask for, in wire order (``frame``, ``sample``,
#: ``time`` are always sent).
OUTPUTS: Final[tuple[str, ...]] = sets.OUTPUTS
#: The outputs of settings that name none: :data:`lipstream.core.sets.DEFAULT_OUTPUTS`
#: in wire order.
DEFAULT_OUTPUTS: Final[tuple[str, ...]] = tuple(o for o in OUTPUTS if o in sets.DEFAULT_OUTPUTS)


def is_tuning_value(v: object) -> bool:
    """A JSON scalar a tuning value may be: bool, int, finite float or string (not null)."""
    if isinstance(v, float):
        return math.isfinite(v)
    return isinstance(v, (bool, int, str))


def parse_tuning_value(text: str) -> TuningValue:
    """Text of a setting's value (a query parameter, ``--set NAME=VALUE``) → its value.

    JSON scalars (``0.03``, ``9``, ``true``) become numbers and booleans; anything else
    stays the string it is (``eq5``), and the check names it if it is wrong.
    """
    try:
        v = json.loads(text, parse_constant=lambda name: name)
    except (ValueError, RecursionError):
        return text
    return v if is_tuning_value(v) else text


@dataclass(frozen=True, slots=True)
class StreamSettings:
    """The settings of one stream, whichever door they came in by.

    Built by :func:`lipstream.core.protocol.start_from_dict` (a ``start`` message),
    :meth:`from_query` (``/v1/analyze``, ``/v1/whip``), the CLI
    (:func:`lipstream.analyze_cmd.settings_from_args`) or a caller; turned into the
    engine's :class:`~lipstream.core.params.Params` by :meth:`params`.

    On construction ``outputs`` is checked (names from :data:`OUTPUTS`, order kept as
    given, the wire's) and a number look-ahead becomes a float. The values of the
    other fields are checked by :meth:`check` / :meth:`params`, i.e. where the engine
    is (a server, or the file path) and not in a client: a client does not refuse what
    the server it talks to may accept; the server's refusal names the value.

    ``lookahead_ms``: ``None`` means "the default" (:data:`~lipstream.core.params.
    DEFAULT_LOOKAHEAD_MS`, the wire's ``null``, a contract) and is echoed so in
    ``started``; :meth:`params` resolves it, so the engine sees a number of ms, and
    whether the filter looks at the whole utterance is said by ``filter`` alone.
    ``tuning`` holds any further :class:`~lipstream.core.params.Params` fields
    (``tau1``, ``alpha``, ``smoothing``, ...; names from :data:`TUNING_FIELDS`).
    """

    fps: int = DEFAULT_FPS
    gender: str = "auto"
    filter: str = "streaming"
    lookahead_ms: float | None = None
    outputs: tuple[str, ...] = DEFAULT_OUTPUTS
    tuning: Mapping[str, TuningValue] = field(default_factory=dict)

    def __post_init__(self) -> None:
        outputs = tuple(self.outputs)
        unknown = [o for o in outputs if o not in OUTPUTS]
        if unknown:
            raise InvalidInput(f"outputs={unknown[0]!r} not in {OUTPUTS}")
        object.__setattr__(self, "outputs", outputs)
        la = self.lookahead_ms
        if isinstance(la, int) and not isinstance(la, bool):
            object.__setattr__(self, "lookahead_ms", float(la))
        object.__setattr__(self, "tuning", dict(self.tuning))

    @property
    def output_set(self) -> frozenset[str]:
        """:attr:`outputs` as the engine takes them (what it computes)."""
        return frozenset(self.outputs)

    @classmethod
    def from_query(cls, values: Mapping[str, str]) -> StreamSettings:
        """Query parameters (one string each) → settings: the settings' names
        (:data:`SETTINGS_FIELDS` but ``tuning``), each tuning name as a parameter of its
        own (``?tau1=0.03``); other names are the caller's. Values parse as ``--set``
        values do (:func:`parse_tuning_value`); ``outputs`` is comma-separated. Raises
        InvalidInput for bad outputs only; :meth:`check` checks the rest."""
        kw: dict[str, Any] = {
            k: parse_tuning_value(values[k]) for k in _SCALAR_FIELDS if k in values
        }
        if "outputs" in values:
            kw["outputs"] = [o.strip() for o in values["outputs"].split(",") if o.strip()]
        kw["tuning"] = {k: parse_tuning_value(v) for k, v in values.items() if k in TUNING_FIELDS}
        return cls(**kw)

    def to_query(self) -> dict[str, str]:
        """The query parameters :meth:`from_query` reads back as these settings (the
        default look-ahead as no parameter)."""
        q = {k: _text(getattr(self, k)) for k in _SCALAR_FIELDS if getattr(self, k) is not None}
        q["outputs"] = ",".join(self.outputs)
        q.update({k: _text(v) for k, v in self.tuning.items()})
        return q

    def check(self) -> StreamSettings:
        """These settings, once every value is known good; InvalidInput naming the first
        bad one otherwise."""
        self.params(16000)
        return self

    def params(self, sample_rate: int) -> Params:
        """The engine's :class:`Params` for these settings at ``sample_rate``; raises
        InvalidInput naming the bad value. ``reference`` and ``eq2`` start from the
        paper's constants (:meth:`Params.paper`), the others from lipstream's."""
        base: dict[str, Any] = {}
        if self.filter in ("reference", "eq2"):
            base = Params.paper().as_dict()
        for k in self.tuning:
            if k in TOP_LEVEL_PARAMS:
                raise InvalidInput(f"tuning may not set {k!r}; it is a setting of its own")
            if k not in TUNING_FIELDS:
                raise InvalidInput(f"unknown tuning setting {k!r}; known: {list(TUNING_FIELDS)}")
        return make_params(
            **{
                **base,
                "sample_rate": sample_rate,
                "fps": self.fps,
                "lookahead_ms": self.lookahead_ms,
                "gender": self.gender,
                "filter": self.filter,
                **self.tuning,
            }
        )


#: Names ``tuning`` may set (``start.tuning``, ``/v1/analyze`` and ``/v1/whip`` query
#: parameters, ``--set NAME=VALUE``): every Params field but the top-level ones, so
#: that a new engine setting is tunable without a protocol change.
TUNING_FIELDS: Final[tuple[str, ...]] = TUNING_PARAMS
#: The fields of :class:`StreamSettings`: each a ``start`` field, a query parameter of
#: ``/v1/analyze`` and ``/v1/whip``, and an option of ``lipstream analyze`` and ``stream``
#: (``tuning``: ``start.tuning``, one query parameter per name, ``--set``).
SETTINGS_FIELDS: Final[tuple[str, ...]] = tuple(f.name for f in fields(StreamSettings))
_SCALAR_FIELDS: Final = tuple(f for f in SETTINGS_FIELDS if f not in ("outputs", "tuning"))
assert set(_SCALAR_FIELDS) | {"sample_rate"} == set(TOP_LEVEL_PARAMS), "a field per setting"


def _text(v: TuningValue) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def query_values(query: str, known: Iterable[str]) -> dict[str, str]:
    """A query string → one value per name; InvalidInput for a name not in ``known``,
    a name given twice or too many parameters (the doors' own refusals)."""
    known = tuple(known)
    try:
        qs: Mapping[str, list[str]] = parse_qs(
            query, keep_blank_values=True, strict_parsing=False, max_num_fields=len(known)
        )
    except ValueError:
        raise InvalidInput("too many query parameters") from None
    unknown = sorted(set(qs) - set(known))
    if unknown:
        raise InvalidInput(f"unknown query parameter(s) {unknown!r}; known: {list(known)}")
    one: dict[str, str] = {}
    for k, vs in qs.items():
        if len(vs) != 1:
            raise InvalidInput(f"query parameter {k!r} given {len(vs)} times")
        one[k] = vs[0]
    return one


class SessionConfig:
    """What the engine runs: the transport (``sample_rate``, ``encoding``) and the
    stream's :class:`StreamSettings`. Validated on construction (InvalidInput).

    ``SessionConfig(sample_rate, encoding, settings)``; the settings' fields may be
    given as keywords instead (``SessionConfig(fps=30, tuning={"tau1": 0.02})``), as
    callers of the engine have always written them.
    """

    __slots__ = ("encoding", "params", "sample_rate", "settings")

    sample_rate: int
    encoding: str
    settings: StreamSettings
    #: The engine's parameters for these settings at this rate.
    params: Params

    def __init__(
        self,
        sample_rate: int = 16000,
        encoding: str = "s16le",
        settings: StreamSettings | None = None,
        **setting_fields: Any,
    ) -> None:
        if settings is None:
            settings = StreamSettings(**setting_fields)
        elif setting_fields:
            raise TypeError(f"settings and {sorted(setting_fields)} both given")
        if encoding not in ENCODINGS:
            raise InvalidInput(f"encoding={encoding!r} not in {ENCODINGS}")
        params = settings.params(sample_rate)
        for name, v in (
            ("sample_rate", sample_rate),
            ("encoding", encoding),
            ("settings", settings),
            ("params", params),
        ):
            object.__setattr__(self, name, v)

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError(f"SessionConfig is frozen; cannot set {name!r}")

    def __repr__(self) -> str:
        return (
            f"SessionConfig(sample_rate={self.sample_rate!r}, encoding={self.encoding!r}, "
            f"settings={self.settings!r})"
        )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SessionConfig):
            return NotImplemented
        return (self.sample_rate, self.encoding, self.settings) == (
            other.sample_rate,
            other.encoding,
            other.settings,
        )

    def __hash__(self) -> int:
        return hash((self.sample_rate, self.encoding, self.fps))

    @property
    def fps(self) -> int:
        return self.settings.fps

    @property
    def gender(self) -> str:
        return self.settings.gender

    @property
    def filter(self) -> str:
        return self.settings.filter

    @property
    def lookahead_ms(self) -> float | None:
        return self.settings.lookahead_ms

    @property
    def outputs(self) -> frozenset[str]:
        """The outputs the engine computes (a set: order is the wire's business)."""
        return self.settings.output_set

    @property
    def tuning(self) -> Mapping[str, TuningValue]:
        return self.settings.tuning
