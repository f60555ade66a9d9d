"""Stored constraint rows: encoding, bulk append and the checks of a bulk append.

The restart that rebuilds a learner's feedback set from these rows (and the
migration of a version-1 store on the way) is tested in
``test/learner/test_restart_from_rows.py``.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from testkit import assert_same_feedback

from feedback_irl_ros.core import FeedbackSet, gridworld
from feedback_irl_ros.core.feedback import KINDS, FeedbackError, reduced_row
from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.io.reduced import (
    STEPS_MARKER,
    decode_rows,
    encode_item,
    encode_row,
    steps_item,
)


@pytest.fixture(scope="module")
def grid():  # overrides test/conftest.py's; ``texts`` come from there
    return gridworld(5)


def test_bulk_rows_rebuild_the_same_feedback_set(grid, texts):
    one_by_one, bulk = FeedbackSet(grid.n_features), FeedbackSet(grid.n_features)
    for kind in KINDS:
        items = [parse_message(kind, t, grid).item for t in texts[kind]]
        one_by_one.extend(items)
        ok, indptr, indices, data, values = decode_rows([encode_item(it) for it in items])
        assert ok.all()
        if kind == "demonstration":  # its steps: the items come back with the MDP
            assert np.all(values == STEPS_MARKER)
            bulk.extend(
                steps_item(grid, indices[a:b], data[a:b], it.item_id, it.source)
                for it, a, b in zip(items, indptr[:-1], indptr[1:])
            )
            with pytest.raises(FeedbackError, match="holds steps"):
                FeedbackSet(grid.n_features).add_reduced(
                    kind, indptr, indices, data, values, [None] * len(items)
                )
        else:
            bulk.add_reduced(
                kind,
                indptr,
                indices,
                data,
                values,
                [it.item_id for it in items],
                [it.source for it in items],
            )
    assert_same_feedback(one_by_one, bulk)


def test_a_demonstration_given_as_counts_keeps_a_count_row(grid):
    text = json.dumps({"id": "d", "trajectory": {"feature_counts": [1.0] * grid.n_features}})
    item = parse_message("demonstration", text, grid).item
    assert item.steps is None
    ok, indptr, indices, data, values = decode_rows([encode_item(item)])
    assert ok.all() and values.tolist() == [0.0]
    fb = FeedbackSet(grid.n_features)
    fb.add_reduced("demonstration", indptr, indices, data, values, ["d"])
    assert fb.n_count_demonstrations == 1 and not fb.demo_steps


def test_a_row_round_trips_exactly_and_damaged_blobs_are_flagged(grid, texts):
    item = parse_message("preference", texts["preference"][0], grid).item
    idx, data, value = reduced_row(item)
    blob = encode_row(idx, data, value)
    assert len(blob) == 8 + 12 * idx.size
    ok, indptr, indices, out, values = decode_rows([blob, None, blob[:-3], b"", blob])
    assert ok.tolist() == [True, False, False, False, True]
    np.testing.assert_array_equal(indices[: idx.size], idx)
    np.testing.assert_array_equal(out[: idx.size], data)
    assert indptr.tolist() == [0, idx.size, 2 * idx.size] and values.tolist() == [value, value]


def test_bulk_rows_are_checked_like_single_items(grid):
    fb = FeedbackSet(grid.n_features)
    indptr = np.array([0, 1])
    with pytest.raises(FeedbackError, match="out of range"):
        fb.add_reduced(
            "oracle",
            indptr,
            np.array([grid.n_features], np.int32),
            np.ones(1),
            np.zeros(1),
            [None],
        )
    with pytest.raises(FeedbackError, match="finite"):
        fb.add_reduced(
            "oracle", indptr, np.array([0], np.int32), np.array([np.nan]), np.zeros(1), [None]
        )
    with pytest.raises(FeedbackError, match="integers"):
        fb.add_reduced(
            "star_rating", indptr, np.array([0], np.int32), np.ones(1), np.array([2.5]), [None]
        )
    assert len(fb) == 0  # nothing appended on a failure
