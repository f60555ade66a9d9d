"""The learner's signature rule through :class:`LearnerCore.ingest`, with a durable store (no ROS).

Each rejection path of docs/signing.md: the reason names the field, the message
is counted as rejected and nothing of it reaches the store or the feedback set.
Also the start-up checks of the ``keyring`` / ``require_signed`` parameters and the
signing of the operator sim and of ``replay``.
"""

from __future__ import annotations

import base64
import json
import time
from typing import Any

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.io.signing import (
    Keyring,
    SignaturePolicy,
    SigningError,
    StationKey,
    keygen,
    signing_input,
)
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import LearnerCore, StartupError
from feedback_irl_ros.learner.startup import signature_policy
from feedback_irl_ros.nodes.replay import BagSigner
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(60)


def batch(texts: list[str]) -> list[tuple[str, int]]:
    return [(t, time.time_ns()) for t in texts]


@pytest.fixture
def keys() -> dict[str, StationKey]:
    return {s: StationKey(s, Ed25519PrivateKey.generate()) for s in ("station_a", "station_b")}


@pytest.fixture
def keyring(keys) -> Keyring:
    return Keyring({s: [k.public_key] for s, k in keys.items()})


def rating(i: int, source: str | None = "station_a", **extra: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "segment": {"states": [i % 16, (i + 1) % 16], "actions": [1, 2]},
        "stars": 1 + i % 5,
        "id": f"r-{i}",
        "stamp": 1766400000.0 + i,
    }
    if source is not None:
        body["source"] = source
    body.update(extra)
    return body


def signed(keys, i: int, source: str = "station_a") -> dict[str, Any]:
    return keys[source].sign("star_rating", rating(i, source))


def make_core(grid, tmp_path, policy: SignaturePolicy) -> LearnerCore:
    store = FeedbackStore(tmp_path / "store.sqlite3", MDPSignature.from_mdp(grid))
    return LearnerCore(grid, store=store, signatures=policy)


def stored_ids(core: LearnerCore) -> set[str]:
    assert core.store is not None
    return {item.item_id for item in core.store.iter_items()}


def ingest_one(core: LearnerCore, body: dict[str, Any], kind: str = "star_rating"):
    return core.ingest(kind, batch([json.dumps(body)]))


# ----------------------------------------------------------------------------- require_signed on
def tampered(keys) -> dict[str, Any]:
    msg = signed(keys, 5)
    msg["segment"]["states"][0] = (msg["segment"]["states"][0] + 1) % 16
    return msg


def moved_stamp(keys) -> dict[str, Any]:
    return {**signed(keys, 6), "stamp": 1766400000.0}


def renamed(keys) -> dict[str, Any]:
    return {**signed(keys, 7), "id": "r-other"}


def other_source(keys) -> dict[str, Any]:
    # signed by station_b but claiming station_a
    body = rating(8, "station_a")
    body["signature"] = base64.b64encode(
        keys["station_b"].private_key.sign(signing_input("star_rating", body))
    ).decode()
    return body


def unknown_key(keys) -> dict[str, Any]:
    stranger = StationKey("station_c", Ed25519PrivateKey.generate())
    return stranger.sign("star_rating", rating(9, "station_c"))


def unknown_key_of_a_known_source(keys) -> dict[str, Any]:
    return StationKey("station_a", Ed25519PrivateKey.generate()).sign("star_rating", rating(10))


REJECTIONS = {
    "unsigned": (
        lambda keys: rating(1, "station_x"),
        "signature",
        "missing, and require_signed is on",
    ),
    "unsigned, keyring source": (
        lambda keys: rating(2),
        "signature",
        "source 'station_a' is in the keyring, so its messages must be signed",
    ),
    "unsigned, no source": (lambda keys: rating(3, None), "signature", "require_signed is on"),
    "tampered segment": (tampered, "signature", "changed after it was signed"),
    "tampered stamp": (moved_stamp, "signature", "changed after it was signed"),
    "tampered id": (renamed, "signature", "changed after it was signed"),
    "key of another source": (
        other_source,
        "signature",
        "signed with the key of source 'station_b', not with a key of 'station_a'",
    ),
    "unknown key": (
        unknown_key,
        "signature",
        "unknown key: source 'station_c' is not in the keyring",
    ),
    "unknown key of a keyring source": (
        unknown_key_of_a_known_source,
        "signature",
        "does not verify with the keyring's key(s) of 'station_a'",
    ),
    "signed without id": (
        lambda keys: {k: v for k, v in signed(keys, 11).items() if k != "id"},
        "id",
        "a signed message must carry id, source and stamp",
    ),
    "signed without source": (
        lambda keys: {k: v for k, v in signed(keys, 12).items() if k != "source"},
        "source",
        "a signed message must carry id, source and stamp",
    ),
    "signed without stamp": (
        lambda keys: {k: v for k, v in signed(keys, 13).items() if k != "stamp"},
        "stamp",
        "a signed message must carry id, source and stamp",
    ),
}


