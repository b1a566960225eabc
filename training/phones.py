"""Phone-label normaliser: any label set used by the corpus -> one small `PhoneClass` record.

Tables live in `training/data/phones.json` (inventory + per-scheme aliases); this module only
looks labels up and applies two context rules that no table can express:

- Julius `q` (sokuon, geminate closure) takes the class of the *following* consonant: before
  p/b/m it is a bilabial closure (the lips close for the whole geminate; SOURCES.md measured
  -44 dB throughout `q` before `p`), before k/t/s it is that consonant's closure/frication.
- Japanese moraic nasal `N` (Julius, espeak) assimilates in place: before p/b/m it is [m]
  (bilabial), otherwise uvular/velar [ɴ].

Schemes: "arpabet" (CMUdict/MFA, stress digits), "ipa" (MFA English IPA set, hand IPA
labels), "sampa", "julius", "pinyin" (initials/finals with tone digits), espeak-ng
mnemonics per language: "espeak-en", "espeak-cmn", "espeak-ja", "espeak-ms", festival's and
flite's English set "radio", and festival's phone sets "festival-it", "festival-fi",
"festival-cs", "festival-ru", "festival-ca". In the table's "strict" schemes only the listed
labels count (an inventory key is not taken verbatim: festival-ru `y` is [ɨ], not [y]).

Classes follow Fig. 17 of Loh & Shaharuddin (docs/METHOD.md) per language: the inventory
gives each phone its class, and "overrides" (language -> {phone: viseme}) change it where
the figure classes a phone of one language differently (the language of a scheme is in
"scheme_languages").
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from lipstream.core.sets import VISEMES

TABLE_PATH = Path(__file__).resolve().parent / "data" / "phones.json"

_GEMINATE = "GEMINATE"
_MORAIC_NASALS = {"ɴ"}


class UnknownPhoneError(KeyError):
    pass


@dataclass(frozen=True)
class PhoneClass:
    """Normalised phone. `openness` is NaN for noise (`spn`): no truth, excluded by metrics."""

    label: str
    scheme: str
    canonical: str
    kind: str  # vowel | bilabial | labiodental | consonant | silence | noise
    openness: float
    viseme: str | None  # one of VISEMES, None for noise
    is_open_vowel: bool

    @property
    def is_silence(self) -> bool:
        return self.kind == "silence"

    @property
    def is_noise(self) -> bool:
        return self.kind == "noise"

    @property
    def is_bilabial(self) -> bool:
        return self.kind == "bilabial"

    @property
    def is_vowel(self) -> bool:
        return self.kind == "vowel"


@cache
def _table() -> dict[str, Any]:
    with TABLE_PATH.open(encoding="utf-8") as fh:
        data: dict[str, Any] = json.load(fh)
    for key, (_kind, _open, viseme) in data["inventory"].items():
        if viseme is not None and viseme not in VISEMES:
            raise ValueError(f"phones.json: viseme={viseme!r} of {key!r} not in {VISEMES}")
    for lang, table in data["overrides"].items():
        for key, viseme in table.items():
            if key not in data["inventory"] or viseme not in VISEMES:
                raise ValueError(f"phones.json: override {lang}: {key!r} -> {viseme!r}")
    return data


def schemes() -> tuple[str, ...]:
    """Every scheme of the table."""
    return tuple(_table()["schemes"])


def viseme_for(key: str, language: str) -> str | None:
    """Fig. 17 class of inventory phone `key` in `language` (its override, else the
    inventory's class); None for noise."""
    data = _table()
    if key not in data["inventory"]:
        raise UnknownPhoneError(f"phone={key!r} not in the inventory")
    viseme: str | None = data["overrides"].get(language, {}).get(key, data["inventory"][key][2])
    return viseme


def scheme_language(scheme: str) -> str:
    """The language code whose Fig. 17 row a scheme's phones follow ("en", "cmn", ...)."""
    langs: dict[str, str] = _table()["scheme_languages"]
    if scheme not in langs:
        raise ValueError(f"scheme={scheme!r} not in {sorted(langs)}")
    return langs[scheme]


def canonical(label: str, scheme: str) -> str:
    """Map `label` of `scheme` to its inventory key; raise UnknownPhoneError if unmapped."""
    data = _table()
    if scheme not in data["schemes"]:
        raise ValueError(f"scheme={scheme!r} not in {sorted(data['schemes'])}")
    aliases: dict[str, str] = data["schemes"][scheme]
    inventory: dict[str, Any] = data["inventory"]
    text = label.strip()
    candidates = [text]
    pattern = data["strip"].get(scheme)
    if pattern:
        candidates.append(re.sub(pattern, "", text))
    for cand in candidates:
        if cand in aliases:
            return aliases[cand]
        if cand in inventory and scheme not in data["strict"]:
            return cand
    raise UnknownPhoneError(f"label={label!r} unknown in scheme={scheme!r}")


def _make(label: str, scheme: str, key: str) -> PhoneClass:
    data = _table()
    kind, openness, _ = data["inventory"][key]
    viseme = viseme_for(key, scheme_language(scheme))
    value = math.nan if openness is None else float(openness)
    open_vowel = kind == "vowel" and value >= float(data["open_vowel_min_openness"])
    return PhoneClass(label, scheme, key, kind, value, viseme, open_vowel)


def normalise(label: str, scheme: str) -> PhoneClass:
    """Context-free normalisation (a Julius `q` alone is treated as a velar closure)."""
    key = canonical(label, scheme)
    if key == _GEMINATE:
        key = "k"
    return _make(label, scheme, key)


def normalise_sequence(labels: Sequence[str], scheme: str) -> list[PhoneClass]:
    """Normalise a phone sequence, resolving geminate `q` and moraic `N` from the next phone.

    Silence between them and the next phone breaks the context (q before a pause -> glottal
    closure ʔ; N before a pause -> ɴ).
    """
    keys = [canonical(lab, scheme) for lab in labels]
    out: list[PhoneClass] = []
    for i, (lab, key) in enumerate(zip(labels, keys, strict=True)):
        nxt = keys[i + 1] if i + 1 < len(keys) else "sil"
        resolved = key
        if key == _GEMINATE:
            resolved = nxt if nxt not in ("sil", "spn", _GEMINATE) and not _is_vowel(nxt) else "ʔ"
        elif key in _MORAIC_NASALS and _kind(nxt) == "bilabial":
            resolved = "m"
        out.append(_make(lab, scheme, resolved))
    return out


def _kind(key: str) -> str:
    return str(_table()["inventory"][key][0])


def _is_vowel(key: str) -> bool:
    return _kind(key) == "vowel"
