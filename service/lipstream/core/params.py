"""Every constant of the method in one place, with where it comes from.

Paper = Furukawa et al., *Voice Animator: Automatic Lip-Synching in Limited Animation by
Audio*, ACE 2017 ([VA] in docs/METHOD.md, which describes the method).  §3.1 gives the
lip-height estimate, §3.2 the limited-animation filter.  Constants that lipstream
changes are listed as *departures* (``D1`` ...); each has a switch in :class:`Params`, so
that what it buys is measured by switching it off (bench/RESULTS.md, "Departures from the
paper (each switched off in turn)").
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, fields, replace
from typing import Any, Final, Literal, TypeAlias

from lipstream.core.errors import InvalidInput

#: Input sample rates accepted everywhere.
ALLOWED_RATES: tuple[int, ...] = (8000, 16000, 22050, 24000, 32000, 44100, 48000)
#: Output frame rates: film/anime 24, PAL video 25, NTSC/web 30, games 60 (and friends).
ALLOWED_FPS: tuple[int, ...] = (12, 15, 24, 25, 30, 48, 50, 60)
GENDERS: tuple[str, ...] = ("auto", "male", "female")
#: ``eq2`` is the paper's foil (§3.2, Eq. 2: constant thresholds 1/3, 2/3 on the ELT of
#: §3.1 as printed), kept to measure what the adaptive filter buys.
FILTERS: tuple[str, ...] = ("streaming", "offline", "reference", "eq2")
POWER_MODES: tuple[str, ...] = ("adaptive", "fixed")
#: How lipstream's filter picks the drawing (D10): ``levels`` from what each frame is
#: (closure, pause, opening level); ``peaks`` the paper's one opening per ELT peak.
KEY_MODES: tuple[str, ...] = ("levels", "peaks")

# --- §3.1, lip motion estimation --------------------------------------------------
PRE_EMPHASIS = 0.97  # §3.1: "pre-emphasized by 1 − 0.97 z⁻¹"
WINDOW_S = 0.032  # §3.1: "32 [ms] of hamming window"
HOP_S = 0.010  # §3.1: "shifting it by 10 [ms]"
ANALYSIS_RATE_HZ = 100  # 1 / HOP_S: the ELT is computed at 100 Hz before downsampling
#: §3.1: centre formants (centerF1, centerF2) by gender.
CENTRE_FORMANTS: dict[str, tuple[float, float]] = {
    "male": (500.0, 1450.0),
    "female": (500.0, 1600.0),
}
ROTATION_DEG = 25.0  # §3.1: axes "rotated ... counterclockwise by 25 degrees"
HEIGHT_SCALE = 0.5  # §3.1, Eq. 1: lip height = 0.5 + height scale · logF1′
CONSONANT_ALPHA = 0.5  # §3.1: consonant height = α · previous vowel height, α = 0.5
VOICELESS_S = 0.2  # Table 1: low power for ≥ 0.2 s ⇒ voiceless
VOICELESS_DECAY = 0.5  # §3.1: decay 0.5 per frame (instead of Ishi et al.'s 0.9)
PAPER_SMOOTHING = 9  # §3.1: "a 9-frame sized smoothing filter" (at 100 Hz)
#: §4: "The threshold mentioned ... was 10^4" — mean square of int16 amplitude.
PAPER_POWER_THRESHOLD = 1.0e4

# --- §3.2, animation filtering ------------------------------------------------------
TAU1 = 0.01  # Eq. 3
TAU2 = 0.02  # Eq. 4
PAPER_FPS = 24  # the frame-counted constants below are given at 24 fps
#: The output frame rate when none is asked for: the paper's.
DEFAULT_FPS = PAPER_FPS
DISK_FRAMES = 5  # §3.2: Poisson disk "of five frames"
DILATION_FRAMES = 2  # §3.2: "the size of the dilation window is 2 frames"
EMPH_LONG = 9  # Table 2: 9 ≤ l
EMPH_MID = 6  # Table 2: 6 ≤ l < 9
EMPH_INSERT = 3  # Table 2: "inserting three frames"
POISSON_SEED = 0  # the reference filter's sampling is seeded, hence deterministic
#: Default look-ahead (ms) of the streaming filter: one frame at 24 fps, past which more
#: look-ahead adds latency for little more agreement with the offline filter
#: (bench/RESULTS.md, "Streaming vs offline (look-ahead)").
DEFAULT_LOOKAHEAD_MS = 42.0


class Offline(enum.Enum):
    """The type of :data:`OFFLINE` (an enum of one, so that type checkers tell it from
    a number of frames)."""

    OFFLINE = "offline"


#: The look-ahead of the ``offline`` filter: no causal limit, the whole future (each
#: frame decided at the end of the stream). The engine's one spelling of "offline"; a
#: look-ahead that is a number is a number of frames, and "the default" is a settings'
#: ``lookahead_ms=None``, resolved by :func:`make_params` before any stage is built.
OFFLINE: Final = Offline.OFFLINE
#: A stage's look-ahead ``L`` in output frames: frame ``t`` is decided once frame
#: ``t + L`` has arrived; an int >= 0, or :data:`OFFLINE`
#: (:attr:`Params.lookahead` gives the one a stream runs with).
Lookahead: TypeAlias = int | Literal[Offline.OFFLINE]


def check_lookahead(lookahead: Lookahead) -> Lookahead:
    """``lookahead`` if it is one (:data:`Lookahead`); ValueError otherwise (a caller's
    mistake: ``None`` is no look-ahead here, and no number of frames is negative)."""
    if lookahead is OFFLINE or (
        isinstance(lookahead, int) and not isinstance(lookahead, bool) and lookahead >= 0
    ):
        return lookahead
    raise ValueError(f"lookahead={lookahead!r} is not a number of frames >= 0 nor OFFLINE")


def lookahead_reach(most: int, lookahead: Lookahead) -> int:
    """How far past frame ``t`` (frames) a stage reads that would read ``most`` frames
    ahead: all ``most`` offline, else no further than the look-ahead."""
    lookahead = check_lookahead(lookahead)
    return most if lookahead is OFFLINE else min(most, lookahead)


def scale_frames(n_at_24: int, fps: int) -> int:
    """A frame count given at the paper's 24 fps, at ``fps`` (at least 1).

    The disk size, hold lengths and insert lengths of §3.2 are durations in frames
    at 24 fps; at 60 fps a 5-frame disk becomes round(5 · 60/24) = 12 frames.
    The 2-frame dilation window is *not* scaled: it means "this frame and the
    next", the afterimage of one drawing.
    """
    return max(1, round(n_at_24 * fps / PAPER_FPS))


@dataclass(frozen=True, slots=True)
class Params:
    """Analysis settings of one stream.  Build with :func:`make_params` to validate.

    Defaults are lipstream's; ``Params.paper()`` gives the paper's §3.1 as printed.
    """

    sample_rate: int = 16000
    fps: int = DEFAULT_FPS
    gender: str = "auto"
    filter: str = "streaming"
    #: Look-ahead of the streaming filter in ms, a number: a settings' ``None`` ("the
    #: default") is resolved by :func:`make_params`. Unused by the whole-file filters.
    lookahead_ms: float = DEFAULT_LOOKAHEAD_MS

    # analysis (D1: LPC on a band-limited spectrum at an internal rate; bench/formants)
    lpc_cutoff_hz: float = 5000.0
    lpc_order: int = 12
    # power classification (D2: adaptive to the noise floor; paper: fixed 1e4)
    power: str = "adaptive"
    power_threshold: float = PAPER_POWER_THRESHOLD
    # §3.1 constants
    alpha: float = CONSONANT_ALPHA
    decay: float = VOICELESS_DECAY
    smoothing: int = 5  # D3: 5-frame smoothing (paper 9) keeps 40–80 ms closures
    # §3.2 constants
    tau1: float = TAU1
    tau2: float = TAU2
    # departures of lipstream's filter (each switchable)
    keys: str = "levels"  # D10: key images by level ("peaks": §3.2's per-peak Eq. 3–5)
    closure_detect: bool = True  # D4: acoustic closure / nasal-murmur / silence detector
    labial_closure: bool = True  # D11: closed lips heard (core/labial.py) close / reopen keys
    valley_keys: bool = True  # D5: ELT valleys are key frames, protected from dilation
    min_valley_depth: float = 0.08  # D5: shallower valleys stay partly open
    valley_close_below: float = 1.0  # D5: only valleys below this (0..1) close
    causal_emphasis: bool = True  # D6: Table 2 emphasis by hold length so far
    quantiser: str = "eq5"  # D7: "level" = Eq. 5 capped by absolute levels; "eq5"
    part_level: float = 0.25  # D7: normalised height from which the mouth is partly open
    open_level: float = 0.6  # D7/D10: normalised height from which it is open
    close_valley_depth: float = 0.25  # D7: a valley this deep below its peak closes
    disk: int = DISK_FRAMES  # key-frame spacing at 24 fps (§3.2's disk)
    horizon: int = 1  # D9: frames past t that dilation/erosion may use (0 = unbounded)

    @property
    def lookahead_frames(self) -> int:
        """L, the streaming filter's look-ahead in output frames: the whole frames that fit
        in ``lookahead_ms``, but at least one whenever ``lookahead_ms > 0`` (at 12 and 15 fps
        the default 42 ms is less than a frame; it is rounded up to one frame, 83 / 67 ms,
        rather than silently becoming the zero-look-ahead mode).  ``lookahead_ms = 0``
        asks for that mode explicitly."""
        ms = self.lookahead_ms
        frames = math.floor(ms * self.fps / 1000.0 + 1e-9)
        return max(1, frames) if ms > 0 else 0

    @property
    def lookahead(self) -> Lookahead:
        """The look-ahead the causal stages run with (the key filter, D11's closures, the
        visemes): :data:`OFFLINE` for ``filter="offline"`` (the same code seeing the whole
        utterance), else :attr:`lookahead_frames` (``reference`` and ``eq2`` hold the
        whole utterance themselves)."""
        return OFFLINE if self.filter == "offline" else self.lookahead_frames

    def with_(self, **changes: Any) -> Params:
        return make_params(**{**self.as_dict(), **changes})

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def paper(cls, **changes: Any) -> Params:
        """§3.1 as printed: fixed power threshold, 9-frame smoothing, reference filter."""
        base = dict(
            power="fixed",
            smoothing=PAPER_SMOOTHING,
            filter="reference",
            closure_detect=False,
            valley_keys=False,
            causal_emphasis=False,
            keys="peaks",
        )
        base.update(changes)
        return make_params(**base)


#: The :class:`Params` fields that are settings of their own (``start`` fields, query
#: parameters and command-line options of their own), hence not tuning.
TOP_LEVEL_PARAMS: tuple[str, ...] = ("sample_rate", "fps", "gender", "filter", "lookahead_ms")
#: The names tuning may set (``start.tuning``, ``/v1/analyze`` query parameters,
#: ``--set NAME=VALUE``): every :class:`Params` field but :data:`TOP_LEVEL_PARAMS`, taken
#: from Params itself so that a new engine setting is tunable without a protocol change.
TUNING_PARAMS: tuple[str, ...] = tuple(
    f.name for f in fields(Params) if f.name not in TOP_LEVEL_PARAMS
)


def make_params(**kw: Any) -> Params:
    """Validated :class:`Params`; raises :class:`InvalidInput` naming the bad value.

    ``lookahead_ms=None`` (a settings' "the default") becomes
    :data:`DEFAULT_LOOKAHEAD_MS` here, the one place it is resolved."""
    known = {f.name for f in fields(Params)}
    unknown = sorted(set(kw) - known)
    if unknown:
        raise InvalidInput(f"unknown setting(s) {unknown!r}; known: {sorted(known)!r}")
    if "lookahead_ms" in kw and kw["lookahead_ms"] is None:
        kw = {**kw, "lookahead_ms": DEFAULT_LOOKAHEAD_MS}
    p = replace(Params(), **kw)
    _check(p)
    if p.lpc_cutoff_hz > p.sample_rate / 2:
        # 8 kHz telephony: analyse up to the Nyquist frequency.
        p = replace(p, lpc_cutoff_hz=float(p.sample_rate / 2))
    return p


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _finite(v: object) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check(p: Params) -> None:
    if not _is_int(p.sample_rate) or p.sample_rate not in ALLOWED_RATES:
        raise InvalidInput(f"sample_rate={p.sample_rate!r} not in {ALLOWED_RATES}")
    if not _is_int(p.fps) or p.fps not in ALLOWED_FPS:
        raise InvalidInput(f"fps={p.fps!r} not in {ALLOWED_FPS}")
    if p.gender not in GENDERS:
        raise InvalidInput(f"gender={p.gender!r} not in {GENDERS}")
    if p.filter not in FILTERS:
        raise InvalidInput(f"filter={p.filter!r} not in {FILTERS}")
    if p.power not in POWER_MODES:
        raise InvalidInput(f"power={p.power!r} not in {POWER_MODES}")
    if not _finite(p.lookahead_ms) or not 0 <= p.lookahead_ms <= 1000:
        raise InvalidInput(f"lookahead_ms={p.lookahead_ms!r} must be a number in 0..1000")
    if not _finite(p.lpc_cutoff_hz) or not 2000 <= p.lpc_cutoff_hz <= 8000:
        raise InvalidInput(f"lpc_cutoff_hz={p.lpc_cutoff_hz!r} must be in 2000..8000")
    if not _is_int(p.lpc_order) or not 4 <= p.lpc_order <= 40:
        raise InvalidInput(f"lpc_order={p.lpc_order!r} must be an integer in 4..40")
    if not _finite(p.power_threshold) or p.power_threshold <= 0:
        raise InvalidInput(f"power_threshold={p.power_threshold!r} must be > 0")
    if p.keys not in KEY_MODES:
        raise InvalidInput(f"keys={p.keys!r} not in {KEY_MODES}")
    if p.quantiser not in ("level", "eq5"):
        raise InvalidInput(f"quantiser={p.quantiser!r} not in ('level', 'eq5')")
    for name in (
        "alpha",
        "decay",
        "tau1",
        "tau2",
        "min_valley_depth",
        "valley_close_below",
        "part_level",
        "open_level",
        "close_valley_depth",
    ):
        v = getattr(p, name)
        if not _finite(v) or not 0 <= v <= 1:
            raise InvalidInput(f"{name}={v!r} must be a number in 0..1")
    if not _is_int(p.smoothing) or p.smoothing < 1 or p.smoothing > 15 or p.smoothing % 2 == 0:
        raise InvalidInput(f"smoothing={p.smoothing!r} must be an odd integer in 1..15")
    if not _is_int(p.horizon) or not 0 <= p.horizon <= 12:
        raise InvalidInput(f"horizon={p.horizon!r} must be an integer in 0..12")
    if not _is_int(p.disk) or not 1 <= p.disk <= 12:
        raise InvalidInput(f"disk={p.disk!r} must be an integer in 1..12")
    for name in ("closure_detect", "labial_closure", "valley_keys", "causal_emphasis"):
        if not isinstance(getattr(p, name), bool):
            raise InvalidInput(f"{name}={getattr(p, name)!r} must be true or false")
