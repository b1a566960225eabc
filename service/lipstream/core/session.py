"""The sans-I/O session: configuration in, ``push(audio)`` → frames, ``flush()``.

Theory of operation
-------------------
A session owns every piece of per-stream state, stage by stage::

    push(bytes) ─► pcm.decode ─► Framer (window buffer) ─► formants.analyse
        ─► tracker.track (noise floor, last vowel, run length, gender votes: one record)
        ─► EltStage (smoothing + decimation queue) ─► LimitedFilter (look-ahead queue)
        ─► Frame(index, sample, time, key, lip_height)

Chunk sizes never matter: each stage emits exactly what its input determines, so
the same audio split any way gives the same frames.  ``filter="offline"`` and
``"reference"`` hold everything until :meth:`Session.flush`.

A server runs the first stages for many sessions at once (``lipstream.core.batch``):
:meth:`Session.frame_audio`, then one analysis and one ``tracker.track_loop`` call for
all the sessions of a tick (their trackers' records in one ``tracker.Table`` kept across
ticks: :meth:`Session.batch_tracker`), then :meth:`Session.features_in` with each
session's features and tracker outputs.  Alone, a session's record is in a table of its
own; :meth:`Session.flush` frees its slot.

States: ``READY`` (no audio yet) → ``STREAMING`` → ``FLUSHED``.  Bad audio raises
:class:`InvalidInput` *before* any state changes, so the session can carry on;
pushing after flush raises :class:`SessionClosed` (a caller bug).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from lipstream.core import formants, lipheight, reference, sets, tracker
from lipstream.core.errors import LipstreamError
from lipstream.core.formants import AnalysisKey, FrameFeatures
from lipstream.core.frames import Frame
from lipstream.core.labial import LabialModel, subframes
from lipstream.core.pcm import Framer, decode, frame_centre
from lipstream.core.settings import SessionConfig as SessionConfig  # Session(SessionConfig(...))
from lipstream.core.streaming import LimitedFilter
from lipstream.core.visemes import VisemeModel, VisemeStage


class SessionClosed(LipstreamError):
    """push() or flush() after flush(): a bug in the caller."""


class State(enum.Enum):
    READY = "ready"
    STREAMING = "streaming"
    FLUSHED = "flushed"


#: Decided frames labelled per viseme step (one model evaluation); their output sets are
#: one ``sets.frame_fields_many`` call (compiled: about 14 µs a frame one at a time, 10 at
#: three, 7.5 from 64, against ``sets.frame_fields``' 19 for a frame it does not remember:
#: with the heard form, few repeat).
LABEL_BATCH = 256


def _round_lip(lip: float) -> float:
    """Rounded here (as in the JSON), so fields derived from it match any re-derivation."""
    return round(float(lip), 4) if math.isfinite(lip) else 0.0


def output_frames(n_samples: int, sample_rate: int, fps: int) -> int:
    """One output frame per 1/fps of audio: ``ceil(n · fps / sr)``."""
    return -(-n_samples * fps // sample_rate)


def frame_sample(i: int, sample_rate: int, fps: int) -> int:
    return (i * sample_rate) // fps


@dataclass(frozen=True, slots=True)
class Decided:
    """A decided frame as the session made it, before it becomes a :class:`Frame` (kept in
    :attr:`Session.trace` with ``trace=True``): the ELT frame it was decided from (its
    cues), the key image, the lip height (rounded, as sent), the viseme class and the heard
    mouth form (NaN: the model hears none). Training and the benchmarks read these."""

    ef: lipheight.EltFrame
    key: int
    lip: float
    viseme: str
    form: float


class Session:
    """One audio stream's analysis.  Not thread-safe; one per connection."""

    def __init__(
        self,
        config: SessionConfig,
        *,
        labial: LabialModel | None = None,
        viseme_model: VisemeModel | None = None,
        key_rules: Mapping[str, bool] | None = None,
        trace: bool = False,
        table: tracker.Table | None = None,
    ) -> None:
        """``labial``, ``viseme_model``, ``key_rules``: the lip-closure model (D11), the
        viseme model and its key rules where not the packaged ones (training's held-out
        folds put others in); ``trace``: keep every decided frame (:attr:`trace`);
        ``table``: where the tracker's record lives (None: a table of its own; a batch
        moves it into its table on the first tick)."""
        self.config = config
        p = self.params = config.params
        self.state = State.READY
        self.framer = Framer(p.sample_rate)
        self.tracker = lipheight.LipHeightTracker(p, table)
        self.elt = lipheight.EltStage(p, subframes(p))
        self.offline = p.filter in ("offline", "reference", "eq2")
        #: Outputs computed here beyond key and lip height (viseme and the sets).
        self._derived = config.outputs - sets.FRAME_OUTPUTS
        self.filter = LimitedFilter(p, p.lookahead, labial=labial)
        # Visemes see no further ahead than the key images (same look-ahead).
        # (the standard sets are derived from the viseme class, so any derived output
        # needs the classifier, whether or not "viseme" itself is sent)
        self.visemes = (
            VisemeStage(p, p.lookahead, model=viseme_model, rules=key_rules)
            if self._derived or trace
            else None
        )
        #: Every frame decided so far, in order, with ``trace=True`` (else None).
        self.trace: list[Decided] | None = [] if trace else None
        self._held: list[FrameFeatures] = []  # reference filter: whole utterance

    # ------------------------------------------------------------- latency
    @property
    def latency_samples(self) -> int | None:
        """Worst-case audio (samples) needed after a frame's instant before it is
        emitted: window half + smoothing/cue reach + look-ahead.  None if offline."""
        if self.offline:
            return None
        p = self.params
        win, half = self.framer.win, self.framer.half
        worst = 0
        L = p.lookahead_frames  # (the filter's: no whole-utterance filter gets here)
        for i in range(p.fps * 4):  # the pattern of floor(100 i / fps) repeats within
            j = lipheight.decimate_index(i + L, p.fps) + self.elt.reach
            need = frame_centre(j, p.sample_rate) - half + win
            worst = max(worst, need - frame_sample(i, p.sample_rate, p.fps))
        return worst

    @property
    def latency_ms(self) -> float | None:
        s = self.latency_samples
        return None if s is None else 1000.0 * s / self.params.sample_rate

    # ------------------------------------------------------------- stream
    def push(self, data: bytes | bytearray | memoryview | npt.NDArray[np.generic]) -> list[Frame]:
        """Feed audio (PCM bytes in the session's encoding, or a 1-D array)."""
        if self.state is State.FLUSHED:
            raise SessionClosed("push() after flush()")
        return self.features_in(self.frame_audio(data))

    # The two halves of push(), for callers that analyse and track many sessions' windows
    # in one batch (lipstream.core.batch): frame_audio() → formants.analyse and
    # tracker.track → features_in().
    def frame_audio(
        self, data: bytes | bytearray | memoryview | npt.NDArray[np.generic]
    ) -> npt.NDArray[np.float64]:
        """Decode and frame a chunk: the analysis windows that became complete."""
        if self.state is State.FLUSHED:
            raise SessionClosed("push() after flush()")
        x = decode(data, self.config.encoding)  # may raise InvalidInput: nothing changed yet
        self.state = State.STREAMING
        return self.framer.push(x)

    def analysis_key(self) -> AnalysisKey:
        """Sessions with equal keys can share one ``formants.analyse`` call."""
        p = self.params
        return (p.sample_rate, self.framer.win, p.lpc_cutoff_hz, p.lpc_order)

    def batch_tracker(self) -> tracker.LipHeightTracker | None:
        """The tracker, whose record a batch advances with other sessions' in their
        table (``batch.track_many``; then :meth:`features_in` with its outputs), or None
        where the features do not go through the tracker (the whole-utterance filters)."""
        return None if self.params.filter in ("reference", "eq2") else self.tracker

    def features_in(
        self,
        windows_or_feats: npt.NDArray[np.float64] | FrameFeatures,
        tracked: tracker.TrackOut | None = None,
    ) -> list[Frame]:
        """Feed the windows of :meth:`frame_audio` (or their features) downstream;
        ``tracked``: the features' tracker outputs where a batch has advanced
        :meth:`batch_tracker` over them already (None: the session tracks them)."""
        return self._feed(windows_or_feats, final=False, tracked=tracked)

    def flush(self) -> list[Frame]:
        """End of stream: every remaining frame.  The session is then closed."""
        if self.state is State.FLUSHED:
            raise SessionClosed("flush() called twice")
        frames = self._feed(self.framer.flush(), final=True)
        self.state = State.FLUSHED
        self.tracker.close()  # its slot goes back to the table
        return frames

    def _feed(
        self,
        windows: npt.NDArray[np.float64] | FrameFeatures,
        final: bool,
        tracked: tracker.TrackOut | None = None,
    ) -> list[Frame]:
        p = self.params
        feats = (
            windows
            if isinstance(windows, FrameFeatures)
            else formants.analyse(windows, p.sample_rate, p.lpc_cutoff_hz, p.lpc_order)
        )
        n_out = output_frames(self.framer.total, p.sample_rate, p.fps) if final else None
        if p.filter in ("reference", "eq2"):
            self._held.append(feats)
            return self._reference(n_out) if final else []
        if tracked is None:
            tr = self.tracker.push(feats)
        elif len(tracked) == len(feats):
            tr = tracked
        else:  # our bug (a batch's split), not the client's
            raise ValueError(f"{len(tracked)} tracker outputs for {len(feats)} frames")
        out: list[Frame] = []
        decided: list[tuple[lipheight.EltFrame, int, float]] = []
        elt = self.elt.push(tr, feats, final_total=n_out)
        for start in range(0, len(elt), LABEL_BATCH):  # bounded, even for a whole file
            part = elt[start : start + LABEL_BATCH]
            if self.visemes is not None:
                for ef in part:
                    self.visemes.observe(ef)
            end = start + len(part)
            decided.extend(
                self.filter.push_many(
                    part,
                    self.elt.fields[start:end],
                    self.elt.bands[start:end],
                    self.elt.sub_fields[start:end],
                    self.elt.sub_bands[start:end],
                )
            )
            if len(decided) >= LABEL_BATCH:
                out.extend(self._frames(decided))
                decided = []
        if final:
            decided.extend(self.filter.flush())
        out.extend(self._frames(decided))
        return out

    def _frames(self, decided: list[tuple[lipheight.EltFrame, int, float]]) -> list[Frame]:
        """Frames for decided ``(ELT frame, key, lip)``, labelled in one viseme step."""
        if not decided:
            return []
        rounded = [(d, int(key), _round_lip(lip)) for d, key, lip in decided]
        if self.visemes is None:
            return [self._frame(d.index, key, lip) for d, key, lip in rounded]
        labels, heard = self.visemes.label_form_many(rounded)
        heard_forms = heard.tolist()
        if self.trace is not None:
            self.trace += [
                Decided(d, key, lip, v, f)
                for (d, key, lip), v, f in zip(rounded, labels, heard_forms, strict=True)
            ]
        # with each frame's heard mouth form (None: the model hears none, and the sets take
        # the class's form)
        items = [
            (v, key, lip, None if math.isnan(form) else form)
            for (_, key, lip), v, form in zip(rounded, labels, heard_forms, strict=True)
        ]
        extras = sets.frame_fields_many(items, self._derived)
        sr, fps = self.params.sample_rate, self.params.fps
        return [
            Frame(d.index, frame_sample(d.index, sr, fps), d.index / fps, key, lip, extra)
            for (d, key, lip), extra in zip(rounded, extras, strict=True)
        ]

    def _frame(
        self,
        i: int,
        key: int,
        lip: float,
        extra: dict[str, Any] | None = None,
        form: float | None = None,
    ) -> Frame:
        """Frame ``i`` from its key, its lip height (already rounded: ``_round_lip``) and
        its derived fields (None: those of no viseme, as without a viseme stage or for the
        paper's reference, with the mouth form ``form``; None: the unclassified form)."""
        p = self.params
        derived = self._derived
        if extra is None:
            extra = sets.frame_fields(None, key, lip, derived, form) if derived else {}
        return Frame(
            index=i,
            sample=frame_sample(i, p.sample_rate, p.fps),
            time=i / p.fps,
            key=key,
            lip_height=lip,
            extra=extra,
        )

    def _reference(self, n_out: int | None) -> list[Frame]:
        p = self.params
        assert n_out is not None
        feats = (
            FrameFeatures.concat(self._held)
            if self._held
            else formants.analyse(np.zeros((0, 2)), p.sample_rate, p.lpc_cutoff_hz, p.lpc_order)
        )
        elt = lipheight.paper_elt(feats, p, n_out)
        if p.filter == "eq2":
            keys = reference.constant_quantise(elt)
        else:
            keys = reference.reference_filter(elt, p.fps, p.tau1, p.tau2)
        return [self._frame(i, int(keys[i]), _round_lip(float(elt[i]))) for i in range(n_out)]
