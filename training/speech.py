"""Training speech for the viseme model: several synthesiser families with exact phone times,
the natural recordings, and seeded augmentation. One loader for training and benchmarks:

    utts = load_training()                               # every family, every language
    utts = load_training(families=["flite-cg"], languages=["en"], augment=2)
    python -m training.speech --list [--augment N]   # counts and seconds per family

Engines (Debian packages only, installed by .ci/install; nothing is downloaded):

- espeak-ng (formant synthesis): family `espeak`, en/cmn/ja/ms with ESPEAK_VARIANTS (none of
  the benchmark's variants m1 m3 m7 f2 f3 f4), it/fi/cs/ru/ca with four of them; phone
  starts from libespeak-ng's phoneme events, with the closure of a voiceless stop (which
  espeak leaves before the stop's event) given to the stop (`corpus.espeak_closures`).
- festival with Debian's festvox voices: `festival-diphone` (English kal/ked, Italian,
  Finnish, Czech, and one speaker's Hindi, Marathi and Telugu), `festival-hts` (English
  slt, Catalan ona), `festival-clunits` (Russian nsh); phone ends from the utterance's
  Segment relation (training/festival.py).
- flite (libflite1): `flite-diphone` (kal 8 kHz, kal16) and `flite-cg` (clustergen awb, rms,
  slt); phone ends from the Segment relation through the C API (training/flite.py).

Shared recordings across families (hold them out together for a clean leave-one-out): flite's
kal/kal16 are festival's kal_diphone database; flite's slt and festival's HTS slt are the same
speaker (CMU ARCTIC slt). SHARED_SPEAKERS lists them.

MBROLA voices are reserved for independent evaluation and are never used here (nor is the
`mbrola` package installed by .ci/install).

Each synthetic utterance starts with LEAD_SILENCE_S of zeros, its phones cover the whole
signal (a trailing pause is added when the engine's audio outlasts its last segment), and
every label is mapped by training/data/phones.json or the utterance is refused (stderr). Files
live in training/out/speech/<engine>/<voice>/<hash>.{wav,json}, the hash taken over the
generator version, engine, voice and text: synthesised once, reused after. Natural
recordings come from training.corpus.load_natural (family = speaker group). Augmented copies
(training/augment.py) are cached the same way under training/out/speech/augmented/.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.io import wavfile

from training import augment as aug
from training.corpus import (
    ESPEAK_VOICE,
    LEAD_SILENCE_S,
    REPO_ROOT,
    Utterance,
    espeak_closures,
    espeak_phones,
    load_natural,
    make_phones,
)
from training.phones import UnknownPhoneError, canonical

GENERATOR_VERSION = 4  # 3: espeak stop closures go to the stop; 4: also a `_|` before it
AUGMENT_VERSION = 1
OUT_DIR = REPO_ROOT / "training" / "out" / "speech"
TEXTS_PATH = Path(__file__).resolve().parent / "data" / "training_texts.json"


@dataclass(frozen=True)
class Voice:
    engine: str  # espeak | festival | flite
    name: str  # the engine's voice id
    family: str  # hold-out unit (engine + synthesis method)
    language: str
    gender: str  # male | female
    scheme: str  # phone scheme of training/data/phones.json
    encoding: str = "utf-8"  # festival: the voice's text encoding
    note: str = ""


#: espeak-ng variants for training (espeak-ng-data/voices/!v; gender from their `gender`
#: lines, else by their pitch lines); the benchmark's m1 m3 m7 f2 f3 f4 are left out.
ESPEAK_VARIANTS: dict[str, str] = {
    "m2": "male",
    "m4": "male",
    "m6": "male",
    "m8": "male",
    "Andy": "male",
    "Mike": "male",
    "f1": "female",
    "f5": "female",
    "Annie": "female",
    "linda": "female",
    "belinda": "female",
    "grandma": "female",
}
ESPEAK_LANGUAGES = ("en", "cmn", "ja", "ms", "it", "fi", "cs", "ru", "ca")
#: the festival languages are read by fewer variants (espeak is the largest family already)
ESPEAK_FEW_VARIANTS = ("m2", "m6", "f1", "Annie")
_ESPEAK_VOICE = {**ESPEAK_VOICE, "it": "it", "fi": "fi", "cs": "cs", "ru": "ru", "ca": "ca"}

_L1, _L2 = "iso-8859-1", "iso-8859-2"
FESTIVAL_VOICES: tuple[Voice, ...] = (
    Voice("festival", "kal_diphone", "festival-diphone", "en", "male", "radio"),
    Voice("festival", "ked_diphone", "festival-diphone", "en", "male", "radio"),
    Voice("festival", "cmu_us_slt_arctic_hts", "festival-hts", "en", "female", "radio"),
    Voice("festival", "pc_diphone", "festival-diphone", "it", "male", "festival-it", _L1),
    Voice("festival", "lp_diphone", "festival-diphone", "it", "female", "festival-it", _L1),
    Voice("festival", "hy_fi_mv_diphone", "festival-diphone", "fi", "male", "festival-fi", _L1),
    Voice("festival", "suo_fi_lj_diphone", "festival-diphone", "fi", "female", "festival-fi", _L1),
    Voice("festival", "czech_dita", "festival-diphone", "cs", "female", "festival-cs", _L2),
    Voice("festival", "czech_machac", "festival-diphone", "cs", "male", "festival-cs", _L2),
    Voice("festival", "czech_ph", "festival-diphone", "cs", "male", "festival-cs", _L2),
    Voice("festival", "czech_krb", "festival-diphone", "cs", "male", "festival-cs", _L2, "a child"),
    Voice("festival", "msu_ru_nsh_clunits", "festival-clunits", "ru", "male", "festival-ru"),
    Voice("festival", "upc_ca_ona_hts", "festival-hts", "ca", "female", "festival-ca", _L1),
    # one speaker (NSK) and one phone set for three languages
    Voice("festival", "hindi_NSK_diphone", "festival-diphone", "hi", "male", "festival-indic"),
    Voice("festival", "marathi_NSK_diphone", "festival-diphone", "mr", "male", "festival-indic"),
    Voice("festival", "telugu_NSK_diphone", "festival-diphone", "te", "male", "festival-indic"),
)
FLITE_VOICES: tuple[Voice, ...] = (
    Voice("flite", "kal", "flite-diphone", "en", "male", "radio", note="8 kHz"),
    Voice("flite", "kal16", "flite-diphone", "en", "male", "radio"),
    Voice("flite", "awb", "flite-cg", "en", "male", "radio", note="Scottish English"),
    Voice("flite", "rms", "flite-cg", "en", "male", "radio"),
    Voice("flite", "slt", "flite-cg", "en", "female", "radio"),
)
ESPEAK_VOICES: tuple[Voice, ...] = tuple(
    Voice("espeak", f"{_ESPEAK_VOICE[lang]}+{variant}", "espeak", lang, gender, f"espeak-{lang}")
    for lang in ESPEAK_LANGUAGES
    for variant, gender in ESPEAK_VARIANTS.items()
    if lang in ESPEAK_VOICE or variant in ESPEAK_FEW_VARIANTS
)
VOICES: tuple[Voice, ...] = ESPEAK_VOICES + FESTIVAL_VOICES + FLITE_VOICES
SYNTHETIC_FAMILIES: tuple[str, ...] = tuple(sorted({v.family for v in VOICES}))
#: voices of different families built from one speaker's recordings
SHARED_SPEAKERS: tuple[tuple[str, ...], ...] = (
    ("festival:kal_diphone", "flite:kal", "flite:kal16"),
    ("festival:cmu_us_slt_arctic_hts", "flite:slt"),
)
#: the pause label each scheme's lead silence and trailing pause get
PAUSE: dict[str, str] = {
    "radio": "pau",
    "festival-it": "#",
    "festival-fi": "#",
    "festival-cs": "#",
    "festival-ru": "pau",
    "festival-ca": "pau",
    "festival-indic": "pau",
}


#: per loaded synthetic utterance, the seconds its synthesis took (recorded in its cache
#: entry), and per family the utterances refused for an unmapped label; for --list
SYNTHESIS_SECONDS: dict[str, float] = {}
REFUSED: Counter[str] = Counter()


def training_texts() -> dict[str, list[str]]:
    data: dict[str, Any] = json.loads(TEXTS_PATH.read_text(encoding="utf-8"))
    return {k: list(v) for k, v in data.items() if not k.startswith("_")}


def _digest(voice: Voice, text: str) -> str:
    key = json.dumps(
        [GENERATOR_VERSION, LEAD_SILENCE_S, voice.engine, voice.name, text], ensure_ascii=False
    )
    return hashlib.sha256(key.encode()).hexdigest()[:16]


def _voice_dir(voice: Voice, root: Path) -> Path:
    return root / voice.engine / voice.name.replace("+", "_")


def segments_to_intervals(
    samples: npt.NDArray[np.int16], sr: int, segments: Sequence[tuple[str, float]], pause: str
) -> tuple[npt.NDArray[np.int16], list[tuple[float, float, str]]]:
    """Engine output (segment name, end s) -> (samples with LEAD_SILENCE_S of zeros first,
    phones covering the whole signal). A phone runs from the previous end to its own; audio
    past the last end becomes a trailing `pause`; a last end past the audio pads zeros."""
    lead = round(LEAD_SILENCE_S * sr)
    out: list[tuple[float, float, str]] = [(0.0, lead / sr, pause)]
    prev = 0.0
    for name, end in segments:
        if end > prev:
            out.append((lead / sr + prev, lead / sr + end, name))
            prev = end
    n_end = lead + len(samples)
    last = out[-1][1]
    body = samples
    if last * sr > n_end:
        pad = int(np.ceil(last * sr)) - n_end
        body = np.concatenate([samples, np.zeros(pad, dtype=np.int16)])
        n_end += pad
    total = n_end / sr
    if total > out[-1][1]:
        out.append((out[-1][1], total, pause))
    return np.concatenate([np.zeros(lead, dtype=np.int16), body]), out


def _synthesise(
    voice: Voice, texts: Sequence[str]
) -> list[tuple[npt.NDArray[np.int16], int, list[tuple[float, float, str]]]]:
    if voice.engine == "espeak":
        res_e = []
        for t in texts:
            samples, sr, phones = espeak_phones(t, voice.name)
            res_e.append((samples, sr, espeak_closures(samples, sr, phones, voice.scheme)))
        return res_e
    if voice.engine == "flite":
        from training import flite

        made = [flite.synthesize(t, voice.name) for t in texts]
    elif voice.engine == "festival":
        from training import festival

        made = festival.synthesize_many(voice.name, texts, voice.encoding)
    else:
        raise ValueError(f"engine={voice.engine!r} not in ('espeak', 'festival', 'flite')")
    res = []
    for syn in made:
        samples, phones = segments_to_intervals(
            syn.samples, syn.sample_rate, syn.segments, PAUSE[voice.scheme]
        )
        res.append((samples, syn.sample_rate, phones))
    return res


def unknown_labels(phones: Iterable[Sequence[Any]], scheme: str) -> list[str]:
    """The labels of `phones` (start, end, label) that training/data/phones.json cannot map."""
    bad = []
    for _a, _b, lab in phones:
        try:
            canonical(str(lab), scheme)
        except UnknownPhoneError:
            bad.append(str(lab))
    return bad


def synthesise_voice(
    voice: Voice, texts: Sequence[str], root: Path | None = None
) -> list[Utterance]:
    """The utterances of `voice` reading `texts` (synthesised once into root, then reused).

    An utterance with a label phones.json does not map is refused (left out, on stderr)."""
    if "mbrola" in voice.name.lower() or voice.name.startswith("mb-"):
        raise ValueError(f"voice={voice.name!r}: MBROLA voices are reserved for evaluation")
    vdir = _voice_dir(voice, root or OUT_DIR)
    vdir.mkdir(parents=True, exist_ok=True)
    digests = [_digest(voice, t) for t in texts]
    missing = [k for k, d in enumerate(digests) if not (vdir / f"{d}.json").exists()]
    if missing:
        t0 = time.perf_counter()
        made = _synthesise(voice, [texts[k] for k in missing])
        seconds = (time.perf_counter() - t0) / len(missing)
        for k, (samples, sr, phones) in zip(missing, made, strict=True):
            wavfile.write(vdir / f"{digests[k]}.wav", sr, samples)
            meta = {
                "engine": voice.engine,
                "voice": voice.name,
                "family": voice.family,
                "language": voice.language,
                "gender": voice.gender,
                "scheme": voice.scheme,
                "text": texts[k],
                "generator_version": GENERATOR_VERSION,
                "synthesis_seconds": round(seconds, 4),
                "sample_rate": sr,
                "phones": [[round(a, 6), round(b, 6), lab] for a, b, lab in phones],
            }
            # the JSON is written last: its presence marks a complete cache entry
            (vdir / f"{digests[k]}.json").write_text(
                json.dumps(meta, ensure_ascii=False, indent=0), encoding="utf-8"
            )
    out = []
    short = voice.name.replace("+", "-").replace("_", "-")
    for k, (text, digest) in enumerate(zip(texts, digests, strict=True)):
        meta = json.loads((vdir / f"{digest}.json").read_text(encoding="utf-8"))
        SYNTHESIS_SECONDS[f"{voice.engine}:{voice.name}:{digest}"] = float(
            meta.get("synthesis_seconds", 0.0)
        )
        bad = unknown_labels(meta["phones"], voice.scheme)
        if bad:
            REFUSED[voice.family] += 1
            print(
                f"training.speech: {voice.engine}:{voice.name} text={text!r}: labels"
                f" {sorted(set(bad))} unknown in scheme={voice.scheme!r}; utterance refused",
                file=sys.stderr,
            )
            continue
        out.append(
            Utterance(
                id=f"trn-{voice.family}-{voice.language}-{short}-{k:02d}",
                wav=vdir / f"{digest}.wav",
                language=voice.language,
                gender=voice.gender,
                voice=f"{voice.engine}:{voice.name}",
                source="synthetic",
                phones=make_phones(((a, b, lab) for a, b, lab in meta["phones"]), voice.scheme),
                text=text,
                family=voice.family,
            )
        )
    return out


def load_synthetic_training(
    families: Sequence[str] | None = None,
    languages: Sequence[str] | None = None,
    root: Path | None = None,
) -> list[Utterance]:
    """Synthetic training utterances of the chosen families and languages (None: all)."""
    texts = training_texts()
    out: list[Utterance] = []
    for voice in VOICES:
        if families is not None and voice.family not in families:
            continue
        if languages is not None and voice.language not in languages:
            continue
        out += synthesise_voice(voice, texts[voice.language], root)
    return out


def augmented_copy(
    utt: Utterance, k: int, seed: int, pool: Sequence[Utterance], root: Path
) -> Utterance:
    """Augmented copy k of `utt` (cached by its audio, phones and chain): a random_chain
    drawn from (seed, utt.id, k); babble from up to 4 other utterances of `pool`."""
    ident = f"{utt.id}\0{k}\0{seed}".encode()
    rng = np.random.default_rng(list(hashlib.sha256(ident).digest()[:8]))
    chain = aug.random_chain(rng, babble_available=len(pool) > 1)
    source_digest = hashlib.sha256(utt.wav.read_bytes()).hexdigest()[:16]
    source_phones = [[round(p.start, 6), round(p.end, 6), p.label] for p in utt.phones]
    key = json.dumps(
        [AUGMENT_VERSION, source_digest, source_phones, chain], sort_keys=True, ensure_ascii=False
    )
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    adir = root / "augmented"
    wav, meta_path = adir / f"{digest}.wav", adir / f"{digest}.json"
    if not meta_path.exists():
        samples, sr = utt.read()
        sources = []
        if any(name == "babble" for name, _ in chain):
            others = [u for u in pool if u.id != utt.id]
            picks = rng.choice(len(others), size=min(4, len(others)), replace=False)
            sources = [others[int(i)].read() for i in picks]
        y, sr2, phones = aug.apply_chain(samples, sr, utt.phones, chain, sources)
        adir.mkdir(parents=True, exist_ok=True)
        wavfile.write(wav, sr2, np.round(np.clip(y, -1, 1 - 1 / 32768) * 32767).astype(np.int16))
        meta = {
            "source": utt.id,
            "chain": chain,
            "sample_rate": sr2,
            "phones": [[round(p.start, 6), round(p.end, 6), p.label] for p in phones],
        }
        meta_path.write_text(json.dumps(meta, ensure_ascii=False), encoding="utf-8")
    meta = json.loads(meta_path.read_text(encoding="utf-8"))
    scale = [(float(a), float(b)) for a, b, _ in meta["phones"]]
    phones = tuple(replace(p, start=a, end=b) for p, (a, b) in zip(utt.phones, scale, strict=True))
    return replace(utt, id=f"{utt.id}-aug{k}", wav=wav, phones=phones)


def load_training(
    families: Sequence[str] | None = None,
    languages: Sequence[str] | None = None,
    augment: int = 0,
    seed: int = 0,
    root: Path | None = None,
) -> list[Utterance]:
    """Synthetic and natural training utterances, plus `augment` augmented copies of each.

    families: None for all, else names from SYNTHETIC_FAMILIES and/or natural speaker groups
    (a natural utterance's `family` is its speaker group, e.g. "mfa-michael"; "natural"
    selects them all). languages: None for all, else codes ("en", "cmn", "ja", "ms", "it",
    "fi", "cs", "ru", "ca", "hi", "mr", "te"). Augmented copies get ids `<id>-aug<k>`;
    their chains depend only on (seed, id, k)."""
    if augment < 0:
        raise ValueError(f"augment={augment!r} < 0")
    base = root or OUT_DIR
    known = set(SYNTHETIC_FAMILIES) | {"natural"}
    natural = load_natural()
    known |= {u.family for u in natural}
    if families is not None:
        bad = sorted(set(families) - known)
        if bad:
            raise ValueError(f"families={bad!r} not in {sorted(known)}")
    utts = load_synthetic_training(families, languages, base)
    for u in natural:
        if families is not None and u.family not in families and "natural" not in families:
            continue
        if languages is not None and u.language not in languages:
            continue
        utts.append(u)
    if augment:
        pool = list(utts)
        utts += [augmented_copy(u, k, seed, pool, base) for u in pool for k in range(augment)]
    return utts


def closure_alignment(utts: Sequence[Utterance]) -> dict[str, tuple[int, float, float, float]]:
    """How each family's phone times sit on its audio, measured at every p between vowels:
    the closure is the longest stretch (5 ms windows, 2.5 ms hop) 30 dB below the vowel
    before. Per family: (count, median p duration, median closure start - p start, median
    closure end - p end), seconds. A closure inside its p (start > 0, end < 0, the burst
    after it) means the times describe the audio; espeak's raw events leave the closure
    before the p (corpus.espeak_closures moves it in)."""
    found: defaultdict[str, list[tuple[float, float, float]]] = defaultdict(list)
    hop, half = 0.0025, 0.0025
    for u in utts:
        ph = u.phones
        if not any(p.cls.canonical == "p" for p in ph):
            continue
        x, sr = u.read()
        for i in range(1, len(ph) - 1):
            p, before, after = ph[i], ph[i - 1], ph[i + 1]
            if p.cls.canonical != "p" or not (before.cls.is_vowel and after.cls.is_vowel):
                continue
            ts = np.arange(before.start + half, after.end - half, hop)
            e = np.array([np.mean(x[int((t - half) * sr) : int((t + half) * sr)] ** 2) for t in ts])
            in_vowel = (ts >= before.start) & (ts < before.end)
            if not in_vowel.any():
                continue
            low = e < np.max(e[in_vowel]) * 1e-3
            best, k = (0, 0, 0), 0
            while k < len(low):
                j = k
                while j < len(low) and low[j]:
                    j += 1
                if j - k > best[0]:
                    best = (j - k, k, j)
                k = j + 1
            if best[0] >= 3:
                found[u.family].append(
                    (p.end - p.start, ts[best[1]] - p.start, ts[best[2] - 1] - p.end)
                )
    out = {}
    for fam, rows in sorted(found.items()):
        arr = np.array(rows)
        med = np.median(arr, axis=0)
        out[fam] = (len(rows), float(med[0]), float(med[1]), float(med[2]))
    return out


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="build/inspect the viseme training data")
    ap.add_argument("--list", action="store_true", help="counts and seconds per group")
    ap.add_argument("--augment", type=int, default=0)
    ap.add_argument(
        "--closures", action="store_true", help="where each family's p closures sit (truth check)"
    )
    ap.add_argument("--family", action="append", help="only these families (repeatable)")
    ap.add_argument("--language", action="append", help="only these languages (repeatable)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    utts = load_training(args.family, args.language, augment=args.augment)
    elapsed = time.perf_counter() - t0
    if args.list:
        counts: Counter[tuple[str, str, str]] = Counter()
        secs: defaultdict[tuple[str, str, str], float] = defaultdict(float)
        voices: defaultdict[tuple[str, str, str], set[str]] = defaultdict(set)
        for u in utts:
            key = (u.family, u.language, u.gender)
            counts[key] += 1
            secs[key] += u.duration
            voices[key].add(u.voice)
        print(
            f"{'family':18s} {'lang':4s} {'gender':7s} {'voices':>6s} {'utts':>5s} {'seconds':>8s}"
        )
        for key in sorted(counts):
            fam, lang, gender = key
            print(
                f"{fam:18s} {lang:4s} {gender:7s} {len(voices[key]):6d} {counts[key]:5d}"
                f" {secs[key]:8.1f}"
            )
        print(f"total {len(utts)} utterances, {sum(u.duration for u in utts):.1f} s")
        refused = ", ".join(f"{f} {n}" for f, n in sorted(REFUSED.items())) or "none"
        print(f"refused (unmapped labels): {refused}")
        print(
            f"synthesis of these {len(SYNTHESIS_SECONDS)} synthetic utterances took"
            f" {sum(SYNTHESIS_SECONDS.values()):.1f} s (as recorded when each was made)"
        )
    print(f"this run: {elapsed:.1f} s (cached entries are reused)")
    if args.closures:
        print("p between vowels: closure (30 dB below the vowel before) relative to the p phone")
        print(f"{'family':18s} {'n':>5s} {'p dur':>7s} {'start':>7s} {'end':>7s}  (ms)")
        for fam, (n, dur, start, end) in closure_alignment(utts).items():
            print(f"{fam:18s} {n:5d} {1000 * dur:7.0f} {1000 * start:+7.0f} {1000 * end:+7.0f}")


if __name__ == "__main__":
    main()
