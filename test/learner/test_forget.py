"""Forgetting through :class:`LearnerCore`: each selector, both models, both solver backends, a restart.

The weights after a forget must be the offline solve of the items that remain, within the
solver's tolerance; a restart must not bring the items back, and a replay of a forgotten id
is a duplicate.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, SolverSettings, gridworld
from feedback_irl_ros.core.solvers import solve
from feedback_irl_ros.io.forget import ForgetRequest, parse_forget
from feedback_irl_ros.io.messages import parse_message
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature, Selection
from feedback_irl_ros.learner import LearnerConfig, LearnerCore, ProcessSolver
from feedback_irl_ros.sim.operator import FeedbackGenerator, true_reward

pytestmark = pytest.mark.timeout(120)
S = 1_000_000_000
T0 = 1_700_000_000  # receive times: second T0 + i for the i-th message


@pytest.fixture(scope="module")
def world():
    mdp = gridworld(4, horizon=8)
    theta = true_reward(mdp, 3)
    good = FeedbackGenerator(mdp, theta, np.random.default_rng(100), source="good")
    bad = FeedbackGenerator(mdp, -theta, np.random.default_rng(101), source="bad")
    msgs: list[tuple[str, str]] = [("demonstration", t) for t in good.make("demonstration", 3)]
    for kind, n in (("preference", 30), ("star_rating", 12), ("oracle", 4)):
        msgs += [(kind, t) for t in good.make(kind, n)]
        msgs += [(kind, t) for t in bad.make(kind, n // 3)]
    msgs += [("demonstration", t) for t in bad.make("demonstration", 1)]
    return mdp, msgs


def _feed(core: LearnerCore, msgs, first: int = 0) -> None:
    for i, (kind, text) in enumerate(msgs, start=first):
        rep = core.ingest(kind, [(text, (T0 + i) * S)])
        assert rep.accepted == 1, rep


def _converge(core: LearnerCore):
    out = None
    for _ in range(200):
        out = core.solve_step(force=out is None)
        if out is None or (out.result is not None and out.result.success):
            break
    assert out is not None and out.result.success, out and out.summary
    return out


def _offline(mdp, msgs, settings):
    fs = FeedbackSet(mdp.n_features)
    for kind, text in msgs:
        fs.add(parse_message(kind, text, mdp).item)
    result = solve(mdp, fs, settings)
    assert result.success
    return result


def _assert_solves_the_rest(mdp, rest, settings, out) -> float:
    """``out`` (a converged slice) is the offline solution of ``rest``; returns the theta tolerance.

    The constraints model is convex: its weights equal the offline solve's.  The likelihood
    model's posterior has local optima and the learner keeps the lower of its warm chain and a
    cold restart: its solution is a converged solution of the remaining items (a fresh solver
    started there stays there; a stale row would move it) and no worse than the offline cold
    solve, and equal to it where both found the same optimum.
    """
    offline = _offline(mdp, rest, settings)
    tol = 2e-3 * max(1.0, float(np.abs(offline.theta).max()))
    objective_tol = 1e-6 * max(1.0, abs(offline.objective))
    if settings.model == "constraints" or abs(out.result.objective - offline.objective) < 1e-3:
        np.testing.assert_allclose(out.theta, offline.theta, rtol=0, atol=tol)
        return tol
    assert out.result.objective < offline.objective + objective_tol
    fs = FeedbackSet(mdp.n_features)
    for kind, text in rest:
        fs.add(parse_message(kind, text, mdp).item)
    start = dataclasses.replace(out.result.state, token=None, rival=None, point=None, memory=None)
    check = solve(mdp, fs, settings, state=start)
    assert check.success and check.objective == pytest.approx(
        out.result.objective, abs=objective_tol
    )
    np.testing.assert_allclose(check.theta, out.theta, rtol=0, atol=tol)
    return tol


def _select(msgs, request: ForgetRequest):
    """The messages the request does not select (computed here, from the messages' own JSON)."""
    sel = request.selection
    out = []
    for i, (kind, text) in enumerate(msgs):
        body = json.loads(text)
        hit = (
            (sel.ids is None or body.get("id") in sel.ids)
            and (sel.source is None or body.get("source") == sel.source)
            and (sel.since is None or T0 + i >= sel.since)
            and (sel.until is None or T0 + i < sel.until)
        )
        if not hit:
            out.append((kind, text))
    return out


def _requests(msgs) -> dict[str, str]:
    ids = [json.loads(t)["id"] for _, t in msgs[5:40:3]]
    return {
        "ids": json.dumps({"ids": ids, "reason": "wrong task", "requested_by": "op"}),
        "source": json.dumps({"source": "bad", "reason": "miscalibrated station"}),
        "time": json.dumps({"since": T0 + 20, "until": T0 + 45}),
        "combined": json.dumps({"source": "bad", "since": T0 + 10, "id": "req-7"}),
    }


def _renamed(text: str) -> str:
    body = json.loads(text)
    body["id"] = "x" + body["id"]
    return json.dumps(body)


def _settings(model: str) -> SolverSettings:
    return SolverSettings(model=model, multiplier_cap=10.0 if model == "constraints" else None)


@pytest.mark.parametrize("model", ["constraints", "likelihood"])
@pytest.mark.parametrize("selector", ["ids", "source", "time", "combined"])
def test_forget_each_selector_then_restart(
    world, tmp_path: Path, model: str, selector: str
) -> None:
    mdp, msgs = world
    settings = _settings(model)
    config = LearnerConfig(settings=settings, solve_time_budget=30.0)
    path = tmp_path / "store.sqlite3"
    core = LearnerCore(mdp, config, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)))
    core.reload()
    _feed(core, msgs)
    before = _converge(core)
    request = parse_forget(_requests(msgs)[selector])
    rest = _select(msgs, request)
    report = core.forget(request)
    assert report.error is None and report.total == len(msgs) - len(rest) > 0
    assert core.n_items == len(rest)
    status = core.status()["forgotten"]
    assert status["requests"] == 1 and sum(status["counts"].values()) == report.total
    assert status["last"]["counts"] == report.counts
    # one new item after the forget: it is learned with the rest
    extra = msgs[1]
    newer = json.loads(extra[1])
    newer["id"] = "after-forget"
    core.ingest(extra[0], [(json.dumps(newer), (T0 + 999) * S)])
    rest = rest + [(extra[0], json.dumps(newer))]
    after = _converge(core)
    tol = _assert_solves_the_rest(mdp, rest, settings, after)
    assert np.abs(before.theta - after.theta).max() > 10 * tol  # the forget made a difference
    # a replay of a forgotten message is a duplicate
    forgotten = [m for m in msgs if m not in rest]
    rep = core.ingest(forgotten[0][0], [(forgotten[0][1], (T0 + 1000) * S)])
    assert rep.accepted == 0 and rep.duplicates == 1
    core.close()
    # a restart does not bring them back
    again = LearnerCore(mdp, config, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)))
    again.reload()
    assert again.n_items == len(rest)
    assert again.ingest(forgotten[-1][0], [(forgotten[-1][1], (T0 + 1001) * S)]).duplicates == 1
    restarted = _converge(again)
    _assert_solves_the_rest(mdp, rest, settings, restarted)
    # the same request again (it has an id) changes nothing
    if request.request_id is not None:
        assert again.forget(request).repeated
    again.close()


