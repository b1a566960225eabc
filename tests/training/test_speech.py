"""Training speech: one word per engine family with exact, covering phone times; the cache."""

from __future__ import annotations

import itertools
import json
import os
from pathlib import Path

import numpy as np
import pytest

from lipstream.core.params import ALLOWED_RATES
from training import corpus, speech

#: one voice of each family (and of each festival synthesis method), with a word to say
WORDS: dict[str, tuple[str, str]] = {
    "espeak": ("en-us+m2", "mama"),
    "festival-diphone": ("kal_diphone", "mama"),
    "festival-hts": ("cmu_us_slt_arctic_hts", "mama"),
    "festival-clunits": ("msu_ru_nsh_clunits", "мама"),
    "flite-diphone": ("kal16", "mama"),
    "flite-cg": ("slt", "mama"),
}


def _voice(family: str) -> speech.Voice:
    name = WORDS[family][0]
    (voice,) = [v for v in speech.VOICES if v.family == family and v.name == name]
    return voice


def test_every_family_has_a_word_test() -> None:
    assert set(WORDS) == set(speech.SYNTHETIC_FAMILIES)


@pytest.mark.parametrize("family", sorted(WORDS))
def test_one_word_per_engine(family: str, tmp_path: Path) -> None:
    voice = _voice(family)
    (utt,) = speech.synthesise_voice(voice, [WORDS[family][1]], tmp_path)
    assert utt.family == family and utt.language == voice.language
    x, sr = utt.read()
    assert sr in ALLOWED_RATES  # the engine takes it as it is
    ph = utt.phones
    # monotone, contiguous, from 0 to the end of the audio (within one sample)
    assert ph[0].start == 0.0
    for a, b in itertools.pairwise(ph):
        assert a.start < a.end and a.end == pytest.approx(b.start, abs=1e-6)
    assert abs(ph[-1].end - len(x) / sr) <= 1.0 / sr + 1e-6
    # the times describe this audio: zeros in the lead silence, the vowels loud
    lead = ph[0]
    assert lead.cls.is_silence and lead.end >= corpus.LEAD_SILENCE_S - 1e-6
    assert np.all(x[: int(corpus.LEAD_SILENCE_S * sr)] == 0)
    vowels = [p for p in ph if p.cls.is_vowel]
    labials = [p for p in ph if p.cls.is_bilabial]
    assert len(vowels) >= 2 and len(labials) >= 2, [p.label for p in ph]
    v = np.concatenate([x[int(p.start * sr) : int(p.end * sr)] for p in vowels])
    assert np.sqrt(np.mean(v**2)) > 0.01