@pytest.mark.parametrize("case", list(REJECTIONS))
def test_require_signed_rejects_and_never_stores(grid, tmp_path, keys, keyring, case):
    make, field, reason = REJECTIONS[case]
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    good = signed(keys, 100)
    message = make(keys)
    report = core.ingest("star_rating", batch([json.dumps(message), json.dumps(good)]))
    assert report.accepted == 1 and report.duplicates == 0
    [rejection] = report.rejections
    assert rejection.field == field and reason in rejection.reason
    assert stored_ids(core) == {"r-100"}
    assert core.counts()["star_rating"] == 1
    status = core.status()
    assert status["rejected"] == 1
    assert (status["signing"]["verified"], status["signing"]["rejected"]) == (1, 1)


def test_a_malformed_signature_is_refused_by_the_schema(grid, tmp_path, keys, keyring):
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    report = ingest_one(core, {**signed(keys, 1), "signature": "c2lnbmF0dXJl"})
    [rejection] = report.rejections
    assert rejection.field == "signature" and "match" in rejection.reason
    assert stored_ids(core) == set()


def test_a_signed_message_verifies_for_every_kind(grid, tmp_path, keys, keyring):
    gen = FeedbackGenerator(
        grid,
        true_reward(grid, 3),
        np.random.default_rng(7),
        source="station_a",
        key=keys["station_a"],
    )
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    for kind in ("demonstration", "preference", "star_rating", "oracle"):
        report = core.ingest(kind, batch(gen.make(kind, 3)))
        assert (report.accepted, report.rejections) == (3, [])
    assert core.status()["signing"]["verified"] == 12
    assert len(stored_ids(core)) == 12


def test_a_replay_of_an_accepted_signed_message_is_a_duplicate(grid, tmp_path, keys, keyring):
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    text = json.dumps(signed(keys, 1))
    assert core.ingest("star_rating", batch([text])).accepted == 1
    again = core.ingest("star_rating", batch([text, text]))
    assert (again.accepted, again.duplicates, again.rejections) == (0, 2, [])
    # the same id with a changed body is a forgery, not a duplicate
    forged = json.loads(text)
    forged["stars"] = 5 if forged["stars"] != 5 else 4
    report = ingest_one(core, forged)
    assert report.duplicates == 0 and report.rejections[0].field == "signature"
    assert stored_ids(core) == {"r-1"}
    assert core.status()["duplicates"] == 2


def test_a_signature_does_not_move_to_another_topic(grid, tmp_path, keys, keyring):
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    body = {
        "segment": {"states": [1, 2], "actions": [1, 2]},
        "reward": 3.0,
        "id": "o-1",
        "stamp": 1.0,
    }
    as_oracle = keys["station_a"].sign("oracle", body)
    assert ingest_one(core, as_oracle, "oracle").accepted == 1
    # a message valid on two topics does not exist in this schema set; the signing input differs anyway
    assert signing_input("oracle", as_oracle) != signing_input("star_rating", as_oracle)


# ----------------------------------------------------------------------------- require_signed off
def test_a_keyring_without_require_signed_still_enforces_what_it_names(
    grid, tmp_path, keys, keyring
):
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=False))
    texts = [
        json.dumps(signed(keys, 1)),  # verified
        json.dumps(rating(2, "station_x")),  # unsigned, not in the keyring: accepted
        json.dumps(rating(3, None)),  # unsigned, no source: accepted
        json.dumps(rating(4, "station_a")),  # unsigned, keyring source: rejected
        json.dumps(tampered(keys)),  # bad signature: rejected
        json.dumps(unknown_key(keys)),  # signed, source not in the keyring: rejected
    ]
    report = core.ingest("star_rating", batch(texts))
    assert report.accepted == 3
    assert [r.item_id for r in report.rejections] == ["r-4", "r-5", "r-9"]
    assert stored_ids(core) == {"r-1", "r-2", "r-3"}
    signing = core.status()["signing"]
    assert (signing["verified"], signing["unsigned"], signing["rejected"]) == (1, 2, 3)
    assert signing["require_signed"] is False and signing["sources"] == ["station_a", "station_b"]


def test_without_a_keyring_signatures_are_not_checked(grid, tmp_path, keys):
    core = make_core(grid, tmp_path, SignaturePolicy(None, require_signed=False))
    report = core.ingest("star_rating", batch([json.dumps(tampered(keys)), json.dumps(rating(1))]))
    assert report.accepted == 2
    signing = core.status()["signing"]
    assert (signing["unchecked"], signing["unsigned"], signing["keyring"]) == (1, 1, None)


