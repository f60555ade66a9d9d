"""Unit tests of the learner's ROS-free logic: :class:`LearnerCore` and its solver worker process.

:class:`LearnerCore` is exercised directly (ingestion, solving in slices, the store,
reload), and the :class:`ProcessSolver` worker against the inline solver; nothing
here imports rclpy or uses DDS.  The node's callbacks, built in a private rclpy
context, are tested in ``test/ros/test_learner_node_callbacks.py``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from feedback_irl_ros.core import ConstraintSolver, SolverSettings, SolveStatus, gridworld
from feedback_irl_ros.core.solvers import LikelihoodSolver, SolverState
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import (
    LearnerConfig,
    LearnerCore,
    StartupError,
    acceptance_log,
    mdp_from_spec,
    reports,
    resolve_store_path,
    worker,
)
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(60)

KINDS = ("demonstration", "preference", "star_rating", "oracle")


def batch(texts: list[str]) -> list[tuple[str, int]]:
    return [(t, time.time_ns()) for t in texts]


def pref(i: int, item_id: Any = None) -> str:
    body: dict[str, Any] = {
        "preferred": {"states": [i % 16] * 5, "actions": [4] * 5},
        "rejected": {"states": [(i + 1) % 16] * 5, "actions": [4] * 5},
    }
    if item_id is not None:
        body["id"] = item_id
    return json.dumps(body)


# ----------------------------------------------------------------------------- ingestion
def test_accepts_all_four_kinds(grid, generator):
    core = LearnerCore(grid)
    for kind in KINDS:
        report = core.ingest(kind, batch(generator.make(kind, 3)))
        assert (report.accepted, report.duplicates, report.rejections) == (3, 0, [])
    assert core.counts() == {k: 3 for k in KINDS}
    st = core.status()
    assert st["accepted"] == 12 and st["rejected"] == 0
    json.dumps(st, allow_nan=False)


BAD = [
    ("preference", "{not json", "(root)", "invalid JSON"),
    ("preference", "[1, 2]", "(root)", "object"),
    (
        "preference",
        json.dumps({"preferred": {"states": [0], "actions": [0]}}),
        "rejected",
        "missing",
    ),
    (
        "preference",
        json.dumps(
            {
                "preferred": {"states": [99], "actions": [0]},
                "rejected": {"states": [0], "actions": [0]},
            }
        ),
        "preferred.states[0]",
        "out of range",
    ),
    (
        "demonstration",
        json.dumps({"trajectory": {"states": [0, 1], "actions": [0, 0]}}),
        "trajectory.states",
        "full horizon",
    ),
    (
        "star_rating",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "stars": 11}),
        "stars",
        "max_stars",
    ),
    (
        "star_rating",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "stars": 2.5}),
        "stars",
        "integer",
    ),
    (
        "oracle",
        '{"segment": {"states": [0], "actions": [0]}, "reward": NaN}',
        "(root)",
        "non-finite",
    ),
    (
        "oracle",
        json.dumps({"segment": {"states": [0], "actions": [0]}, "reward": 1, "typo": 1}),
        "typo",
        "unexpected",
    ),
    (
        "oracle",
        json.dumps({"segment": {"feature_counts": [1.0] * 3}, "reward": 1}),
        "segment.feature_counts",
        "expected 16",
    ),
]


@pytest.mark.parametrize("kind,text,field,reason", BAD, ids=[f"{b[0]}-{b[2]}" for b in BAD])
def test_rejections_name_field_and_reason(grid, generator, kind, text, field, reason):
    core = LearnerCore(grid)
    core.ingest("preference", batch(generator.make("preference", 2)))
    before = core.counts()
    report = core.ingest(kind, batch([text]))
    assert report.accepted == 0
    (rej,) = report.rejections
    assert rej.field == field
    assert reason.lower() in rej.reason.lower()
    assert core.counts() == before  # nothing accepted before is touched
    assert core.status()["rejected_by_kind"][kind] == 1
    out = rej.as_dict("/ns/" + kind)
    assert out["topic"] == "/ns/" + kind and out["field"] == field and out["input"]


def test_rejection_keeps_id_and_truncates_copy(grid):
    core = LearnerCore(grid)
    text = json.dumps(
        {
            "id": "bad-1",
            "preferred": {"states": [0] * 900, "actions": [0] * 900},
            "rejected": {"states": [99], "actions": [0]},
        }
    )
    (rej,) = core.ingest("preference", batch([text])).rejections
    assert rej.item_id == "bad-1"
    assert len(rej.preview) == reports.REJECTED_PREVIEW_CHARS and rej.preview.endswith("...")
    assert rej.size == len(text)


def test_valid_messages_flow_between_invalid_ones(grid, generator):
    core = LearnerCore(grid)
    good = generator.make("oracle", 5)
    mixed = [good[0], "junk", good[1], "{}", good[2], good[3], "[]", good[4]]
    report = core.ingest("oracle", batch(mixed))
    assert report.accepted == 5 and len(report.rejections) == 3


def test_duplicate_ids_are_ignored(grid):
    core = LearnerCore(grid)
    assert core.ingest("preference", batch([pref(1, "a"), pref(2, "b")])).accepted == 2
    report = core.ingest("preference", batch([pref(3, "a"), pref(4, "c"), pref(5, "c")]))
    assert (report.accepted, report.duplicates) == (1, 2)
    assert (
        core.ingest("preference", batch([pref(6), pref(6)])).accepted == 2
    )  # no id: not deduplicated
    st = core.status()
    assert st["counts"]["preference"] == 5 and st["duplicates"] == 2


def test_an_invalid_message_does_not_claim_its_id(grid):
    core = LearnerCore(grid)
    bad = json.dumps(
        {
            "id": "x",
            "preferred": {"states": [99], "actions": [0]},
            "rejected": {"states": [0], "actions": [0]},
        }
    )
    assert core.ingest("preference", batch([bad])).rejections
    assert core.ingest("preference", batch([pref(1, "x")])).accepted == 1


def test_max_stars_follows_the_configuration(grid):
    core = LearnerCore(grid, LearnerConfig(max_stars=3))
    text = json.dumps({"segment": {"states": [0], "actions": [0]}, "stars": 4})
    assert core.ingest("star_rating", batch([text])).rejections
    core.configure(LearnerConfig(max_stars=5))
    assert core.ingest("star_rating", batch([text])).accepted == 1


# ----------------------------------------------------------------------------- solving
def test_solve_publishes_finite_outputs_and_warm_starts(grid, generator):
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0))
    assert core.solve_step() is None  # no feedback: nothing to solve
    for kind in KINDS:
        core.ingest(kind, batch(generator.make(kind, 4)))
    out = core.solve_step()
    assert out is not None and out.converged and out.publish and out.error is None
    assert out.theta.shape == (grid.n_features,)
    assert out.policy.shape == (grid.horizon, grid.n_states, grid.n_actions)
    np.testing.assert_allclose(out.policy.sum(axis=2), 1.0, atol=1e-9)
    assert core.status()["last_solve"]["warm"] is False
    assert core.solve_step() is None  # converged and nothing new
    core.ingest("preference", batch(generator.make("preference", 3)))
    out2 = core.solve_step()
    # the warm chain converged on feedback no cold solve has seen: published, and checked next
    assert out2.publish and out2.result.warm_start and out2.result.chain_converged
    assert not out2.converged and core.has_work()
    checked = core.solve_step()  # a call without new feedback: the cold restart beside the chain
    assert checked.converged and checked.publish
    assert core.solve_step() is None  # converged, checked and nothing new
    st = core.status()
    assert st["last_solve"]["warm_source"] == "previous" and st["published"]["count"] == 3
    assert st["published"]["feedback_items"] == 19
    forced = core.solve_step(force=True)
    assert forced is not None and forced.converged
    level, message, values = core.health()
    assert level == "OK" and values["accepted"] == 19


def test_time_budget_slices_resume(grid, generator, monkeypatch):
    # the solver's clock advances one second per evaluation of the objective: a budget is a number of
    # evaluations, the same on any CPU and under any load
    from feedback_irl_ros.core.solvers.constraints import lagrangian
    from feedback_irl_ros.core.solvers.constraints import solve as constraints_solve

    evaluations = [0]
    maxent_dual = lagrangian.maxent_dual

    def counted_dual(*args):
        evaluations[0] += 1
        return maxent_dual(*args)

    monkeypatch.setattr(lagrangian, "maxent_dual", counted_dual)
    monkeypatch.setattr(
        constraints_solve, "time", SimpleNamespace(perf_counter=lambda: float(evaluations[0]))
    )
    settings = SolverSettings(model="constraints", eps_abs=1e-12, eps_rel=1e-12)
    items = {kind: batch(generator.make(kind, 10)) for kind in KINDS}
    whole = LearnerCore(grid, LearnerConfig(settings=settings, solve_time_budget=1e9))
    for kind, texts in items.items():
        whole.ingest(kind, texts)
    out = whole.solve_step()
    assert out.converged and out.result.seconds == out.result.n_evaluations
    budget = out.result.seconds / 4  # a quarter of the whole solve
    # the deadline is polled after every quasi-Newton step: a slice ends within one step past it (the
    # theta-step's first evaluation and at most 30 of its line search, lbfgs._line_search)
    overrun = 1 + 30
    core = LearnerCore(grid, LearnerConfig(settings=settings, solve_time_budget=budget))
    for kind, texts in items.items():
        core.ingest(kind, texts)
    totals = []
    for _ in range(40):
        out = core.solve_step()
        assert out is not None and out.error is None
        assert out.result.status in (SolveStatus.TIME_LIMIT, SolveStatus.CONVERGED)
        assert out.result.seconds <= budget + overrun
        assert out.publish == (out.result.iterations > 0)
        totals.append(core.status()["solver"]["total_iterations"])
        assert core.has_work() == out.result.resumable
        if totals[-1] >= 3 and len(totals) >= 2:
            break
    assert totals == sorted(totals) and totals[-1] >= 3 and len(totals) >= 2
    assert core.status()["last_solve"]["warm_source"] == "previous"


def test_changed_settings_trigger_a_new_solve(grid, generator):
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0))
    core.ingest("preference", batch(generator.make("preference", 5)))
    assert core.solve_step().converged and not core.has_work()
    core.configure(
        LearnerConfig(settings=SolverSettings(model="constraints", l2=0.1), solve_time_budget=20.0)
    )
    assert core.has_work()
    assert core.status()["solver"]["settings"]["l2"] == 0.1


def test_status_splits_each_slice_into_set_up_and_iterations(grid, generator):
    core = LearnerCore(
        grid, LearnerConfig(settings=SolverSettings(model="constraints"), solve_time_budget=20.0)
    )  # constraints
    for kind in KINDS:
        core.ingest(kind, batch(generator.make(kind, 6)))
    assert core.solve_step().converged
    first = core.status()["last_solve"]
    rows = 6 + 6 + 2 * 6  # preferences, oracle values, two rows per rating
    assert (
        first["appended_rows"] == rows
        and not first["workspace_rebuilt"]
        and not first["continued_iteration"]
    )
    for key in ("setup_seconds", "iteration_seconds", "slice_seconds"):
        assert first[key] > 0, key
    assert (
        first["setup_seconds"] + first["iteration_seconds"]
        <= first["seconds"]
        <= first["slice_seconds"]
    )
    core.ingest("preference", batch(generator.make("preference", 1)))
    assert core.solve_step().converged
    second = core.status()["last_solve"]
    assert (
        second["appended_rows"] == 1 and not second["workspace_rebuilt"]
    )  # the workspace was kept
    level, _, values = core.health()
    assert values["setup_seconds"] == second["setup_seconds"]
    assert values["iteration_seconds"] == second["iteration_seconds"]


def test_a_learner_that_falls_behind_warns_with_the_lag(grid, generator):
    now = [1000.0]
    config = LearnerConfig(solve_time_budget=20.0, solve_period=2.0)
    core = LearnerCore(grid, config, clock=lambda: now[0])
    core.ingest("preference", batch(generator.make("preference", 4)))
    assert core.solve_step().converged
    st = core.status()
    assert st["lag"] == {"items": 0, "seconds": 0.0, "warn_after_seconds": 10.0, "warn": False}
    now[0] += 1.0
    core.ingest("preference", batch(generator.make("preference", 2)))
    now[0] += 3.0
    core.ingest("oracle", batch(generator.make("oracle", 1)))
    now[0] += 6.0  # the oldest unpublished item is 9 s old: within 5 periods of 2 s
    lag = core.status()["lag"]
    assert (lag["items"], lag["seconds"], lag["warn"]) == (3, 9.0, False)
    assert "behind" not in core.health()[1]
    now[0] += 2.0
    lag = core.status()["lag"]
    assert (lag["items"], lag["seconds"], lag["warn"]) == (3, 11.0, True)
    level, message, values = core.health()
    assert (
        level == "WARN"
        and "falling behind" in message
        and "3 items" in message
        and "11.0 s" in message
    )
    assert (values["lag_items"], values["lag_seconds"]) == (3, 11.0)
    assert core.solve_step().converged
    assert core.status()["lag"]["items"] == 0 and core.health()[0] == "OK"


def test_the_lag_counts_from_the_oldest_item_not_yet_published(grid, generator, monkeypatch):
    monkeypatch.setattr(acceptance_log, "_MAX_ACCEPT_LOG", 16)
    now = [0.0]
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0), clock=lambda: now[0])
    # more batches than the log keeps: merged, and never younger than the truth
    for step in range(50):
        core.ingest("preference", batch([pref(step)]))
        now[0] += 1.0
    lag = core.status()["lag"]
    assert lag["items"] == 50 and lag["seconds"] == now[0]
    assert len(core._accepted_at) <= 16
    assert core.solve_step().converged
    assert core.status()["lag"]["items"] == 0


def _fake_result(grid, status: SolveStatus, theta: np.ndarray):
    from feedback_irl_ros.core import solve
    from feedback_irl_ros.core.feedback import FeedbackSet

    real = solve(
        grid, FeedbackSet(grid.n_features), SolverSettings(model="constraints"), max_iterations=1
    )
    import dataclasses

    return dataclasses.replace(real, status=status, theta=theta, iterations=3, message=status.name)


@pytest.mark.parametrize(
    "status,theta",
    [
        (SolveStatus.CONVERGED, np.full(16, np.nan)),
        (SolveStatus.TIME_LIMIT, np.full(16, np.inf)),
        (SolveStatus.NUMERICAL_ERROR, np.zeros(16)),
        (SolveStatus.INFEASIBLE, np.zeros(16)),
    ],
)
def test_failed_or_non_finite_solves_publish_nothing(grid, generator, monkeypatch, status, theta):
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0))
    core.ingest("preference", batch(generator.make("preference", 5)))
    good = core.solve_step()
    assert good.publish
    kept = core.published_theta
    core.ingest("preference", batch(generator.make("preference", 2)))
    fake = _fake_result(grid, status, theta)
    for solver in (ConstraintSolver, LikelihoodSolver):  # whichever model the learner runs
        monkeypatch.setattr(solver, "solve", lambda self, *a, **k: fake)
    bad = core.solve_step()
    assert not bad.publish and bad.theta is None and bad.error
    np.testing.assert_array_equal(core.published_theta, kept)
    st = core.status()
    assert st["last_solve"]["published"] is False and st["last_error"]["where"] == "solve"
    assert st["published"]["count"] == 1
    assert core.health()[0] == "ERROR"
    json.dumps(st, allow_nan=False)
    assert not core.has_work()  # not retried until something changes
    monkeypatch.undo()
    core.ingest("preference", batch(generator.make("preference", 1)))
    again = core.solve_step()
    assert again.publish and core.health()[0] in ("OK", "WARN")


def test_solver_exception_is_reported_not_raised(grid, generator, monkeypatch):
    core = LearnerCore(grid)
    core.ingest("oracle", batch(generator.make("oracle", 3)))

    def boom(*a, **k):
        raise RuntimeError("kaboom")

    for solver in (ConstraintSolver, LikelihoodSolver):
        monkeypatch.setattr(solver, "solve", boom)
    out = core.solve_step()
    assert out.error and "kaboom" in out.error and not out.publish
    assert core.status()["last_solve"]["status"] == "EXCEPTION"


def test_stop_request_refuses_new_slices(grid, generator):
    core = LearnerCore(grid)
    core.ingest("oracle", batch(generator.make("oracle", 3)))
    core.request_stop()
    assert core.solve_step() is None
    assert core.wait_idle(0.1)


# ----------------------------------------------------------------------------- store
def test_items_are_durable_before_they_count_and_reload_warm(grid, generator, tmp_path):
    path = tmp_path / "fb.sqlite3"
    sig = MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0), store=FeedbackStore(path, sig))
    core.reload()
    for kind in KINDS:
        report = core.ingest(kind, batch(generator.make(kind, 3)))
        assert report.accepted == 3
        assert core.store.counts_by_kind()[kind] == 3  # committed when ingest returns
    assert core.solve_step().converged
    core.ingest("preference", batch(generator.make("preference", 2)))  # after the checkpoint
    counts = core.counts()
    theta = core.published_theta
    core.close()

    again = LearnerCore(
        grid, LearnerConfig(solve_time_budget=20.0), store=FeedbackStore(path, sig)
    )
    report = again.reload()
    assert report.items == 14 and report.skipped == 0 and report.checkpoint == "loaded"
    assert again.counts() == counts
    outputs = again.checkpoint_outputs()
    assert outputs is not None
    np.testing.assert_allclose(outputs[0], theta)
    out = again.solve_step()
    assert out.result.warm_start and again.status()["last_solve"]["warm_source"] == "checkpoint"
    assert (
        again.ingest(
            "preference", batch([json.loads(json.dumps(generator.make("preference", 1)[0]))])
        ).accepted
        == 1
    )
    again.close()


def test_reload_restores_ids(grid, tmp_path):
    path = tmp_path / "fb.sqlite3"
    sig = MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, store=FeedbackStore(path, sig))
    core.ingest("preference", batch([pref(1, "keep")]))
    core.close()
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    again.reload()
    report = again.ingest("preference", batch([pref(1, "keep")]))
    assert (report.accepted, report.duplicates) == (0, 1)
    again.close()


def solved_with_store(
    grid, generator, path, preferences: int, demonstrations: int = 0
) -> tuple[LearnerCore, MDPSignature]:
    """A learner on a store at ``path`` that has ingested and solved (converged) some feedback."""
    sig = MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0), store=FeedbackStore(path, sig))
    core.ingest("preference", batch(generator.make("preference", preferences)))
    if demonstrations:
        core.ingest("demonstration", batch(generator.make("demonstration", demonstrations)))
    assert core.solve_step().converged
    return core, sig


def test_checkpoint_is_ignored_when_items_do_not_line_up(grid, generator, tmp_path):
    path = tmp_path / "fb.sqlite3"
    core, sig = solved_with_store(grid, generator, path, preferences=4)
    st = core.store
    arrays, meta, upto = st.load_checkpoint()
    st.save_checkpoint(arrays, {**meta, "counts": {"preference": 99}}, upto)
    core.close()
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    assert again.reload().checkpoint.startswith("ignored")
    assert again.checkpoint_outputs() is None
    assert not again.solve_step().result.warm_start
    again.close()


def test_reload_hands_the_checkpoint_over_before_replaying_the_store(grid, generator, tmp_path):
    path = tmp_path / "fb.sqlite3"
    core, sig = solved_with_store(grid, generator, path, preferences=6, demonstrations=1)
    saved = core.status()["published"]
    theta = SolverState.from_arrays(dict(core.store.load_checkpoint()[0])).theta
    core.close()
    again = LearnerCore(
        grid, LearnerConfig(solve_time_budget=20.0), store=FeedbackStore(path, sig)
    )
    seen = []
    report = again.reload(lambda t, policy: seen.append((t, policy, len(again._feedback))))
    ((early_theta, policy, replayed),) = seen
    assert replayed == 0  # before the replay
    np.testing.assert_array_equal(early_theta, theta)
    assert policy.shape == (grid.horizon, grid.n_states, grid.n_actions)
    assert report.checkpoint == "loaded" and report.items == 7
    assert again.status()["published"]["feedback_items"] == saved["feedback_items"] == 7
    assert again.checkpoint_outputs() is None  # handed over already: not published twice
    assert again.solve_step().result.warm_start
    again.close()


def test_a_checkpoint_of_another_model_is_not_handed_over(grid, generator, tmp_path):
    path = tmp_path / "fb.sqlite3"
    core, sig = solved_with_store(grid, generator, path, preferences=4)
    core.close()
    config = LearnerConfig(
        settings=LearnerConfig.solver_settings(
            l2=-1.0,
            rho=30.0,
            multiplier_cap=10.0,
            eps_abs=1e-4,
            eps_rel=1e-4,
            model="constraints" if core.config.settings.model == "likelihood" else "likelihood",
        )
    )
    again = LearnerCore(grid, config, store=FeedbackStore(path, sig))
    seen = []
    assert again.reload(lambda t, policy: seen.append(t)).checkpoint.startswith("ignored")
    assert seen == [] and again.status()["published"]["feedback_items"] == 0
    again.close()


def test_store_failure_rejects_and_counts_nothing(grid, generator, tmp_path):
    core = LearnerCore(
        grid, store=FeedbackStore(tmp_path / "fb.sqlite3", MDPSignature.from_mdp(grid))
    )
    core.store.close()
    report = core.ingest("oracle", batch(generator.make("oracle", 3)))
    assert report.accepted == 0 and len(report.rejections) == 3
    assert {r.field for r in report.rejections} == {"(store)"}
    assert core.counts()["oracle"] == 0
    assert core.status()["last_error"]["where"] == "store"
    assert core.health()[0] == "ERROR"


# ----------------------------------------------------------------------------- helpers
def test_mdp_spec_and_store_path(tmp_path):
    assert mdp_from_spec("gridworld:3").n_states == 9
    with pytest.raises(StartupError, match="gridworld:N"):
        mdp_from_spec("gridworld:x")
    with pytest.raises(StartupError, match="no such file"):
        mdp_from_spec(str(tmp_path / "missing.npz"))
    from feedback_irl_ros.core import save_mdp

    save_mdp(gridworld(2), tmp_path / "g.npz")
    assert mdp_from_spec(str(tmp_path / "g.npz")).n_states == 4
    assert resolve_store_path("").path is None and resolve_store_path("none").path is None
    assert resolve_store_path("default").path.name == "feedback.sqlite3"
    assert resolve_store_path("/x/y.db").path == Path("/x/y.db")


def test_solver_settings_from_parameters():
    def cap(value: float):
        return LearnerConfig.solver_settings(
            l2=0.1, rho=1, multiplier_cap=value, eps_abs=1e-4, eps_rel=0, model="constraints"
        ).multiplier_cap

    assert cap(0) is None and cap(-3) is None and cap(2) == 2
    # the cap and rho are the constraints model's: the likelihood model's settings leave them out
    likelihood = LearnerConfig.solver_settings(
        l2=0.1, rho=1, multiplier_cap=2, eps_abs=1e-4, eps_rel=0, model="likelihood"
    )
    assert likelihood.multiplier_cap is None and likelihood.rho == SolverSettings().rho
    with pytest.raises(ValueError, match="eps_abs, eps_rel"):
        LearnerConfig.solver_settings(l2=0.1, rho=1, multiplier_cap=2, eps_abs=0, eps_rel=0)
    with pytest.raises(ValueError, match="solve_time_budget"):
        LearnerConfig(solve_time_budget=0.0)


# ----------------------------------------------------------------------------- the solver worker process
def ingest_into(cores, texts: dict[str, list[str]]) -> None:
    """The same feedback, kind by kind, into each of ``cores``."""
    for core in cores:
        for kind, kind_texts in texts.items():
            core.ingest(kind, batch(kind_texts))


def agreement_tolerance(core: LearnerCore, theta: np.ndarray) -> float:
    """How far two converged solves of the same items may differ in ``theta`` (absolute).

    Each stops within its tolerance of the same optimum: ten times the relative tolerance,
    relative to ``max(1, max |theta|)``.
    """
    return 10.0 * core.config.settings.eps_rel * max(1.0, float(np.abs(theta).max()))


def until_converged(core: LearnerCore, outcome, slices: int = 8):
    """``outcome``, or the slices after it until one converges (at most ``slices``)."""
    for _ in range(slices):
        if outcome.converged:
            break
        outcome = core.solve_step()
        assert outcome is not None
    return outcome


def solve_both_alike(inline_core: LearnerCore, process_core: LearnerCore):
    """One solve step of each; the process solver finds the inline solver's weights.

    Both run the same solver on the same items from the same state, but not the same
    arithmetic: a worker restarted after a crash rebuilds its problem from the replica in one
    go where the inline solver appended it slice by slice, and BLAS kernels add in an order
    that depends on the CPU and on the alignment of the arrays (this test failed bit for bit
    on an AVX-512 CPU, 2.4e-9 relative).  So they are compared at what the solver promises:
    the weights within its tolerance, the objective (which a lost or doubled item would move)
    far tighter.
    """
    a, b = inline_core.solve_step(), process_core.solve_step()
    assert a is not None and b is not None and a.result is not None and b.result is not None
    tol = agreement_tolerance(inline_core, a.theta)
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=tol)
    assert a.result.objective == pytest.approx(b.result.objective, rel=1e-7, abs=1e-9)
    return a, b


def test_process_solver_matches_inline_and_survives_a_crash(grid, generator):
    import os
    import signal as sig

    from feedback_irl_ros.learner import InlineSolver, ProcessSolver, SolverProcessError

    config = LearnerConfig(solve_time_budget=20.0)
    process = ProcessSolver(grid)
    try:
        inline_core = LearnerCore(grid, config)
        process_core = LearnerCore(grid, config, solver=process)
        assert isinstance(inline_core.solver, InlineSolver)
        cores = (inline_core, process_core)
        ingest_into(cores, {k: generator.make(k, 4) for k in KINDS})
        a, b = solve_both_alike(*cores)
        assert a.converged and b.converged
        # a policy moves by at most 2 T dtheta for rewards of unit features
        theta_tol = agreement_tolerance(inline_core, a.theta)
        np.testing.assert_allclose(a.policy, b.policy, rtol=0, atol=2 * grid.horizon * theta_tol)
        assert process_core.status()["solver"]["backend"] == "process"
        # incremental: only the new items travel; the replica stays in step
        ingest_into(cores, {"preference": generator.make("preference", 3)})
        a, b = solve_both_alike(*cores)
        assert b.result.warm_start
        # a worker found dead before a slice is restarted with a full resync
        os.kill(process.pid, sig.SIGKILL)
        time.sleep(0.3)
        ingest_into(cores, {"oracle": generator.make("oracle", 1)})
        a, b = solve_both_alike(*cores)
        assert b.publish and process.restarts == 1
        # a cold restart checks the chain fed since the last cold solve, in time-bounded slices: each
        # core goes on until its own check is done (under load one may need more slices)
        a, b = (until_converged(core, out) for core, out in zip(cores, (a, b)))
        assert a.converged and b.converged and process.restarts == 1
        tol = agreement_tolerance(inline_core, a.theta)
        np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=tol)
    finally:
        process.close()
    assert process.pid is None
    with pytest.raises(SolverProcessError):
        process.run(None, [], 0, SolverSettings(), None, 1.0)


def test_the_worker_keeps_its_workspace_and_ships_the_replica_in_chunks(
    grid, generator, monkeypatch
):
    from feedback_irl_ros.learner import ProcessSolver

    monkeypatch.setattr(worker, "_SHIP_CHUNK", 3)  # several chunks per kind
    config = LearnerConfig(
        settings=SolverSettings(model="constraints", multiplier_cap=0.05), solve_time_budget=20.0
    )
    process = ProcessSolver(grid)
    try:
        inline_core = LearnerCore(grid, config)
        process_core = LearnerCore(grid, config, solver=process)
        cores = (inline_core, process_core)
        ingest_into(cores, {k: generator.make(k, 8) for k in KINDS})
        a, b = solve_both_alike(*cores)
        assert a.converged and b.converged
        # a small cap makes conflicts: the parent names them from its own ids
        assert a.result.conflicts and [c.item_id for c in b.result.conflicts] == [
            c.item_id for c in a.result.conflicts
        ]
        assert all(c.item_id for c in b.result.conflicts)
        ingest_into(cores, {"preference": generator.make("preference", 2)})
        b = process_core.solve_step()
        last = process_core.status()["last_solve"]
        assert (
            last["appended_rows"] == 2 and not last["workspace_rebuilt"]
        )  # the worker appended 2 rows only
        process_core.configure(
            LearnerConfig(
                settings=SolverSettings(model="constraints", multiplier_cap=0.05, l2=0.02),
                solve_time_budget=20.0,
            )
        )
        assert process_core.solve_step().converged
        last = process_core.status()["last_solve"]
        assert (
            last["appended_rows"] == 0 and not last["workspace_rebuilt"]
        )  # a new l2 keeps it too
    finally:
        process.close()


def test_process_solver_crash_mid_slice_then_stop(grid):
    import os
    import signal as sig
    import threading

    from feedback_irl_ros.learner import ProcessSolver

    big = gridworld(12)
    gen = FeedbackGenerator(big, true_reward(big, 0), np.random.default_rng(0))
    process = ProcessSolver(big)
    core = LearnerCore(
        big,
        LearnerConfig(
            settings=SolverSettings(model="constraints", eps_abs=0.0, eps_rel=1e-300),
            solve_time_budget=60.0,
        ),
        solver=process,
    )
    for kind in KINDS:
        core.ingest(kind, batch(gen.make(kind, 30)))

    def long_slice() -> tuple[threading.Thread, list]:
        outcome: list = []
        thread = threading.Thread(target=lambda: outcome.append(core.solve_step(force=True)))
        thread.start()
        wait = time.monotonic() + 30
        while not core.status()["solver"]["running"] and time.monotonic() < wait:
            time.sleep(0.05)
        time.sleep(1.5)  # well inside the 60 s budget
        return thread, outcome

    try:
        thread, outcome = long_slice()
        os.kill(process.pid, sig.SIGKILL)  # the worker dies in the middle of a slice
        thread.join(timeout=30)
        assert outcome and outcome[0].error and "solver worker" in outcome[0].error
        assert not outcome[0].publish and core.health()[0] == "ERROR"
        assert (
            core.has_work()
        )  # a worker failure is retried on the next tick, without new feedback
        thread, outcome = long_slice()  # restarted; now stop it
        core.close(timeout=20.0)
        thread.join(timeout=30)
        # ended 50 s after the stop at most, with 58 s of the slice's budget left: the stop interrupted it
        assert not thread.is_alive()
        assert process.pid is None and process.restarts == 1
    finally:
        process.close()


def test_a_converged_chain_is_checkpointed_while_its_cold_restart_runs(grid, generator, tmp_path):
    """A new kind of feedback starts a cold restart beside the warm chain (likelihood model); slices
    report ITERATION_LIMIT until it has converged, which on a large store takes many of them.  The
    converged chain's state is saved meanwhile, so a restart does not go back to the old checkpoint."""
    path = tmp_path / "fb.sqlite3"
    sig = MDPSignature.from_mdp(grid)
    settings = SolverSettings(model="likelihood", max_iterations=6)
    core = LearnerCore(
        grid,
        LearnerConfig(settings=settings, solve_time_budget=20.0),
        store=FeedbackStore(path, sig),
    )
    core.ingest("demonstration", batch(generator.make("demonstration", 2)))
    core.ingest("preference", batch(generator.make("preference", 20)))
    for _ in range(200):
        if core.solve_step().converged:
            break
    first = core.store.load_checkpoint()[2]
    core.ingest("star_rating", batch(generator.make("star_rating", 20)))
    seen = []
    for _ in range(400):
        outcome = core.solve_step()
        result = outcome.result
        seen.append((result.chain_converged, core.store.load_checkpoint()[2]))
        if result.success:
            break
    assert result.success
    pending = [upto for chain, upto in seen if chain]
    assert pending, "the cold restart finished with the chain: nothing to check"
    assert all(upto > first for upto in pending)
    core.close()
