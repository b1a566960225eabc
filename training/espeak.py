"""Minimal ctypes binding to libespeak-ng: audio + phoneme events, synchronous mode.

Only what the corpus needs: `synthesize(text, voice)` returns int16 samples at the engine's
sample rate (22050 Hz) and the phoneme events (espeak mnemonics) with their sample positions.
Struct layout follows /usr/include/espeak-ng/speak_lib.h (espeak-ng 1.51).
"""

from __future__ import annotations

import ctypes
import threading
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

LIBRARY_NAME = "libespeak-ng.so.1"

# speak_lib.h enums / flags
AUDIO_OUTPUT_SYNCHRONOUS = 2
ESPEAK_INITIALIZE_PHONEME_EVENTS = 0x0001
ESPEAK_INITIALIZE_DONT_EXIT = 0x8000
ESPEAK_CHARS_UTF8 = 1
ESPEAK_SSML = 0x10
ESPEAK_ENDPAUSE = 0x1000
POS_CHARACTER = 1
EVENT_LIST_TERMINATED = 0
EVENT_WORD = 1
EVENT_SENTENCE = 2
EVENT_END = 5
EVENT_MSG_TERMINATED = 6
EVENT_PHONEME = 7


class _EventId(ctypes.Union):
    _fields_ = (
        ("number", ctypes.c_int),
        ("name", ctypes.c_char_p),
        ("string", ctypes.c_char * 8),
    )


class _Event(ctypes.Structure):
    _fields_ = (
        ("type", ctypes.c_int),
        ("unique_identifier", ctypes.c_uint),
        ("text_position", ctypes.c_int),
        ("length", ctypes.c_int),
        ("audio_position", ctypes.c_int),  # ms
        ("sample", ctypes.c_int),  # sample index in the output stream
        ("user_data", ctypes.c_void_p),
        ("id", _EventId),
    )


_SynthCallback = ctypes.CFUNCTYPE(
    ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(_Event)
)


@dataclass(frozen=True)
class PhonemeEvent:
    """One espeakEVENT_PHONEME: mnemonic and start position in samples."""

    sample: int
    audio_position_ms: int
    phoneme: str


@dataclass(frozen=True)
class Synthesis:
    samples: npt.NDArray[np.int16]  # shape (n,), mono
    sample_rate: int
    events: tuple[PhonemeEvent, ...]


class EspeakError(RuntimeError):
    pass


class _Engine:
    """Process-wide engine (libespeak-ng has global state); calls are serialised by a lock."""

    def __init__(self) -> None:
        try:
            self._lib = ctypes.CDLL(LIBRARY_NAME)
        except OSError as exc:  # pragma: no cover - depends on the machine
            raise EspeakError(f"cannot load {LIBRARY_NAME!r}: {exc}") from exc
        self._lib.espeak_Initialize.restype = ctypes.c_int
        self._lib.espeak_Initialize.argtypes = (
            ctypes.c_int,
            ctypes.c_int,
            ctypes.c_char_p,
            ctypes.c_int,
        )
        self._lib.espeak_SetVoiceByName.argtypes = (ctypes.c_char_p,)
        self._lib.espeak_Synth.argtypes = (
            ctypes.c_void_p,
            ctypes.c_size_t,
            ctypes.c_uint,
            ctypes.c_int,
            ctypes.c_uint,
            ctypes.c_uint,
            ctypes.c_void_p,
            ctypes.c_void_p,
        )
        rate = self._lib.espeak_Initialize(
            AUDIO_OUTPUT_SYNCHRONOUS,
            0,
            None,
            ESPEAK_INITIALIZE_PHONEME_EVENTS | ESPEAK_INITIALIZE_DONT_EXIT,
        )
        if rate <= 0:
            raise EspeakError(f"espeak_Initialize failed: {rate}")
        self.sample_rate = int(rate)
        self._lock = threading.Lock()
        self._chunks: list[npt.NDArray[np.int16]] = []
        self._events: list[PhonemeEvent] = []
        self._callback = _SynthCallback(self._on_synth)  # keep a reference
        self._lib.espeak_SetSynthCallback(self._callback)

    def _on_synth(
        self, wav: ctypes._Pointer[ctypes.c_short], n: int, events: ctypes._Pointer[_Event]
    ) -> int:
        if n > 0 and wav:
            self._chunks.append(np.ctypeslib.as_array(wav, shape=(n,)).astype(np.int16))
        i = 0
        while events[i].type != EVENT_LIST_TERMINATED:
            ev = events[i]
            if ev.type == EVENT_PHONEME:
                name = bytes(ev.id.string).split(b"\0", 1)[0].decode("utf-8", "replace")
                self._events.append(PhonemeEvent(int(ev.sample), int(ev.audio_position), name))
            i += 1
        return 0

    def synthesize(self, text: str, voice: str) -> Synthesis:
        with self._lock:
            if self._lib.espeak_SetVoiceByName(voice.encode()) != 0:
                raise EspeakError(f"voice={voice!r} not accepted by espeak-ng")
            self._chunks, self._events = [], []
            data = text.encode("utf-8") + b"\0"
            flags = ESPEAK_CHARS_UTF8 | ESPEAK_ENDPAUSE | (ESPEAK_SSML if "<" in text else 0)
            err = self._lib.espeak_Synth(data, len(data), 0, POS_CHARACTER, 0, flags, None, None)
            if err != 0:
                raise EspeakError(f"espeak_Synth failed with {err} for text={text!r}")
            samples = np.concatenate(self._chunks) if self._chunks else np.zeros(0, dtype=np.int16)
            return Synthesis(samples, self.sample_rate, tuple(self._events))


_ENGINE: _Engine | None = None


def synthesize(text: str, voice: str) -> Synthesis:
    """Synthesise `text` with espeak-ng voice name `voice` (e.g. "en-us+f3").

    Returns int16 mono samples at `sample_rate` (22050 Hz) and the phoneme events in order;
    each event's `sample` is where that phoneme starts in `samples`.
    """
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = _Engine()
    return _ENGINE.synthesize(text, voice)
