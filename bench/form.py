"""Mouth-form scores: the ``mouth_form`` of frames against the truth of ``training.form``.

Scores (speech frames only, :class:`FormScore`): Pearson r per utterance, averaged over
utterances; clearly rounded frames (truth ≤ −0.5) shown ≤ −0.25; clearly spread
(truth ≥ +0.5) shown ≥ +0.25; clearly shaped (|truth| ≥ 0.5) shown the other way
(|form| ≥ 0.25, opposite sign).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

CLEAR = 0.5  # |truth| at least this: a clearly rounded / spread frame
SHOWN = 0.25  # |form| at least this: shown rounded / spread


@dataclass
class FormScore:
    """Accumulated form scores over utterances (speech frames only)."""

    rs: list[float] = field(default_factory=list)
    rounded: int = 0
    rounded_shown: int = 0
    spread: int = 0
    spread_shown: int = 0
    wrong: int = 0
    frames: int = 0

    def add(self, truth: FloatArray, form: FloatArray) -> None:
        ok = np.isfinite(truth) & np.isfinite(form)
        t, f = truth[ok], form[ok]
        self.frames += int(ok.sum())
        if len(t) >= 3 and np.std(t) > 1e-6 and np.std(f) > 1e-6:
            self.rs.append(float(np.corrcoef(t, f)[0, 1]))
        r, s = t <= -CLEAR, t >= CLEAR
        self.rounded += int(r.sum())
        self.rounded_shown += int((f[r] <= -SHOWN).sum())
        self.spread += int(s.sum())
        self.spread_shown += int((f[s] >= SHOWN).sum())
        self.wrong += int((f[r] >= SHOWN).sum() + (f[s] <= -SHOWN).sum())

    def merge(self, other: FormScore) -> None:
        self.rs += other.rs
        for k in ("rounded", "rounded_shown", "spread", "spread_shown", "wrong", "frames"):
            setattr(self, k, getattr(self, k) + getattr(other, k))

    def summary(self) -> dict[str, float | int | None]:
        def share(a: int, b: int) -> float | None:
            return a / b if b else None

        return {
            "r": float(np.mean(self.rs)) if self.rs else None,
            "rounded_shown": share(self.rounded_shown, self.rounded),
            "spread_shown": share(self.spread_shown, self.spread),
            "wrong_way": share(self.wrong, self.rounded + self.spread),
            "frames": self.frames,
        }


def row(name: str, s: FormScore) -> str:
    """One markdown row: name | frames | r | rounded shown % | spread shown % | wrong way %."""
    d = s.summary()

    def pct(x: float | int | None) -> str:
        return "-" if x is None else f"{100 * float(x):.0f}"

    r = d["r"]
    return (
        f"| {name} | {d['frames']} | {'-' if r is None else f'{float(r):.2f}'} |"
        f" {pct(d['rounded_shown'])} | {pct(d['spread_shown'])} | {pct(d['wrong_way'])} |"
    )


HEADER = (
    "| held out | speech frames | r | rounded shown rounded % | spread shown spread % |"
    " shown the other way % |\n|---|---|---|---|---|---|"
)
__all__ = ["HEADER", "FormScore", "row"]
