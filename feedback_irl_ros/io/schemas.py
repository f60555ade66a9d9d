"""Locate, load and compile the JSON Schemas of the feedback messages.

The wire format of the four feedback topics is defined by JSON Schema
(draft 2020-12) files in ``msg_schemas/``: one per kind
(``demonstration``, ``preference``, ``star_rating``, ``oracle``) plus the shared
``segment.schema.json`` that they ``$ref``.  This module finds that directory in
whichever way the package was installed, loads every schema into an offline
:class:`referencing.Registry` (``$id`` values are names, never fetched) and hands
out compiled, cached validators so that validating a message costs only the
validation itself.

Lookup order for the schema directory (first one that holds all schemas wins):

1. ``<repo>/msg_schemas`` next to the package sources
   (source checkout, editable install);
2. ``<sys.prefix>/share/feedback_irl_ros/msg_schemas``
   (``pip install`` of the ``setup.py`` ``data_files``);
3. ``get_package_share_directory("feedback_irl_ros")/msg_schemas``
   (colcon/ament install), only if :mod:`ament_index_python` is importable.

Integers are strict: the validators treat only JSON integer literals
(Python ``int``, not ``bool``) as ``"integer"``, so ``3.0`` is refused where the
schema asks for an integer.  Plain draft 2020-12 would accept it; being strict
avoids silently truncating a state index or star count written as a float.

Performance (the node must ingest thousands of messages per second): each
kind's schema is bundled once (``$ref`` targets inlined after offline
resolution), and the validator class adds two exact fast paths to the stock
keywords -- ``items`` checks an all-integer/all-number array in one pass
instead of one descent per element, and ``oneOf`` skips alternatives that
already fail on ``type``/``required`` when the remaining one validates.  On any
failure the stock keyword implementation runs, so error reports are unchanged.
A 20-step preference validates in well under 0.1 ms.
"""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from jsonschema import validators
from jsonschema.protocols import Validator
from referencing import Registry, Resource
from referencing.exceptions import NoSuchResource
from referencing.jsonschema import DRAFT202012

__all__ = [
    "FORGET_SCHEMA_FILE",
    "KIND_SCHEMA_FILES",
    "QUERY_SCHEMA_FILES",
    "SCHEMA_FILES",
    "SEGMENT_SCHEMA_FILE",
    "SchemaNotFoundError",
    "candidate_schema_dirs",
    "clear_caches",
    "find_schema_dir",
    "get_forget_validator",
    "get_validator",
    "load_schema",
    "schema_registry",
]

#: Schema file of each feedback kind.
KIND_SCHEMA_FILES: dict[str, str] = {
    "demonstration": "demonstration.schema.json",
    "preference": "preference.schema.json",
    "star_rating": "star_rating.schema.json",
    "oracle": "oracle.schema.json",
}
#: The shared segment definition ``$ref``-ed by every kind's schema.
SEGMENT_SCHEMA_FILE = "segment.schema.json"
#: Schema files of the active-query messages: the learner's suggestions and a station's candidates.
QUERY_SCHEMA_FILES: dict[str, str] = {
    "query_suggestions": "query_suggestions.schema.json",
    "query_candidates": "query_candidates.schema.json",
}
#: The schema of a forget request (``feedback/forget``; :mod:`.forget`).
FORGET_SCHEMA_FILE = "forget.schema.json"
#: Every schema file the package ships.
SCHEMA_FILES: tuple[str, ...] = (
    SEGMENT_SCHEMA_FILE,
    *KIND_SCHEMA_FILES.values(),
    *QUERY_SCHEMA_FILES.values(),
    FORGET_SCHEMA_FILE,
)

_PACKAGE = "feedback_irl_ros"


class SchemaNotFoundError(FileNotFoundError):
    """The ``msg_schemas`` directory is in none of the expected places (broken install)."""


def candidate_schema_dirs() -> list[Path]:
    """Directories searched for the schemas, in lookup order.

    Returns
    -------
    list of Path
        Repo-relative, ``sys.prefix`` share, then the ament share directory (the
        last only when :mod:`ament_index_python` is importable and knows the package).
    """
    dirs = [
        Path(__file__).resolve().parents[2] / "msg_schemas",
        Path(sys.prefix) / "share" / _PACKAGE / "msg_schemas",
    ]
    share = _ament_share_directory(_PACKAGE)
    if share is not None:
        dirs.append(share / "msg_schemas")
    return dirs


def _ament_share_directory(package: str) -> Path | None:
    """The package's share directory in the ament index, or None (no ament_index_python, not indexed).

    The only place that consults the ament index, so that a test can replace the
    lookup as a whole (in a colcon workspace the package really is indexed).
    """
    try:
        from ament_index_python.packages import get_package_share_directory
    except ImportError:
        return None
    try:
        return Path(get_package_share_directory(package))
    except Exception:  # PackageNotFoundError, or a broken AMENT_PREFIX_PATH
        return None


