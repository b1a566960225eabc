"""Every compiled kernel of :mod:`lipstream.core.kernels` (and the tracker stage's loop,
``tracker.track_loop``) by name, with how to compile it (or load it from numba's cache)
now: the warm-up the server runs before it listens.

Its own module, above the kernels and the stages whose named records (D11's state and
model, the viseme rules, the set tables) the kernels are compiled for: the kernels import
none of the stages, so there is no import circle (tests/test_layers.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from lipstream.core import formants, labial, sets, tracker, visemes
from lipstream.core.kernels import (
    ELT_FIELDS,
    ELT_STATE,
    LEVEL_CONSTS,
    LEVEL_STATE,
    VISEME_CONSTS,
    VISEME_FIELDS,
    VISEME_META,
    Z_CONSTS,
    analyse_rows,
    cue_z,
    elt_push,
    hidden,
    level_keys,
    level_keys_labial,
    set_weights,
    viseme_cues,
    viseme_cues_z,
    viseme_inputs,
    viseme_labels,
    viseme_rules,
    viseme_z,
)
from lipstream.core.params import DEFAULT_FPS, Params


def _warm_analyse_rows() -> None:
    w = np.zeros((1, 9))
    edges = np.array([0, 9], np.int64)
    analyse_rows(
        w,
        np.ones(8),
        0.97,
        16,
        4,
        np.ones(3),
        np.ones((5, 3)),
        np.array([1, 3, 1, 2, 5], np.int64),
        np.array([8.0, 1.0, 0.3, 1.0, 1.0]),
        np.ones((1, 9)),
        edges[:1],
        edges[1:],
    )


def _warm_track() -> None:
    one, i = np.ones(1), np.zeros(1, np.int64)
    tracker.track_loop(tracker.new_state(Params()), i, i, i + 1, *[one] * 6)


def _warm_viseme_cues() -> None:
    ones = np.ones(VISEME_CONSTS)  # (no scale of 0: numba raises on division by zero)
    viseme_cues(np.zeros((1, VISEME_FIELDS)), np.zeros((1, 18)), np.ones(6), np.zeros(18), ones, 54)


def _warm_cue_z() -> None:
    yes, one = np.ones(1, np.bool_), np.ones(1)
    cue_z(np.zeros((1, 1)), yes, np.zeros(1), one.copy(), one.copy(), one, np.ones(Z_CONSTS))


def _warm_viseme_stage() -> None:
    ts, one = np.zeros(1, np.int64), np.ones(1)
    viseme_inputs(np.zeros((1, 1)), 0, ts, ts, 0, ts, one)
    yes = np.ones(1, np.bool_)
    viseme_rules(np.zeros((1, 2)), yes, yes, ts, np.ones(2, np.bool_), 0, 1, True, True, True)


def _warm_viseme_labels() -> None:
    held, consts, one = np.zeros((0, 54)), np.ones(VISEME_CONSTS), np.ones(1)
    fields, bands = np.zeros((1, VISEME_FIELDS)), np.zeros((1, 18))
    mean, var, floor = np.ones((3, 54))
    viseme_cues_z(
        held, fields, bands, np.ones(6), np.zeros(18), consts, True, mean, var, one, floor, one * 1
    )  # fmt: skip
    meta = np.zeros((1, VISEME_META), np.int64)
    viseme_z(np.zeros((1, 1)), 0, meta, one, meta[0, :1].copy(), 0, np.zeros(5), np.ones(5))
    nc = len(visemes.CLASSES)
    rules = visemes.rules_record(visemes.KEY_RULES, visemes.default_model())
    viseme_labels(np.zeros((1, nc)), np.zeros(nc), meta, one, rules)


def _warm_level_keys() -> None:
    fields = np.zeros((1, ELT_FIELDS))
    level_keys(
        fields, 0, 0, 0, 1, True, np.zeros(LEVEL_STATE), np.zeros(LEVEL_CONSTS), np.zeros(1),
        np.zeros((1, 0, ELT_FIELDS)), np.zeros((0, 1)), 0,
    )  # fmt: skip


def _warm_set_weights() -> None:
    set_weights(np.zeros((1, 4)), sets.kernel_tables())


def _warm_labial_push() -> None:
    stage = labial.CompiledLabialStage(labial.default_model(), 1, DEFAULT_FPS)
    stage.push(np.zeros((1, ELT_FIELDS)), np.zeros((1, formants.N_BANDS)))
    ns = labial.SUBFRAMES
    stage = labial.CompiledLabialStage(labial.default_model(), 1, DEFAULT_FPS, ns)
    fields, p = np.zeros((1, ELT_FIELDS)), np.zeros(1)
    level_keys_labial(
        fields, 0, 0, 0, 1, True, np.zeros(LEVEL_STATE), np.zeros(LEVEL_CONSTS), p,
        np.zeros((1, formants.N_BANDS)), stage.state, stage.model.record,
        np.zeros((1, ns, ELT_FIELDS)), np.zeros((ns, 1)), 0, np.zeros((ns, 1, ELT_FIELDS)),
        np.zeros((ns, 1, formants.N_BANDS)),
    )  # fmt: skip


def _warm_elt_push() -> None:
    one, yes, per = np.ones(1), np.ones(1, np.bool_), np.ones(1, np.int64)
    buf, band_buf = np.zeros((ELT_FIELDS, 1)), np.zeros((1, 1), np.float32)
    st, params = np.zeros(ELT_STATE, np.int64), np.array([24, 100, 0, 0, 0], np.int64)
    elt_push(
        buf, band_buf, st, params, 1, one, yes, yes, per, one, one, one, one, one, one, one, one,
        one, np.ones((1, 1)),
    )  # fmt: skip


#: Every kernel by name, with how to compile it (or load it from the cache): a call on
#: tiny inputs (its callees, ``_levinson_row`` and the rest, compile with it).
WARM_UP_STEPS: dict[str, tuple[Any, Callable[[], object]]] = {
    "analyse_rows": (analyse_rows, _warm_analyse_rows),
    "track": (tracker.track_loop, _warm_track),
    "viseme_cues": (viseme_cues, _warm_viseme_cues),
    "cue_z": (cue_z, _warm_cue_z),
    "viseme_stage": (viseme_inputs, _warm_viseme_stage),
    "viseme_labels": (viseme_z, _warm_viseme_labels),
    "elt_push": (elt_push, _warm_elt_push),
    "level_keys": (level_keys, _warm_level_keys),
    "labial_push": (level_keys_labial, _warm_labial_push),
    "set_weights": (set_weights, _warm_set_weights),
}


def load_numba() -> None:
    """Load numba's own implementations (of numpy, random, typed containers ...) now,
    without scipy.linalg; :func:`warm_up` does it first.

    numba loads them at the first compile or cache load in a process. Among them,
    ``numba.np.arraymath`` imports scipy.linalg (0.2 s of a warm start, more on a busy
    machine) only to learn whether BLAS is there for ``np.correlate`` and ``np.convolve``,
    which no kernel calls (numba's linear algebra imports it again where it is compiled).
    Hidden, numba takes its plain loops for those two in this process; the kernels compile
    and load exactly as before. Once they are loaded, a call does nothing."""
    from numba.core.registry import cpu_target

    with hidden("scipy.linalg"):
        cpu_target.target_context.refresh()


def warm_up(names: tuple[str, ...] | None = None) -> None:
    """Compile (or load from the cache) the kernels ``names`` (default: all) now."""
    load_numba()
    for name, (_, step) in WARM_UP_STEPS.items():
        if names is None or name in names:
            step()
