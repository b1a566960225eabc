"""The tracker's running noise floor equals the plain sliding-window minimum."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from lipstream.core.lipheight import FLOOR_WINDOW, _running_floor


def sliding_min(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    hist = np.concatenate([np.full(FLOOR_WINDOW - 1, np.inf), old, new])
    win = np.lib.stride_tricks.sliding_window_view(hist, FLOOR_WINDOW)
    return win[old.size : old.size + new.size].min(axis=1)


@settings(max_examples=300, deadline=None)
@given(
    st.integers(0, FLOOR_WINDOW + 5),
    st.integers(1, FLOOR_WINDOW + 60),
    st.integers(0, 2**31),
)
def test_running_floor_is_the_window_minimum(n_old: int, n_new: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    old, new = rng.normal(40, 10, n_old), rng.normal(40, 10, n_new)
    assert np.array_equal(_running_floor(old[-FLOOR_WINDOW:], new), sliding_min(old, new))