@functools.cache
def find_schema_dir() -> Path:
    """The first candidate directory that contains every schema file.

    Raises
    ------
    SchemaNotFoundError
        Naming every directory that was tried.
    """
    tried = candidate_schema_dirs()
    for d in tried:
        if all((d / name).is_file() for name in SCHEMA_FILES):
            return d
    raise SchemaNotFoundError(
        "feedback message schemas not found; looked for "
        + ", ".join(SCHEMA_FILES)
        + " in: "
        + "; ".join(str(d) for d in tried)
    )


@functools.cache
def _load_file(name: str) -> Mapping[str, Any]:
    path = find_schema_dir() / name
    with open(path, encoding="utf-8") as fh:
        schema = json.load(fh)
    if not isinstance(schema, dict) or "$id" not in schema:
        raise ValueError(f"{path}: a schema must be a JSON object with an $id")
    return schema


def load_schema(kind_or_file: str) -> dict[str, Any]:
    """The decoded schema of a feedback kind (``"preference"``) or a file (``"segment.schema.json"``).

    Returns a fresh deep copy so callers cannot corrupt the cached original.

    Raises
    ------
    KeyError
        Unknown kind or file name.
    """
    name = {**KIND_SCHEMA_FILES, **QUERY_SCHEMA_FILES}.get(kind_or_file, kind_or_file)
    if name not in SCHEMA_FILES:
        raise KeyError(
            f"unknown schema {kind_or_file!r}; expected one of {sorted(KIND_SCHEMA_FILES)} "
            f"or {list(SCHEMA_FILES)}"
        )
    return json.loads(json.dumps(_load_file(name)))


def _refuse_retrieval(uri: str) -> Resource:
    """Registry fallback: never fetch an unknown ``$ref`` (no network, no filesystem)."""
    # referencing's attrs classes are declared with the pre-PEP 681 ``__dataclass_transform__``,
    # which mypy does not read: it sees no ``ref`` field (nor ``Registry(retrieve=...)`` below).
    raise NoSuchResource(ref=uri)  # type: ignore[call-arg]


@functools.cache
def schema_registry() -> Registry:
    """An offline registry holding every shipped schema under its ``$id``.

    Unknown references raise :class:`referencing.exceptions.NoSuchResource`
    (surfacing as :class:`referencing.exceptions.Unresolvable` during validation)
    instead of being retrieved over the network.
    """
    resources: Iterable[tuple[str, Resource]] = [
        (
            _load_file(name)["$id"],
            Resource.from_contents(_load_file(name), default_specification=DRAFT202012),
        )
        for name in SCHEMA_FILES
    ]
    registry: Registry = Registry(retrieve=_refuse_retrieval)  # type: ignore[call-arg]
    return registry.with_resources(resources).crawl()


def _is_strict_integer(checker: Any, instance: Any) -> bool:
    """``"integer"`` means a JSON integer literal: a Python ``int`` that is not a ``bool``."""
    return isinstance(instance, int) and not isinstance(instance, bool)


def _all_nonnegative_ints(items: list) -> bool:
    return set(map(type, items)) <= {int} and (not items or min(items) >= 0)


def _all_ints(items: list) -> bool:
    return set(map(type, items)) <= {int}


def _all_numbers(items: list) -> bool:
    return set(map(type, items)) <= {int, float}


#: Item schemas (as sorted keyword tuples) whose check over a whole array has an
#: exact vectorised equivalent.  A True result is final; on False the generic
#: per-item validation runs and produces the usual, precisely located errors.
_FAST_ITEM_CHECKS: dict[tuple, Any] = {
    (("minimum", 0), ("type", "integer")): _all_nonnegative_ints,
    (("type", "integer"),): _all_ints,
    (("type", "number"),): _all_numbers,
}


def _make_fast_items(generic: Any) -> Any:
    def items(
        validator: Any, item_schema: Any, instance: Any, schema: Mapping[str, Any]
    ) -> Iterable[Any]:
        # jsonschema descends once per element (~4 us each); long integer arrays
        # are the bulk of every message, so check them in one pass first.
        if (
            type(instance) is list
            and isinstance(item_schema, dict)
            and "prefixItems" not in schema
        ):
            try:
                fast = _FAST_ITEM_CHECKS.get(tuple(sorted(item_schema.items())))
            except TypeError:  # unhashable keyword values: no fast path
                fast = None
            if fast is not None and fast(instance):
                return
        yield from generic(validator, item_schema, instance, schema)

    return items


def _certainly_fails(validator: Any, branch: Any, instance: Any) -> bool:
    """True when ``branch`` rejects ``instance`` already on its ``type`` or ``required`` keyword."""
    if not isinstance(branch, dict):
        return False
    expected = branch.get("type")
    if isinstance(expected, str) and not validator.is_type(instance, expected):
        return True
    required = branch.get("required")
    return (
        isinstance(required, list)
        and isinstance(instance, dict)
        and any(name not in instance for name in required)
    )


