"""The paper's §3.2 steps, each on a hand-made input with a known answer."""

from __future__ import annotations

import numpy as np

from lipstream.core import reference as ref


def test_cut_points() -> None:
    elt = np.array([0.5, 0.2, 0.1, 0.4, 0.8, 0.3, 0.3, 0.6, 0.2])
    assert ref.cut_points(elt) == [0, 2, 6]


def test_segment_thresholds_eq3_eq4() -> None:
    elt = np.array([0.5, 0.2, 0.1, 0.4, 0.8, 0.3, 0.3, 0.6, 0.2])
    t1, t2 = ref.segment_thresholds(elt, 0.01, 0.02)
    # segment [2, 6): min 0.1, max 0.8
    assert t1[3] == 0.1 + 0.01
    assert t2[3] == (0.8 - 0.1) / 2 + 0.1 + 0.02
    q = ref.quantise(elt, t1, t2)
    assert list(q[2:6]) == [0, 1, 2, 1]


def test_constant_thresholds_eq2() -> None:
    assert list(ref.constant_quantise(np.array([0.0, 0.33, 0.34, 0.66, 0.67, 1.0]))) == [
        0,
        0,
        1,
        1,
        2,
        2,
    ]


def test_poisson_keys_respect_disk_and_keep_maxima() -> None:
    keys = ref.poisson_keys(60, [10, 30], 5, seed=1)
    assert 10 in keys and 30 in keys
    others = [k for k in keys if k not in (10, 30)]
    for k in others:
        assert all(abs(k - j) >= 5 for j in keys if j != k)
    assert ref.poisson_keys(60, [10, 30], 5, seed=1) == keys  # deterministic


def test_dilation_two_frames() -> None:
    v = np.array([-1, -1, 2, -1, 0, 1, -1])
    assert list(ref.dilate(v)) == [-1, 2, 2, 0, 1, 1, -1]


def test_erosion_with_one_between_closed_and_open() -> None:
    v = np.array([0, -1, -1, -1, 2, -1, -1, -1, -1, 0, -1, -1, 1])
    assert list(ref.erode_blanks(v)) == [0, 0, 1, 2, 2, 2, 1, 1, 0, 0, 0, 1, 1]


def test_emphasis_table2() -> None:
    e = ref.emphasise
    assert list(e(np.array([0] + [2] * 9 + [0]), 24)) == [0, 2, 2, 2, 1, 1, 1, 2, 2, 2, 0]  # (a)
    assert list(e(np.array([0] + [2] * 6 + [0]), 24)) == [0, 2, 2, 2, 1, 2, 2, 0]  # (b)
    assert list(e(np.array([2] + [1] * 9 + [0]), 24)) == [2, 1, 1, 1, 2, 2, 2, 1, 1, 1, 0]  # (c)
    assert list(e(np.array([0] + [1] * 9 + [2]), 24)) == [0, 1, 1, 1, 0, 0, 0, 1, 1, 1, 2]  # (d)
    assert list(e(np.array([0] + [1] * 7 + [2]), 24)) == [0, 1, 1, 1, 0, 1, 1, 1, 2]  # (e)
    assert list(e(np.array([0] * 12), 24)) == [0] * 12  # closed holds stay


def test_reference_filter_shape() -> None:
    t = np.arange(96) / 24
    elt = 0.5 + 0.5 * np.sin(2 * np.pi * 2 * t)
    keys = ref.reference_filter(elt, 24, 0.01, 0.02)
    assert keys.shape == (96,) and set(keys.tolist()) <= {0, 1, 2}
    assert 2 in keys.tolist()
