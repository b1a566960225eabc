"""The compiled LPC kernel gives the formants of the eigenvalue reference path."""

from __future__ import annotations

import numpy as np
import pytest

from lipstream.core import formants, kernels
from lipstream.core.pcm import Framer


def _autocorr(windows: np.ndarray, sr: int, order: int = 12) -> tuple[np.ndarray, float]:
    window, nfft, kept, lagwin = formants._plan(windows.shape[1] - 1, sr, 5000.0, order)
    x = (windows[:, 1:] - 0.97 * windows[:, :-1]) * window
    spec = np.fft.rfft(x, nfft, axis=1)
    pw = spec.real**2 + spec.imag**2
    r = np.fft.irfft(pw[:, : kept + 1], 2 * kept, axis=1)[:, : order + 1] * lagwin
    return r, 2.0 * kept * sr / nfft


def _frames(x: np.ndarray, sr: int) -> np.ndarray:
    fr = Framer(sr)
    return np.concatenate([fr.push(x), fr.flush()])


def _same(a: np.ndarray, b: np.ndarray, tol: float) -> np.ndarray:
    both_nan = np.isnan(a) & np.isnan(b)
    with np.errstate(invalid="ignore"):
        return both_nan | (np.abs(a - b) <= tol)


@pytest.mark.parametrize("order", [4, 12, 40])  # the range Params allows
def test_kernel_equals_levinson_and_eigenvalues(
    natural_speech: tuple[np.ndarray, int], order: int
) -> None:
    x, sr = natural_speech
    rng = np.random.default_rng(0)
    windows = np.concatenate(
        [_frames(x, sr), rng.standard_normal((200, 513)) * 1e-3, np.zeros((5, 513))]
    )
    r, rate = _autocorr(windows, sr, order)
    a, f1, f2, ok = kernels.lpc_formants(r, rate, formants.MIN_FORMANT_HZ, 600.0)
    ref_a = formants.levinson(r, order)
    e1, e2 = formants.formants_from_lpc(ref_a, rate)
    assert ok.all()
    np.testing.assert_allclose(a, ref_a, rtol=1e-9, atol=1e-12)
    assert _same(f1, e1, 1e-6).all() and _same(f2, e2, 1e-6).all()
    assert order < 12 or np.isfinite(f1).mean() > 0.5  # speech has formants
    assert np.isnan(f1[-5:]).all() and (a[-5:, 1:] == 0).all()  # digital silence


def test_rows_that_do_not_converge_take_the_eigenvalue_path(
    natural_speech: tuple[np.ndarray, int], monkeypatch: pytest.MonkeyPatch
) -> None:
    x, sr = natural_speech
    windows = _frames(x[: sr * 2], sr)
    ref = formants.analyse(windows, sr, 5000.0, 12)
    real = kernels.lpc_formants

    def flaky(r: np.ndarray, rate: float, lo: float, bw: float) -> tuple[np.ndarray, ...]:
        a, f1, f2, ok = real(r, rate, lo, bw)
        ok[::3] = False
        f1[::3] = f2[::3] = np.nan
        return a, f1, f2, ok

    monkeypatch.setattr(kernels, "lpc_formants", flaky)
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
    one = np.ones(3)
    with pytest.raises(ValueError, match="inconsistent shapes"):
        kernels.track(
            one,
            one[:2],  # one power value short
            one,
            one,
            one,
            one,
            np.zeros(kernels.TRACK_STATE),
            np.zeros(25),
            np.zeros(200),
            np.zeros(kernels.TRACK_CONSTS),
            np.zeros(4, np.int64),
        )
    with pytest.raises(ValueError, match="inconsistent shapes"):
        kernels.spectral_cues(
            np.zeros((2, 8)), np.ones((2, 9)), np.ones((1, 8)), 4, 1, 6, 1, 2, 3, 1.0, 1.0, 0.3
        )


def test_viseme_cues_equal_the_python_cues(natural_speech: tuple[np.ndarray, int]) -> None:
    from lipstream.core.lipheight import EltStage, LipHeightTracker
    from lipstream.core.params import make_params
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
    stage = VisemeStage(p, 1)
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
        "from lipstream.core import kernels; kernels.warm_up(); "
        "from lipstream.core.session import Session, SessionConfig; "
        "import numpy as np; s = Session(SessionConfig()); "
        "s.push(np.zeros(16000, np.int16).tobytes()); print(kernels.CACHED, len(s.flush()))"
    )
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    # Only a locator that never applies to a plain .py file: no cache location at all.
    env["NUMBA_CACHE_LOCATOR_CLASSES"] = "ZipCacheLocator"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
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
    stage = VisemeStage(Params(), 1)
    for ef in frames:
        stage.observe(ef)
    stage._advance(len(frames))
    norm, ref = SpeakerNorm(), []
    for ef in frames:
        norm.update(ef)
        ref.append(frame_cues(ef, norm))
    np.testing.assert_array_equal(np.array([stage._cues[i] for i in range(30)]), np.array(ref))
    assert stage.speaker.n_bands == norm.n_bands and stage.speaker.lf1 == norm.lf1
