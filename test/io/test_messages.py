"""Tests for the feedback wire format: schemas, parsing, validation and JSONL files."""

from __future__ import annotations

import dataclasses
import json
import pickle
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import pytest
from jsonschema import validators
from referencing.exceptions import Unresolvable

from feedback_irl_ros.core.feedback import FeedbackError, FeedbackSet
from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.core.mdp import MDP
from feedback_irl_ros.io import messages, schemas
from feedback_irl_ros.io.feedback_files import (
    FeedbackFileError,
    encode_feedback_line,
    parse_feedback_line,
    read_feedback_jsonl,
)
from feedback_irl_ros.io.messages import (
    TOPIC_FOR_KIND,
    MessageError,
    MessageLimits,
    ParsedMessage,
    encode_message,
    parse_message,
    validate_against_schema,
)

REPO = Path(__file__).resolve().parents[2]
KINDS = ("demonstration", "preference", "star_rating", "oracle")


@pytest.fixture(scope="module")
def grid():
    """gridworld(3): 9 states, 5 actions, one-hot state features (K = 9), horizon 20."""
    return gridworld(3)


@pytest.fixture(scope="module")
def sa_mdp():
    """2 states, 2 actions, state-action features phi(s, a) in R^3."""
    transitions = np.full((2, 2, 2), 0.5)
    features = np.array([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0], [1.0, 1.0, 0.0]]])
    return MDP.from_arrays(transitions, features, np.array([1.0, 0.0]), horizon=3)


def dense(counts, k):
    return counts.to_dense(k)


def seg(states, actions):
    return {"states": list(states), "actions": list(actions)}


DEMO_STATES = [0, 1, 2, 5, 8] + [8] * 15  # 20 states = full horizon
DEMO_ACTIONS = [3, 3, 1, 1] + [4] * 16


# --------------------------------------------------------------------------- valid messages
def test_demonstration_states_form(grid):
    msg = encode_message(
        "demonstration",
        {
            "trajectory": seg(DEMO_STATES, DEMO_ACTIONS),
            "id": "d1",
            "source": "station-a",
            "stamp": 1718000000.25,
        },
    )
    parsed = parse_message("demonstration", msg, grid)
    assert isinstance(parsed, ParsedMessage)
    assert parsed.kind == "demonstration" and parsed.item.kind == "demonstration"
    assert parsed.item_id == parsed.item.item_id == "d1"
    assert parsed.source == "station-a"
    assert parsed.stamp == pytest.approx(1718000000.25) and isinstance(parsed.stamp, float)
    assert parsed.item.value is None
    # one-hot state features: each state's visit count; state 8 is visited 16 times
    expected = np.zeros(9)
    expected[[0, 1, 2, 5]] = 1
    expected[8] = 16
    (counts,) = parsed.item.counts
    np.testing.assert_array_equal(dense(counts, 9), expected)
    np.testing.assert_array_equal(counts.indices, [0, 1, 2, 5, 8])
    assert parsed.message["id"] == "d1"


def test_demonstration_without_final_action_state_only(grid):
    parsed = parse_message(
        "demonstration", {"trajectory": seg(DEMO_STATES, DEMO_ACTIONS[:-1])}, grid
    )
    assert dense(parsed.item.counts[0], 9).sum() == 20
    assert parsed.item_id is None and parsed.source is None and parsed.stamp is None


def test_demonstration_feature_counts_form_is_not_length_checked(grid):
    parsed = parse_message(
        "demonstration",
        {"trajectory": {"feature_counts": {"indices": [0, 8], "values": [1, 19]}}},
        grid,
    )
    np.testing.assert_array_equal(dense(parsed.item.counts[0], 9), [1, 0, 0, 0, 0, 0, 0, 0, 19])


def test_preference_states_form(grid):
    body = {
        "preferred": seg([0, 1, 2], [3, 3, 4]),
        "rejected": seg([0, 3, 3], [1, 4, 4]),
        "id": "p1",
    }
    parsed = parse_message("preference", encode_message("preference", body), grid)
    preferred, rejected = parsed.item.counts
    np.testing.assert_array_equal(dense(preferred, 9), [1, 1, 1, 0, 0, 0, 0, 0, 0])
    np.testing.assert_array_equal(dense(rejected, 9), [1, 0, 0, 2, 0, 0, 0, 0, 0])
    assert parsed.item_id == "p1"
    # the item goes straight into a FeedbackSet as phi(preferred) - phi(rejected)
    fs = FeedbackSet(9)
    fs.add(parsed.item)
    np.testing.assert_array_equal(
        fs.preferences.matrix().toarray()[0], [0, 1, 1, -2, 0, 0, 0, 0, 0]
    )


