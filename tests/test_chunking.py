from __future__ import annotations

import numpy as np
import pytest

from flower_data.chunking import PADDING_RULE, chunk_actions


def test_relative_space_episode_end_by_hand() -> None:
    # eef_delta-like: 2 relative dims + gripper (repeat). T = 3, H = 4.
    a = np.array([[1.0, 2.0, 1.0], [3.0, 4.0, 0.0], [5.0, 6.0, 1.0]], dtype=np.float32)
    chunks, valid = chunk_actions(a, 4, np.array([False, False, True]))
    expected = np.array(
        [
            [[1, 2, 1], [3, 4, 0], [5, 6, 1], [0, 0, 1]],
            [[3, 4, 0], [5, 6, 1], [0, 0, 1], [0, 0, 1]],
            [[5, 6, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]],
        ],
        dtype=np.float32,
    )
    np.testing.assert_array_equal(chunks, expected)
    assert chunks.dtype == np.float32
    np.testing.assert_array_equal(valid, [[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0]])
    assert valid.dtype == np.bool_


def test_absolute_space_episode_end_by_hand() -> None:
    a = np.array([[0.1, 1.0], [0.2, 1.0], [0.3, 0.0]])
    chunks, valid = chunk_actions(a, 4, np.array([True, True]))
    expected = np.array(
        [
            [[0.1, 1], [0.2, 1], [0.3, 0], [0.3, 0]],
            [[0.2, 1], [0.3, 0], [0.3, 0], [0.3, 0]],
            [[0.3, 0], [0.3, 0], [0.3, 0], [0.3, 0]],
        ]
    )
    np.testing.assert_array_equal(chunks, expected)
    np.testing.assert_array_equal(valid, [[1, 1, 1, 0], [1, 1, 0, 0], [1, 0, 0, 0]])


def test_against_a_loop_and_input_untouched() -> None:
    rng = np.random.default_rng(0)
    a = rng.normal(size=(7, 5))
    orig = a.copy()
    rep = np.array([True, False, True, False, False])
    chunks, valid = chunk_actions(a, 20, rep)
    for t in range(7):
        for h in range(20):
            if t + h < 7:
                assert valid[t, h] and (chunks[t, h] == a[t + h]).all()
            else:
                assert not valid[t, h]
                np.testing.assert_array_equal(chunks[t, h], np.where(rep, a[6], 0.0))
    np.testing.assert_array_equal(a, orig)
    short, v = chunk_actions(a, 1, rep)
    np.testing.assert_array_equal(short[:, 0], a)
    assert v.all()


def test_errors_and_rule_text() -> None:
    with pytest.raises(ValueError, match="T >= 1"):
        chunk_actions(np.zeros((0, 3)), 4, np.zeros(3, bool))
    with pytest.raises(ValueError, match="horizon"):
        chunk_actions(np.zeros((2, 3)), 0, np.zeros(3, bool))
    with pytest.raises(ValueError, match="bool"):
        chunk_actions(np.zeros((2, 3)), 2, np.zeros(2, bool))
    assert "relative dims are 0" in PADDING_RULE and "repeat a[T-1]" in PADDING_RULE
