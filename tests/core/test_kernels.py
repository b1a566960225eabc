"""The compiled LPC kernel gives the formants of the eigenvalue reference path."""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core import formants, kernels
from lipstream.core.pcm import Framer


def _frames(x: np.ndarray, sr: int) -> np.ndarray:
    fr = Framer(sr)
    return np.concatenate([fr.push(x), fr.flush()])


def _same(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    both_nan = np.isnan(a) & np.isnan(b)
    with np.errstate(invalid="ignore"):
        return both_nan | (np.abs(a - b) <= tol)


def reference_analyse(
    windows: np.ndarray, sr: int, cutoff: float, order: int
) -> tuple[formants.FrameFeatures, np.ndarray]:
    """formants.analyse in plain numpy, one step per array operation: the
    implementation the compiled kernel replaced (two real FFTs, the autocorrelations by
    inverse FFT, Levinson, the companion-matrix eigenvalues).  Returns the features and
    the LPC polynomials."""
    plan = formants._plan(windows.shape[1] - 1, sr, cutoff, order)
    nfft, kept = plan.nfft, plan.kept
    raw = windows[:, 1:]
    pre = (raw - 0.97 * windows[:, :-1]) * plan.window
    pw = np.abs(np.fft.rfft(pre, nfft, axis=1)[:, : kept + 1]) ** 2
    p0 = np.abs(np.fft.rfft(raw * plan.window, nfft, axis=1)) ** 2
    rate = 2.0 * kept * sr / nfft
    r = np.fft.irfft(pw, 2 * kept, axis=1)[:, : order + 1] * plan.lagwin
    a = formants.levinson(r, order)
    f1, f2 = formants.formants_from_lpc(a, rate)
    ac = np.fft.irfft(pw * np.abs(np.fft.rfft(a, 2 * kept, axis=1)) ** 2, 2 * kept, axis=1)

    binhz = sr / nfft
    lo, hi = int(formants.LOW_BAND_HZ / binhz), int(formants.HIGH_BAND_HZ / binhz)
    band_lo = int(np.ceil(formants.BAND_LO_HZ / binhz))
    scale = 2.0 / (nfft * float(np.sum(plan.window**2))) * 32768.0**2
    power = np.mean(raw**2, axis=1) * 32768.0**2
    cut = p0[:, 1 : kept + 1].sum(axis=1)
    low_ratio = p0[:, 1 : lo + 1].sum(axis=1) / (cut + 1e-20)
    band_power = p0[:, band_lo : kept + 1].sum(axis=1) * scale
    high_ratio = p0[:, hi:].sum(axis=1) / (p0[:, 1:].sum(axis=1) + 1e-20)
    # Pitch: the highest interior local maximum in the lag range, the first if tied.
    lag_lo = max(2, int(rate / formants.F0_MAX))
    lag_hi = min(kept - 2, int(rate / formants.F0_MIN))
    acn = ac / np.maximum(ac[:, :1], 1e-20)
    lags = np.arange(lag_lo, lag_hi + 1)
    v = acn[:, lags]
    peak = (v > acn[:, lags - 1]) & (v >= acn[:, lags + 1])
    v = np.where(peak, v, -np.inf)
    best = v.argmax(axis=1)
    voicing = np.maximum(v[np.arange(len(v)), best], 0.0)
    f0 = np.where(voicing > formants.VOICING_MIN, rate / lags[best], np.nan)
    bands = np.log10(p0 @ formants._mel_matrix(nfft, sr) * scale + 1.0)
    feats = formants.FrameFeatures(
        f1, f2, power, band_power, low_ratio, high_ratio, f0, voicing, bands
    )
    return feats, a


@pytest.mark.parametrize(
    ("sr", "cutoff", "order"),
    [
        (16000, 5000.0, 12),  # the default
        (16000, 5000.0, 4),  # the order range Params allows: 4..40
        (16000, 5000.0, 40),
        (8000, 4000.0, 12),  # the cut-off at Nyquist (8 kHz input)
        (48000, 2000.0, 8),  # the lowest cut-off, the highest rate
        (44100, 8000.0, 18),  # the highest cut-off
    ],
)
def test_analysis_kernel_equals_the_numpy_reference(
    natural_speech: tuple[np.ndarray, int], sr: int, cutoff: float, order: int
) -> None:
    from scipy.signal import resample_poly

    x, sr0 = natural_speech
    x = resample_poly(x[: sr0 * 6], sr, sr0)
    rng = np.random.default_rng(0)
    windows = _frames(x, sr)
    win = windows.shape[1]
    windows = np.concatenate([windows, rng.standard_normal((100, win)) * 1e-3, np.zeros((5, win))])
    got = formants.analyse(windows, sr, cutoff, order)
    ref, ref_a = reference_analyse(windows, sr, cutoff, order)
    assert _same(got.f1, ref.f1, 1e-6).all() and _same(got.f2, ref.f2, 1e-6).all()
    assert order < 12 or np.isfinite(got.f1).mean() > 0.5  # speech has formants
    assert np.isnan(got.f1[-5:]).all()  # digital silence: no resonance
    for name in ("power", "band_power", "low_ratio", "high_ratio", "voicing"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(got.bands, ref.bands, rtol=0, atol=1e-9)
    near_threshold = np.abs(ref.voicing - formants.VOICING_MIN) < 1e-9
    assert (_same(got.f0, ref.f0, 1e-9) | near_threshold).all()
    assert np.isfinite(got.f0).sum() > 10  # the speech is voiced in places
    # The predictors too (the eigenvalue fallback starts from them).
    _, _, ok, a = kernels.analyse_rows(*_kernel_args(windows, sr, cutoff, order))
    assert ok.all()
    np.testing.assert_allclose(a, ref_a, rtol=1e-8, atol=1e-9)


def _kernel_args(windows: np.ndarray, sr: int, cutoff: float, order: int) -> tuple[object, ...]:
    """The arguments formants.analyse passes to kernels.analyse_rows."""
    captured: list[tuple[object, ...]] = []
    real = kernels.analyse_rows

    def spy(*args: object) -> object:
        captured.append(args)
        return real(*args)

    kernels.analyse_rows = spy
    try:
        formants.analyse(windows[:1], sr, cutoff, order)
    finally:
        kernels.analyse_rows = real
    return (windows, *captured[0][1:])


def test_aberth_roots_equal_numpy_roots() -> None:
    """LPC-like polynomials (resonance pairs spread over the band, a few real roots):
    every root to 1e-9 (1e-6 at degree 40) where the iteration reports convergence, and
    it converges on all of them up to degree 24 (at 40, where a few rows may not, the
    eigenvalue path takes them: the test below)."""
    rng = np.random.default_rng(1)
    for p in (2, 5, 12, 24, 40):
        converged = 0
        for _ in range(50):
            n_real = p % 2 + (2 * int(rng.integers(0, 2)) if p > 2 else 0)
            n_pairs = (p - n_real) // 2
            step = (np.pi - 0.2) / max(n_pairs, 1)
            angs = np.linspace(0.1, np.pi - 0.1, n_pairs) + rng.uniform(-0.3, 0.3, n_pairs) * step
            angs = np.clip(angs, 0.05, np.pi - 0.05)  # (a pair near the axis is a double root)
            pairs = rng.uniform(0.5, 0.99, n_pairs) * np.exp(1j * angs)
            reals = np.linspace(-0.8, 0.8, n_real) + rng.uniform(-0.1, 0.1, n_real)
            roots = np.concatenate([pairs, pairs.conj(), reals])
            a = np.real(np.poly(roots))
            zr, zi, scratch = np.empty(p), np.empty(p), np.empty((6, p))
            if not kernels._aberth_row(a, zr, zi, scratch):
                continue
            converged += 1
            dist = np.abs((zr + 1j * zi)[:, None] - roots[None, :])
            tol = 1e-9 if p <= 24 else 1e-6  # (degree 40: the coefficients' rounding alone)
            assert dist.min(axis=1).max() < tol and dist.min(axis=0).max() < tol
        assert converged == 50 if p <= 24 else converged >= 45, (p, converged)


def test_rows_that_do_not_converge_take_the_eigenvalue_path(
    natural_speech: tuple[np.ndarray, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    x, sr = natural_speech
    windows = _frames(x[: sr * 2], sr)
    ref = formants.analyse(windows, sr, 5000.0, 12)
    real = kernels.analyse_rows

    def flaky(*args: object) -> tuple[np.ndarray, ...]:
        feats, bands, ok, a = real(*args)
        ok[::3] = False
        feats[:2, ::3] = np.nan
        return feats, bands, ok, a

    monkeypatch.setattr(kernels, "analyse_rows", flaky)
    got = formants.analyse(windows, sr, 5000.0, 12)
    assert _same(got.f1, ref.f1, 1e-6).all() and _same(got.f2, ref.f2, 1e-6).all()
    assert np.isfinite(got.f1[::3]).any()


def test_kernels_refuse_inconsistent_shapes() -> None:
    """numba does not check bounds: a wrong shape must raise, not read past an array."""
    with pytest.raises(ValueError, match="inconsistent shapes"):
        kernels.viseme_cues(
            np.zeros((2, kernels.VISEME_FIELDS)),
            np.zeros((2, 18)),
            np.ones(6),
            np.zeros(3),  # the speaker's band means must have one value per band
            np.ones(kernels.VISEME_CONSTS),
            54,
        )
    windows = np.zeros((2, 513))
    args = _kernel_args(windows, 16000, 5000.0, 12)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        kernels.analyse_rows(windows[:, :400], *args[1:])  # windows shorter than the window
    with pytest.raises(ValueError, match="inconsistent shapes"):
        kernels.analyse_rows(windows, *args[1:6], np.ones((5, 13)), *args[7:])  # cos table


def _raw_cue_model() -> object:
    """The packaged model without its cue statistics: a stage that keeps raw cues."""
    import dataclasses

    from lipstream.core.visemes import default_model

    return dataclasses.replace(default_model(), cue_mean=None, cue_var=None)


def test_cue_z_equals_a_plain_running_mean_and_variance() -> None:
    """kernels.cue_z (visemes.CueNorm) against the update written out in Python."""
    from lipstream.core.visemes import CueNorm

    rng = np.random.default_rng(1)
    raw = rng.normal(3.0, 2.0, size=(40, 5))
    speech = rng.random(40) > 0.3
    m0, v0 = np.zeros(5), np.array([1.0, 4.0, 0.25, 1e-6, 2.0])
    norm = CueNorm(m0, v0, prior=4.0, memory=10.0)
    got = np.concatenate([norm.push(raw[:13], speech[:13]), norm.push(raw[13:], speech[13:])])
    m, v, c = m0.copy(), v0.copy(), 4.0
    want = []
    for x, sp in zip(raw, speech, strict=True):
        if sp:
            c = min(c + 1.0, 10.0)
            d = x - m
            m = m + d / c
            v = v + (d * d - v) / c
        want.append((x - m) / np.sqrt(np.maximum(v, norm.floor)))
    np.testing.assert_allclose(got, np.array(want), rtol=1e-12, atol=1e-12)
    # after a few seconds of one voice its cues are centred and of unit spread
    long = rng.normal(3.0, 2.0, size=(400, 5))
    z = CueNorm(m0, v0, prior=4.0, memory=200.0).push(long, np.ones(400, bool))[200:]
    assert np.all(np.abs(z.mean(axis=0)) < 0.3) and np.all(np.abs(z.std(axis=0) - 1.0) < 0.2)


def test_viseme_cues_equal_the_python_cues(natural_speech: tuple[np.ndarray, int]) -> None:
    from lipstream.core.lipheight import EltStage
    from lipstream.core.params import make_params
    from lipstream.core.tracker import LipHeightTracker
    from lipstream.core.visemes import SpeakerNorm, VisemeStage, frame_cues

    x, sr = natural_speech
    p = make_params(sample_rate=sr)
    fr = Framer(sr)
    feats = formants.analyse(np.concatenate([fr.push(x), fr.flush()]), sr, 5000.0, 12)
    n_out = len(feats) * p.fps // 100
    elt = EltStage(p).push(LipHeightTracker(p).push(feats), feats, final_total=n_out)
    norm = SpeakerNorm()
    ref = []
    for ef in elt:
        norm.update(ef)
        ref.append(frame_cues(ef, norm))
    stage = VisemeStage(p, 1, model=_raw_cue_model())
    for ef in elt:
        stage.observe(ef)
    stage._advance(len(elt))
    got = np.array([stage._cues[ef.index] for ef in elt])
    np.testing.assert_array_equal(got, np.array(ref))
    assert stage.speaker.lf1 == norm.lf1 and np.array_equal(stage.speaker.bands, norm.bands)
    assert len(elt) > 25


def test_no_writable_cache_means_compiled_in_memory_not_a_crash(tmp_path: object) -> None:
    """A read-only install (no writable __pycache__, no NUMBA_CACHE_DIR, no home) must
    still run: numba refuses ``cache=True`` there, and the kernels compile uncached."""
    import os
    import subprocess
    import sys

    code = (
        "from lipstream.core import kernels, warm; warm.warm_up(); "
        "from lipstream.core.session import Session, SessionConfig; "
        "import numpy as np; s = Session(SessionConfig()); "
        "s.push(np.zeros(16000, np.int16).tobytes()); print(kernels.CACHED, len(s.flush()))"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    # Only a locator that never applies to a plain .py file: no cache location at all.
    env["NUMBA_CACHE_LOCATOR_CLASSES"] = "ZipCacheLocator"
    from harness import deadline

    out = subprocess.run(
        [sys.executable, "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=deadline(240),
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[0] == "False"


def test_viseme_cues_without_band_energies_equal_the_python_cues() -> None:
    """Frames with no band vector (not from the streaming ELT) take the same kernel."""
    from lipstream.core.lipheight import EltFrame
    from lipstream.core.params import Params
    from lipstream.core.visemes import SpeakerNorm, VisemeStage, frame_cues

    rng = np.random.default_rng(0)
    frames = [
        EltFrame(
            index=i,
            height=0.1,
            closure=i % 3 == 0,
            silence=i % 7 == 0,
            period=i % 3,
            f1=float(rng.uniform(300, 900)),
            f2=float(rng.uniform(900, 2500)),
            power_db=50.0,
            low_ratio=0.3,
            high_ratio=0.1,
            f0=120.0,
        )
        for i in range(30)
    ]
    stage = VisemeStage(Params(), 1, model=_raw_cue_model())
    for ef in frames:
        stage.observe(ef)
    stage._advance(len(frames))
    norm, ref = SpeakerNorm(), []
    for ef in frames:
        norm.update(ef)
        ref.append(frame_cues(ef, norm))
    np.testing.assert_array_equal(np.array([stage._cues[i] for i in range(30)]), np.array(ref))
    assert stage.speaker.n_bands == norm.n_bands and stage.speaker.lf1 == norm.lf1