def test_preference_mixed_forms_dense_and_sparse(grid):
    body = {
        "preferred": {"feature_counts": [0, 0, 1, 0, 0, 0, 0, 0, 2]},
        "rejected": {"feature_counts": {"indices": [6, 4, 6], "values": [1, 0.5, 2]}},
    }
    preferred, rejected = parse_message("preference", body, grid).item.counts
    np.testing.assert_array_equal(preferred.indices, [2, 8])
    np.testing.assert_array_equal(preferred.values, [1.0, 2.0])
    np.testing.assert_array_equal(rejected.indices, [4, 6])  # sorted, duplicates summed
    np.testing.assert_array_equal(rejected.values, [0.5, 3.0])


def test_star_rating_both_forms(grid):
    a = parse_message(
        "star_rating", '{"segment": {"states": [4, 5, 8], "actions": [3, 1, 4]}, "stars": 7}', grid
    )
    assert a.item.kind == "star_rating" and a.item.value == 7 and isinstance(a.item.value, int)
    np.testing.assert_array_equal(dense(a.item.counts[0], 9), [0, 0, 0, 0, 1, 1, 0, 0, 1])
    b = parse_message(
        "star_rating",
        {"segment": {"feature_counts": {"indices": [1, 1], "values": [1, -1]}}, "stars": 10},
        grid,
    )
    assert b.item.value == 10
    assert b.item.counts[0].indices.size == 0  # cancelling duplicates -> empty count
    c = parse_message("star_rating", {"segment": seg([0], []), "stars": 3}, grid, max_stars=3)
    np.testing.assert_array_equal(dense(c.item.counts[0], 9), [1, 0, 0, 0, 0, 0, 0, 0, 0])


def test_oracle_both_forms(grid):
    a = parse_message(
        "oracle", b'{"segment": {"states": [2, 5], "actions": [1, 4]}, "reward": 137.5}', grid
    )
    assert a.item.kind == "oracle" and a.item.value == 137.5
    np.testing.assert_array_equal(dense(a.item.counts[0], 9), [0, 0, 1, 0, 0, 1, 0, 0, 0])
    b = parse_message(
        "oracle",
        {"segment": {"feature_counts": [0, 0, 0, 0, 1.5, 0, 0, 0, 0]}, "reward": -2},
        grid,
    )
    assert b.item.value == -2.0 and isinstance(b.item.value, float)
    np.testing.assert_array_equal(b.item.counts[0].indices, [4])
    np.testing.assert_array_equal(b.item.counts[0].values, [1.5])


def test_state_action_features(sa_mdp):
    parsed = parse_message("oracle", {"segment": seg([0, 1, 1], [1, 0, 1]), "reward": 1}, sa_mdp)
    # phi(0,1) + phi(1,0) + phi(1,1) = [0,1,0] + [0,0,1] + [1,1,0]
    np.testing.assert_array_equal(dense(parsed.item.counts[0], 3), [1, 2, 1])
    with pytest.raises(MessageError) as info:
        parse_message("oracle", {"segment": seg([0, 1, 1], [1, 0]), "reward": 1}, sa_mdp)
    assert info.value.field == "segment.actions"
    assert "expected 3 actions for 3 states" in info.value.reason
    with pytest.raises(MessageError) as info:
        parse_message("oracle", {"segment": seg([0], []), "reward": 1}, sa_mdp)
    assert info.value.field == "segment.actions"


def test_topics_and_dict_payload_is_kept(grid):
    assert TOPIC_FOR_KIND == {
        "demonstration": "feedback/demonstration",
        "preference": "feedback/preference",
        "star_rating": "feedback/star_rating",
        "oracle": "feedback/oracle",
    }
    body = {"segment": seg([1], [0]), "reward": 0}
    assert parse_message("oracle", body, grid).message is body


# --------------------------------------------------------------------------- malformed messages
STAR = '{"segment": {"states": [0, 1, 2], "actions": [3, 3, 4]}, "stars": 3}'
PREF_OK = {"preferred": seg([0, 1, 2], [3, 3, 4]), "rejected": seg([0, 3, 6], [1, 1, 4])}


def _pref(**changes):
    body = json.loads(json.dumps(PREF_OK))
    body.update(changes)
    return body


def _star(segment=None, **changes):
    body = {"segment": segment if segment is not None else seg([0, 1, 2], [3, 3, 4]), "stars": 3}
    body.update(changes)
    return body


BIG = 10**30