def test_unknown_label_refuses_the_utterance(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    voice = _voice("flite-cg")
    (good,) = speech.synthesise_voice(voice, ["map"], tmp_path)
    meta_path = good.wav.with_suffix(".json")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    meta["phones"][1][2] = "XX9"
    meta_path.write_text(json.dumps(meta), encoding="utf-8")
    assert speech.synthesise_voice(voice, ["map"], tmp_path) == []
    assert "'XX9'" in capsys.readouterr().err


def test_cache_is_reused(tmp_path: Path) -> None:
    voice = _voice("festival-diphone")
    (first,) = speech.synthesise_voice(voice, ["bob"], tmp_path)
    stamp = first.wav.stat().st_mtime_ns
    os.utime(first.wav, ns=(stamp - 10**9, stamp - 10**9))
    before = first.wav.stat().st_mtime_ns
    (again,) = speech.synthesise_voice(voice, ["bob"], tmp_path)
    assert again.wav == first.wav and again.wav.stat().st_mtime_ns == before  # not rewritten
    assert again.phones == first.phones
    (other,) = speech.synthesise_voice(voice, ["pop"], tmp_path)  # a new text: new entry
    assert other.wav != first.wav


def test_augmented_copies_are_cached_and_reproducible(tmp_path: Path) -> None:
    voice = _voice("flite-diphone")
    utts = speech.synthesise_voice(voice, ["bob", "mama", "pop"], tmp_path)
    a = [speech.augmented_copy(u, 0, 7, utts, tmp_path) for u in utts]
    b = [speech.augmented_copy(u, 0, 7, utts, tmp_path) for u in utts]
    assert [u.wav for u in a] == [u.wav for u in b]
    assert all(u.id.endswith("-aug0") and u.family == "flite-diphone" for u in a)
    for orig, copy in zip(utts, a, strict=True):
        x, sr = copy.read()
        assert len(copy.phones) == len(orig.phones)
        assert abs(copy.phones[-1].end - len(x) / sr) <= 2.0 / sr
    c = speech.augmented_copy(utts[0], 1, 7, utts, tmp_path)
    assert c.wav != a[0].wav  # another copy, another chain


def test_texts_are_new() -> None:
    """No training sentence is a benchmark sentence or a natural recording's text."""
    bench_texts = {t for _, _, _, t, _ in corpus.synthetic_specs()}
    natural = {u.text.strip().lower() for u in corpus.load_natural() if u.text}
    for lang, texts in speech.training_texts().items():
        assert len(set(texts)) == len(texts), lang
        for t in texts:
            assert t not in bench_texts and t.strip().lower() not in natural, (lang, t)
    voice_langs = {v.language for v in speech.VOICES}
    assert voice_langs == set(speech.training_texts())


def test_natural_recordings_carry_their_speaker_group() -> None:
    nat = corpus.load_natural()
    assert all(u.family == u.voice and u.family for u in nat)
    assert {u.family for u in nat if u.id.startswith("nat-mfa-")} == {"mfa-michael"}


def test_no_mbrola_voice() -> None:
    for v in speech.VOICES:
        assert "mbrola" not in v.name.lower() and not v.name.startswith("mb-"), v
    with pytest.raises(ValueError, match="MBROLA"):
        speech.synthesise_voice(
            speech.Voice("espeak", "mb-en1", "espeak", "en", "male", "espeak-en"), ["bob"]
        )


def test_unknown_family_is_named() -> None:
    with pytest.raises(ValueError, match="festival-mbrola"):
        speech.load_training(families=["festival-mbrola"])


def test_espeak_stop_closures_belong_to_the_stop(tmp_path: Path) -> None:
    """espeak-ng's event of a voiceless stop comes at its release; the closure before it
    (zeros or a near-silent decay) is given to the stop, not left in the vowel before."""
    voice = _voice("espeak")
    text = "a papa, a tapa."
    (utt,) = speech.synthesise_voice(voice, [text], tmp_path)
    x, sr = utt.read()
    raw = corpus.espeak_phones(text, voice.name)[2]
    assert [lab for _, _, lab in raw] == [p.label for p in utt.phones]
    n = int(0.005 * sr)

    def rms_db(a: float, b: float) -> float:
        seg = x[int(a * sr) : int(b * sr)]
        return float(10 * np.log10(np.mean(seg**2) + 1e-12))

    checked = 0
    for i, p in enumerate(utt.phones):
        prev = utt.phones[i - 1]
        if p.label in ("p", "t") and prev.cls.is_vowel:
            moved = raw[i][0] - p.start
            assert 0.02 <= moved <= corpus.CLOSURE_MAX_S, (p, moved)
            loud = max(
                rms_db(t, t + 0.005) for t in np.arange(prev.start, prev.end - 0.005, 0.0025)
            )
            assert rms_db(p.start, p.start + n / sr) < loud - 20  # the stop opens with its closure
            assert rms_db(prev.end - 2 * n / sr, prev.end) > loud - 30  # the vowel ends voiced
            checked += 1
    assert checked == 4


def test_load_training_reuses_its_cache(tmp_path: Path) -> None:
    utts = speech.load_training(families=["flite-cg"], languages=["en"], root=tmp_path)
    texts = speech.training_texts()["en"]
    assert len(utts) == 3 * len(texts)  # awb, rms, slt
    assert {u.family for u in utts} == {"flite-cg"} and {u.gender for u in utts} == {
        "male",
        "female",
    }
    stamps = {u.wav: u.wav.stat().st_mtime_ns for u in utts}
    again = speech.load_training(families=["flite-cg"], languages=["en"], root=tmp_path)
    assert [u.id for u in again] == [u.id for u in utts]
    assert {u.wav: u.wav.stat().st_mtime_ns for u in again} == stamps
    natural = speech.load_training(families=["natural"], languages=["ja"], root=tmp_path)
    assert natural and all(u.source == "natural" and u.language == "ja" for u in natural)


def test_espeak_mandarin_syllable_break_before_a_stop_is_its_closure() -> None:
    text, voice = "wu3 ge4 ping2 guo3.", "cmn-latn-pinyin+m2"
    samples, sr, raw = corpus.espeak_phones(text, voice)
    fixed = corpus.espeak_closures(samples, sr, raw, "espeak-cmn")
    labels = [lab for _, _, lab in raw]
    breaks = [i for i in range(1, len(raw)) if labels[i - 1] == "_|" and labels[i] in ("k", "ph")]
    assert len(breaks) >= 3, labels
    assert len(fixed) == len(raw) - len(breaks)  # each `_|` before a stop joined the stop
    for a, b in itertools.pairwise(fixed):
        assert a[1] == b[0] and a[0] < a[1]
    for i in breaks:
        (stop,) = [p for p in fixed if p[1] == raw[i][1]]
        assert stop[2] == labels[i] and stop[0] <= raw[i - 1][0]


def test_closures_sit_inside_their_p(tmp_path: Path) -> None:
    """The truth check of --closures: in every family's speech the silent closure of a p
    between vowels lies inside the p phone (espeak's raw events put it in the vowel)."""
    utts = []
    for family in ("espeak", "festival-diphone", "flite-cg"):
        utts += speech.synthesise_voice(_voice(family), ["a papa, a happy puppy"], tmp_path)
    table = speech.closure_alignment(utts)
    assert set(table) == {"espeak", "festival-diphone", "flite-cg"}
    for fam, (n, _dur, start, end) in table.items():
        assert n >= 2 and start >= -0.003 and end <= 0.0, (fam, table[fam])