def _make_fast_one_of(generic: Any) -> Any:
    def one_of(
        validator: Any, branches: Any, instance: Any, schema: Mapping[str, Any]
    ) -> Iterable[Any]:
        # The segment alternatives are told apart by their required keys: when
        # exactly one alternative survives that cheap screen and validates, the
        # instance is valid and nothing else need be descended into.  In every
        # other case the generic keyword runs and reports the usual errors.
        if isinstance(branches, list):
            possible = [
                i for i, b in enumerate(branches) if not _certainly_fails(validator, b, instance)
            ]
            if len(possible) == 1:
                index = possible[0]
                if (
                    next(validator.descend(instance, branches[index], schema_path=index), None)
                    is None
                ):
                    return
        yield from generic(validator, branches, instance, schema)

    return one_of


@functools.cache
def _validator_class(base: type[Validator]) -> type[Validator]:
    """``base`` with strict integers and fast ``items``/``oneOf`` keywords (a new class, not registered globally)."""
    type_checker = base.TYPE_CHECKER.redefine("integer", _is_strict_integer)
    return validators.extend(
        base,
        type_checker=type_checker,
        validators={
            "items": _make_fast_items(base.VALIDATORS["items"]),
            "oneOf": _make_fast_one_of(base.VALIDATORS["oneOf"]),
        },
    )


_DROP_WHEN_INLINED = ("$schema", "$id", "$defs", "examples")


def _bundle(node: Any, resolver: Any, depth: int = 0) -> Any:
    """A copy of ``node`` with every ``$ref`` replaced by its (bundled) target and no ``$schema``.

    Why: following a ``$ref`` costs a URI join and a registry lookup per
    segment, and jsonschema's ``evolve`` re-selects the validator class from a
    referenced resource's ``$schema``, which would silently drop the strict
    integer checker.  Bundling removes both problems; our schemas are acyclic.
    """
    if depth > 32:
        raise ValueError("schema $ref nesting too deep (cyclic reference?)")
    if isinstance(node, list):
        return [_bundle(x, resolver, depth) for x in node]
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        resolved = resolver.lookup(node["$ref"])  # offline: the registry refuses to retrieve
        target = _bundle(resolved.contents, resolved.resolver, depth + 1)
        if isinstance(target, dict):
            target = {k: v for k, v in target.items() if k not in _DROP_WHEN_INLINED}
        siblings = {
            k: _bundle(v, resolver, depth) for k, v in node.items() if k not in ("$ref", "$schema")
        }
        if not siblings:
            return target
        return {**siblings, "allOf": [*siblings.pop("allOf", []), target]}
    out = {}
    for key, value in node.items():
        if key == "$schema":
            continue
        if key in ("$defs", "examples", "const", "enum", "default"):
            out[key] = value  # data or dead definitions after bundling: keep verbatim
        else:
            out[key] = _bundle(value, resolver, depth)
    return out


@functools.cache
def get_validator(kind: str) -> Validator:
    """The compiled, cached validator of a feedback kind's schema (or of ``query_suggestions`` /
    ``query_candidates``).

    Every shipped schema is checked against its meta-schema once, here.  The
    validator runs on a bundled copy of the schema (see :func:`_bundle`), using
    a private subclass of the schema's draft validator with strict integers and
    a vectorised ``items`` check; results are identical to plain validation
    except that ``3.0`` is not an integer.

    Raises
    ------
    KeyError
        Unknown kind.
    jsonschema.exceptions.SchemaError
        A shipped schema is not valid JSON Schema (a packaging bug).
    referencing.exceptions.Unresolvable
        A ``$ref`` names a schema that is not shipped (never fetched remotely).
    """
    files = {**KIND_SCHEMA_FILES, **QUERY_SCHEMA_FILES}
    if kind not in files:
        raise KeyError(f"unknown feedback kind {kind!r}; expected one of {sorted(files)}")
    schema = _load_file(files[kind])
    base = validators.validator_for(schema)
    for name in (SEGMENT_SCHEMA_FILE, files[kind]):
        validators.validator_for(_load_file(name)).check_schema(_load_file(name))
    registry = schema_registry()
    bundled = _bundle(schema, registry.resolver(schema["$id"]))
    return _validator_class(base)(bundled, registry=registry)


@functools.cache
def get_forget_validator() -> Validator:
    """The compiled, cached validator of a forget request (``forget.schema.json``), checked once."""
    schema = _load_file(FORGET_SCHEMA_FILE)
    base = validators.validator_for(schema)
    base.check_schema(schema)
    return _validator_class(base)(schema)


def clear_caches() -> None:
    """Forget the located directory, loaded schemas and validators (tests, hot reload)."""
    for fn in (find_schema_dir, _load_file, schema_registry, get_validator, get_forget_validator):
        fn.cache_clear()