MALFORMED = [
    # (id, kind, payload, field, reason substring)
    ("bad-json", "star_rating", '{"segment": {"states": [0], ', "(root)", "invalid JSON"),
    ("trailing-garbage", "star_rating", STAR + " x", "(root)", "invalid JSON: Extra data"),
    ("empty-payload", "star_rating", "", "(root)", "invalid JSON"),
    (
        "nan-token",
        "oracle",
        '{"segment": {"states": [0], "actions": [0]}, "reward": NaN}',
        "(root)",
        "non-finite number NaN is not allowed",
    ),
    (
        "infinity-token",
        "oracle",
        '{"segment": {"feature_counts": [Infinity,0,0,0,0,0,0,0,0]}, "reward": 1}',
        "(root)",
        "non-finite number Infinity is not allowed",
    ),
    (
        "neg-infinity-token",
        "oracle",
        '{"segment": {"states": [0], "actions": [0]}, "reward": -Infinity}',
        "(root)",
        "non-finite number -Infinity is not allowed",
    ),
    (
        "not-utf8",
        "star_rating",
        b'{"segment": {"states": [0], "actions": [0]}, "stars": 3, "source": "\xff"}',
        "(root)",
        "not valid UTF-8",
    ),
    (
        "duplicate-key",
        "star_rating",
        STAR[:-1] + ', "stars": 4}',
        "(root)",
        "duplicate key 'stars'",
    ),
    ("not-an-object", "star_rating", "[1, 2]", "(root)", "must be an object, got array"),
    (
        "missing-field",
        "preference",
        {"preferred": seg([0], [0])},
        "rejected",
        "required property is missing",
    ),
    (
        "missing-stars",
        "star_rating",
        {"segment": seg([0], [0])},
        "stars",
        "required property is missing",
    ),
    (
        "missing-actions",
        "star_rating",
        _star({"states": [0, 1]}),
        "segment.actions",
        "required property is missing",
    ),
    (
        "extra-field",
        "star_rating",
        _star(comment="great"),
        "comment",
        "unexpected property (allowed: segment, ",
    ),
    (
        "extra-segment-field",
        "preference",
        _pref(rejected={"states": [0], "actions": [0], "weight": 2}),
        "rejected.weight",
        "unexpected property (allowed: states, actions)",
    ),
    (
        "segment-neither-form",
        "star_rating",
        _star({"trajectory": [0]}),
        "segment",
        "must be {states, actions} or {feature_counts}",
    ),
    (
        "segment-both-forms",
        "star_rating",
        _star({"states": [0], "actions": [0], "feature_counts": [0] * 9}),
        "segment",
        "must be {states, actions} or {feature_counts} (got keys actions, feature_counts, states)",
    ),
    (
        "segment-not-object",
        "demonstration",
        {"trajectory": [0, 1]},
        "trajectory",
        "must be {states, actions} or {feature_counts} (got array",
    ),
    (
        "wrong-type-stars",
        "star_rating",
        _star(stars="3"),
        "stars",
        'must be an integer, got string "3"',
    ),
    (
        "wrong-type-reward",
        "oracle",
        {"segment": seg([0], [0]), "reward": None},
        "reward",
        "must be a number, got null",
    ),
    (
        "wrong-type-states",
        "star_rating",
        _star({"states": "0 1 2", "actions": []}),
        "segment.states",
        "must be an array",
    ),
    (
        "float-state",
        "preference",
        _pref(preferred=seg([0, 1.0], [0, 0])),
        "preferred.states[1]",
        "must be an integer, got number 1.0",
    ),
    (
        "bool-action",
        "star_rating",
        _star(seg([0, 1], [True, 0])),
        "segment.actions[0]",
        "must be an integer",
    ),
    ("empty-states", "star_rating", _star(seg([], [])), "segment.states", "must not be empty"),
    (
        "negative-state",
        "preference",
        _pref(preferred=seg([0, -1, 2], [0, 0, 0])),
        "preferred.states[1]",
        "must be >= 0, got -1",
    ),
    (
        "state-out-of-range",
        "preference",
        _pref(rejected=seg([0, 3, 9], [0, 0, 0])),
        "rejected.states[2]",
        "state index 9 out of range [0, 9)",
    ),
    (
        "huge-state",
        "star_rating",
        _star(seg([BIG], [0])),
        "segment.states[0]",
        f"state index {BIG} out of range",
    ),
    (
        "negative-action",
        "star_rating",
        _star(seg([0, 1], [0, -3])),
        "segment.actions[1]",
        "must be >= 0",
    ),
    (
        "action-out-of-range",
        "star_rating",
        _star(seg([0, 1], [5, 0])),
        "segment.actions[0]",
        "action index 5 out of range [0, 5)",
    ),
    (
        "too-few-actions",
        "star_rating",
        _star(seg([0, 1, 2], [0])),
        "segment.actions",
        "expected 3 or 2 actions for 3 states (state-only features), got 1",
    ),
    (
        "too-many-actions",
        "star_rating",
        _star(seg([0, 1], [0, 0, 0])),
        "segment.actions",
        "expected 2 or 1 actions for 2 states",
    ),
    (
        "dense-wrong-length",
        "oracle",
        {"segment": {"feature_counts": [1, 2, 3]}, "reward": 1},
        "segment.feature_counts",
        "expected 9 values (one per feature), got 3",
    ),
    (
        "dense-too-long",
        "oracle",
        {"segment": {"feature_counts": [0] * 10}, "reward": 1},
        "segment.feature_counts",
        "expected 9 values (one per feature), got 10",
    ),
    (
        "dense-empty",
        "oracle",
        {"segment": {"feature_counts": []}, "reward": 1},
        "segment.feature_counts",
        "must not be empty",
    ),
    (
        "dense-non-number",
        "oracle",
        {"segment": {"feature_counts": [0, 0, "1", 0, 0, 0, 0, 0, 0]}, "reward": 1},
        "segment.feature_counts[2]",
        "must be a number",
    ),
    (
        "dense-overflow",
        "oracle",
        '{"segment": {"feature_counts": [0,0,0,1e400,0,0,0,0,0]}, "reward": 1}',
        "segment.feature_counts[3]",
        "must be a finite number",
    ),
    (
        "counts-wrong-shape",
        "oracle",
        {"segment": {"feature_counts": 3}, "reward": 1},
        "segment.feature_counts",
        "must be an array of K numbers or {indices, values}",
    ),
    (
        "sparse-index-out-of-range",
        "oracle",
        {"segment": {"feature_counts": {"indices": [0, 4, 9], "values": [1, 1, 1]}}, "reward": 1},
        "segment.feature_counts.indices[2]",
        "feature index 9 out of range [0, 9)",
    ),
    (
        "sparse-negative-index",
        "oracle",
        {"segment": {"feature_counts": {"indices": [-1], "values": [1]}}, "reward": 1},
        "segment.feature_counts.indices[0]",
        "must be >= 0",
    ),
    (
        "sparse-lengths-differ",
        "oracle",
        {"segment": {"feature_counts": {"indices": [0, 1], "values": [1, 2, 3]}}, "reward": 1},
        "segment.feature_counts",
        "2 indices but 3 values",
    ),
    (
        "sparse-missing-values",
        "oracle",
        {"segment": {"feature_counts": {"indices": [0]}}, "reward": 1},
        "segment.feature_counts.values",
        "required property is missing",
    ),
    (
        "sparse-overflow-value",
        "oracle",
        '{"segment": {"feature_counts": {"indices": [0, 1], "values": [1, -1e999]}}, "reward": 1}',
        "segment.feature_counts.values[1]",
        "must be a finite number",
    ),
    ("stars-zero", "star_rating", _star(stars=0), "stars", "must be >= 1, got 0"),
    ("stars-eleven", "star_rating", _star(stars=11), "stars", "must be <= max_stars = 10, got 11"),
    (
        "stars-fraction",
        "star_rating",
        _star(stars=2.5),
        "stars",
        "must be an integer, got number 2.5",
    ),
    (
        "stars-float-integral",
        "star_rating",
        STAR.replace('"stars": 3', '"stars": 3.0'),
        "stars",
        "must be an integer, got number 3.0",
    ),
    ("stars-bool", "star_rating", _star(stars=True), "stars", "must be an integer, got boolean"),
    (
        "reward-overflow",
        "oracle",
        '{"segment": {"states": [0], "actions": [0]}, "reward": 1e400}',
        "reward",
        "must be a finite number",
    ),
    (
        "demo-too-short",
        "demonstration",
        {"trajectory": seg(DEMO_STATES[:-1], DEMO_ACTIONS[:-1])},
        "trajectory.states",
        "expected 20 states, got 19",
    ),
    (
        "demo-too-long",
        "demonstration",
        {"trajectory": seg(DEMO_STATES + [8], DEMO_ACTIONS + [4])},
        "trajectory.states",
        "expected 20 states, got 21",
    ),
    (
        "oversize",
        "star_rating",
        '{"segment": {"states": [0], "actions": [0]}, "stars": 3, "source": "'
        + "x" * 1_000_000
        + '"}',
        "(root)",
        "exceeds max_message_bytes = 1000000",
    ),
    ("empty-id", "star_rating", _star(id=""), "id", "must not be empty"),
    (
        "long-id",
        "star_rating",
        _star(id="x" * 129),
        "id",
        "must have at most 128 characters, got 129",
    ),
    ("id-not-string", "star_rating", _star(id=7), "id", "must be a string"),
    ("long-source", "star_rating", _star(source="s" * 129), "source", "at most 128 characters"),
    ("negative-stamp", "star_rating", _star(stamp=-1), "stamp", "must be >= 0, got -1"),
    (
        "string-stamp",
        "star_rating",
        _star(stamp="2024-06-10T12:00:00Z"),
        "stamp",
        "must be a number",
    ),
    (
        "overflow-stamp",
        "star_rating",
        STAR[:-1] + ', "stamp": 1e999}',
        "stamp",
        "must be a finite number",
    ),
]


