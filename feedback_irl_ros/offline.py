"""Offline learning: feedback files (JSONL, rosbag2 bags or a learner's store) in, a result ``.npz`` out, no ROS.

The JSONL lines are ``{"kind": ..., "message": {...}}`` where the message is
exactly what the topic ``feedback/<kind>`` carries; a bag is read for its
``.../feedback/<kind>`` topics and its ``.../feedback/forget`` requests, applied
where they were recorded (received times are the bag's log times); a store
gives the items that its tombstones have not forgotten.  Every path goes
through the same parser and validation as the live node, so offline and live
learning see the same items.  :func:`export_feedback` writes what any of them
holds as the JSONL that ``learn`` reads.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .core.feedback import KINDS, FeedbackSet
from .core.maxent import policy_for_reward
from .core.mdp import MDP
from .core.mdp_spec import load_mdp_spec
from .core.solvers import SolveResult, SolverSettings, solve
from .io.feedback_files import read_feedback_jsonl
from .io.forget import parse_forget
from .io.messages import (
    MessageError,
    MessageLimits,
    ParsedMessage,
    parse_message,
    parse_stored_message,
)
from .io.store import STORE_FILE_NAME, FeedbackStore, MDPSignature

__all__ = [
    "FeedbackLoad",
    "export_feedback",
    "is_store",
    "learn",
    "load_feedback",
    "load_mdp_spec",
    "noise_line",
    "summary",
    "write_result",
]


@dataclass
class FeedbackLoad:
    """What reading a feedback source produced."""

    items: list[ParsedMessage] = field(default_factory=list)
    rejected: list[tuple[str, str]] = field(default_factory=list)  # (where, "field: reason")
    duplicates: int = 0
    #: Receive time (ns since the epoch) of each item, where the source knows it (bags, stores).
    received: list[int | None] = field(default_factory=list)
    #: Items forgotten by the bag's forget requests, per kind, and the requests applied.
    forgotten: dict[str, int] = field(default_factory=dict)
    forget_requests: int = 0


def is_store(path: Path) -> bool:
    """Whether ``path`` is a learner's SQLite store (by its header), not a bag or a JSONL file."""
    if not path.is_file():
        return False
    with open(path, "rb") as fh:
        return fh.read(16) == b"SQLite format 3\x00"


def _is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix == ".mcap"


def _bag_messages(
    path: Path, mdp: MDP, max_stars: int, limits: MessageLimits
) -> Iterator[tuple[str, int, ParsedMessage | MessageError | str]]:
    """``(where, log time, parsed message or its error)``, and ``(where, log time, text)`` for a
    forget request, in log-time order."""
    from .io.bag import BagReader, deserialize_string  # local: only needed for bags

    reader = BagReader(path)
    topics = {
        name: name.rsplit("/", 1)[-1]
        for name in reader.topics
        if name.rsplit("/", 2)[-2:-1] == ["feedback"]
        and name.rsplit("/", 1)[-1] in (*KINDS, "forget")
    }
    for topic, stamp, cdr in reader.messages(topics):
        kind = topics[topic]
        where = f"{path}:{topic}@{stamp}"
        if kind == "forget":
            yield where, stamp, deserialize_string(cdr)
            continue
        try:
            yield (
                where,
                stamp,
                parse_message(
                    kind, deserialize_string(cdr), mdp, max_stars=max_stars, limits=limits
                ),
            )
        except MessageError as exc:
            yield where, stamp, exc


def _forget_loaded(out: FeedbackLoad, text: str, where: str, applied: set[str]) -> None:
    """Apply one recorded forget request to the items loaded so far (as the learner did then)."""
    try:
        request = parse_forget(text)
    except MessageError as exc:
        out.rejected.append((where, str(exc)))
        return
    if request.request_id is not None:
        if request.request_id in applied:
            return  # applied once, however often it was sent
        applied.add(request.request_id)
    times = np.array([-1 if t is None else t for t in out.received], dtype=np.int64)
    hit = request.selection.mask(
        [m.item_id for m in out.items], [m.source for m in out.items], times
    )
    out.forget_requests += 1
    for i in np.flatnonzero(hit).tolist():
        kind = out.items[i].kind
        out.forgotten[kind] = out.forgotten.get(kind, 0) + 1
    keep = (~hit).tolist()
    out.items = [m for m, k in zip(out.items, keep) if k]
    out.received = [t for t, k in zip(out.received, keep) if k]


