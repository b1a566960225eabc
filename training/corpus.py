"""The speech corpus: utterances with exact (synthetic) or forced-aligned (natural) phone
timing, and the truth at a time (:func:`phone_index`). The benchmarks score the engine on
it (``python -m bench.accuracy``, ...); the training speech (:mod:`training.speech`)
is built from its tools and its natural recordings.

Synthetic: espeak-ng speech in en/cmn/ja/ms, 3 male + 3 female voice variants per language,
phone boundaries from libespeak-ng's espeakEVENT_PHONEME sample positions (a phone runs from
its event to the next event). Generated once into `training/out/corpus/synthetic/` (WAV + JSON
phone list, keyed by a hash of text, voice and generator version) and reused.

Natural: the 84 recordings in `training/data/natural/` (each source's origin, commit and licence
in `training/data/natural/SOURCES.md`, its licence file beside its recordings); env
LIPSTREAM_NATURAL_DATA points elsewhere if set.

    utts = load_corpus("all")          # list[Utterance]
    samples, sr = utts[0].read()       # float64 in [-1, 1), mono
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.io import wavfile

from training.phones import PhoneClass, canonical, normalise_sequence

REPO_ROOT = Path(__file__).resolve().parents[1]
CACHE_DIR = REPO_ROOT / "training" / "out" / "corpus"
GENERATOR_VERSION = 2  # 2: voiceless stop closures given to the stop (espeak_closures)
LEAD_SILENCE_S = 0.3  # zeros prepended to every synthetic utterance (a leading pause)
COMMA_BREAK = '<break time="300ms"/>'  # added after commas: espeak's own comma pause is 150 ms
# espeak_closures: the closure of a voiceless stop is the stretch before its event whose RMS
# (over CLOSURE_WINDOW_S) is CLOSURE_DROP_DB below the previous phone's loudest
CLOSURE_WINDOW_S = 0.005
CLOSURE_DROP_DB = 20.0
CLOSURE_MAX_S = 0.15
#: canonical phones whose espeak event marks the release (training/data/phones.json keys)
VOICELESS_STOPS = frozenset({"p", "t", "k", "tʃ", "ts", "tɕ", "ʈʂ"})
SYLLABLE_BREAK = "_|"  # espeak's short pause between syllables (Mandarin: before a stop)

LANGUAGES = ("en", "cmn", "ja", "ms")
SUBSETS = ("synthetic", "natural", "all")


@dataclass(frozen=True)
class Phone:
    start: float  # seconds
    end: float  # seconds
    label: str  # label as given by the source
    cls: PhoneClass


@dataclass(frozen=True)
class Utterance:
    id: str
    wav: Path
    language: str  # en | cmn | ja | ms
    gender: str  # male | female | unknown
    voice: str  # speaker / voice id, for holding out whole voices
    source: str  # synthetic | natural
    phones: tuple[Phone, ...]
    text: str = ""
    #: the hold-out unit of leave-one-source-out validation: the engine family of synthetic
    #: speech ("espeak", "festival-diphone", ...; training/speech.py), the speaker group
    #: of a natural recording (its `voice`)
    family: str = ""

    def read(self) -> tuple[npt.NDArray[np.float64], int]:
        """Samples as float64 mono in [-1, 1) and the sample rate (Hz)."""
        return read_wav(self.wav)

    @property
    def duration(self) -> float:
        return self.phones[-1].end if self.phones else 0.0


def phone_index(phones: Sequence[Phone], t: npt.NDArray[np.float64]) -> npt.NDArray[np.int64]:
    """Index of the phone containing each time ``t`` (s), -1 outside all phones."""
    starts = np.array([p.start for p in phones])
    ends = np.array([p.end for p in phones])
    idx = np.searchsorted(starts, t, side="right") - 1
    ok = (idx >= 0) & (t < ends[np.clip(idx, 0, None)])
    return np.where(ok, idx, -1).astype(np.int64)


def read_wav(path: Path) -> tuple[npt.NDArray[np.float64], int]:
    rate, data = wavfile.read(path)
    arr = np.asarray(data)
    if arr.ndim == 2:
        arr = arr.mean(axis=1)
    if arr.dtype == np.int16:
        out = arr.astype(np.float64) / 32768.0
    elif arr.dtype == np.int32:
        out = arr.astype(np.float64) / 2147483648.0
    elif arr.dtype == np.uint8:
        out = (arr.astype(np.float64) - 128.0) / 128.0
    else:
        out = arr.astype(np.float64)
    return out, int(rate)


def make_phones(intervals: Iterable[tuple[float, float, str]], scheme: str) -> tuple[Phone, ...]:
    """(start_s, end_s, label) triples -> Phones with normalised classes (context-aware)."""
    items = [(float(a), float(b), str(lab)) for a, b, lab in intervals if float(b) > float(a)]
    classes = normalise_sequence([lab for _, _, lab in items], scheme)
    return tuple(Phone(a, b, lab, c) for (a, b, lab), c in zip(items, classes, strict=True))


# --------------------------------------------------------------------------------------------
# synthetic (espeak-ng)

# Harvard-like sentences rich in p/b/m with commas and full stops (pauses >= 300 ms).
SENTENCES: dict[str, tuple[str, ...]] = {
    "en": (
        "The birch canoe slid on the smooth planks.",
        "Glue the sheet to the dark blue background.",
        "A pot of tea helps to pass the evening.",
        "The box was thrown beside the parked truck.",
        "Bob, please pump up my bike, then bring the map back.",
        "Mom baked a plum pie, and Pam brought maple butter.",
    ),
    # Hanyu pinyin with tone digits, read by espeak's cmn-latn-pinyin voice (the plain `cmn`
    # voice of espeak-ng 1.51 reads the tone digits of its hanzi dictionary as English numbers).
    "cmn": (
        "ba4 ba5 he2 ma1 ma5 qu4 pao3 bu4.",
        "wo3 men5 ming2 tian1 qu4 bei3 jing1, mai3 ping2 guo3.",
        "ba1 bai3 biao1 bing1 ben1 bei3 po1, pao4 bing1 bing4 ba3 bei3 bian1 pao3.",
        "mei2 you3 ban4 fa3, pao3 bu4 bu2 yao4 tai4 man4.",
        "peng2 you5 men5, qing3 man4 man4 chi1 mian4 bao1.",
        "zhe4 shi4 yi1 ben3 xin1 shu1, wo3 hen3 xi3 huan5.",
    ),
    # kana (espeak's ja voice reads romaji as English)
    "ja": (
        "ぱぱと ままは、 ぼうしを かいました。",
        "これは おもちゃです。 ぶたの ぬいぐるみ。",
        "みんなで ぱんを たべます、 ほんとうに おいしい。",
        "さむい ばんは、 まどを しめましょう。",
        "ぼくは まいにち、 ぷーるで およぎます。",
        "あたらしい ほんを、 ともだちに かしました。",
    ),
    "ms": (
        "Bapa pergi ke pasar, membeli ubi dan pisang.",
        "Mama memasak bubur pada pagi Sabtu.",
        "Pemandu bas itu memandu dengan perlahan, sampai ke Pulau Pinang.",
        "Budak itu bermain bola, lalu pulang makan malam.",
        "Saya mahu membaca buku baru, bersama abang saya.",
        "Pagi ini, kami minum kopi di rumah nenek.",
    ),
}
ESPEAK_VOICE: dict[str, str] = {"en": "en-us", "cmn": "cmn-latn-pinyin", "ja": "ja", "ms": "ms"}
ESPEAK_SCHEME: dict[str, str] = {
    "en": "espeak-en",
    "cmn": "espeak-cmn",
    "ja": "espeak-ja",
    "ms": "espeak-ms",
}
# espeak-ng variants (espeak-ng-data/voices/!v): m* male, f* female
VARIANTS: dict[str, str] = {
    "m1": "male",
    "m3": "male",
    "m7": "male",
    "f2": "female",
    "f3": "female",
    "f4": "female",
}


def _ssml(text: str) -> str:
    body = re.sub(r"([,、，])\s*", lambda m: m.group(1) + " " + COMMA_BREAK + " ", text)
    return f"<speak>{body}</speak>"


def espeak_phones(
    text: str, voice: str
) -> tuple[npt.NDArray[np.int16], int, list[tuple[float, float, str]]]:
    """espeak-ng speech of `text` (commas get COMMA_BREAK) after LEAD_SILENCE_S of zeros.

    Returns int16 samples, the sample rate and (start_s, end_s, mnemonic) phones covering
    the whole signal: the lead is `_`, each phone runs from its event to the next one.
    """
    from training.espeak import synthesize

    syn = synthesize(_ssml(text), voice)
    sr = syn.sample_rate
    lead = round(LEAD_SILENCE_S * sr)
    samples = np.concatenate([np.zeros(lead, dtype=np.int16), syn.samples])
    events = [(lead + ev.sample, ev.phoneme) for ev in syn.events]
    phones: list[tuple[float, float, str]] = [(0.0, lead / sr, "_")]
    for i, (pos, name) in enumerate(events):
        end = events[i + 1][0] if i + 1 < len(events) else len(samples)
        end = min(end, len(samples))
        if end > pos:
            phones.append((pos / sr, end / sr, name))
    return samples, sr, phones


def espeak_closures(
    samples: npt.NDArray[np.int16],
    sr: int,
    phones: Sequence[tuple[float, float, str]],
    scheme: str,
) -> list[tuple[float, float, str]]:
    """espeak-ng's event of a voiceless stop or affricate comes at its release: the closure
    before it (exact zeros, or a near-silent decay) is left in the previous phone's time
    (e.g. "a pa": the zeros from 65 to 110 ms belong to `a#`, the `p` event is at 110 ms),
    or, in Mandarin, in a syllable-break pause `_|` of its own (~40 ms before ph, k, t).
    The closure is given to the stop (the lips close there for p, the tongue for t and k):
    a `_|` between a phone and the stop becomes part of the stop, and so does the quiet
    stretch ending there (RMS over CLOSURE_WINDOW_S more than CLOSURE_DROP_DB below the
    previous phone's loudest; at most CLOSURE_MAX_S; the previous phone keeps at least
    CLOSURE_WINDOW_S). Other phones and real pauses are left as they are."""
    starts = [float(a) for a, _, _ in phones]
    ends = [float(b) for _, b, _ in phones]
    labels = [str(lab) for _, _, lab in phones]
    gone: set[int] = set()
    x = samples.astype(np.float64)
    win = max(1, round(CLOSURE_WINDOW_S * sr))
    csum = np.concatenate([[0.0], np.cumsum(x * x)])
    power = (csum[win:] - csum[:-win]) / win  # power[j]: mean of x[j : j + win]

    def pause(k: int) -> bool:
        return labels[k].startswith("_") or canonical(labels[k], scheme) == "sil"

    for i in range(1, len(labels)):
        if canonical(labels[i], scheme) not in VOICELESS_STOPS:
            continue
        prev = i - 1
        if labels[prev] == SYLLABLE_BREAK and prev >= 1 and not pause(prev - 1):
            starts[i] = starts[prev]
            gone.add(prev)
            prev -= 1
        if pause(prev):
            continue
        event, lo = round(starts[i] * sr), round(starts[prev] * sr) + win
        if event - win <= lo:
            ends[prev] = starts[i]
            continue
        threshold = float(np.max(power[lo - win : event - win])) * 10.0 ** (-CLOSURE_DROP_DB / 10)
        start = event
        floor = max(lo, event - round(CLOSURE_MAX_S * sr))
        while start - win >= floor and power[start - win] < threshold:
            start -= 1
        if event - start >= win:
            starts[i] = start / sr
        ends[prev] = starts[i]
    return [
        (a, b, lab)
        for k, (a, b, lab) in enumerate(zip(starts, ends, labels, strict=True))
        if k not in gone
    ]


def synthetic_specs() -> list[tuple[str, str, str, str, int]]:
    """(utterance id, language, variant, text, sentence index) for the whole synthetic set."""
    specs = []
    for lang in LANGUAGES:
        for variant in VARIANTS:
            for k, text in enumerate(SENTENCES[lang]):
                specs.append((f"syn-{lang}-{variant}-{k:02d}", lang, variant, text, k))
    return specs


def _spec_hash(lang: str, variant: str, text: str) -> str:
    key = json.dumps(
        [GENERATOR_VERSION, LEAD_SILENCE_S, COMMA_BREAK, ESPEAK_VOICE[lang], variant, text],
        ensure_ascii=False,
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def synthesize_utterance(
    utt_id: str, lang: str, variant: str, text: str, out_dir: Path
) -> Utterance:
    """Synthesise one utterance into out_dir (<id>.wav, <id>.json) unless cached; load it."""
    out_dir.mkdir(parents=True, exist_ok=True)
    wav_path = out_dir / f"{utt_id}.wav"
    json_path = out_dir / f"{utt_id}.json"
    digest = _spec_hash(lang, variant, text)
    meta: dict[str, Any] | None = None
    if json_path.exists() and wav_path.exists():
        meta = json.loads(json_path.read_text(encoding="utf-8"))
        if meta.get("hash") != digest:
            meta = None
    if meta is None:
        voice = f"{ESPEAK_VOICE[lang]}+{variant}"
        samples, sr, phones = espeak_phones(text, voice)
        # the closure of a voiceless stop belongs to the stop, not to the phone before
        phones = espeak_closures(samples, sr, phones, ESPEAK_SCHEME[lang])
        wavfile.write(wav_path, sr, samples)
        meta = {
            "id": utt_id,
            "hash": digest,
            "language": lang,
            "voice": voice,
            "gender": VARIANTS[variant],
            "text": text,
            "sample_rate": sr,
            "phones": [[round(a, 6), round(b, 6), lab] for a, b, lab in phones],
        }
        json_path.write_text(json.dumps(meta, ensure_ascii=False, indent=0), encoding="utf-8")
    return Utterance(
        id=utt_id,
        wav=wav_path,
        language=lang,
        gender=str(meta["gender"]),
        voice=str(meta["voice"]),
        source="synthetic",
        phones=make_phones(((a, b, lab) for a, b, lab in meta["phones"]), ESPEAK_SCHEME[lang]),
        text=text,
        family="espeak",
    )


def load_synthetic(
    cache_dir: Path | None = None, languages: Sequence[str] = LANGUAGES
) -> list[Utterance]:
    out_dir = (cache_dir or CACHE_DIR) / "synthetic"
    return [
        synthesize_utterance(uid, lang, variant, text, out_dir)
        for uid, lang, variant, text, _ in synthetic_specs()
        if lang in languages
    ]


# --------------------------------------------------------------------------------------------
# natural recordings


def natural_dir() -> Path:
    env = os.environ.get("LIPSTREAM_NATURAL_DATA")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent / "data" / "natural"


_SKIP_LINE = re.compile(r"^\s*[\w ]*\[\s*\d*\s*\]\s*:?\s*$")  # "item [1]:", "intervals [3]:"
_TOKEN = re.compile(r'"((?:[^"]|"")*)"|(<exists>|<absent>)|([-+]?\d+(?:\.\d*)?(?:[eE][-+]?\d+)?)')


def read_textgrid(path: Path) -> dict[str, list[tuple[float, float, str]]]:
    """Praat TextGrid (long or short text format) -> {tier name: [(xmin, xmax, text), ...]}.

    IntervalTiers only (TextTiers are skipped). Praat's text format is a stream of numbers and
    strings; everything else (keys, `=`, `item [1]:`) is annotation and ignored.
    """
    raw = path.read_bytes()
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        text = raw.decode("utf-16")
    else:
        text = raw.decode("utf-8-sig")
    tokens: list[str | float] = []
    for line in text.splitlines():
        if _SKIP_LINE.match(line):
            continue
        for m in _TOKEN.finditer(line):
            if m.group(1) is not None:
                tokens.append(m.group(1).replace('""', '"'))
            elif m.group(2) is not None:
                tokens.append(m.group(2))
            else:
                tokens.append(float(m.group(3)))
    pos = 0

    def take() -> str | float:
        nonlocal pos
        tok = tokens[pos]
        pos += 1
        return tok

    if take() != "ooTextFile" or take() != "TextGrid":
        raise ValueError(f"{path}: not a TextGrid text file")
    take(), take()  # xmin xmax
    if take() != "<exists>":
        return {}
    n_tiers = int(take())
    tiers: dict[str, list[tuple[float, float, str]]] = {}
    for _ in range(n_tiers):
        klass, name = str(take()), str(take())
        take(), take()
        n = int(take())
        if klass == "IntervalTier":
            tiers[name] = [(float(take()), float(take()), str(take())) for _ in range(n)]
        else:
            for _ in range(n):
                take(), take()
    return tiers


def read_julius_lab(path: Path) -> list[tuple[float, float, str]]:
    out = []
    for line in path.read_text(encoding="utf-8").splitlines():
        parts = line.split()
        if len(parts) >= 3:
            out.append((float(parts[0]), float(parts[1]), parts[2]))
    return out


def read_pocketsphinx_json(path: Path) -> list[tuple[float, float, str]]:
    """pocketsphinx alignment JSON: utterance -> words "w" -> phones "w" with "b"/"d" seconds."""
    data = json.loads(path.read_text(encoding="utf-8"))
    out: list[tuple[float, float, str]] = []
    for word in data.get("w", []):
        subs = word.get("w")
        if subs:
            out.extend((p["b"], p["b"] + p["d"], p["t"]) for p in subs)
        else:  # a word without phones: silence/filler markers only
            out.append((word["b"], word["b"] + word["d"], "SIL"))
    return out


def _nat(
    uid: str,
    wav: Path,
    lang: str,
    gender: str,
    voice: str,
    intervals: list[tuple[float, float, str]],
    scheme: str,
    text: str = "",
) -> Utterance:
    phones = make_phones(intervals, scheme)
    return Utterance(uid, wav, lang, gender, voice, "natural", phones, text, family=voice)


def load_natural(root: Path | None = None) -> list[Utterance]:
    """All natural recordings (84 with the shared data set). Genders from SOURCES.md notes."""
    base = root or natural_dir()
    if not base.is_dir():
        raise FileNotFoundError(f"natural data not found at {base} (set LIPSTREAM_NATURAL_DATA)")
    utts: list[Utterance] = []
    d = base / "pocketsphinx_librivox"
    for js in sorted(d.glob("*.phone.json")):
        stem = js.name.removesuffix(".phone.json")
        txt = d / f"{stem}.txt"
        utts.append(
            _nat(
                f"nat-psphinx-{stem[-4:]}",
                d / f"{stem}.wav",
                "en",
                "unknown",
                "librivox-sns01",
                read_pocketsphinx_json(js),
                "arpabet",
                txt.read_text(encoding="utf-8").strip() if txt.exists() else "",
            )
        )
    d = base / "charsiu_aishell3"
    for tg in sorted(d.glob("*.TextGrid")):
        # AISHELL-3 speaker genders are in its spk-info.txt, not shipped here: unknown.
        utts.append(
            _nat(
                f"nat-charsiu-{tg.stem}",
                d / f"{tg.stem}_16k.wav",
                "cmn",
                "unknown",
                f"aishell3-{tg.stem[:7]}",
                read_textgrid(tg)["phones"],
                "pinyin",
            )
        )
    d = base / "praatio_bobby"
    utts.append(
        _nat(
            "nat-praatio-bobby",
            d / "bobby.wav",
            "en",
            "male",
            "praatio-bobby",
            read_textgrid(d / "bobby_phones.TextGrid")["phone"],
            "arpabet",
            "Bobby ripped the ledger",
        )
    )
    d = base / "mfa_tests"
    for stem in ("acoustic_corpus", "cold_corpus", "cold_corpus3", "mfa_michael"):
        # "michael" and "sickmichael" are the same voice (with a cold): one hold-out voice
        scheme = "ipa" if stem == "mfa_michael" else "arpabet"
        lab = d / f"{stem}.lab"
        utts.append(
            _nat(
                f"nat-mfa-{stem}",
                d / f"{stem}.wav",
                "en",
                "male",
                "mfa-michael",
                read_textgrid(d / f"{stem}.TextGrid")["phones"],
                scheme,
                lab.read_text(encoding="utf-8").strip() if lab.exists() else "",
            )
        )
    d = base / "praatio_examples"
    utts.append(
        _nat(
            "nat-praatio-mary",
            d / "mary_16k.wav",
            "en",
            "male",
            "praatio-mary",
            read_textgrid(d / "mary.TextGrid")["phone"],
            "ipa",
            "mary rolled the barrel",
        )
    )
    utts.append(
        _nat(
            "nat-praatio-damon",
            d / "damon_set_test.wav",
            "en",
            "unknown",
            "praatio-damon",
            read_textgrid(d / "damon_set_test.TextGrid")["phons"],
            "sampa",
            "damon fried the omelet",
        )
    )
    d = base / "object_teaching_ja"
    texts: dict[str, str] = {}
    ulist = d / "utterance_list.txt"
    if ulist.exists():
        for line in ulist.read_text(encoding="utf-8").splitlines():
            parts = line.split(maxsplit=1)
            if len(parts) == 2:
                texts[parts[0]] = parts[1]

    def _key(p: Path) -> tuple[int, ...]:
        return tuple(int(x) for x in p.stem.split("_"))

    for lab in sorted(d.glob("*.lab"), key=_key):
        utts.append(
            _nat(
                f"nat-objteach-{lab.stem}",
                d / f"{lab.stem}_16k.wav",
                "ja",
                "unknown",
                "objteach-ja",
                read_julius_lab(lab),
                "julius",
                texts.get(lab.stem, ""),
            )
        )
    for u in utts:
        if not u.wav.exists():
            raise FileNotFoundError(f"{u.id}: missing audio {u.wav}")
    return utts


def load_corpus(subset: str = "all", cache_dir: Path | None = None) -> list[Utterance]:
    if subset not in SUBSETS:
        raise ValueError(f"subset={subset!r} not in {SUBSETS}")
    out: list[Utterance] = []
    if subset in ("synthetic", "all"):
        out += load_synthetic(cache_dir)
    if subset in ("natural", "all"):
        out += load_natural()
    return out


def main() -> None:
    import argparse
    from collections import Counter

    ap = argparse.ArgumentParser(description="generate/inspect the benchmark corpus")
    ap.add_argument("--subset", choices=SUBSETS, default="all")
    args = ap.parse_args()
    utts = load_corpus(args.subset)
    counts = Counter((u.source, u.language, u.gender) for u in utts)
    for key, n in sorted(counts.items()):
        dur = sum(u.duration for u in utts if (u.source, u.language, u.gender) == key)
        print(f"{key[0]:9s} {key[1]:3s} {key[2]:7s} {n:3d} utts {dur:7.1f} s")
    print(f"total {len(utts)}")


if __name__ == "__main__":
    main()