@pytest.mark.parametrize(
    "case_id, kind, payload, field, reason", MALFORMED, ids=[c[0] for c in MALFORMED]
)
def test_malformed_message_is_rejected(grid, case_id, kind, payload, field, reason):
    if isinstance(payload, dict):
        payload = json.dumps(payload)  # exercise the text path; the dict path is tested below
    with pytest.raises(MessageError) as info:
        parse_message(kind, payload, grid)
    err = info.value
    assert err.field == field, f"{case_id}: {err}"
    assert reason in err.reason, f"{case_id}: {err}"
    assert str(err) == f"{err.field}: {err.reason}"


@pytest.mark.parametrize(
    "case_id, kind, payload, field, reason",
    [c for c in MALFORMED if isinstance(c[2], dict)],
    ids=[c[0] for c in MALFORMED if isinstance(c[2], dict)],
)
def test_malformed_dict_payload_gives_same_error(grid, case_id, kind, payload, field, reason):
    with pytest.raises(MessageError) as info:
        parse_message(kind, payload, grid)
    assert (info.value.field, reason in info.value.reason) == (field, True), str(info.value)


def test_reward_nan_in_dict_payload(grid):
    with pytest.raises(MessageError, match=r"^reward: must be a finite number"):
        parse_message("oracle", {"segment": seg([0], [0]), "reward": float("nan")}, grid)


