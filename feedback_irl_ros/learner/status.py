"""The learner's reports as JSON: the ``learner_status`` pieces and the ``/diagnostics`` verdict.

Everything here is plain data in, plain data out (no locks, no ROS): the core
collects its counters under its lock and these functions shape them.  JSON has
no inf/NaN, so every float goes through :func:`finite`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ..core.solvers import SolveResult, SolverSettings, SolveStatus

if TYPE_CHECKING:
    from ..core.mdp import MDP
    from .config import LearnerConfig
    from .reports import ReloadReport

__all__ = [
    "LAG_WARN_PERIODS",
    "MAX_LISTED_CONFLICTS",
    "config_json",
    "conflict_json",
    "finite",
    "health",
    "mdp_json",
    "node_status",
    "noise_json",
    "residuals_json",
    "settings_json",
    "slice_record",
    "slice_summary",
    "store_json",
]

#: Most conflicts listed by id in ``learner_status`` (the count is always complete).
MAX_LISTED_CONFLICTS = 20
#: ``learner_status`` / ``/diagnostics`` warn when the published weights lag the accepted feedback by more
#: than this many solve periods.
LAG_WARN_PERIODS = 5.0


def finite(value: Any) -> float | None:
    """A float for JSON, or None when not finite (JSON has no inf/NaN)."""
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def node_status(
    node: str, core: dict[str, Any], recording: dict[str, Any] | None
) -> dict[str, Any]:
    """The ``learner_status`` message: the node's fully qualified name first, the core's report, the recording last.

    Parameters
    ----------
    node : str
        The learner's fully qualified name (``/robot1/feedback_irl``).
    core : dict
        :meth:`~feedback_irl_ros.learner.core.LearnerCore.status`.
    recording : dict or None
        ``{"path", "messages"}`` of the bag being recorded, or None.
    """
    return {"node": node, **core, "recording": recording}


def mdp_json(mdp: MDP, spec: str) -> dict[str, Any]:
    """The status's ``mdp``: how it was named and its sizes."""
    return {
        "spec": spec,
        "n_states": mdp.n_states,
        "n_actions": mdp.n_actions,
        "n_features": mdp.n_features,
        "horizon": mdp.horizon,
    }


def store_json(path: Path, last_seq: int, reload: ReloadReport | None) -> dict[str, Any]:
    """The status's ``store``: where, how far, and what the start-up replay found."""
    return {
        "path": str(path),
        "last_seq": last_seq,
        "reloaded": reload.items if reload else 0,
        "reload_skipped": reload.skipped if reload else 0,
        "reload_seconds": round(reload.seconds, 3) if reload else 0.0,
        "checkpoint": reload.checkpoint if reload else "none",
    }


def config_json(config: LearnerConfig) -> dict[str, Any]:
    """The status's ``solver.settings``: the model's own settings and the slice's limits."""
    return {
        **settings_json(config.settings),
        "solve_time_budget": config.solve_time_budget,
        "max_stars": config.max_stars,
    }


def settings_json(settings: SolverSettings) -> dict[str, Any]:
    """The solver settings a checkpoint records and ``learner_status`` reports: those of the model in use.

    ``rho`` and ``multiplier_cap`` are the constraints model's; the likelihood model has neither.
    """
    out: dict[str, Any] = {"model": settings.model, "l2": settings.l2}
    if settings.model == "constraints":
        out.update(rho=settings.rho, multiplier_cap=settings.multiplier_cap)
    out.update(eps_abs=settings.eps_abs, eps_rel=settings.eps_rel)
    return out


def residuals_json(result: SolveResult) -> dict[str, Any]:
    """A result's distance from the optimum in the words of its model.

    Constraints: the ADMM primal and dual residuals and the penalty ``rho``.  Likelihood: the largest
    gradient component of the reward weights (and cut points) and of the noise parameters.
    """
    if result.model == "likelihood":
        return {
            "gradient_reward": finite(result.gradient_reward),
            "gradient_noise": finite(result.gradient_noise),
        }
    return {
        "primal_residual": finite(result.primal_residual),
        "dual_residual": finite(result.dual_residual),
        "rho": finite(result.rho),
    }


