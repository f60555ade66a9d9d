"""Signed feedback without the learner: the canonical encoding, the documented test vector, keys, keyring, CLI.

The learner's rule (which message is accepted or rejected) is tested through
:class:`LearnerCore` in ``test/learner/test_signed_ingest.py``.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import re
import stat
import struct
from pathlib import Path

import pytest
import yaml
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from feedback_irl_ros.__main__ import main
from feedback_irl_ros.io.messages import validate_against_schema
from feedback_irl_ros.io.signing import (
    Keyring,
    KeyringError,
    SigningError,
    StationKey,
    canonical_json,
    infer_kind,
    keygen,
    signing_input,
)

REPO = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------------------- RFC 8785
def _double(bits: str) -> float:
    return struct.unpack(">d", bytes.fromhex(bits))[0]


#: RFC 8785, appendix B: IEEE 754 bit patterns and their canonical text.
RFC8785_NUMBERS = [
    ("0000000000000000", "0"),
    ("8000000000000000", "0"),
    ("0000000000000001", "5e-324"),
    ("8000000000000001", "-5e-324"),
    ("7fefffffffffffff", "1.7976931348623157e+308"),
    ("ffefffffffffffff", "-1.7976931348623157e+308"),
    ("4340000000000000", "9007199254740992"),
    ("c340000000000000", "-9007199254740992"),
    ("4430000000000000", "295147905179352830000"),
    ("44b52d02c7e14af5", "9.999999999999997e+22"),
    ("44b52d02c7e14af6", "1e+23"),
    ("44b52d02c7e14af7", "1.0000000000000001e+23"),
    ("444b1ae4d6e2ef4e", "999999999999999700000"),
    ("444b1ae4d6e2ef4f", "999999999999999900000"),
    ("444b1ae4d6e2ef50", "1e+21"),
    ("3eb0c6f7a0b5ed8c", "9.999999999999997e-7"),
    ("3eb0c6f7a0b5ed8d", "0.000001"),
    ("41b3de4355555553", "333333333.3333332"),
    ("41b3de4355555554", "333333333.33333325"),
    ("41b3de4355555555", "333333333.3333333"),
    ("41b3de4355555556", "333333333.3333334"),
    ("41b3de4355555557", "333333333.33333343"),
    ("becbf647612f3696", "-0.0000033333333333333333"),
    ("43143ff3c1cb0959", "1424953923781206.2"),
]


@pytest.mark.parametrize(("bits", "text"), RFC8785_NUMBERS)
def test_numbers_are_written_as_rfc8785_appendix_b(bits, text):
    assert canonical_json(_double(bits)) == text.encode()


def test_rfc8785_example_object():
    # RFC 8785 section 3.2.2: whitespace, number forms, escapes and member order
    decoded = json.loads(
        '{"numbers": [333333333.33333329, 1E30, 4.50, 2e-3, 0.000000000000000000000000001],'
        ' "string": "\\u20ac$\\u000F\\u000aA\'\\u0042\\u0022\\u005c\\\\\\"\\/",'
        ' "literals": [null, true, false]}'
    )
    assert (
        canonical_json(decoded)
        == (
            '{"literals":[null,true,false],"numbers":[333333333.3333333,1e+30,4.5,0.002,1e-27],'
            '"string":"\u20ac$\\u000f\\nA\'B\\"\\\\\\\\\\"/"}'
        ).encode()
    )


def test_members_are_sorted_by_utf16_code_units():
    # RFC 8785 section 3.2.3: U+1F600 (a surrogate pair in UTF-16) sorts before U+FB33
    names = ["\u20ac", "\r", "\ufb33", "1", "\U0001f600", "\u0080", "\u00f6"]
    out = canonical_json({name: i for i, name in enumerate(names)}).decode()
    order = [json.loads(f"[{m}]")[0] for m in re.findall(r'("(?:[^"\\]|\\.)*"):', out)]
    assert order == ["\r", "1", "\u0080", "\u00f6", "\u20ac", "\U0001f600", "\ufb33"]


@pytest.mark.parametrize(
    "value", [float("nan"), float("inf"), 2**53, -(2**53), "\ud800", {1: 2}, object()]
)
def test_values_without_a_canonical_form_are_refused(value):
    with pytest.raises(SigningError):
        canonical_json({"x": [value]})


def test_integer_lists_and_the_generic_path_agree():
    # the fast path for all-integer lists against the element-wise writer (a bool breaks it)
    assert canonical_json([1, 2, -3]) == b"[1,2,-3]"
    assert canonical_json([True, 2]) == b"[true,2]"
    assert canonical_json([2**53 - 1, -(2**53) + 1]) == b"[9007199254740991,-9007199254740991]"
    assert canonical_json([]) == b"[]"


# ----------------------------------------------------------------------------- the documented vector
def _doc_vectors() -> dict[str, str]:
    text = (REPO / "docs" / "signing.md").read_text(encoding="utf-8")
    blocks = re.findall(r"<!-- vector:(\w+) -->\n```\w*\n(.*?)\n```", text, flags=re.S)
    return dict(blocks)


def test_the_test_vector_in_docs_signing_md_holds():
    v = _doc_vectors()
    assert set(v) == {
        "seed",
        "private_key_pem",
        "public_key",
        "message",
        "signing_input",
        "signature",
        "signed",
    }
    private = Ed25519PrivateKey.from_private_bytes(bytes.fromhex(v["seed"]))
    key = StationKey("station_a", private)
    assert Keyring({"station_a": [key.public_key]}).texts == {"station_a": [v["public_key"]]}
    message = json.loads(v["message"])
    data = signing_input("star_rating", message)
    assert data == v["signing_input"].encode()
    documented_digest = re.search(r"SHA-256 is\s+`([0-9a-f]{64})`", _read_doc()).group(1)
    assert hashlib.sha256(data).hexdigest() == documented_digest
    signed = key.sign("star_rating", message)
    assert signed["signature"] == v["signature"]
    assert json.dumps(signed, separators=(",", ":")) == v["signed"]
    validate_against_schema("star_rating", json.loads(v["signed"]))
    # the PEM file of the doc is the same key, and the CLI signs the message the same way
    assert base64.b64decode(v["signature"]) == private.sign(data)


def _read_doc() -> str:
    return (REPO / "docs" / "signing.md").read_text(encoding="utf-8")


def test_the_cli_reproduces_the_documented_signature(tmp_path, monkeypatch, capsys):
    v = _doc_vectors()
    key_file = tmp_path / "station_a.key"
    key_file.write_text(v["private_key_pem"] + "\n")
    key_file.chmod(0o600)
    monkeypatch.setattr("sys.stdin", io.TextIOWrapper(io.BytesIO(v["message"].encode())))
    assert main(["sign", str(key_file)]) == 0
    out, err = capsys.readouterr()
    assert out == v["signed"] + "\n" and err == ""


# ----------------------------------------------------------------------------- signing
@pytest.fixture
def station_key() -> StationKey:
    return StationKey("station_a", Ed25519PrivateKey.generate())


def test_sign_adds_source_stamp_and_id_and_keeps_given_ones(station_key):
    bare = {"segment": {"feature_counts": [1, 2]}, "reward": 3.5}
    signed = station_key.sign("oracle", bare, now=1766400000.5)
    assert signed["source"] == "station_a" and signed["stamp"] == 1766400000.5
    assert re.fullmatch(r"station_a-[0-9a-f]{32}", signed["id"])
    assert "signature" not in bare  # the input is not modified
    again = station_key.sign(
        "oracle", signed
    )  # a signed message re-signed: same fields, same signature
    assert again == signed
    validate_against_schema("oracle", signed)


def test_sign_refuses_a_message_of_another_source(station_key):
    with pytest.raises(SigningError, match="source is 'station_b'"):
        station_key.sign(
            "oracle", {"segment": {"feature_counts": [1]}, "reward": 1, "source": "station_b"}
        )


def test_the_kind_is_part_of_what_is_signed(station_key):
    body = {"segment": {"feature_counts": [1]}, "reward": 1, "id": "x", "stamp": 1}
    assert signing_input("oracle", body) != signing_input("star_rating", body)
    assert signing_input("oracle", body).startswith(b"feedback_irl_ros/v1\noracle\n{")


def test_infer_kind():
    assert infer_kind({"trajectory": {}}) == "demonstration"
    assert infer_kind({"preferred": {}, "rejected": {}}) == "preference"
    assert infer_kind({"stars": 3}) == "star_rating"
    assert infer_kind({"reward": 1}) == "oracle"
    with pytest.raises(SigningError, match="--kind"):
        infer_kind({"stars": 1, "reward": 1})


# ----------------------------------------------------------------------------- keygen and keyring
def test_keygen_writes_a_private_key_0600_and_adds_the_public_key(tmp_path):
    key_path, ring_path = keygen("station_a", tmp_path / "keys")
    keygen("station_b", tmp_path / "keys")
    assert key_path == tmp_path / "keys" / "station_a.key"
    assert stat.S_IMODE(key_path.stat().st_mode) == 0o600
    key = StationKey.load(key_path)
    assert key.station == "station_a"
    ring = Keyring.load(ring_path)
    assert sorted(ring.keys) == ["station_a", "station_b"]
    assert ring.texts["station_a"] == Keyring({"x": [key.public_key]}).texts["x"]
    assert key_path.read_text().startswith("-----BEGIN PRIVATE KEY-----")


def test_keygen_refuses_to_overwrite_and_force_revokes_the_old_key(tmp_path):
    key_path, ring_path = keygen("station_a", tmp_path)
    old = Keyring.load(ring_path).texts["station_a"]
    with pytest.raises(SigningError, match="exists"):
        keygen("station_a", tmp_path)
    keygen("station_a", tmp_path, force=True)
    new = Keyring.load(ring_path).texts["station_a"]
    assert len(new) == 1 and new != old
    assert new == Keyring({"s": [StationKey.load(key_path).public_key]}).texts["s"]


@pytest.mark.parametrize("station", ["", "a/b", "..", "x" * 129])
def test_keygen_refuses_bad_station_names(tmp_path, station):
    with pytest.raises(SigningError, match="station name"):
        keygen(station, tmp_path)


def test_a_keyring_takes_one_key_or_a_list(tmp_path, station_key):
    text = Keyring({"a": [station_key.public_key]}).texts["a"][0]
    path = tmp_path / "ring.yaml"
    path.write_text(yaml.safe_dump({"a": text, "b": [text, text]}))
    ring = Keyring.load(path)
    assert len(ring.keys["a"]) == 1 and len(ring.keys["b"]) == 2


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("[1, 2]", "must map each source"),
        ("a: [", "not YAML"),
        ("a: []", "source 'a' must have a key"),
        ("a: 12", "source 'a' must have a key"),
        ("a: notbase64!", "source 'a': an Ed25519 public key is not standard base64"),
        ("a: AAAA", "source 'a': an Ed25519 public key must be 32 bytes"),
    ],
)
def test_a_malformed_keyring_names_the_problem(tmp_path, content, match):
    path = tmp_path / "ring.yaml"
    path.write_text(content)
    with pytest.raises(KeyringError, match=re.escape(match)):
        Keyring.load(path)


def test_a_missing_keyring_or_key_is_an_error(tmp_path):
    with pytest.raises(KeyringError, match="keyring"):
        Keyring.load(tmp_path / "absent.yaml")
    with pytest.raises(SigningError, match="cannot read the key"):
        StationKey.load(tmp_path / "absent.key")
    (tmp_path / "bad.key").write_text("not a key")
    with pytest.raises(SigningError, match="not an unencrypted PEM private key"):
        StationKey.load(tmp_path / "bad.key")


# ----------------------------------------------------------------------------- the CLI
def _run(monkeypatch, capsys, argv: list[str], stdin: str = "") -> tuple[int, str, str]:
    monkeypatch.setattr("sys.stdin", io.TextIOWrapper(io.BytesIO(stdin.encode())))
    code = main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_keygen_then_sign_jsonl_keeps_the_form(tmp_path, monkeypatch, capsys):
    code, out, _ = _run(monkeypatch, capsys, ["keygen", "station_a", "--out", str(tmp_path)])
    assert code == 0 and "station_a.key" in out
    lines = [
        json.dumps({"preferred": {"feature_counts": [1]}, "rejected": {"feature_counts": [2]}}),
        "",
        "# a comment",
        json.dumps(
            {"kind": "oracle", "message": {"segment": {"feature_counts": [1]}, "reward": 2}}
        ),
    ]
    code, out, err = _run(
        monkeypatch, capsys, ["sign", str(tmp_path / "station_a.key")], "\n".join(lines) + "\n"
    )
    assert code == 0, err
    got = out.split("\n")
    assert got[1:3] == ["", "# a comment"] and got[4] == ""
    ring = Keyring.load(tmp_path / "keyring.yaml")
    pub = ring.keys["station_a"][0]
    first, record = json.loads(got[0]), json.loads(got[3])
    assert set(record) == {"kind", "message"} and record["kind"] == "oracle"
    for kind, message in (("preference", first), ("oracle", record["message"])):
        pub.verify(base64.b64decode(message["signature"]), signing_input(kind, message))


def test_cli_sign_reports_the_line_and_prints_nothing_on_error(tmp_path, monkeypatch, capsys):
    keygen("station_a", tmp_path)
    good = json.dumps({"stars": 3, "segment": {"feature_counts": [1]}})
    bad = json.dumps({"stars": 3, "segment": {"feature_counts": [1]}, "colour": "red"})
    code, out, err = _run(
        monkeypatch, capsys, ["sign", str(tmp_path / "station_a.key")], f"{good}\n{bad}\n"
    )
    assert code == 2 and out == ""
    assert "line 2" in err and "colour" in err


def test_cli_sign_warns_about_a_key_others_can_read(tmp_path, monkeypatch, capsys):
    key_path, _ = keygen("station_a", tmp_path)
    key_path.chmod(0o644)
    code, out, err = _run(
        monkeypatch,
        capsys,
        ["sign", str(key_path)],
        json.dumps({"stars": 1, "segment": {"feature_counts": [1]}}),
    )
    assert code == 0 and out.count("\n") == 1
    assert "accessible to other users" in err