def test_unknown_kind_and_bad_max_stars(grid):
    with pytest.raises(MessageError) as info:
        parse_message("rating", STAR, grid)
    assert info.value.field == "kind" and "unknown feedback kind" in info.value.reason
    with pytest.raises(ValueError, match="max_stars"):
        parse_message("star_rating", STAR, grid, max_stars=0)


def test_max_stars_parameter(grid):
    assert parse_message("star_rating", _star(stars=5), grid, max_stars=5).item.value == 5
    with pytest.raises(MessageError, match=r"^stars: must be <= max_stars = 4, got 5$"):
        parse_message("star_rating", _star(stars=5), grid, max_stars=4)


def test_configurable_limits(grid):
    limits = MessageLimits(max_message_bytes=100, max_segment_length=4, max_sparse_entries=3)
    with pytest.raises(MessageError) as info:
        parse_message("star_rating", _star(seg(range(5), [0] * 5)), grid, limits=limits)
    assert info.value.field == "segment.states" and "max_segment_length = 4" in info.value.reason
    with pytest.raises(MessageError) as info:
        parse_message(
            "oracle",
            {
                "segment": {"feature_counts": {"indices": [0, 0, 0, 0], "values": [1] * 4}},
                "reward": 1,
            },
            grid,
            limits=limits,
        )
    assert info.value.field == "segment.feature_counts.indices"
    assert "max_sparse_entries = 3" in info.value.reason
    text = encode_message("star_rating", _star(source="x" * 60))
    with pytest.raises(
        MessageError, match=r"^\(root\): message of \d+ bytes exceeds max_message_bytes = 100"
    ):
        parse_message("star_rating", text, grid, limits=limits)
    # multi-byte characters count as bytes, not characters
    text = encode_message("star_rating", _star())[:-1] + ', "source": "' + "\u00e9" * 20 + '"}'
    assert len(text) <= 100 < len(text.encode())
    with pytest.raises(MessageError, match="exceeds max_message_bytes"):
        parse_message("star_rating", text, grid, limits=limits)
    with pytest.raises(ValueError):
        MessageLimits(max_message_bytes=0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        limits.max_message_bytes = 5  # frozen


def test_core_feedback_error_is_converted_with_prefixed_path(grid, monkeypatch):
    def boom(mdp, states, actions=None):
        raise FeedbackError("states", "boom")

    monkeypatch.setattr(messages, "segment_feature_counts", boom)
    with pytest.raises(MessageError) as info:
        parse_message("preference", PREF_OK, grid)
    assert (info.value.field, info.value.reason) == ("preferred.states", "boom")


def test_message_error_attributes_and_pickling():
    err = MessageError("preferred.states[3]", "state index 12 out of range [0, 9)")
    assert isinstance(err, ValueError)
    assert str(err) == "preferred.states[3]: state index 12 out of range [0, 9)"
    again = pickle.loads(pickle.dumps(err))
    assert (again.field, again.reason) == (err.field, err.reason)
    assert err.prefixed("message").field == "message.preferred.states[3]"
    assert MessageError("(root)", "x").prefixed("message").field == "message"


def test_validate_against_schema_directly():
    validate_against_schema("preference", PREF_OK)
    with pytest.raises(MessageError) as info:
        validate_against_schema("preference", _pref(preferred=seg([0, "a"], [0, 0])))
    assert info.value.field == "preferred.states[1]"
    with pytest.raises(MessageError) as info:
        validate_against_schema("nope", {})
    assert info.value.field == "kind"


# --------------------------------------------------------------------------- encoding
def test_encode_message_is_compact_and_round_trips(grid):
    body = {
        "segment": {"states": np.array([0, 1]), "actions": [np.int64(3), 4]},
        "stars": np.int32(4),
    }
    text = encode_message("star_rating", body)
    assert " " not in text
    assert json.loads(text) == {"segment": {"states": [0, 1], "actions": [3, 4]}, "stars": 4}
    assert parse_message("star_rating", text, grid).item.value == 4
    with pytest.raises(ValueError):
        encode_message("oracle", {"segment": seg([0], [0]), "reward": float("nan")})
    with pytest.raises(MessageError):
        encode_message("bogus", {})


# --------------------------------------------------------------------------- schemas
@pytest.mark.parametrize("name", schemas.SCHEMA_FILES)
def test_schema_files_are_valid_and_documented(name):
    schema = schemas.load_schema(name)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    assert schema["$id"].endswith("/msg_schemas/" + name)
    assert schema["title"] and len(schema["description"]) > 50
    assert schema["examples"]
    validators.Draft202012Validator.check_schema(schema)


@pytest.mark.parametrize("kind", KINDS)
def test_schema_examples_parse(grid, kind):
    schema = schemas.load_schema(kind)
    assert schema["additionalProperties"] is False
    for example in schema["examples"]:
        validate_against_schema(kind, example)
        parsed = parse_message(kind, encode_message(kind, example), grid)
        assert parsed.item.kind == kind


def test_segment_examples_are_valid_segments(grid):
    for example in schemas.load_schema("segment.schema.json")["examples"]:
        parse_message("star_rating", {"segment": example, "stars": 1}, grid)


def test_metadata_definitions_identical_across_kinds():
    props = [schemas.load_schema(k)["properties"] for k in KINDS]
    for name in ("id", "source", "stamp"):
        assert all(p[name] == props[0][name] for p in props)


def test_schema_dir_is_repo_checkout():
    assert schemas.find_schema_dir() == REPO / "msg_schemas"
    dirs = schemas.candidate_schema_dirs()
    assert dirs[0] == REPO / "msg_schemas"
    assert dirs[1] == Path(sys.prefix) / "share" / "feedback_irl_ros" / "msg_schemas"


@pytest.fixture
def fresh_schema_caches():
    schemas.clear_caches()
    yield
    schemas.clear_caches()


def _install_schemas(dest: Path) -> None:
    dest.mkdir(parents=True)
    for name in schemas.SCHEMA_FILES:
        shutil.copy(REPO / "msg_schemas" / name, dest / name)


def test_schema_lookup_falls_back_to_sys_prefix(tmp_path, monkeypatch, fresh_schema_caches, grid):
    monkeypatch.setattr(
        schemas, "__file__", str(tmp_path / "site" / "feedback_irl_ros" / "io" / "schemas.py")
    )
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))
    monkeypatch.setattr(
        schemas, "_ament_share_directory", lambda package: None
    )  # not in an ament index
    assert len(schemas.candidate_schema_dirs()) == 2
    with pytest.raises(schemas.SchemaNotFoundError, match="looked for"):
        schemas.find_schema_dir()
    schemas.clear_caches()
    _install_schemas(tmp_path / "prefix" / "share" / "feedback_irl_ros" / "msg_schemas")
    assert (
        schemas.find_schema_dir()
        == tmp_path / "prefix" / "share" / "feedback_irl_ros" / "msg_schemas"
    )
    assert parse_message("star_rating", STAR, grid).item.value == 3