def conflict_json(conflict: Any) -> dict[str, Any]:
    """A conflict for ``learner_status``: multiplier (constraints) or probabilities (likelihood)."""
    out: dict[str, Any] = {
        "kind": conflict.kind,
        "index": conflict.index,
        "id": conflict.item_id,
        "multiplier": finite(conflict.multiplier),
    }
    if conflict.probability is not None:
        out["probability"] = finite(conflict.probability)
        out["error_probability"] = finite(conflict.error_probability)
    return out


def noise_json(estimate: Any) -> dict[str, Any]:
    """A learned :class:`~feedback_irl_ros.core.solvers.NoiseEstimate` for ``learner_status`` (no NaN/inf)."""

    def clean(value: Any) -> Any:
        if isinstance(value, (list, tuple)):
            return [clean(v) for v in value]
        return finite(value) if isinstance(value, float) else value

    return {k: clean(v) for k, v in estimate.as_dict().items()}


def slice_record(
    result: SolveResult | None,
    n_items: int,
    warm: str,
    published: bool,
    error: str | None,
    stamp: float,
    slice_seconds: float,
) -> dict[str, Any]:
    """The ``last_solve`` entry of ``learner_status`` for one slice.

    Parameters
    ----------
    result : SolveResult or None
        None when the solver raised.
    n_items : int
        Feedback items in the solved snapshot.
    warm : str
        ``"cold"``, ``"previous"`` or ``"checkpoint"``: where the slice started from.
    published : bool
    error : str or None
        Why the slice failed.
    stamp : float
        Wall-clock time of the record.
    slice_seconds : float
        The whole slice as the learner saw it (worker transfer and policy included).
    """
    info: dict[str, Any] = {
        "status": "EXCEPTION" if result is None else result.status.name,
        "feedback_items": n_items,
        "warm": warm != "cold",
        "warm_source": warm,
        "published": published,
        "error": error,
        "stamp": stamp,
    }
    if result is not None:
        conflicts = list(result.conflicts)
        info.update(
            {
                "message": result.message,
                "iterations": result.iterations,
                "total_iterations": result.state.total_iterations,
                **residuals_json(result),
                "objective": finite(result.objective),
                **({"penalty": finite(result.penalty)} if result.model == "constraints" else {}),
                "max_violation": {k: finite(v) for k, v in result.max_violation.items()},
                "n_conflicts": result.n_conflicts,
                "conflicts": [conflict_json(c) for c in conflicts[:MAX_LISTED_CONFLICTS]],
                "model": result.model,
                "noise": [noise_json(n) for n in result.noise],
                "seconds": round(result.seconds, 6),
                # where the slice's time went: workspace set-up (appending the new feedback), iterations, and
                # the whole slice as the learner saw it (worker transfer and policy included)
                "setup_seconds": round(result.setup_seconds, 6),
                "iteration_seconds": round(result.iteration_seconds, 6),
                "slice_seconds": round(slice_seconds, 6),
                "appended_rows": result.appended_rows,
                "workspace_rebuilt": result.rebuilt,
                "continued_iteration": result.continued,
            }
        )
    return info


def slice_summary(result: SolveResult, n_items: int, warm: str, published: bool) -> str:
    """One line for logs and the ``~/solve_now`` reply."""
    what = {
        SolveStatus.CONVERGED: "converged",
        SolveStatus.TIME_LIMIT: "time budget used up",
        SolveStatus.ITERATION_LIMIT: "iteration limit reached",
        SolveStatus.STOPPED: "stopped",
        SolveStatus.STALLED: "stalled",
    }.get(result.status, result.status.name.lower())
    if result.model == "likelihood":
        text = (
            f"{what} after {result.iterations} quasi-Newton steps ({result.seconds:.3f} s, {warm} "
            f"start) on {n_items} items; gradient: reward {result.gradient_reward:.3g}, noise "
            f"{result.gradient_noise:.3g}"
        )
    else:
        text = (
            f"{what} after {result.iterations} ADMM iterations ({result.seconds:.3f} s, {warm} start) "
            f"on {n_items} items; primal {result.primal_residual:.3g}, dual {result.dual_residual:.3g}"
        )
    if result.conflicts:
        text += f"; {result.n_conflicts} conflicting items"
    text += "; published" if published else "; nothing new to publish"
    if result.resumable:
        text += "; continuing on the next tick"
    return text