def test_the_default_core_accepts_unsigned_messages_as_before(grid, generator):
    core = LearnerCore(grid)
    assert core.ingest("preference", batch(generator.make("preference", 3))).accepted == 3
    assert core.status()["signing"]["require_signed"] is False


# ----------------------------------------------------------------------------- parameters
def test_require_signed_needs_a_keyring():
    with pytest.raises(SigningError, match="require_signed: needs a keyring"):
        SignaturePolicy(None, require_signed=True)
    with pytest.raises(StartupError, match="invalid parameter require_signed: needs a keyring"):
        signature_policy("", True)


def test_the_keyring_parameter(tmp_path):
    _, ring = keygen("station_a", tmp_path)
    policy = signature_policy(str(ring), True)
    assert policy.describe() == {
        "require_signed": True,
        "keyring": str(ring),
        "sources": ["station_a"],
    }
    assert signature_policy("none", False).keyring is None
    (tmp_path / "bad.yaml").write_text("- a\n")
    with pytest.raises(StartupError, match=r"invalid parameter keyring .*bad\.yaml: must map"):
        signature_policy(str(tmp_path / "bad.yaml"), False)
    with pytest.raises(StartupError, match=r"absent\.yaml"):
        signature_policy(str(tmp_path / "absent.yaml"), False)


# ----------------------------------------------------------------------------- sim and replay
def test_the_operator_sim_signs_when_given_a_key(grid, keys, keyring):
    policy = SignaturePolicy(keyring, require_signed=True)
    gen = FeedbackGenerator(
        grid,
        true_reward(grid, 3),
        np.random.default_rng(7),
        source="station_b",
        key=keys["station_b"],
    )
    for kind in ("demonstration", "preference", "star_rating", "oracle"):
        for text in gen.make(kind, 2):
            assert policy.check(kind, parse_message(kind, text, grid)) == "verified"
    unsigned = FeedbackGenerator(grid, true_reward(grid, 3), np.random.default_rng(7), source="s")
    assert "signature" not in json.loads(unsigned.make("oracle", 1)[0])
    with pytest.raises(ValueError, match="must agree"):
        FeedbackGenerator(
            grid, true_reward(grid, 3), np.random.default_rng(7), source="x", key=keys["station_b"]
        )


def test_replay_signs_the_messages_of_its_keys_stations(grid, keys, keyring):
    policy = SignaturePolicy(keyring, require_signed=True)
    signer = BagSigner([keys["station_a"], keys["station_b"]])
    topic = "/feedback/star_rating"
    out_a = signer(topic, json.dumps(rating(1, "station_a")))
    out_b = signer(topic, json.dumps(rating(2, "station_b")))
    out_x = signer(topic, json.dumps(rating(3, "station_x")))
    out_none = signer(topic, json.dumps(rating(4, None)))  # two keys: which one is not known
    out_junk = signer(topic, "not json")
    for text in (out_a, out_b):
        parsed = parse_message("star_rating", text, grid)
        assert policy.check("star_rating", parsed) == "verified"
        assert parsed.item_id in ("r-1", "r-2")  # id and stamp are kept: a replay is a duplicate
    assert json.loads(out_x) == rating(3, "station_x") and json.loads(out_none) == rating(4, None)
    assert out_junk == "not json"
    assert (signer.signed, signer.unchanged) == (2, 3)
    one = BagSigner([keys["station_a"]])
    with_source = json.loads(one(topic, json.dumps(rating(5, None))))
    assert with_source["source"] == "station_a" and with_source["stamp"] == rating(5)["stamp"]
    # an already signed message of the key's station is signed again, to the same signature
    assert json.loads(one(topic, out_a)) == json.loads(out_a)


def test_a_long_burst_is_checked_in_chunks_and_reported_in_arrival_order(
    grid, tmp_path, keys, keyring
):
    # more than one verification chunk (64 messages), forgeries spread over them
    core = make_core(grid, tmp_path, SignaturePolicy(keyring, require_signed=True))
    texts, forged = [], []
    for i in range(300):
        if i % 37 == 5:
            texts.append(
                json.dumps({**signed(keys, i), "stars": 1 + (signed(keys, i)["stars"] % 5)})
            )
            forged.append(f"r-{i}")
        elif i % 53 == 7:
            texts.append("{not json")
            forged.append(None)
        else:
            texts.append(json.dumps(signed(keys, i)))
    report = core.ingest("star_rating", batch(texts))
    assert report.accepted == 300 - len(forged)
    assert [r.item_id for r in report.rejections] == forged
    assert [r.field for r in report.rejections] == ["signature" if f else "(root)" for f in forged]
    assert len(stored_ids(core)) == report.accepted
    assert core.status()["signing"]["verified"] == report.accepted
    core.close()