def test_schema_lookup_falls_back_to_ament(tmp_path, monkeypatch, fresh_schema_caches):
    monkeypatch.setattr(
        schemas, "__file__", str(tmp_path / "site" / "feedback_irl_ros" / "io" / "schemas.py")
    )
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "prefix"))
    share = tmp_path / "ws" / "install" / "share" / "feedback_irl_ros"
    _install_schemas(share / "msg_schemas")
    packages = types.ModuleType("ament_index_python.packages")
    packages.get_package_share_directory = lambda name: (
        str(share) if name == "feedback_irl_ros" else 1 / 0
    )
    package = types.ModuleType("ament_index_python")
    package.packages = packages
    monkeypatch.setitem(sys.modules, "ament_index_python", package)
    monkeypatch.setitem(sys.modules, "ament_index_python.packages", packages)
    assert schemas.candidate_schema_dirs()[2] == share / "msg_schemas"
    assert schemas.find_schema_dir() == share / "msg_schemas"


def test_ament_lookup_without_ament_index_python(monkeypatch):
    # both names: in a sourced workspace ament_index_python.packages is usually imported already
    monkeypatch.setitem(sys.modules, "ament_index_python", None)
    monkeypatch.setitem(sys.modules, "ament_index_python.packages", None)
    assert schemas._ament_share_directory("feedback_irl_ros") is None