@pytest.mark.parametrize("model", ["constraints", "likelihood"])
def test_the_solver_worker_applies_the_removal_in_order(world, model: str) -> None:
    """Items appended before and after a forget, all unsent to the worker: it ends where the
    in-thread solver ends, and both at the offline solve of the rest (no store: selected in memory)."""
    mdp, msgs = world
    settings = _settings(model)
    config = LearnerConfig(settings=settings, solve_time_budget=30.0)
    process = ProcessSolver(mdp)
    try:
        cores = (LearnerCore(mdp, config), LearnerCore(mdp, config, solver=process))
        for core in cores:
            _feed(core, msgs[:40])
            _converge(core)
            _feed(core, msgs[40:], 40)  # unsent when the forget comes
            core.forget(parse_forget(json.dumps({"source": "bad", "until": T0 + 60})))
            renamed = _renamed(msgs[0][1])
            assert core.ingest(msgs[0][0], [(renamed, (T0 + 500) * S)]).accepted == 1
        a, b = (_converge(c) for c in cores)
        assert process.restarts == 0 and process.shipped_items < 2 * len(msgs)  # no resync
        request = parse_forget(json.dumps({"source": "bad", "until": T0 + 60}))
        rest = _select(msgs, request) + [(msgs[0][0], _renamed(msgs[0][1]))]
        assert all(c.n_items == len(rest) for c in cores)
        tol = _assert_solves_the_rest(mdp, rest, settings, a)
        _assert_solves_the_rest(mdp, rest, settings, b)
        np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=tol)
    finally:
        process.close()


