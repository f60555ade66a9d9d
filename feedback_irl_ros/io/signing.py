"""Signed feedback: Ed25519 station keys, the keyring, the signing input and the learner's rule.

A station signs each feedback message with its own Ed25519 key (the maintained
``cryptography`` library does the cryptography); the learner checks it against
a keyring that maps each ``source`` to the public keys allowed to speak for it.
The full specification, with a test vector, is ``docs/signing.md``; in short:

* The message carries ``"signature"``: the standard base64 (with padding) of
  the 64-byte Ed25519 signature.
* What is signed (:func:`signing_input`) is the ASCII context
  ``feedback_irl_ros/v1`` , a newline, the feedback kind (the topic's last
  name), a newline, and the RFC 8785 (JSON Canonicalization Scheme) encoding of
  the message object without its ``signature`` member.  Everything else, in
  particular ``id``, ``source`` and ``stamp``, is covered, so a change in any
  field breaks the signature; the kind is covered so that a message cannot be
  moved to another topic.
* A signed message must carry ``id``, ``source`` and ``stamp``: the keyring is
  looked up by ``source``, and a replay is recognised by its ``id``.

The learner's rule (:class:`SignaturePolicy`):

======================  ================================  ================================
message                 keyring given                     no keyring
======================  ================================  ================================
signed                  verified against the keys of its  accepted, not checked (and
                        ``source``, else rejected         ``require_signed`` needs a keyring)
unsigned, ``source``    rejected: a keyring source        --
in the keyring          always signs
unsigned, other         rejected if ``require_signed``,   accepted
                        else accepted
======================  ================================  ================================

So with ``require_signed`` off but a keyring given, nobody can speak unsigned
(or with a bad signature) for a station of the keyring, while stations not yet
in it go on as before: the way to move a deployment to signing one station at
a time.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import os
import stat
import tempfile
import time
import uuid
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)

from .messages import MessageError, ParsedMessage

__all__ = [
    "CONTEXT",
    "KEYRING_FILE",
    "KEY_SUFFIX",
    "SIGNATURE_FIELD",
    "Keyring",
    "KeyringError",
    "SignaturePolicy",
    "SigningError",
    "StationKey",
    "Verdict",
    "canonical_json",
    "infer_kind",
    "keygen",
    "signing_input",
]

#: The message member that holds the signature.
SIGNATURE_FIELD = "signature"
#: Domain separation: the first line of every signing input (version 1 of this scheme).
CONTEXT = b"feedback_irl_ros/v1"
#: File name of a station's private key, after the station's name.
KEY_SUFFIX = ".key"
#: File name of the keyring that ``keygen`` maintains in its output directory.
KEYRING_FILE = "keyring.yaml"
#: The members a signed message must carry (see the module docstring).
REQUIRED_WHEN_SIGNED = ("id", "source", "stamp")
#: Most keyring keys tried to name the station whose key signed a message of another source; the
#: search only runs for a message that failed already, and this bounds what a flood of them costs.
MAX_KEYS_SEARCHED = 8

_KEYRING_HEADER = (
    "# feedback_irl_ros keyring: source -> Ed25519 public keys (standard base64 of the 32 raw bytes).\n"
    "# Read by the learner's `keyring` parameter; `python -m feedback_irl_ros keygen` adds to it.\n"
    "# List several keys under one source to rotate keys; delete a key to revoke it.\n"
)


class SigningError(ValueError):
    """A key, a keyring or a message that cannot be signed (a configuration or usage error)."""


class KeyringError(SigningError):
    """A keyring file that cannot be read or does not have the expected form."""


# ----------------------------------------------------------------------------- canonical encoding
_TWO_53 = 2**53
_SAFE = _TWO_53 - 1


def _number(value: float) -> str:
    """ECMAScript ``Number.prototype.toString`` of a finite double, as RFC 8785 section 3.2.2.3 asks.

    Python's ``repr`` gives the shortest digits that round-trip (the same digits ECMAScript
    chooses); only where the decimal point goes and how the exponent is written differ.
    """
    if not math.isfinite(value):
        raise SigningError(f"a non-finite number ({value!r}) has no canonical JSON encoding")
    if value == 0:
        return "0"  # also -0
    if value.is_integer() and abs(value) < _TWO_53:
        return str(int(value))
    sign = "-" if value < 0 else ""
    mantissa, _, exponent = repr(abs(value)).partition("e")
    whole, _, fraction = mantissa.partition(".")
    digits = (whole + fraction).lstrip("0")
    stripped = digits.rstrip("0")
    # value == int(stripped) * 10 ** (n - k): the decimal point sits after digit n (ECMAScript's n)
    n = len(digits) + int(exponent or 0) - len(fraction)
    digits = stripped
    k = len(digits)
    if k <= n <= 21:
        text = digits + "0" * (n - k)
    elif 0 < n <= 21:
        text = digits[:n] + "." + digits[n:]
    elif -6 < n <= 0:
        text = "0." + "0" * (-n) + digits
    else:
        e = n - 1
        text = (
            digits[0]
            + ("." + digits[1:] if k > 1 else "")
            + ("e+" if e >= 0 else "e-")
            + str(abs(e))
        )
    return sign + text


def _utf16_key(name: str) -> bytes:
    """RFC 8785 orders member names by their UTF-16 code units."""
    return name.encode("utf-16-be", "surrogatepass")


#: JSON string encoder with the shortest escapes and raw non-ASCII, as RFC 8785 section 3.2.2.2 asks.
_string = json.encoder.encode_basestring
#: Compact JSON of a list of integers (which RFC 8785 writes as JSON does).
_compact = json.JSONEncoder(separators=(",", ":")).encode


def _write(value: Any, out: list[str]) -> None:
    kind = type(value)
    if kind is dict:
        out.append("{")
        first = True
        if not all(type(name) is str for name in value):
            raise SigningError("a member name is not a string")
        ascii_names = all(map(str.isascii, value))
        for name in sorted(value) if ascii_names else sorted(value, key=_utf16_key):
            if not first:
                out.append(",")
            first = False
            out.append(_string(name))
            out.append(":")
            _write(value[name], out)
        out.append("}")
    elif kind is list or kind is tuple:
        if (
            value
            and set(map(type, value)) == {int}
            and min(value) >= -_SAFE
            and max(value) <= _SAFE
        ):
            out.append(_compact(value))  # the bulk of a message: state and action indices
            return
        out.append("[")
        for i, item in enumerate(value):
            if i:
                out.append(",")
            _write(item, out)
        out.append("]")
    elif kind is str:
        out.append(_string(value))
    elif value is None:
        out.append("null")
    elif kind is bool:
        out.append("true" if value else "false")
    elif kind is int:
        if abs(value) > _SAFE:  # I-JSON: a number is a double, and this integer is not one exactly
            raise SigningError(
                f"the integer {value} is beyond +-(2^53 - 1), outside I-JSON's range"
            )
        out.append(str(value))
    elif kind is float:
        out.append(_number(value))
    else:
        raise SigningError(f"{kind.__name__} is not a JSON value")


def canonical_json(value: Any) -> bytes:
    """The RFC 8785 (JSON Canonicalization Scheme) encoding of a decoded JSON value, as UTF-8.

    Members sorted by their names' UTF-16 code units, no whitespace, strings with the
    shortest escapes, numbers as ECMAScript writes them (``1.0`` is ``1``, ``1e-7`` is
    ``1e-7``, ``1e21`` is ``1e+21``).

    Raises
    ------
    SigningError
        A value JSON cannot carry (NaN, an infinity, a lone surrogate, a non-JSON type).
    """
    out: list[str] = []
    _write(value, out)
    try:
        return "".join(out).encode("utf-8")
    except UnicodeEncodeError:
        raise SigningError("a string holds a lone surrogate, which UTF-8 cannot encode") from None


def signing_input(kind: str, message: Mapping[str, Any]) -> bytes:
    """The bytes a station signs: ``CONTEXT``, kind and the canonical message without its signature.

    ``b"feedback_irl_ros/v1\\n" + kind + b"\\n" + canonical_json(message - signature)``.
    """
    body = {k: v for k, v in message.items() if k != SIGNATURE_FIELD}
    return CONTEXT + b"\n" + kind.encode("ascii") + b"\n" + canonical_json(body)


#: The member that tells each kind apart (a message has no ``kind`` member; its topic says it).
_KIND_MARKERS = (
    ("trajectory", "demonstration"),
    ("preferred", "preference"),
    ("stars", "star_rating"),
    ("reward", "oracle"),
)


def infer_kind(message: Mapping[str, Any]) -> str:
    """The feedback kind of a bare message, from the member only that kind has.

    Raises
    ------
    SigningError
        No kind's member, or several.
    """
    found = [kind for marker, kind in _KIND_MARKERS if marker in message]
    if len(found) != 1:
        raise SigningError(
            "cannot tell the feedback kind of the message (one of the members trajectory, "
            f"preferred, stars or reward is expected, found {found or 'none'}); give --kind"
        )
    return found[0]


# ----------------------------------------------------------------------------- keys
def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: str, length: int, what: str) -> bytes:
    try:
        data = base64.b64decode(text.encode("ascii"), validate=True)
    except (binascii.Error, UnicodeEncodeError, ValueError):
        raise SigningError(f"{what} is not standard base64") from None
    if len(data) != length:
        raise SigningError(f"{what} must be {length} bytes, got {len(data)}")
    return data


def public_key_text(key: Ed25519PublicKey) -> str:
    """A public key as the keyring writes it: standard base64 of its 32 raw bytes."""
    return _b64(key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw))


def public_key_from_text(text: str) -> Ed25519PublicKey:
    """The inverse of :func:`public_key_text`; raises :class:`SigningError`."""
    return Ed25519PublicKey.from_public_bytes(_unb64(text, 32, "an Ed25519 public key"))


@dataclass(frozen=True)
class StationKey:
    """A station's private key and the station (``source``) it speaks for.

    Attributes
    ----------
    station : str
        The ``source`` its messages carry (the key file's name without ``.key``).
    private_key : Ed25519PrivateKey
    """

    station: str
    private_key: Ed25519PrivateKey

    @classmethod
    def load(cls, path: str | os.PathLike, station: str | None = None) -> StationKey:
        """Read a PEM (PKCS#8) private key file; ``station`` defaults to the file name without ``.key``.

        Raises
        ------
        SigningError
            Unreadable file, not an unencrypted Ed25519 private key.
        """
        path = Path(path)
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise SigningError(f"{path}: cannot read the key: {exc.strerror or exc}") from None
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as exc:
            raise SigningError(f"{path}: not an unencrypted PEM private key ({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise SigningError(f"{path}: not an Ed25519 key ({type(key).__name__})")
        name = station if station else path.name.removesuffix(KEY_SUFFIX)
        return cls(name, key)

    @property
    def public_key(self) -> Ed25519PublicKey:
        return self.private_key.public_key()

    def sign(self, kind: str, message: Mapping[str, Any], *, now: float | None = None) -> dict:
        """A copy of ``message`` with its ``signature`` (any earlier one replaced).

        A missing ``source`` becomes :attr:`station`, a missing ``stamp`` the time now and
        a missing ``id`` a random one (``<station>-<32 hex digits>``): a signed message
        must carry all three.

        Raises
        ------
        SigningError
            The message names another ``source`` (the learner would reject it), or holds a value
            that has no canonical encoding.
        """
        out = {k: v for k, v in message.items() if k != SIGNATURE_FIELD}
        source = out.setdefault("source", self.station)
        if source != self.station:
            raise SigningError(
                f"the message's source is {source!r} but the key is for station {self.station!r}"
            )
        if "stamp" not in out:
            out["stamp"] = time.time() if now is None else now
        if "id" not in out:
            out["id"] = f"{self.station}-{uuid.uuid4().hex}"
        out[SIGNATURE_FIELD] = _b64(self.private_key.sign(signing_input(kind, out)))
        return out


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` with mode 0600, atomically (a temporary file renamed)."""
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=KEY_SUFFIX, dir=path.parent)
    try:
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def keygen(
    station: str, directory: str | os.PathLike, *, force: bool = False
) -> tuple[Path, Path]:
    """Make a key pair for ``station``: ``DIR/STATION.key`` (mode 0600) and its entry in ``DIR/keyring.yaml``.

    Parameters
    ----------
    station : str
        The station's ``source`` name (1..128 characters, no path separator).
    directory : path
        Created if missing.
    force : bool
        Replace an existing key of the station: the file is overwritten and the station's
        keys in the keyring become the new one only (the old key is revoked).

    Returns
    -------
    key_path, keyring_path : Path

    Raises
    ------
    SigningError
        A bad station name, an existing key without ``force``, an unreadable keyring.
    """
    if not 1 <= len(station) <= 128 or "/" in station or station in (".", "..") or "\0" in station:
        raise SigningError(f"station name {station!r}: 1..128 characters, no '/'")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    key_path = directory / f"{station}{KEY_SUFFIX}"
    keyring_path = directory / KEYRING_FILE
    if key_path.exists() and not force:
        raise SigningError(f"{key_path} exists; --force replaces it (and revokes its public key)")
    keyring = Keyring.load(keyring_path) if keyring_path.exists() else Keyring({})
    private = Ed25519PrivateKey.generate()
    pem = private.private_bytes(
        serialization.Encoding.PEM,
        serialization.PrivateFormat.PKCS8,
        serialization.NoEncryption(),
    )
    keys = {s: list(k) for s, k in keyring.texts.items() if not (force and s == station)}
    text = public_key_text(private.public_key())
    keys.setdefault(station, [])
    if text not in keys[station]:
        keys[station].append(text)
    _write_private(key_path, pem)
    Keyring.from_texts(keys).save(keyring_path)
    return key_path, keyring_path


# ----------------------------------------------------------------------------- keyring
class Keyring:
    """The public keys allowed to sign for each ``source``.

    Parameters
    ----------
    keys : mapping of str to sequence of Ed25519PublicKey
    path : Path, optional
        Where it was read from (reported in the status).
    """

    def __init__(
        self, keys: Mapping[str, Iterable[Ed25519PublicKey]], path: Path | None = None
    ) -> None:
        self.keys: dict[str, tuple[Ed25519PublicKey, ...]] = {
            source: tuple(ks) for source, ks in keys.items()
        }
        self.path = path

    @property
    def texts(self) -> dict[str, list[str]]:
        """Each source's keys as :func:`public_key_text`."""
        return {s: [public_key_text(k) for k in ks] for s, ks in self.keys.items()}

    @classmethod
    def from_texts(cls, texts: Mapping[str, Iterable[str]], path: Path | None = None) -> Keyring:
        return cls({s: [public_key_from_text(t) for t in ts] for s, ts in texts.items()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> Keyring:
        """Read a keyring YAML file: a mapping of source to one key or a list of keys.

        Raises
        ------
        KeyringError
            Unreadable, not YAML, not a mapping of strings to base64 Ed25519 public keys;
            the message names the source.
        """
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise KeyringError(f"keyring {path}: {exc.strerror or exc}") from None
        except (yaml.YAMLError, UnicodeDecodeError) as exc:
            raise KeyringError(f"keyring {path}: not YAML: {exc}") from None
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise KeyringError(f"keyring {path}: must map each source to its public keys")
        keys: dict[str, list[Ed25519PublicKey]] = {}
        for source, value in data.items():
            if not isinstance(source, str) or not source:
                raise KeyringError(f"keyring {path}: source {source!r} is not a non-empty string")
            texts = [value] if isinstance(value, str) else value
            if (
                not isinstance(texts, list)
                or not texts
                or not all(isinstance(t, str) for t in texts)
            ):
                raise KeyringError(
                    f"keyring {path}: source {source!r} must have a key or a list of keys"
                )
            try:
                keys[source] = [public_key_from_text(t) for t in texts]
            except SigningError as exc:
                raise KeyringError(f"keyring {path}: source {source!r}: {exc}") from None
        return cls(keys, path)

    def save(self, path: str | os.PathLike) -> None:
        """Write the keyring as YAML (atomically: a temporary file renamed)."""
        path = Path(path)
        text = _KEYRING_HEADER + yaml.safe_dump(
            self.texts, default_flow_style=False, sort_keys=True
        )
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".yaml", dir=path.parent)
        try:
            os.fchmod(fd, 0o644)
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(text)
            os.replace(tmp, path)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise

    def __contains__(self, source: object) -> bool:
        return source in self.keys

    def __len__(self) -> int:
        return len(self.keys)


def key_file_warning(path: str | os.PathLike) -> str | None:
    """Why a private key file's permissions are unsafe (readable by others), or None."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        return f"{path}: the private key is accessible to other users (mode {stat.S_IMODE(mode):o}); chmod 600 it"
    return None


# ----------------------------------------------------------------------------- the learner's rule
#: What :meth:`SignaturePolicy.check` found about an accepted message.
Verdict = str  # "verified" | "unsigned" | "unchecked"


class SignaturePolicy:
    """Which messages the learner accepts, as far as signatures go (the table of the module docstring).

    Parameters
    ----------
    keyring : Keyring or None
    require_signed : bool
        Reject every message that does not verify.

    Raises
    ------
    SigningError
        ``require_signed`` without a keyring.
    """

    def __init__(self, keyring: Keyring | None, require_signed: bool) -> None:
        if require_signed and keyring is None:
            raise SigningError("require_signed: needs a keyring (set the keyring parameter)")
        self.keyring = keyring
        self.require_signed = bool(require_signed)

    def check(self, kind: str, parsed: ParsedMessage) -> Verdict:
        """Check one schema-valid message; return how it passed.

        Returns
        -------
        {"verified", "unsigned", "unchecked"}
            Signed and verified; unsigned and allowed; signed but no keyring to check it against.

        Raises
        ------
        MessageError
            Field ``"signature"``, ``"source"``, ``"id"`` or ``"stamp"``, with the reason.
        """
        message = parsed.message
        signature = message.get(SIGNATURE_FIELD)
        keyring = self.keyring
        source = parsed.source
        if signature is None:
            if keyring is None:
                return "unsigned"
            if source in keyring:
                raise MessageError(
                    SIGNATURE_FIELD,
                    f"missing: source {source!r} is in the keyring, so its messages must be signed",
                )
            if self.require_signed:
                raise MessageError(SIGNATURE_FIELD, "missing, and require_signed is on")
            return "unsigned"
        if keyring is None:
            return "unchecked"
        for name in REQUIRED_WHEN_SIGNED:
            if message.get(name) is None:
                raise MessageError(name, "a signed message must carry id, source and stamp")
        try:
            raw = _unb64(signature, 64, "the signature")
            data = signing_input(kind, message)
        except SigningError as exc:
            raise MessageError(SIGNATURE_FIELD, str(exc)) from None
        own = keyring.keys.get(str(source), ())
        for key in own:
            if _verifies(key, raw, data):
                return "verified"
        other = self._signer_among_others(source, raw, data)
        if other is not None:
            raise MessageError(
                SIGNATURE_FIELD,
                f"signed with the key of source {other!r}, not with a key of {source!r}",
            )
        if not own:
            raise MessageError(
                SIGNATURE_FIELD, f"unknown key: source {source!r} is not in the keyring"
            )
        raise MessageError(
            SIGNATURE_FIELD,
            f"does not verify with the keyring's key(s) of {source!r}: the message was changed "
            "after it was signed, or it was signed with a key the keyring does not hold",
        )

    def check_all(
        self, kind: str, messages: Sequence[ParsedMessage]
    ) -> list[Verdict | MessageError]:
        """:meth:`check` of each message, in order; a rejection is returned, not raised.

        Thread-safe (it only reads the policy): the learner runs it on chunks of a burst
        in worker threads, where Ed25519 verification runs without the GIL.
        """
        out: list[Verdict | MessageError] = []
        for parsed in messages:
            try:
                out.append(self.check(kind, parsed))
            except MessageError as exc:
                out.append(exc)
        return out

    @property
    def verifies(self) -> bool:
        """Whether :meth:`check` can cost a signature verification (a keyring is set)."""
        return self.keyring is not None

    def _signer_among_others(self, source: str | None, raw: bytes, data: bytes) -> str | None:
        assert self.keyring is not None
        tried = 0
        for other, keys in self.keyring.keys.items():
            if other == source:
                continue
            for key in keys:
                if tried >= MAX_KEYS_SEARCHED:
                    return None
                tried += 1
                if _verifies(key, raw, data):
                    return other
        return None

    def describe(self) -> dict[str, Any]:
        """The policy for the status: ``require_signed``, the keyring's path and sources."""
        keyring = self.keyring
        return {
            "require_signed": self.require_signed,
            "keyring": None if keyring is None else str(keyring.path or ""),
            "sources": [] if keyring is None else sorted(keyring.keys),
        }


def _verifies(key: Ed25519PublicKey, signature: bytes, data: bytes) -> bool:
    try:
        key.verify(signature, data)
    except InvalidSignature:
        return False
    return True
