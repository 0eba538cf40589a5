"""Lossless casts between a dataset's spaces and the env's (issue 29, class 5): :mod:`uges_cli.data.space_cast`."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from uges_cli.data.space_cast import cast_reason, lossless_dtype, needs_cast

INF = np.inf


@pytest.mark.parametrize("src, dst, ok", [
    (np.float32, np.float64, True),
    (np.float16, np.float32, True),
    (np.float64, np.float32, False),  # rounds
    (np.float32, np.int32, False),  # drops fractions
    (np.uint8, np.int16, True),
    (np.uint8, np.float32, True),  # pixels: exact
    (np.int8, np.int64, True),
    (np.int16, np.uint16, False),  # negatives
    (np.uint16, np.int16, False),  # overflows
    (np.int32, np.float64, True),
    (np.int32, np.float32, False),  # 2**24 + 1 is not a float32
    (np.int64, np.float64, False),  # 2**53 + 1 is not a float64
    (np.bool_, np.uint8, True),
    (np.int64, np.int32, False),
])
def test_lossless_dtype(src, dst, ok):
    assert lossless_dtype(src, dst) is ok


def test_bounds_that_keep_integers_exact_allow_a_float():
    assert lossless_dtype(np.int64, np.float32, low=np.array([0]), high=np.array([255]))
    assert not lossless_dtype(np.int64, np.float32, low=np.array([0]), high=np.array([2**30]))


@pytest.mark.parametrize("mine, theirs, fits", [
    (gym.spaces.Box(-INF, INF, (17,), np.float32), gym.spaces.Box(-INF, INF, (17,), np.float64), True),
    (gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Box(-1, 1, (3,), np.float64), True),
    (gym.spaces.Box(-0.4, 0.4, (3,), np.float32), gym.spaces.Box(-0.4, 0.4, (3,), np.float64), True),  # rounded bounds
    (gym.spaces.Box(0, 255, (4, 4), np.uint8), gym.spaces.Box(0, 255, (4, 4), np.float32), True),
    (gym.spaces.Box(-INF, INF, (17,), np.float64), gym.spaces.Box(-INF, INF, (17,), np.float32), False),
    (gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Box(-2, 2, (3,), np.float64), False),  # other bounds
    (gym.spaces.Box(-1, 1, (3,), np.float32), gym.spaces.Box(-1, 1, (4,), np.float64), False),  # other shape
    (gym.spaces.Discrete(4, dtype=np.int32), gym.spaces.Discrete(4, dtype=np.int64), True),
    (gym.spaces.Discrete(4, dtype=np.int64), gym.spaces.Discrete(5, dtype=np.int64), False),
    (gym.spaces.Discrete(4), gym.spaces.Box(0, 3, (), np.int64), False),
])
def test_cast_reason(mine, theirs, fits):
    why = cast_reason(mine, theirs)
    assert (why is None) is fits, why
    if not fits:
        assert why


def test_equal_spaces_need_no_cast():
    s = gym.spaces.Box(-1, 1, (3,), np.float32)
    assert cast_reason(s, s) is None and not needs_cast(s, s)
    assert needs_cast(s, gym.spaces.Box(-1, 1, (3,), np.float64))


def test_the_refusal_says_what_would_be_lost():
    why = cast_reason(gym.spaces.Box(-INF, INF, (2,), np.float64), gym.spaces.Box(-INF, INF, (2,), np.float32))
    assert why == "float64 -> float32 would lose information"