def test_a_store_failure_forgets_nothing(world, tmp_path: Path) -> None:
    mdp, msgs = world
    core = LearnerCore(
        mdp, store=FeedbackStore(tmp_path / "s.sqlite3", MDPSignature.from_mdp(mdp))
    )
    core.reload()
    _feed(core, msgs[:10])
    core.store.close()
    report = core.forget(ForgetRequest(Selection(source="good")))
    assert report.error and "closed" in report.error and report.total == 0
    assert core.n_items == 10 and core.status()["last_error"]["where"] == "forget"


def test_the_forget_command_on_a_stopped_learners_store(world, tmp_path: Path, capsys) -> None:
    from feedback_irl_ros.__main__ import main as cli

    mdp, msgs = world
    path = tmp_path / "store.sqlite3"
    config = LearnerConfig(settings=_settings("constraints"), solve_time_budget=30.0)
    core = LearnerCore(mdp, config, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)))
    core.reload()
    _feed(core, msgs)
    _converge(core)
    # refused while the learner holds the store
    assert cli(["forget", str(path), "--source", "bad"]) == 2
    assert "in use by" in capsys.readouterr().err
    core.close()
    since = "2023-11-14T22:13:40+00:00"  # T0 + 20
    args = ["forget", str(path), "--source", "bad", "--since", since, "--reason", "wrong task"]
    assert cli([*args, "--id", "cli-1", "--requested-by", "alice"]) == 0
    out = json.loads(capsys.readouterr().out)
    rest = _select(msgs, ForgetRequest(Selection(source="bad", since=T0 + 20)))
    assert out["forgotten"] == len(msgs) - len(rest) and not out["repeated"]
    assert cli([*args, "--id", "cli-1"]) == 0 and json.loads(capsys.readouterr().out)["repeated"]
    assert cli(["forget", str(path), "--ids", json.loads(rest[0][1])["id"], "--purge"]) == 0
    assert json.loads(capsys.readouterr().out)["purged"] == 1
    rest = rest[1:]
    assert cli(["forget", str(path), "--list"]) == 0
    log = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert (log[0]["requested_by"], log[0]["reason"], log[0]["request_id"]) == (
        "alice",
        "wrong task",
        "cli-1",
    )
    assert log[0]["selection"] == {"source": "bad", "since": T0 + 20} and log[1]["purged_ns"]
    assert cli(["forget", str(path)]) == 2 and "give --ids" in capsys.readouterr().err
    # the learner restarted on it learns the rest
    again = LearnerCore(mdp, config, store=FeedbackStore(path, MDPSignature.from_mdp(mdp)))
    again.reload()
    assert again.n_items == len(rest)
    _assert_solves_the_rest(mdp, rest, config.settings, _converge(again))
    again.close()


@pytest.mark.slow
def test_benchmark_quick_runs() -> None:
    from testkit import run_benchmark_quick

    res = run_benchmark_quick("bench_forget.py", timeout=300)
    assert "to new weights" in res.stdout and "constraints/1000" in res.stdout