def health(
    status: dict[str, Any], failed: bool, rejected_recently: int
) -> tuple[str, str, dict[str, Any]]:
    """``(level, message, key values)`` for ``/diagnostics``, from a ``learner_status`` report.

    ERROR when the last solve failed (``failed``) or the store failed since the last
    good solve; WARN when there is no feedback yet, the published weights
    lag the accepted feedback by more than :data:`LAG_WARN_PERIODS` solve
    periods, conflicts are reported or messages were rejected in the last
    10 s (``rejected_recently``); OK otherwise.
    """
    st = status
    last = st["last_solve"] or {}
    err = st["last_error"]
    values: dict[str, Any] = {
        "accepted": st["accepted"],
        "rejected": st["rejected"],
        "duplicates": st["duplicates"],
    }
    values.update({f"count.{k}": v for k, v in st["counts"].items()})
    values.update(
        {
            "solves": st["solver"]["solves"],
            "converged": st["solver"]["converged"],
            "failures": st["solver"]["failures"],
            "solver_running": st["solver"]["running"],
            "last_status": last.get("status", "none"),
            "iterations": last.get("iterations", 0),
            "total_iterations": st["solver"]["total_iterations"],
            # the distance from the optimum in the model's words (:func:`residuals_json`)
            **{
                key: last.get(key)
                for key in (
                    ("gradient_reward", "gradient_noise")
                    if st["solver"]["settings"]["model"] == "likelihood"
                    else ("primal_residual", "dual_residual")
                )
            },
            "conflicts": last.get("n_conflicts", 0),
            "solve_seconds": last.get("seconds", 0.0),
            "warm": last.get("warm", False),
            "published": st["published"]["count"],
            "published_items": st["published"]["feedback_items"],
            "lag_items": st["lag"]["items"],
            "lag_seconds": st["lag"]["seconds"],
            "setup_seconds": last.get("setup_seconds", 0.0),
            "iteration_seconds": last.get("iteration_seconds", 0.0),
            "last_error": err["message"] if err else "",
        }
    )
    for kind, v in (last.get("max_violation") or {}).items():
        values[f"max_violation.{kind}"] = v
    values["model"] = st["solver"]["settings"]["model"]
    for est in last.get("noise") or []:
        where = f"noise.{est['kind']}[{est['source']}]"
        for key in ("rationality", "error_rate", "noise_scale", "other_reward"):
            if est.get(key) is not None:
                values[f"{where}.{key}"] = est[key]
    if st["store"] is not None:
        values["store_items"] = st["store"]["last_seq"]
        values["store_path"] = st["store"]["path"]
    recent = rejected_recently
    if failed:
        return (
            "ERROR",
            f"last solve failed: {last.get('error') or last.get('message')}",
            values,
        )
    if err is not None and err["where"] == "store" and err["stamp"] >= (last.get("stamp") or 0):
        return "ERROR", f"store: {err['message']}", values
    if st["accepted"] == 0:
        return "WARN", "waiting for feedback", values
    lag = st["lag"]
    if lag["warn"]:
        return (
            "WARN",
            (
                f"learner falling behind: the weights lag the accepted feedback by {lag['items']} items "
                f"and {lag['seconds']:.1f} s (more than {LAG_WARN_PERIODS:g} solve periods)"
            ),
            values,
        )
    if last.get("n_conflicts") and last.get("model") != "likelihood":
        # a noise model expects some wrong answers: under it conflicts are listed for review, not a warning
        return (
            "WARN",
            f"{last['n_conflicts']} conflicting feedback items (multipliers at the cap)",
            values,
        )
    if recent:
        return "WARN", f"{recent} messages rejected in the last 10 s", values
    state = (
        "converged"
        if last.get("status") == "CONVERGED"
        else (last.get("status") or "no solve yet").lower()
    )
    surprising = f"; {last['n_conflicts']} surprising answers" if last.get("n_conflicts") else ""
    return (
        "OK",
        f"learning from {st['accepted']} items; last solve {state}{surprising}",
        values,
    )
