"""Minimal ctypes binding to libflite (Debian `libflite1`): audio + the Segment relation.

`synthesize(text, voice)` returns int16 samples at the voice's rate and the phone segments
(name, end time in seconds) exactly as flite's synthesis placed them: flite builds the
waveform from the Segment relation's `end` times (diphone joins, clustergen frames), so a
segment runs from the previous segment's end to its own. Phone names are flite's CMU set
(festival's `radio` set: aa ae ah ... pau).

Voices are the ones Debian's libflite1 ships as libraries: kal (8 kHz diphone), kal16 (16 kHz
diphone), awb, rms, slt (clustergen). Struct layout from /usr/include/flite/cst_wave.h
(flite 2.2).
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

LIBRARY_NAME = "libflite.so.1"
#: voice -> (shared library, register function)
VOICES: dict[str, tuple[str, str]] = {
    name: (f"libflite_cmu_us_{name}.so.1", f"register_cmu_us_{name}")
    for name in ("kal", "kal16", "awb", "rms", "slt")
}


class FliteError(RuntimeError):
    pass


class _Wave(ctypes.Structure):
    _fields_ = (
        ("type", ctypes.c_char_p),
        ("sample_rate", ctypes.c_int),
        ("num_samples", ctypes.c_int),
        ("num_channels", ctypes.c_int),
        ("samples", ctypes.POINTER(ctypes.c_short)),
    )


@dataclass(frozen=True)
class Synthesis:
    samples: npt.NDArray[np.int16]  # shape (n,), mono
    sample_rate: int
    segments: tuple[tuple[str, float], ...]  # (phone, end time in seconds), in order


class _Engine:
    """Process-wide flite (voices hold global state); calls are serialised by a lock."""

    def __init__(self) -> None:
        try:
            lib = ctypes.CDLL(LIBRARY_NAME)
        except OSError as exc:  # pragma: no cover - depends on the machine
            raise FliteError(f"cannot load {LIBRARY_NAME!r}: {exc}") from exc
        vp, cp = ctypes.c_void_p, ctypes.c_char_p
        for name, restype, argtypes in (
            ("flite_synth_text", vp, (cp, vp)),
            ("utt_wave", ctypes.POINTER(_Wave), (vp,)),
            ("utt_relation", vp, (vp, cp)),
            ("relation_head", vp, (vp,)),
            ("item_next", vp, (vp,)),
            ("item_feat_float", ctypes.c_float, (vp, cp)),
            ("item_feat_string", cp, (vp, cp)),
            ("delete_utterance", None, (vp,)),
        ):
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
        lib.flite_init()
        self._lib = lib
        self._voices: dict[str, int] = {}
        self._voice_libs: list[ctypes.CDLL] = []
        self._lock = threading.Lock()

    def _voice(self, voice: str) -> int:
        if voice not in VOICES:
            raise FliteError(f"voice={voice!r} not in {sorted(VOICES)}")
        if voice not in self._voices:
            so, register = VOICES[voice]
            try:
                vlib = ctypes.CDLL(so)
            except OSError as exc:
                raise FliteError(f"cannot load flite voice {so!r}: {exc}") from exc
            fn = getattr(vlib, register)
            fn.restype, fn.argtypes = ctypes.c_void_p, (ctypes.c_char_p,)
            handle = fn(None)
            if not handle:
                raise FliteError(f"{register} returned no voice")
            self._voice_libs.append(vlib)
            self._voices[voice] = int(handle)
        return self._voices[voice]

    def synthesize(self, text: str, voice: str) -> Synthesis:
        with self._lock:
            lib = self._lib
            utt = lib.flite_synth_text(text.encode("utf-8"), self._voice(voice))
            if not utt:
                raise FliteError(f"flite_synth_text failed for text={text!r}")
            try:
                wave = lib.utt_wave(utt).contents
                if wave.num_channels != 1:
                    raise FliteError(f"flite returned {wave.num_channels} channels")
                n = int(wave.num_samples)
                samples = np.ctypeslib.as_array(wave.samples, shape=(n,)).astype(np.int16)
                segments = []
                item = lib.relation_head(lib.utt_relation(utt, b"Segment"))
                while item:
                    name = lib.item_feat_string(item, b"name").decode("utf-8")
                    segments.append((name, float(lib.item_feat_float(item, b"end"))))
                    item = lib.item_next(item)
                return Synthesis(samples, int(wave.sample_rate), tuple(segments))
            finally:
                lib.delete_utterance(utt)


_ENGINE: _Engine | None = None


def synthesize(text: str, voice: str) -> Synthesis:
    """Synthesise `text` with flite voice `voice` (one of VOICES)."""
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = _Engine()
    return _ENGINE.synthesize(text, voice)
