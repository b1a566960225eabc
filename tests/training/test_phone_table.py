"""The truth table (training/data/phones.json): Fig. 17 of Loh & Shaharuddin (docs/METHOD.md)
per language, and every label that an engine or a data set of this project emits is mapped."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

import harness
from training import corpus, phones, speech

FESTIVAL_TIMEOUT_S = 120.0


def test_every_scheme_has_a_language_and_known_overrides() -> None:
    data = phones._table()
    assert set(data["scheme_languages"]) == set(data["schemes"])
    assert set(data["strict"]) <= set(data["schemes"])
    for lang, table in data["overrides"].items():
        assert lang in set(data["scheme_languages"].values()), lang
        for key, vis in table.items():
            assert key in data["inventory"] and vis in phones.VISEMES


@pytest.mark.parametrize("language", ["en", "ms", "cmn"])
def test_table_agrees_with_fig17(language: str) -> None:
    listed = phones._table()["fig17"][language]
    assert set(listed) == set(phones.VISEMES) - {"silent"}  # all 8 classes of the figure
    for cls, keys in listed.items():
        for key in keys:
            assert phones.viseme_for(key, language) == cls, (language, key)


def test_fig17_per_language_cases() -> None:
    """The cases the issue names: Malay and Mandarin a strongly spread, English /ɑː/ and /ʌ/
    neutral; Mandarin's back allophone of /a/ (ang) is its /a/, not English /ɑː/."""
    assert phones.normalise("a", "espeak-ms").viseme == "strongly_spread"
    assert phones.normalise("a1", "pinyin").viseme == "strongly_spread"
    assert phones.normalise("ang2", "pinyin").viseme == "strongly_spread"
    assert phones.normalise("A", "espeak-cmn").viseme == "strongly_spread"
    for label, scheme in (
        ("AA1", "arpabet"),
        ("AH1", "arpabet"),
        ("aa", "radio"),
        ("V", "espeak-en"),
    ):
        assert phones.normalise(label, scheme).viseme == "neutral", (label, scheme)
    assert phones.normalise("ae", "radio").viseme == "strongly_spread"  # English /æ/
    assert (
        phones.normalise("ang2", "pinyin").openness == phones.normalise("AA1", "arpabet").openness
    )


def test_strict_schemes_take_no_inventory_key_verbatim() -> None:
    assert phones.normalise("y", "festival-ru").canonical == "ɨ"  # not the inventory's [y]
    with pytest.raises(phones.UnknownPhoneError):
        phones.normalise("ʃ", "radio")


def _festival_phone_sets() -> dict[str, list[str]]:
    """{festival voice: its phone set's phone names}, asked from festival itself."""
    voices = [v for v in speech.VOICES if v.engine == "festival"]
    lines = []
    for v in voices:
        lines += [
            f"(voice_{v.name})",
            f'(format t "{v.name} %l\\n"'
            " (mapcar car (car (cdr (assoc 'phones (PhoneSet.description nil))))))",
        ]
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "sets.scm"
        script.write_text("\n".join(lines) + "\n", encoding="ascii")
        proc = harness.run(
            ["festival", "-b", str(script)],
            timeout=harness.deadline(FESTIVAL_TIMEOUT_S),
            capture_output=True,
        )
    out = proc.stdout + proc.stderr
    sets: dict[str, list[str]] = {}
    for line in out.decode("latin-1").splitlines():
        name, _, rest = line.partition(" ")
        if name in {v.name for v in voices} and rest.startswith("("):
            sets[name] = rest.strip("()").split()
    assert set(sets) == {v.name for v in voices}, out.decode("latin-1")[-500:]
    return sets


def test_every_festival_phone_is_mapped() -> None:
    sets = _festival_phone_sets()
    for v in speech.VOICES:
        if v.engine == "festival":
            bad = [p for p in sets[v.name] if speech.unknown_labels([(0, 1, p)], v.scheme)]
            assert not bad, (v.name, v.scheme, bad)
            assert len(sets[v.name]) >= 30, v.name


def test_every_espeak_and_flite_label_of_the_texts_is_mapped() -> None:
    """Every sentence (training and benchmark) read by one voice per engine and language:
    the labels depend on the language and text, not the variant."""
    from training import espeak, flite

    texts = speech.training_texts()
    voices = {v.language: v.name.split("+")[0] for v in speech.ESPEAK_VOICES}
    assert set(voices) == set(speech.ESPEAK_LANGUAGES)
    for lang, voice in voices.items():
        sentences = texts[lang] + list(corpus.SENTENCES.get(lang, ()))
        for text in sentences:
            _, _, ph = corpus.espeak_phones(text, voice)
            assert not speech.unknown_labels(ph, f"espeak-{lang}"), (lang, text)
    assert espeak.synthesize("a", "en-us").sample_rate > 0
    for text in texts["en"] + list(corpus.SENTENCES["en"]):
        for voice in ("kal16", "slt"):
            segs = flite.synthesize(text, voice).segments
            assert not speech.unknown_labels([(0, 1, n) for n, _ in segs], "radio")


def test_every_natural_label_is_mapped() -> None:
    utts = corpus.load_natural()  # raises UnknownPhoneError on an unmapped label
    assert len(utts) == 84
    assert all(p.cls.kind for u in utts for p in u.phones)
