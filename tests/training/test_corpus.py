"""Phone normaliser, TextGrid/lab readers, and one short espeak-ng synthesis."""

from __future__ import annotations

import ctypes.util
from pathlib import Path

import pytest

from training import corpus, phones


def test_normaliser_core_cases() -> None:
    assert phones.normalise("AH0", "arpabet").canonical == "ə"
    assert phones.normalise("AA1", "arpabet").is_open_vowel
    assert phones.normalise("M", "arpabet").is_bilabial
    assert phones.normalise("[SIL]", "pinyin").is_silence
    assert phones.normalise("b", "pinyin").is_bilabial
    assert phones.normalise("uang3", "pinyin").is_open_vowel
    assert phones.normalise("a", "espeak-en").viseme == "strongly_spread"  # espeak en a = æ
    assert phones.normalise("f", "sampa").viseme == "tightly_spread"
    assert phones.normalise("silB", "julius").viseme == "silent"
    with pytest.raises(phones.UnknownPhoneError):
        phones.normalise("XX9", "arpabet")


def test_julius_context_rules() -> None:
    seq = phones.normalise_sequence(["a", "q", "p", "a", "N", "b", "o", "q", "k", "N"], "julius")
    assert [p.canonical for p in seq] == ["a", "p", "p", "a", "m", "b", "o", "k", "k", "ɴ"]
    assert seq[1].is_bilabial and not seq[7].is_bilabial


def test_every_viseme_is_known() -> None:
    data = phones._table()
    for key, (_kind, _o, vis) in data["inventory"].items():
        assert vis is None or vis in phones.VISEMES, key
    for scheme, table in data["schemes"].items():
        for label, key in table.items():
            assert key in data["inventory"], (scheme, label)


def test_textgrid_short_and_long(tmp_path: Path) -> None:
    short = tmp_path / "s.TextGrid"
    short.write_text(
        'File type = "ooTextFile"\nObject class = "TextGrid"\n\n0\n1\n<exists>\n1\n'
        '"IntervalTier"\n"phones"\n0\n1\n2\n0\n0.4\n""\n0.4\n1\n"B"\n'
    )
    long = tmp_path / "l.TextGrid"
    long.write_text(
        'File type = "ooTextFile"\nObject class = "TextGrid"\n\nxmin = 0\nxmax = 1\n'
        "tiers? <exists>\nsize = 1\nitem []:\n    item [1]:\n"
        '        class = "IntervalTier"\n        name = "phones"\n        xmin = 0\n'
        "        xmax = 1\n        intervals: size = 2\n        intervals [1]:\n"
        '            xmin = 0\n            xmax = 0.4\n            text = ""\n'
        "        intervals [2]:\n            xmin = 0.4\n            xmax = 1\n"
        '            text = "B"\n'
    )
    expect = {"phones": [(0.0, 0.4, ""), (0.4, 1.0, "B")]}
    assert corpus.read_textgrid(short) == expect
    assert corpus.read_textgrid(long) == expect


def test_natural_corpus_loads() -> None:
    assert corpus.natural_dir().is_dir(), (
        f"natural recordings missing at {corpus.natural_dir()} "
        "(training/data/natural in the repository, or set LIPSTREAM_NATURAL_DATA)"
    )
    utts = corpus.load_natural()
    assert len(utts) == 84
    for u in utts:
        assert u.phones and all(p.end > p.start for p in u.phones)
        assert u.language in corpus.LANGUAGES


def test_synthesis_one_sentence(tmp_path: Path) -> None:
    assert ctypes.util.find_library("espeak-ng"), "libespeak-ng missing: apt-get install espeak-ng"
    u = corpus.synthesize_utterance("t", "en", "m3", "Bob, pump it.", tmp_path)
    samples, sr = u.read()
    assert sr == 22050
    assert abs(u.duration - len(samples) / sr) < 1e-3
    labels = [p.label for p in u.phones]
    assert labels[0] == "_" and "b" in labels and "p" in labels
    assert sum(p.cls.is_bilabial for p in u.phones) >= 3
    # the comma gives a pause >= 300 ms
    from bench.metrics import merge_runs

    spans = merge_runs(u.phones, "is_silence")
    assert any(b - a >= 0.3 and a > 0.3 for a, b in spans)
    # bilabial closures are quieter than the vowels around them (timing sanity)
    import numpy as np

    def level(cond: str) -> float:
        segs = [
            samples[int(p.start * sr) : int(p.end * sr)] for p in u.phones if getattr(p.cls, cond)
        ]
        x = np.concatenate(segs)
        return float(np.sqrt(np.mean(x**2)))

    assert level("is_bilabial") < level("is_vowel")
    # cached: a second call does not re-synthesise (same file, same phones)
    mtime = u.wav.stat().st_mtime_ns
    again = corpus.synthesize_utterance("t", "en", "m3", "Bob, pump it.", tmp_path)
    assert again.phones == u.phones and u.wav.stat().st_mtime_ns == mtime