def test_ament_lookup_of_a_package_that_is_not_indexed(monkeypatch):
    packages = types.ModuleType("ament_index_python.packages")

    def not_found(name):
        raise KeyError(f"package {name!r} not found")  # PackageNotFoundError is a KeyError

    packages.get_package_share_directory = not_found
    package = types.ModuleType("ament_index_python")
    package.packages = packages
    monkeypatch.setitem(sys.modules, "ament_index_python", package)
    monkeypatch.setitem(sys.modules, "ament_index_python.packages", packages)
    assert schemas._ament_share_directory("feedback_irl_ros") is None


def test_registry_never_retrieves_remote_refs(monkeypatch):
    import urllib.request

    def no_network(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(urllib.request, "urlopen", no_network)
    resolver = schemas.schema_registry().resolver()
    resolved = resolver.lookup("https://feedback-irl-ros.example/msg_schemas/segment.schema.json")
    assert resolved.contents["title"] == "Segment"
    with pytest.raises(Unresolvable):
        resolver.lookup("https://feedback-irl-ros.example/msg_schemas/missing.schema.json")
    with pytest.raises(Unresolvable):
        resolver.lookup("https://json-schema.example.org/elsewhere.json")


def test_validators_are_cached_and_strict_inside_refs():
    assert schemas.get_validator("preference") is schemas.get_validator("preference")
    v = schemas.get_validator("preference")
    assert not v.is_valid(
        _pref(preferred=seg([0, 1.0], [0, 0]))
    )  # strict ints in the $ref-ed segment
    assert v.is_valid(PREF_OK)
    # the segment's oneOf still means "exactly one": both forms at once are refused
    assert not v.is_valid(_pref(preferred={"states": [0], "actions": [0], "feature_counts": [0]}))


def test_load_schema_returns_copies():
    a = schemas.load_schema("oracle")
    a["title"] = "changed"
    assert schemas.load_schema("oracle")["title"] != "changed"
    with pytest.raises(KeyError):
        schemas.load_schema("nonexistent")


# --------------------------------------------------------------------------- JSON Lines
def test_parse_feedback_line(grid):
    line = encode_feedback_line("preference", PREF_OK)
    parsed = parse_feedback_line(line, grid)
    assert parsed.kind == "preference"
    np.testing.assert_array_equal(dense(parsed.item.counts[0], 9), [1, 1, 1, 0, 0, 0, 0, 0, 0])
    cases = [
        ('{"message": {}}', "kind", "required property is missing"),
        ('{"kind": "rating", "message": {}}', "kind", "unknown feedback kind"),
        ('{"kind": 3, "message": {}}', "kind", "unknown feedback kind"),
        ('{"kind": "oracle"}', "message", "required property is missing"),
        ('{"kind": "oracle", "message": "{}"}', "message", "must be an object"),
        ('{"kind": "oracle", "message": {}, "topic": "x"}', "topic", "unexpected property"),
        ("[1]", "(root)", "must be an object {kind, message}"),
        ('{"kind": "oracle", "message": {"reward": 1', "(root)", "invalid JSON"),
        (
            '{"kind": "oracle", "message": {"segment": {"states": [0], "actions": [0]}, "reward": NaN}}',
            "(root)",
            "non-finite number NaN",
        ),
        (
            '{"kind": "oracle", "message": {"reward": 1}}',
            "message.segment",
            "required property is missing",
        ),
        (
            '{"kind": "star_rating", "message": {"segment": {"states": [0, 12], "actions": [0]}, "stars": 2}}',
            "message.segment.states[1]",
            "state index 12 out of range",
        ),
        ('{"kind": "star_rating", "message": []}', "message", "must be an object"),
    ]
    for line, field, reason in cases:
        with pytest.raises(MessageError) as info:
            parse_feedback_line(line, grid)
        assert info.value.field == field, (line, str(info.value))
        assert reason in info.value.reason, (line, str(info.value))


def _write_jsonl(path: Path) -> Path:
    lines = [
        "# feedback recorded at station-a",  # 1
        encode_feedback_line(
            "demonstration", {"trajectory": seg(DEMO_STATES, DEMO_ACTIONS), "id": "d1"}
        ),  # 2
        "",  # 3
        "   ",  # 4
        encode_feedback_line("preference", dict(PREF_OK, id="p1")),  # 5
        encode_feedback_line("star_rating", _star(stars=11)),  # 6: invalid
        "   # indented comment",  # 7
        encode_feedback_line(
            "oracle", {"segment": {"feature_counts": [0] * 8 + [2]}, "reward": 4.0}
        ),  # 8
        '{"kind": "oracle", "message": {"segment": {"states": [0], "actions": [0]}, "reward": 1',  # 9: invalid
        encode_feedback_line("star_rating", _star(stars=2, id="r1")),  # 10
    ]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def test_read_feedback_jsonl_stops_at_first_invalid_line(tmp_path, grid):
    path = _write_jsonl(tmp_path / "feedback.jsonl")
    reader = read_feedback_jsonl(path, grid)
    first = next(reader)
    assert first.kind == "demonstration" and first.item_id == "d1"
    assert next(reader).item_id == "p1"
    with pytest.raises(FeedbackFileError) as info:
        next(reader)
    err = info.value
    assert (err.path, err.line, err.field) == (str(path), 6, "message.stars")
    assert "max_stars = 10" in err.reason
    assert str(err) == f"{path}:6: message.stars: {err.reason}"
    again = pickle.loads(pickle.dumps(err))
    assert (again.path, again.line, again.field, again.reason) == (
        err.path,
        6,
        err.field,
        err.reason,
    )


def test_read_feedback_jsonl_skip_invalid(tmp_path, grid):
    path = _write_jsonl(tmp_path / "feedback.jsonl")
    reader = read_feedback_jsonl(path, grid, skip_invalid=True)
    parsed = list(reader)
    assert [p.kind for p in parsed] == ["demonstration", "preference", "oracle", "star_rating"]
    assert [p.item_id for p in parsed] == ["d1", "p1", None, "r1"]
    assert [(e.line, e.field) for e in reader.errors] == [(6, "message.stars"), (9, "(root)")]
    assert "invalid JSON" in reader.errors[1].reason
    assert reader.n_records == 6
    # max_stars applies to files too
    assert len(list(read_feedback_jsonl(path, grid, skip_invalid=True, max_stars=20))) == 5


def test_read_feedback_jsonl_bom_crlf_and_bad_bytes(tmp_path, grid):
    path = tmp_path / "f.jsonl"
    good = encode_feedback_line("star_rating", _star()).encode()
    path.write_bytes(b"\xef\xbb\xbf" + good + b"\r\n" + b'{"kind": "\xff"}\r\n' + good + b"\r\n")
    reader = read_feedback_jsonl(path, grid, skip_invalid=True)
    assert len(list(reader)) == 2
    assert [(e.line, e.field) for e in reader.errors] == [(2, "(root)")]
    assert "UTF-8" in reader.errors[0].reason


def test_read_feedback_jsonl_missing_file(tmp_path, grid):
    with pytest.raises(OSError):
        list(read_feedback_jsonl(tmp_path / "absent.jsonl", grid))


def test_read_feedback_jsonl_line_size_limit(tmp_path, grid):
    path = tmp_path / "f.jsonl"
    path.write_text(encode_feedback_line("star_rating", _star(source="x" * 100)) + "\n")
    reader = read_feedback_jsonl(
        path, grid, limits=MessageLimits(max_message_bytes=64), skip_invalid=True
    )
    assert list(reader) == []
    assert (
        reader.errors[0].field == "(root)" and "max_message_bytes = 64" in reader.errors[0].reason
    )


# --------------------------------------------------------------------------- stored payloads
def test_parse_stored_message_rebuilds_the_same_item_and_refuses_garbage(grid):
    from feedback_irl_ros.io.messages import parse_stored_message

    text = encode_message(
        "preference",
        {
            "preferred": {"states": [0, 1, 1], "actions": [3, 4, 4]},
            "rejected": {"feature_counts": {"indices": [8, 2], "values": [1.0, 2.0]}},
            "id": "p-1",
        },
    )
    live, stored = (
        parse_message("preference", text, grid),
        parse_stored_message("preference", text, grid),
    )
    assert stored.item_id == live.item_id == "p-1"
    for a, b in zip(live.item.counts, stored.item.counts):
        np.testing.assert_array_equal(a.indices, b.indices)
        np.testing.assert_array_equal(a.values, b.values)
    for bad in (
        "{not json",
        "[1, 2]",
        '{"preferred": {"states": [0]}}',
        '{"preferred": 3, "rejected": 4}',
    ):
        with pytest.raises(MessageError) as exc:
            parse_stored_message("preference", bad, grid)
        assert exc.value.field == "(root)" or exc.value.field.startswith("preferred")
    with pytest.raises(MessageError, match="out of range"):
        parse_stored_message(
            "oracle", '{"segment": {"states": [99], "actions": []}, "reward": 1}', grid
        )
