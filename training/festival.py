"""Festival (Debian `festival` + festvox voices) through its batch mode: audio + Segment ends.

`synthesize_many(voice, texts)` runs one `festival -b` process for a whole list of texts of
one voice (festival's start-up, ~0.2 s, is paid once), and returns for each text the int16
samples and the Segment relation's phones with their end times in seconds. Festival builds
the waveform from those segment times (diphone and HTS voices impose them; cluster-unit
voices set them from the selected units), so they are exact for the audio it returns.

Voices read text in their own encoding (Czech ISO-8859-2, Finnish/Italian/Catalan
ISO-8859-1); the script is written in it. Phone names are the voice's phone set (English:
`radio`; see training/data/phones.json for each).
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from scipy.io import wavfile

from training.flite import Synthesis  # the same record: samples, rate, (phone, end s)

FESTIVAL = "festival"
TIMEOUT_BASE_S = 30.0
TIMEOUT_PER_TEXT_S = 10.0


class FestivalError(RuntimeError):
    pass


def _scheme_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _script(voice: str, texts: Sequence[str], out: Path) -> str:
    lines = [f"(voice_{voice})"]
    for k, text in enumerate(texts):
        wav, seg = out / f"{k}.wav", out / f"{k}.seg"
        lines += [
            f"(set! utt (Utterance Text {_scheme_string(text)}))",
            "(utt.synth utt)",
            f"(utt.save.wave utt {_scheme_string(str(wav))} 'riff)",
            f'(set! fd (fopen {_scheme_string(str(seg))} "w"))',
            '(mapcar (lambda (s) (format fd "%s %f\\n" (item.name s) (item.feat s "end")))'
            " (utt.relation.items utt 'Segment))",
            "(fclose fd)",
        ]
    return "\n".join(lines) + "\n"


def synthesize_many(voice: str, texts: Sequence[str], encoding: str = "utf-8") -> list[Synthesis]:
    """Synthesise every text with festival voice `voice` (e.g. "kal_diphone"), in order."""
    if not texts:
        return []
    with tempfile.TemporaryDirectory(prefix="lipstream-festival-") as tmp:
        out = Path(tmp)
        script = out / "run.scm"
        script.write_bytes(_script(voice, texts, out).encode(encoding))
        proc = subprocess.Popen(
            [FESTIVAL, "-b", str(script)],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        try:
            log, _ = proc.communicate(timeout=TIMEOUT_BASE_S + TIMEOUT_PER_TEXT_S * len(texts))
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.communicate()
            raise FestivalError(
                f"festival voice={voice!r} timed out on {len(texts)} texts"
            ) from None
        results = []
        for k, text in enumerate(texts):
            wav, seg = out / f"{k}.wav", out / f"{k}.seg"
            if not (wav.exists() and seg.exists()):
                tail = log.decode(encoding, "replace")[-400:]
                raise FestivalError(f"festival voice={voice!r} failed on text={text!r}: {tail}")
            rate, data = wavfile.read(wav)
            samples = np.asarray(data)
            if samples.ndim != 1 or samples.dtype != np.int16:
                raise FestivalError(
                    f"festival voice={voice!r}: wave {samples.shape} {samples.dtype}"
                )
            segments = []
            for line in seg.read_bytes().decode(encoding).splitlines():
                name, end = line.rsplit(" ", 1)
                segments.append((name, float(end)))
            results.append(Synthesis(samples, int(rate), tuple(segments)))
        return results