def _store_messages(
    path: Path, mdp: MDP
) -> Iterator[tuple[str, int, ParsedMessage | MessageError]]:
    """The items of a store that count (tombstoned ones left out), parsed as a restart parses them."""
    with FeedbackStore(path, MDPSignature.from_mdp(mdp), verify=False, owner="learn") as store:
        for item in store.iter_items():
            where = f"{path}:seq {item.seq}"
            try:
                yield (
                    where,
                    item.received_ns,
                    parse_stored_message(item.kind, item.payload, mdp, max_stars=2**31 - 1),
                )
            except MessageError as exc:
                yield where, item.received_ns, exc


def load_feedback(
    path: str | Path,
    mdp: MDP,
    *,
    max_stars: int = 10,
    limits: MessageLimits = MessageLimits(),  # noqa: B008 (frozen, so a shared default is safe)
    skip_invalid: bool = False,
) -> FeedbackLoad:
    """Read every feedback item of a JSONL file, a bag or a store, dropping repeated ids.

    A bag's forget requests are applied to the items recorded before them (their ids stay
    seen, so a later copy is a repeat); a store's tombstoned items are left out.

    Parameters
    ----------
    skip_invalid : bool
        Keep going past invalid entries (recorded in ``rejected``) instead of raising.
        Bags are always read with ``skip_invalid`` semantics: they record rejected
        messages on purpose.
    """
    path = Path(path)
    out = FeedbackLoad()
    seen: set[str] = set()

    def keep(msg: ParsedMessage, received: int | None = None) -> None:
        if msg.item_id is not None:
            if msg.item_id in seen:
                out.duplicates += 1
                return
            seen.add(msg.item_id)
        out.items.append(msg)
        out.received.append(received)

    if is_store(path) or (path.is_dir() and (path / STORE_FILE_NAME).is_file()):
        store = path if path.is_file() else path / STORE_FILE_NAME
        for where, received, got in _store_messages(store, mdp):
            if isinstance(got, MessageError):
                out.rejected.append((where, str(got)))
            else:
                keep(got, received)
        return out
    if _is_bag(path):
        applied: set[str] = set()
        for where, stamp, recorded in _bag_messages(path, mdp, max_stars, limits):
            if isinstance(recorded, str):
                _forget_loaded(out, recorded, where, applied)
            elif isinstance(recorded, MessageError):
                out.rejected.append((where, str(recorded)))
            else:
                keep(recorded, stamp)
        return out
    reader = read_feedback_jsonl(
        path, mdp, max_stars=max_stars, limits=limits, skip_invalid=skip_invalid
    )
    for msg in reader:
        keep(msg, None)
    out.rejected.extend(
        (f"{e.path}:{e.line}", f"{e.field}: {e.reason}") for e in getattr(reader, "errors", [])
    )
    return out


def export_feedback(loaded: FeedbackLoad, out: str | Path) -> int:
    """Write ``loaded`` as the JSONL that ``learn`` reads; returns the number of lines.

    Each line is ``{"kind", "message", "received"}``: the message as accepted (its
    ``id``, ``source`` and ``stamp`` included) and its receive time in seconds since
    the epoch (null where the source did not know it).  Written to a temporary file
    and renamed, so a failed export leaves no half file.
    """
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp")
    n = 0
    with open(tmp, "w", encoding="utf-8") as fh:
        for msg, received in zip(loaded.items, loaded.received):
            line = {
                "kind": msg.kind,
                "message": msg.message,
                "received": None if received is None else received / 1e9,
            }
            fh.write(json.dumps(line, separators=(",", ":"), allow_nan=False) + "\n")
            n += 1
    tmp.replace(out)
    return n


def learn(mdp: MDP, messages: list[ParsedMessage], settings: SolverSettings) -> SolveResult:
    """Solve for the reward weights from parsed feedback."""
    fb = FeedbackSet(mdp.n_features)
    for msg in messages:
        fb.add(msg.item)
    return solve(mdp, fb, settings)


