"""Train the packaged viseme classifier (`service/lipstream/data/viseme_model.json`).

    python -m bench.train_visemes [--hidden 24] [--epochs 60] [--seed 0] [--lolo]
                                  [--out service/lipstream/data/viseme_model.json]

Training speech: espeak-ng in en/cmn/ja/ms, voice variants TRAIN_VARIANTS and sentences
TRAIN_SENTENCES, none of which the benchmark corpus (bench/corpus.py: variants m1 m3 m7 f2
f3 f4, its own sentences) uses; so `python -m bench.visemes` scores held-out voices and
texts, and the natural recordings are never seen.  Inputs are taken through the real
engine and `VisemeStage` itself (a recording stand-in for the model), so training and
serving see identical features.  Targets: the viseme of the phone at each frame's time.

The model: standardised inputs → tanh hidden layer → 9 softmax outputs, trained with Adam
on a class-weighted cross-entropy (weights ∝ frequency^-BALANCE, so that rare classes such
as f/v and ʃ/ʒ keep a usable recall), int8-quantised in the JSON.

`--lolo` also reports leave-one-language-out: a model trained without language L, scored
on the benchmark corpus's L (held-out voices too).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.io import wavfile

from bench.corpus import (
    CACHE_DIR,
    COMMA_BREAK,
    ESPEAK_SCHEME,
    ESPEAK_VOICE,
    LANGUAGES,
    LEAD_SILENCE_S,
    Utterance,
    load_corpus,
    make_phones,
)
from bench.phones import UnknownPhoneError, canonical
from bench.visemes import (
    ABBR,
    SPEECH_CLASSES,
    EngineFrame,
    run_engine,
    summarise,
    truth_labels,
)
from lipstream.core.params import DEFAULT_FPS, Params
from lipstream.core.visemes import (
    CLASSES,
    CONTEXT_24,
    KEY_RULES,
    VisemeModel,
    VisemeStage,
    apply_key_rules,
)

FloatArray = npt.NDArray[np.float64]
REPO = Path(__file__).resolve().parents[1]
MODEL_PATH = REPO / "service" / "lipstream" / "data" / "viseme_model.json"
FEATURE_CACHE = REPO / "bench" / "out" / "viseme_features"
TRAIN_DIR = CACHE_DIR / "train_visemes"
FEATURE_VERSION = 2

#: espeak-ng variants used for training only (the benchmark uses m1 m3 m7 f2 f3 f4);
#: genders from the variant files' `gender` lines, else by their pitch lines (robert, paul,
#: iven, Mike: 65–120 Hz; adam, klatt, klatt3: espeak's default male pitch).
TRAIN_VARIANTS: dict[str, str] = {
    "m2": "male",
    "m4": "male",
    "m5": "male",
    "m6": "male",
    "f1": "female",
    "f5": "female",
    "m8": "male",
    "Andy": "male",
    "robert": "male",
    "Annie": "female",
    "linda": "female",
    "aunty": "female",
    "steph": "female",
    "Alicia": "female",
    "anika": "female",
    "grandma": "female",
    "belinda": "female",
    "adam": "male",
    "paul": "male",
    "iven": "male",
    "Mike": "male",
    "klatt": "male",
    "klatt3": "male",
}
#: Training sentences, disjoint from bench/corpus.py SENTENCES, rich in f/v, ʃ/ʒ, w/u, r.
TRAIN_SENTENCES: dict[str, tuple[str, ...]] = {
    "en": (
        "Five wise wolves chose to move south in the fall.",
        "She showed us a short video of the shore.",
        "Would you pour a cup of warm soup for Ruth?",
        "Father saw a large fox jump over the fence.",
        "Cheap shoes usually wear out in a few weeks.",
        "The measure of a good team is how it treats new members.",
        "Kevin gave Sue a violet flower from the garden.",
        "Look at the moon, it is round and bright tonight.",
        "Fish and chips were served with vinegar and salt.",
        "Will you join the choir at the village church?",
        "Thank you for the lovely photo of your father.",
        "Zoe wishes to visit the zoo on Tuesday.",
    ),
    "cmn": (
        "wo3 xi3 huan5 chi1 yu2 he2 mi3 fan4.",
        "ta1 zai4 shu1 dian4 mai3 le5 san1 ben3 shu1.",
        "jin1 tian1 tian1 qi4 hen3 hao3, wo3 men5 qu4 gong1 yuan2.",
        "lao3 shi1 shuo1 hua4 hen3 man4.",
        "fei1 ji1 cong2 shang4 hai3 fei1 dao4 guang3 zhou1.",
        "xiao3 gou3 zai4 cao3 di4 shang4 pao3.",
        "qing3 ni3 bang1 wo3 da3 kai1 chuang1 hu5.",
        "wu3 ge4 ren2 zuo4 zai4 zhuo1 zi5 pang2 bian1.",
        "zhong1 guo2 you3 hen3 duo1 gu3 lao3 de5 cheng2 shi4.",
        "ru2 guo3 ming2 tian1 xia4 yu3, wo3 jiu4 bu2 qu4.",
        "fu4 qin1 he2 mu3 qin1 dou1 hen3 xi3 huan1 wo3.",
        "ni3 yao4 he1 cha2 hai2 shi4 ka1 fei1?",
    ),
    "ja": (
        "わたしは まいあさ おちゃを のみます。",
        "しずかな うみで ふねに のりました。",
        "きょうは そらが とても きれいです。",
        "ふゆに なると ゆきが ふります。",
        "つくえの うえに りんごが みっつ あります。",
        "せんせいに てがみを かきました。",
        "えきの まえで ともだちを まちます。",
        "ちいさい ねこが にわで あそんで います。",
        "らいしゅう おおさかへ いきます。",
        "やまの うえから まちが みえます。",
        "しゅくだいを わすれて、 しかられました。",
        "ふじさんは にほんで いちばん たかい やまです。",
    ),
    "ms": (
        "Ayah saya bekerja di sebuah kilang kereta.",
        "Kucing itu suka tidur di atas sofa.",
        "Cuaca hari ini sangat panas dan lembap.",
        "Wang itu disimpan di dalam beg merah.",
        "Mereka makan nasi goreng dan minum teh.",
        "Kami akan pergi ke sekolah esok pagi.",
        "Fikiran saya jauh ke kampung halaman.",
        "Syarikat itu membina jambatan baharu.",
        "Guru itu mengajar murid membaca dan menulis.",
        "Hujan turun dengan lebat pada waktu malam.",
        "Wartawan itu menulis tentang fesyen terbaru.",
        "Doktor menyuruh dia minum air suam.",
    ),
}

#: espeak mnemonics of the training sentences that bench/data/phones.json lacks (training
#: only; the benchmark's own labels are untouched): label → a label the scheme knows.
TRAIN_ALIASES: dict[str, dict[str, str]] = {
    "espeak-cmn": {"ong": "u", "iA": "A", ";": "j", "y&": "y"},  # ong = [ʊŋ]; ';' = palatal glide
    "espeak-ja": {"_j": "j", "t_s": "ts", "N\\": "N"},
}

BALANCE = 0.5  # class weight ∝ frequency^-BALANCE (0 = none, 1 = fully balanced)
L2 = 1e-4
LEARNING_RATE = 3e-3
BATCH = 256


# ------------------------------------------------------------------------ corpus
def _ssml(text: str) -> str:
    body = re.sub(r"([,、，])\s*", lambda m: m.group(1) + " " + COMMA_BREAK + " ", text)
    return f"<speak>{body}</speak>"


def training_corpus(languages: Sequence[str] = LANGUAGES) -> list[Utterance]:
    """The training utterances (synthesised once into bench/out/corpus/train_visemes/)."""
    TRAIN_DIR.mkdir(parents=True, exist_ok=True)
    out = []
    for lang in languages:
        for variant, gender in TRAIN_VARIANTS.items():
            for k, text in enumerate(TRAIN_SENTENCES[lang]):
                uid = f"trn-{lang}-{variant}-{k:02d}"
                voice = f"{ESPEAK_VOICE[lang]}+{variant}"
                key = json.dumps([1, LEAD_SILENCE_S, voice, text], ensure_ascii=False)
                digest = hashlib.sha256(key.encode()).hexdigest()[:16]
                wav, meta_path = TRAIN_DIR / f"{uid}.wav", TRAIN_DIR / f"{uid}.json"
                meta: dict[str, Any] | None = None
                if wav.exists() and meta_path.exists():
                    meta = json.loads(meta_path.read_text(encoding="utf-8"))
                    if meta.get("hash") != digest:
                        meta = None
                if meta is None:
                    from bench.espeak import synthesize

                    syn = synthesize(_ssml(text), voice)
                    sr = syn.sample_rate
                    lead = round(LEAD_SILENCE_S * sr)
                    samples = np.concatenate([np.zeros(lead, dtype=np.int16), syn.samples])
                    ev = [(lead + e.sample, e.phoneme) for e in syn.events]
                    phones: list[list[Any]] = [[0.0, lead / sr, "_"]]
                    for i, (pos, name) in enumerate(ev):
                        end = min(ev[i + 1][0] if i + 1 < len(ev) else len(samples), len(samples))
                        if end > pos:
                            phones.append([round(pos / sr, 6), round(end / sr, 6), name])
                    wavfile.write(wav, sr, samples)
                    meta = {"hash": digest, "voice": voice, "gender": gender, "phones": phones}
                    meta_path.write_text(json.dumps(meta, ensure_ascii=False), encoding="utf-8")
                labels = _known_labels(meta["phones"], ESPEAK_SCHEME[lang])
                if labels is None:
                    continue
                out.append(
                    Utterance(
                        id=uid,
                        wav=wav,
                        language=lang,
                        gender=gender,
                        voice=voice,
                        source="train",
                        phones=make_phones(labels, ESPEAK_SCHEME[lang]),
                        text=text,
                    )
                )
    return out


def _known_labels(
    phones: Sequence[Sequence[Any]], scheme: str
) -> list[tuple[float, float, str]] | None:
    """Phone triples with labels bench/phones.py knows; an unknown espeak mnemonic is
    retried without its digits (e.g. en `aI3` → `aI`); None if one stays unknown
    (the utterance is then left out, reported on stderr)."""
    out = []
    for a, b, lab in phones:
        alias = TRAIN_ALIASES.get(scheme, {}).get(str(lab), str(lab))
        for cand in (alias, re.sub(r"[0-9]", "", alias)):
            try:
                canonical(cand, scheme)
            except UnknownPhoneError:
                continue
            out.append((float(a), float(b), cand))
            break
        else:
            print(
                f"train_visemes: label {lab!r} unknown in {scheme}; utterance left out",
                file=sys.stderr,
            )
            return None
    return out


# ------------------------------------------------------------------------ features
class _Recorder:
    """Stands in for the model inside VisemeStage: keeps each input, scores all zero."""

    def __init__(self) -> None:
        self.context_24 = CONTEXT_24
        self.inputs: list[FloatArray] = []

    def logits(self, x: FloatArray) -> FloatArray:
        self.inputs.extend(row.copy() for row in x)  # one row per frame, however batched
        return np.zeros((len(x), len(CLASSES)))


@dataclass
class Features:
    """Per-frame arrays over many utterances (n frames)."""

    x: FloatArray  # (n, d) model inputs
    y: npt.NDArray[np.int64]  # (n,) class index, -1 = no truth (noise)
    key: npt.NDArray[np.int64]
    closure: npt.NDArray[np.bool_]
    silence: npt.NDArray[np.bool_]
    utt: list[str]
    lang: list[str]
    gender: list[str]
    source: list[str]


def extract(
    utts: Sequence[Utterance], fps: int = DEFAULT_FPS, lookahead_ms: float | None = None
) -> Features:
    """Model inputs and truth for every frame of `utts` (cached per utterance)."""
    FEATURE_CACHE.mkdir(parents=True, exist_ok=True)
    xs, ys, keys, cls_, sils = [], [], [], [], []
    uid, lang, gender, source = [], [], [], []
    for u in utts:
        cache = FEATURE_CACHE / f"{u.id}-{fps}-{lookahead_ms}-v{FEATURE_VERSION}.npz"
        if cache.exists() and cache.stat().st_mtime >= u.wav.stat().st_mtime:
            z = np.load(cache)
            x, y, k, c, s = z["x"], z["y"], z["key"], z["closure"], z["silence"]
        else:
            rec = _Recorder()

            def make(p: Params, la: int | None, rec: _Recorder = rec) -> VisemeStage:
                return VisemeStage(p, la, model=rec)  # type: ignore[arg-type]

            samples, sr = u.read()
            frames: list[EngineFrame] = run_engine(
                samples, sr, fps=fps, lookahead_ms=lookahead_ms, make_stage=make
            )
            n = sum(1 for f in frames if f.ef.index / fps < u.duration)
            truth = truth_labels(u, n, fps)
            x = np.array(rec.inputs[:n])
            y = np.array([-1 if t is None else CLASSES.index(t) for t in truth], dtype=np.int64)
            k = np.array([f.key for f in frames[:n]], dtype=np.int64)
            c = np.array([f.ef.closure for f in frames[:n]], dtype=bool)
            s = np.array([f.ef.silence for f in frames[:n]], dtype=bool)
            np.savez(cache, x=x, y=y, key=k, closure=c, silence=s)
        xs.append(x)
        ys.append(y)
        keys.append(k)
        cls_.append(c)
        sils.append(s)
        uid += [u.id] * len(y)
        lang += [u.language] * len(y)
        gender += [u.gender] * len(y)
        source += [u.source] * len(y)
    return Features(
        np.concatenate(xs),
        np.concatenate(ys),
        np.concatenate(keys),
        np.concatenate(cls_),
        np.concatenate(sils),
        uid,
        lang,
        gender,
        source,
    )


# ------------------------------------------------------------------------ training
def train(
    x: FloatArray,
    y: npt.NDArray[np.int64],
    hidden: int,
    epochs: int,
    seed: int,
    balance: float = BALANCE,
) -> VisemeModel:
    """Fit the MLP on frames with truth (y ≥ 0)."""
    rng = np.random.default_rng(seed)
    ok = y >= 0
    x, y = x[ok], y[ok]
    mean = x.mean(axis=0)
    scale = x.std(axis=0)
    scale = np.where(scale > 1e-6, scale, 1.0)
    z = (x - mean) / scale
    n, d = z.shape
    c = len(CLASSES)
    counts = np.bincount(y, minlength=c).astype(np.float64)
    cw = np.where(counts > 0, (counts / n + 1e-9) ** -balance, 0.0)
    cw /= (cw * counts).sum() / n
    w1 = rng.normal(0, 1 / np.sqrt(d), (d, hidden))
    b1 = np.zeros(hidden)
    w2 = rng.normal(0, 1 / np.sqrt(hidden), (hidden, c))
    b2 = np.zeros(c)
    params = [w1, b1, w2, b2]
    m = [np.zeros_like(q) for q in params]
    v = [np.zeros_like(q) for q in params]
    step = 0
    for ep in range(epochs):
        lr = LEARNING_RATE * (0.5 * (1 + np.cos(np.pi * ep / epochs)))
        perm = rng.permutation(n)
        for s in range(0, n, BATCH):
            idx = perm[s : s + BATCH]
            zb, yb = z[idx], y[idx]
            h = np.tanh(zb @ w1 + b1)
            lo = h @ w2 + b2
            lo -= lo.max(axis=1, keepdims=True)
            pr = np.exp(lo)
            pr /= pr.sum(axis=1, keepdims=True)
            wb = cw[yb]
            g = pr.copy()
            g[np.arange(len(yb)), yb] -= 1.0
            g *= wb[:, None] / len(yb)
            gw2 = h.T @ g + L2 * w2
            gb2 = g.sum(axis=0)
            gh = (g @ w2.T) * (1 - h * h)
            gw1 = zb.T @ gh + L2 * w1
            gb1 = gh.sum(axis=0)
            step += 1
            for i, gr in enumerate((gw1, gb1, gw2, gb2)):
                m[i] = 0.9 * m[i] + 0.1 * gr
                v[i] = 0.999 * v[i] + 0.001 * gr * gr
                mh = m[i] / (1 - 0.9**step)
                vh = v[i] / (1 - 0.999**step)
                params[i] -= lr * mh / (np.sqrt(vh) + 1e-8)
    return VisemeModel(mean, scale, w1, b1, w2, b2, np.zeros(c))


def _quantised(model: VisemeModel) -> VisemeModel:
    """The model as it will be loaded from its JSON (int8 weights)."""
    return VisemeModel.from_json(model.to_json())


def predict(model: VisemeModel, f: Features, key_rules: bool = True) -> list[str]:
    """Labels as VisemeStage gives them (same scores, same key rules)."""
    scores = model.logits(f.x)
    rules = KEY_RULES if key_rules else {}
    out = []
    for i in range(len(f.y)):
        ef = _FlagFrame(bool(f.closure[i]), bool(f.silence[i]))
        out.append(apply_key_rules(scores[i], ef, int(f.key[i]), rules))  # type: ignore[arg-type]
    return out


@dataclass(frozen=True)
class _FlagFrame:
    closure: bool
    silence: bool


def confusion(
    f: Features, pred: Sequence[str], mask: npt.NDArray[np.bool_] | None = None
) -> dict[str, dict[str, int]]:
    conf: dict[str, dict[str, int]] = {}
    for i, (t, p) in enumerate(zip(f.y, pred, strict=True)):
        if t < 0 or (mask is not None and not mask[i]):
            continue
        row = conf.setdefault(CLASSES[int(t)], {})
        row[p] = row.get(p, 0) + 1
    return conf


def report(name: str, conf: dict[str, dict[str, int]]) -> str:
    s = summarise(conf)
    rec = " ".join(f"{ABBR[c]}={100 * (s['recall'][c] or 0):.0f}" for c in SPEECH_CLASSES)

    def pct(k: str) -> float:
        return 100.0 * float(s[k] or 0.0)

    return (
        f"{name:28s} speech {pct('speech_accuracy'):5.1f}  all {pct('all_accuracy'):5.1f}"
        f"  bal {pct('balanced_accuracy'):5.1f}  min {pct('min_recall'):4.0f}  {rec}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--hidden", type=int, default=24)
    ap.add_argument("--epochs", type=int, default=60)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--balance", type=float, default=BALANCE)
    ap.add_argument("--lolo", action="store_true", help="also leave-one-language-out")
    ap.add_argument("--out", type=Path, default=MODEL_PATH)
    args = ap.parse_args(argv)

    trn = extract(training_corpus())
    evl = extract(load_corpus("all"))
    print(f"train frames {len(trn.y)}, eval frames {len(evl.y)}", file=sys.stderr)
    model = _quantised(train(trn.x, trn.y, args.hidden, args.epochs, args.seed, args.balance))
    print(report("train (seen)", confusion(trn, predict(model, trn))))
    pred = predict(model, evl)
    syn = np.array([s == "synthetic" for s in evl.source])
    print(report("held-out synthetic", confusion(evl, pred, syn)))
    print(report("natural (never seen)", confusion(evl, pred, ~syn)))
    for lang in LANGUAGES:
        m = syn & np.array([g == lang for g in evl.lang])
        print(report(f"  held-out syn {lang}", confusion(evl, pred, m)))
    if args.lolo:
        for lang in LANGUAGES:
            keep = np.array([g != lang for g in trn.lang])
            mdl = _quantised(
                train(trn.x[keep], trn.y[keep], args.hidden, args.epochs, args.seed, args.balance)
            )
            p = predict(mdl, evl)
            m = syn & np.array([g == lang for g in evl.lang])
            print(report(f"LOLO syn {lang}", confusion(evl, p, m)))
            mn = ~syn & np.array([g == lang for g in evl.lang])
            if mn.any():
                print(report(f"LOLO natural {lang}", confusion(evl, p, mn)))
    meta = {
        "trained_by": "bench/train_visemes.py",
        "hidden": args.hidden,
        "epochs": args.epochs,
        "seed": args.seed,
        "balance": args.balance,
        "train_variants": list(TRAIN_VARIANTS),
        "train_frames": int((trn.y >= 0).sum()),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(model.to_json(meta), separators=(",", ":")) + "\n", encoding="utf-8"
    )
    print(f"written {args.out} ({args.out.stat().st_size} bytes)", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
