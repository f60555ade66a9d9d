"""Offline learning: feedback files (JSONL or rosbag2 bags) in, a result ``.npz`` out, no ROS.

The JSONL lines are ``{"kind": ..., "message": {...}}`` where the message is
exactly what the topic ``feedback/<kind>`` carries; a bag is read for its
``.../feedback/<kind>`` topics.  Both paths go through the same parser and
validation as the live node, so offline and live learning see the same items.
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
from .io.messages import (
    MessageError,
    MessageLimits,
    ParsedMessage,
    parse_message,
    read_feedback_jsonl,
)

__all__ = [
    "FeedbackLoad",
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


def _is_bag(path: Path) -> bool:
    return path.is_dir() or path.suffix == ".mcap"


def _bag_messages(
    path: Path, mdp: MDP, max_stars: int, limits: MessageLimits
) -> Iterator[tuple[str, ParsedMessage | MessageError]]:
    from .io.bag import BagReader, deserialize_string  # local: only needed for bags

    reader = BagReader(path)
    topics = {
        name: name.rsplit("/", 1)[-1]
        for name in reader.topics
        if name.rsplit("/", 2)[-2:-1] == ["feedback"] and name.rsplit("/", 1)[-1] in KINDS
    }
    for topic, stamp, cdr in reader.messages(topics):
        kind = topics[topic]
        where = f"{path}:{topic}@{stamp}"
        try:
            yield (
                where,
                parse_message(
                    kind, deserialize_string(cdr), mdp, max_stars=max_stars, limits=limits
                ),
            )
        except MessageError as exc:
            yield where, exc


def load_feedback(
    path: str | Path,
    mdp: MDP,
    *,
    max_stars: int = 10,
    limits: MessageLimits = MessageLimits(),  # noqa: B008 (frozen, so a shared default is safe)
    skip_invalid: bool = False,
) -> FeedbackLoad:
    """Read every feedback item of a JSONL file or a bag, dropping repeated ids.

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

    def keep(msg: ParsedMessage) -> None:
        if msg.item_id is not None:
            if msg.item_id in seen:
                out.duplicates += 1
                return
            seen.add(msg.item_id)
        out.items.append(msg)

    if _is_bag(path):
        for where, got in _bag_messages(path, mdp, max_stars, limits):
            if isinstance(got, MessageError):
                out.rejected.append((where, str(got)))
            else:
                keep(got)
        return out
    reader = read_feedback_jsonl(
        path, mdp, max_stars=max_stars, limits=limits, skip_invalid=skip_invalid
    )
    for msg in reader:
        keep(msg)
    out.rejected.extend(
        (f"{e.path}:{e.line}", f"{e.field}: {e.reason}") for e in getattr(reader, "errors", [])
    )
    return out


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
    ``kinds``) and ``lam_<block>``.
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
            f"gradient: reward {result.dual_residual:.2e}, noise {result.primal_residual:.2e}",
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