def write_result(path: str | Path, mdp: MDP, result: SolveResult, counts: dict[str, int]) -> None:
    """Write the result ``.npz``.

    Keys: ``theta`` (K,), ``policy`` (T, S, A), ``eta`` and ``levels`` (star reward levels
    and the levels they separate), ``status`` (int), ``message``, ``iterations``,
    ``solve_seconds``, ``max_violation`` (one per kind in ``violation_kinds``),
    ``objective``, ``model``, ``conflict_ids`` (the conflicting items' ids; '' for none),
    ``conflict_kinds``, ``conflict_indices``, ``conflict_probabilities`` and
    ``conflict_error_probabilities`` (likelihood model: the observed answer's probability and
    the posterior probability that it is an error; NaN under the constraints model),
    ``noise`` (the learned operator noise as a JSON array of
    :class:`~feedback_irl_ros.core.solvers.NoiseEstimate` s), ``counts`` (items per kind in
    ``kinds``) and, for the constraints model, ``lam_<block>``.
    """
    kinds = ["preference", "star_rating", "oracle"]
    arrays = {
        "theta": result.theta,
        "policy": policy_for_reward(mdp, result.theta),
        "eta": result.eta,
        "levels": result.levels,
        "status": np.asarray(int(result.status)),
        "message": np.asarray(result.message),
        "iterations": np.asarray(result.iterations),
        "solve_seconds": np.asarray(result.seconds),
        "objective": np.asarray(result.objective),
        "max_violation": np.array([result.max_violation[k] for k in kinds]),
        "violation_kinds": np.array(kinds),
        "model": np.asarray(result.model),
        "conflict_ids": np.array([c.item_id or "" for c in result.conflicts], dtype=str),
        "conflict_kinds": np.array([c.kind for c in result.conflicts], dtype=str),
        "conflict_indices": np.array([c.index for c in result.conflicts], dtype=np.int64),
        "conflict_probabilities": np.array(
            [np.nan if c.probability is None else c.probability for c in result.conflicts],
            dtype=float,
        ),
        "conflict_error_probabilities": np.array(
            [
                np.nan if c.error_probability is None else c.error_probability
                for c in result.conflicts
            ],
            dtype=float,
        ),
        "noise": np.asarray(json.dumps([n.as_dict() for n in result.noise])),
        "counts": np.array([counts.get(k, 0) for k in KINDS]),
        "kinds": np.array(KINDS),
    }
    if result.model == "constraints":
        arrays.update({f"lam_{b}": v for b, v in result.multipliers.items()})
    if not all(np.all(np.isfinite(arrays[k])) for k in ("theta", "policy")):
        raise ValueError("refusing to write a non-finite result")
    # the names are fixed above, none of them a parameter of np.savez_compressed (file, allow_pickle)
    np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def summary(result: SolveResult, counts: dict[str, int]) -> str:
    """A short human-readable report."""
    lines = [
        "feedback: " + ", ".join(f"{k}={v}" for k, v in counts.items()),
        f"status: {result.status.name} ({result.message})",
    ]
    if result.model == "likelihood":
        lines += [
            f"quasi-Newton steps: {result.iterations}, solve seconds: {result.seconds:.3f}",
            f"gradient: reward {result.gradient_reward:.2e}, noise {result.gradient_noise:.2e}",
        ]
    else:
        lines += [
            f"iterations: {result.iterations}, solve seconds: {result.seconds:.3f}, rho: {result.rho:.3g}",
            f"residuals: primal {result.primal_residual:.2e}, dual {result.dual_residual:.2e}",
        ]
    lines += [
        "max violation: " + ", ".join(f"{k}={v:.2e}" for k, v in result.max_violation.items()),
        f"conflicts: {result.n_conflicts}",
    ]
    lines[1:1] = [f"model: {result.model}"]
    for est in result.noise:
        lines.append("noise: " + noise_line(est))
    return "\n".join(lines)


def noise_line(est) -> str:
    """One learned noise estimate as text, e.g. ``preference 'station-a' (2000 items): rationality 2.1 [1.6, 2.8],
    error rate 0.18 [0.15, 0.21]``."""

    def interval(pair) -> str:
        return "" if pair is None else f" [{pair[0]:.3g}, {pair[1]:.3g}]"

    parts = []
    if est.rationality is not None:
        parts.append(
            f"rationality {est.rationality:.3g}"
            + (" (reference)" if est.fixed else interval(est.rationality_interval))
        )
    if est.error_rate is not None:
        name = "lapse rate" if est.kind == "demonstration" else "error rate"
        parts.append(f"{name} {est.error_rate:.3g}{interval(est.error_rate_interval)}")
    if getattr(est, "other_reward", None) is not None:
        parts.append(f"another operator's reward {est.other_reward:.3g}")
    if est.noise_scale is not None:
        parts.append(f"noise scale {est.noise_scale:.3g}{interval(est.noise_scale_interval)}")
    return f"{est.kind} {est.source!r} ({est.n_items} items): " + ", ".join(parts)


def result_json(result: SolveResult) -> str:
    """Compact JSON of the scalar fields (for logs)."""
    return json.dumps(
        {
            "status": result.status.name,
            "model": result.model,
            "iterations": result.iterations,
            "seconds": round(result.seconds, 4),
            "max_violation": result.max_violation,
            "conflicts": [c.item_id for c in result.conflicts][:20],
            "noise": [n.as_dict() for n in result.noise],
        }
    )
