"""Unit tests of the learner's logic and callbacks, without DDS traffic.

:class:`LearnerCore` is exercised directly; :class:`LearnerNode` is built in a
private rclpy context and its callbacks are called by hand (publishers are
replaced by recorders), so nothing depends on discovery or timing.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from feedback_irl_ros.core import ConstraintSolver, SolverSettings, SolveStatus, gridworld
from feedback_irl_ros.core.admm import DEFAULT_MODEL, MODEL_L2
from feedback_irl_ros.core.likelihood import LikelihoodSolver
from feedback_irl_ros.io.bags import serialize_string
from feedback_irl_ros.io.store import FeedbackStore, MDPSignature
from feedback_irl_ros.learner import (
    LearnerConfig,
    LearnerCore,
    StartupError,
    mdp_from_spec,
    reports,
    resolve_store_path,
    worker,
)
from feedback_irl_ros.learner import core as learner_core
from feedback_irl_ros.operator_sim import FeedbackGenerator, PolicyEvaluator, true_reward

pytestmark = pytest.mark.timeout(60)

REPO = Path(__file__).resolve().parents[1]
KINDS = ("demonstration", "preference", "star_rating", "oracle")


@pytest.fixture(scope="module")
def grid():
    return gridworld(4)


@pytest.fixture
def generator(grid) -> FeedbackGenerator:
    return FeedbackGenerator(grid, true_reward(grid, 3), np.random.default_rng(7), source="unit")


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
    assert out2.converged and out2.result.warm_start
    st = core.status()
    assert st["last_solve"]["warm_source"] == "previous" and st["published"]["count"] == 2
    assert st["published"]["feedback_items"] == 19
    forced = core.solve_step(force=True)
    assert forced is not None and forced.converged
    level, message, values = core.health()
    assert level == "OK" and values["accepted"] == 19


def test_time_budget_slices_resume(grid, generator):
    # 0.25 s of wall clock per slice: enough for an ADMM iteration even when other work starves this
    # process of CPU (0.03 s made no iteration in 40 slices at a load average of 9 on 2 cores)
    core = LearnerCore(
        grid,
        LearnerConfig(
            settings=SolverSettings(eps_abs=1e-12, eps_rel=1e-12), solve_time_budget=0.25
        ),
    )
    for kind in KINDS:
        core.ingest(kind, batch(generator.make(kind, 10)))
    totals = []
    for _ in range(40):
        out = core.solve_step()
        assert out is not None and out.error is None
        assert out.result.status in (SolveStatus.TIME_LIMIT, SolveStatus.CONVERGED)
        assert out.result.seconds < 1.0
        assert out.publish == (out.result.iterations > 0)
        totals.append(core.status()["solver"]["total_iterations"])
        assert core.has_work() == out.result.resumable
        if totals[-1] >= 3:
            break
    assert totals == sorted(totals) and totals[-1] >= 3
    assert core.status()["last_solve"]["warm_source"] == "previous"


def test_changed_settings_trigger_a_new_solve(grid, generator):
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0))
    core.ingest("preference", batch(generator.make("preference", 5)))
    assert core.solve_step().converged and not core.has_work()
    core.configure(LearnerConfig(settings=SolverSettings(l2=0.1), solve_time_budget=20.0))
    assert core.has_work()
    assert core.status()["solver"]["settings"]["l2"] == 0.1


def test_status_splits_each_slice_into_set_up_and_iterations(grid, generator):
    core = LearnerCore(
        grid, LearnerConfig(settings=SolverSettings(), solve_time_budget=20.0)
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
    monkeypatch.setattr(learner_core, "_MAX_ACCEPT_LOG", 16)
    now = [0.0]
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0), clock=lambda: now[0])
    for step in range(
        50
    ):  # more batches than the log keeps: merged, and never younger than the truth
        core.ingest("preference", batch([pref(step)]))
        now[0] += 1.0
    lag = core.status()["lag"]
    assert lag["items"] == 50 and lag["seconds"] == now[0]
    assert len(core._accept_log) <= 16
    assert core.solve_step().converged
    assert core.status()["lag"]["items"] == 0


def _fake_result(grid, status: SolveStatus, theta: np.ndarray):
    from feedback_irl_ros.core import solve
    from feedback_irl_ros.core.feedback import FeedbackSet

    real = solve(grid, FeedbackSet(grid.n_features), SolverSettings(), max_iterations=1)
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


def test_checkpoint_is_ignored_when_items_do_not_line_up(grid, generator, tmp_path):
    path = tmp_path / "fb.sqlite3"
    sig = MDPSignature.from_mdp(grid)
    core = LearnerCore(grid, LearnerConfig(solve_time_budget=20.0), store=FeedbackStore(path, sig))
    core.ingest("preference", batch(generator.make("preference", 4)))
    assert core.solve_step().converged
    st = core.store
    arrays, meta, upto = st.load_checkpoint()
    st.save_checkpoint(arrays, {**meta, "counts": {"preference": 99}}, upto)
    core.close()
    again = LearnerCore(grid, store=FeedbackStore(path, sig))
    assert again.reload().checkpoint.startswith("ignored")
    assert again.checkpoint_outputs() is None
    assert not again.solve_step().result.warm_start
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
    assert resolve_store_path("") is None and resolve_store_path("none") is None
    assert resolve_store_path("default").name == "feedback.sqlite3"
    assert resolve_store_path("/x/y.db") == Path("/x/y.db")


def test_solver_settings_from_parameters():
    def cap(value: float):
        return LearnerConfig.solver_settings(
            l2=0.1, rho=1, multiplier_cap=value, eps_abs=1e-4, eps_rel=0
        ).multiplier_cap

    assert cap(0) is None and cap(-3) is None and cap(2) == 2
    with pytest.raises(ValueError, match="eps_abs, eps_rel"):
        LearnerConfig.solver_settings(l2=0.1, rho=1, multiplier_cap=2, eps_abs=0, eps_rel=0)
    with pytest.raises(ValueError, match="solve_time_budget"):
        LearnerConfig(solve_time_budget=0.0)


def test_generator_messages_are_valid_and_evaluator_is_zero_for_truth(grid):
    from feedback_irl_ros.io.messages import parse_message

    theta = true_reward(grid, 1)
    gen = FeedbackGenerator(
        grid, theta, np.random.default_rng(0), source="s", contradiction_fraction=0.5
    )
    ids = set()
    for kind in KINDS:
        for text in gen.make(kind, 20):
            parsed = parse_message(kind, text, grid)
            assert parsed.source == "s" and parsed.item_id not in ids
            ids.add(parsed.item_id)
    assert 20 <= gen.contradictory <= 60
    ev = PolicyEvaluator(grid, theta)
    assert ev.error(ev.true_policy)["error"] == pytest.approx(0.0)
    from feedback_irl_ros.core.sampling import uniform_policy

    assert ev.error(uniform_policy(grid))["error"] > 0.3
    with pytest.raises(ValueError, match="shape"):
        ev.error(np.zeros((1, 2, 3)))
    assert np.array_equal(true_reward(grid, 1), theta) and not np.array_equal(
        true_reward(grid, 2), theta
    )


# ----------------------------------------------------------------------------- ROS conversions
def test_multiarray_layout_round_trip():
    from feedback_irl_ros.nodes.ros_conversions import array_to_multiarray, multiarray_to_array

    policy = np.random.default_rng(0).random((3, 4, 5))
    msg = array_to_multiarray(policy, ("t", "s", "a"))
    assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
        ("t", 3, 60),
        ("s", 4, 20),
        ("a", 5, 5),
    ]
    assert msg.layout.data_offset == 0 and len(msg.data) == 60
    back, labels = multiarray_to_array(msg)
    assert labels == ["t", "s", "a"]
    np.testing.assert_array_equal(back, policy)
    from rclpy.serialization import serialize_message

    from feedback_irl_ros.io.bags import deserialize_float64_multiarray

    wire, wire_labels = deserialize_float64_multiarray(serialize_message(msg))
    assert wire_labels == ["t", "s", "a"]
    np.testing.assert_array_equal(wire, policy)
    with pytest.raises(ValueError, match="labels"):
        array_to_multiarray(policy, ("t",))


def test_multiarray_with_padding_strides_and_offset():
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from feedback_irl_ros.nodes.ros_conversions import MultiArrayLayoutError, multiarray_to_array

    msg = Float64MultiArray()
    # 2 x 3 matrix stored row-padded to 4 columns after 1 value of offset
    msg.layout.dim = [
        MultiArrayDimension(label="r", size=2, stride=8),
        MultiArrayDimension(label="c", size=3, stride=4),
    ]
    msg.layout.data_offset = 1
    msg.data = [float(x) for x in range(9)]
    arr, _ = multiarray_to_array(msg)
    np.testing.assert_array_equal(arr, [[1, 2, 3], [5, 6, 7]])
    msg.data = [0.0, 1.0]
    with pytest.raises(MultiArrayLayoutError):
        multiarray_to_array(msg)


def test_diagnostic_status_levels():
    from diagnostic_msgs.msg import DiagnosticStatus

    from feedback_irl_ros.nodes.ros_conversions import (
        diagnostic_array,
        diagnostic_status,
        level_name,
    )

    st = diagnostic_status("WARN", "n", "m", "hw", {"a": 1, "b": 0.5, "c": True, "d": None})
    assert st.level == DiagnosticStatus.WARN == b"\x01" and level_name(st.level) == "WARN"
    assert [(kv.key, kv.value) for kv in st.values] == [
        ("a", "1"),
        ("b", "0.5"),
        ("c", "true"),
        ("d", "None"),
    ]
    arr = diagnostic_array([st], 1_500_000_000_123)
    assert (arr.header.stamp.sec, arr.header.stamp.nanosec) == (1500, 123)
    with pytest.raises(ValueError):
        diagnostic_status("LOUD", "n", "m")


# ----------------------------------------------------------------------------- the node, callbacks by hand
class _Recorder:
    def __init__(self) -> None:
        self.messages: list = []

    def publish(self, msg: Any) -> None:
        self.messages.append(msg)


@pytest.fixture
def rcl_context():
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    ctx.try_shutdown()


def _node(ctx, tmp_path: Path, **params: Any):
    from rclpy.parameter import Parameter

    params.setdefault("store_path", "none")
    params.setdefault("mdp", "gridworld:4")
    params.setdefault(
        "solver_process", False
    )  # a worker process per node would only slow these tests down
    from feedback_irl_ros.nodes.learner_node import LearnerNode

    overrides = [Parameter(k, value=v) for k, v in params.items()]
    node = LearnerNode(context=ctx, parameter_overrides=overrides, namespace="/unit")
    node._pub = {k: _Recorder() for k in node._pub}
    return node


def test_node_callbacks_validate_ingest_solve_and_publish(rcl_context, tmp_path, generator):
    from std_srvs.srv import Trigger

    node = _node(rcl_context, tmp_path, solve_time_budget=20.0, solver_process=True)
    try:
        assert node.core.status()["solver"]["backend"] == "process"
        cb = node._feedback_callback("preference")
        for text in generator.make("preference", 5):
            cb(serialize_string(text), {"received_timestamp": time.time_ns()})
        cb(serialize_string("garbage"), {})
        cb(b"\x07\x07\x07\x07", {})  # not CDR at all
        assert node.core.counts()["preference"] == 5
        rejected = [json.loads(m.data) for m in node._pub["feedback/rejected"].messages]
        assert [r["field"] for r in rejected] == ["(root)", "(root)"]
        assert (
            rejected[0]["topic"] == "/unit/feedback/preference"
            and "invalid JSON" in rejected[0]["reason"]
        )
        assert "encapsulation" in rejected[1]["reason"]
        response = node._on_solve_now(Trigger.Request(), Trigger.Response())
        assert response.success and "converged" in response.message
        (weights,) = node._pub["reward_weights"].messages
        (policy,) = node._pub["policy"].messages
        assert [(d.label, d.size, d.stride) for d in weights.layout.dim] == [("feature", 16, 16)]
        assert [(d.label, d.size, d.stride) for d in policy.layout.dim] == [
            ("t", 20, 1600),
            ("s", 16, 80),
            ("a", 5, 5),
        ]
        status = json.loads(node._pub["learner_status"].messages[-1].data)
        assert (
            status["node"] == "/unit/feedback_irl"
            and status["accepted"] == 5
            and status["rejected"] == 2
        )
        node._on_diagnostics_tick()
        (diag,) = node._pub["/diagnostics"].messages[-1].status
        assert (
            diag.level == b"\x01" and "rejected" in diag.message
        )  # WARN: rejections in the last 10 s
        assert diag.hardware_id == "/unit/feedback_irl"
        keys = {kv.key for kv in diag.values}
        assert {
            "accepted",
            "rejected",
            "last_status",
            "primal_residual",
            "conflicts",
            "warm",
        } <= keys
    finally:
        node.close()
        node.destroy_node()


def test_node_refuses_to_publish_non_finite(rcl_context, tmp_path):
    node = _node(rcl_context, tmp_path)
    try:
        node._publish_outputs(np.array([np.nan] * 16), np.zeros((20, 16, 5)))
        assert node._pub["reward_weights"].messages == [] and node._pub["policy"].messages == []
    finally:
        node.close()
        node.destroy_node()


def test_solve_now_without_feedback(rcl_context, tmp_path):
    from std_srvs.srv import Trigger

    node = _node(rcl_context, tmp_path)
    try:
        response = node._on_solve_now(Trigger.Request(), Trigger.Response())
        assert not response.success and "no feedback" in response.message
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.parametrize(
    "name,value,ok,reason",
    [
        ("l2", -5.0, False, "l2"),
        ("l2", -1.0, True, ""),  # negative: the model's default
        ("l2", 2, True, ""),  # an integer is accepted for a double
        ("model", "constraints", True, ""),
        ("model", "bayes", False, "model"),
        ("l2", "abc", False, "number"),
        ("rho", 0.0, False, "rho"),
        ("solve_period", 0.0, False, "solve_period"),
        ("solve_period", 0.5, True, ""),
        ("solve_time_budget", float("nan"), False, "solve_time_budget"),
        ("multiplier_cap", -1.0, True, ""),  # <= 0: hard constraints
        ("multiplier_cap", 5.0, True, ""),
        ("eps_abs", 2.0, False, "eps_abs"),
        ("max_stars", 0, False, "max_stars"),
        ("max_stars", 5.5, False, "type"),  # rclpy refuses the type before our check
        ("mdp", "gridworld:3", False, "read-only"),
        ("store_path", "/tmp/x", False, "read-only"),
    ],
)
def test_parameters_are_validated_on_set(rcl_context, tmp_path, name, value, ok, reason):
    from rclpy.parameter import Parameter

    node = _node(rcl_context, tmp_path)
    try:
        (result,) = node.set_parameters([Parameter(name, value=value)])
        assert result.successful is ok, result.reason
        assert reason.lower() in result.reason.lower()
        if ok and name == "multiplier_cap":
            assert node.core.config.settings.multiplier_cap == (None if value <= 0 else value)
        if ok and name == "solve_period":
            assert node._solve_timer.timer_period_ns == int(value * 1e9)
        if ok and name == "l2":
            assert node.core.config.settings.l2 == (2.0 if value > 0 else MODEL_L2[DEFAULT_MODEL])
        if ok and name == "model":
            assert node.core.config.settings.model == value
    finally:
        node.close()
        node.destroy_node()


def test_every_parameter_has_a_description(rcl_context, tmp_path):
    node = _node(rcl_context, tmp_path)
    try:
        names = [
            "mdp",
            "model",
            "solve_period",
            "solve_time_budget",
            "l2",
            "rho",
            "multiplier_cap",
            "eps_abs",
            "eps_rel",
            "max_stars",
            "store_path",
            "record_path",
        ]
        for desc in node.describe_parameters(names):
            assert desc.description, desc.name
        ranged = {
            d.name
            for d in node.describe_parameters(names)
            if d.floating_point_range or d.integer_range
        }
        assert {"solve_period", "l2", "rho", "eps_abs", "max_stars"} <= ranged
    finally:
        node.close()
        node.destroy_node()


@pytest.mark.parametrize(
    "params,match",
    [
        ({"mdp": "nowhere.npz"}, "no such file"),
        ({"l2": -5.0}, "l2"),
        ({"eps_abs": 0.0, "eps_rel": 0.0}, "eps_abs"),
    ],
)
def test_node_startup_errors(rcl_context, tmp_path, params, match):
    with pytest.raises(StartupError, match=match):
        _node(rcl_context, tmp_path, **params)


def test_node_refuses_a_store_of_another_mdp(rcl_context, tmp_path):
    path = tmp_path / "fb.sqlite3"
    FeedbackStore(path, MDPSignature.from_mdp(gridworld(3))).close()
    with pytest.raises(StartupError, match="different MDP"):
        _node(rcl_context, tmp_path, store_path=str(path))


def test_params_file_configures_the_node(tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from feedback_irl_ros.nodes.learner_node import LearnerNode

    text = (
        (REPO / "config" / "learner.yaml")
        .read_text()
        .replace('store_path: "default"', 'store_path: "none"')
    )
    text = text.replace("solve_period: 1.0", "solve_period: 2.5").replace(
        'mdp: "gridworld:8"', 'mdp: "gridworld:3"'
    )
    params = tmp_path / "learner.yaml"
    params.write_text(text)
    ctx = Context()
    rclpy.init(
        context=ctx,
        args=["x", "--ros-args", "--params-file", str(params)],
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = LearnerNode(context=ctx, namespace="/somewhere")
        try:
            assert node.get_parameter("solve_period").value == 2.5
            assert node.core.mdp.n_states == 9 and node.core.store is None
            assert node.core.config.settings.multiplier_cap == 10.0
        finally:
            node.close()
            node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_operator_params_file_loads(tmp_path):
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    from feedback_irl_ros import operator_sim

    ctx = Context()
    rclpy.init(
        context=ctx,
        args=[
            "x",
            "--ros-args",
            "--params-file",
            str(REPO / "config" / "operator_sim.yaml"),
            "-p",
            "mdp:=gridworld:3",
        ],
        signal_handler_options=SignalHandlerOptions.NO,
    )
    try:
        node = operator_sim.node_class()(context=ctx)
        try:
            assert node.get_parameter("preference_rate").value == 5.0
            assert node.mdp.n_states == 9
            from rclpy.parameter import Parameter

            (res,) = node.set_parameters([Parameter("preference_rate", value=-1.0)])
            assert not res.successful
            (res,) = node.set_parameters([Parameter("preference_rate", value=7)])
            assert res.successful and node._rates.preference == 7.0
        finally:
            node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_main_help_and_bad_arguments(capsys):
    from feedback_irl_ros.nodes import learner_node

    assert learner_node.main(["--help"]) == 0
    assert "--ros-args" in capsys.readouterr().out
    assert learner_node.main(["--bogus"]) == 2


# ----------------------------------------------------------------------------- the solver worker process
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
        texts = {k: generator.make(k, 4) for k in KINDS}
        for core in (inline_core, process_core):
            for kind in KINDS:
                core.ingest(kind, batch(texts[kind]))
        a, b = inline_core.solve_step(), process_core.solve_step()
        assert a.converged and b.converged
        np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.policy, b.policy, rtol=1e-9, atol=1e-12)
        assert process_core.status()["solver"]["backend"] == "process"
        # incremental: only the new items travel; the replica stays in step
        more = generator.make("preference", 3)
        for core in (inline_core, process_core):
            core.ingest("preference", batch(more))
        a, b = inline_core.solve_step(), process_core.solve_step()
        np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9, atol=1e-9)
        assert b.result.warm_start
        # a worker found dead before a slice is restarted with a full resync
        os.kill(process.pid, sig.SIGKILL)
        time.sleep(0.3)
        extra = generator.make("oracle", 1)
        for core in (inline_core, process_core):
            core.ingest("oracle", batch(extra))
        a, b = inline_core.solve_step(), process_core.solve_step()
        assert b.converged and process.restarts == 1
        np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9, atol=1e-9)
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
    config = LearnerConfig(settings=SolverSettings(multiplier_cap=0.05), solve_time_budget=20.0)
    process = ProcessSolver(grid)
    try:
        inline_core = LearnerCore(grid, config)
        process_core = LearnerCore(grid, config, solver=process)
        texts = {k: generator.make(k, 8) for k in KINDS}
        for core in (inline_core, process_core):
            for kind in KINDS:
                core.ingest(kind, batch(texts[kind]))
        a, b = inline_core.solve_step(), process_core.solve_step()
        assert a.converged and b.converged
        np.testing.assert_allclose(a.theta, b.theta, rtol=1e-9, atol=1e-9)
        # a small cap makes conflicts: the parent names them from its own ids
        assert a.result.conflicts and [c.item_id for c in b.result.conflicts] == [
            c.item_id for c in a.result.conflicts
        ]
        assert all(c.item_id for c in b.result.conflicts)
        more = generator.make("preference", 2)
        for core in (inline_core, process_core):
            core.ingest("preference", batch(more))
        b = process_core.solve_step()
        last = process_core.status()["last_solve"]
        assert (
            last["appended_rows"] == 2 and not last["workspace_rebuilt"]
        )  # the worker appended 2 rows only
        process_core.configure(
            LearnerConfig(
                settings=SolverSettings(multiplier_cap=0.05, l2=0.02), solve_time_budget=20.0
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
            settings=SolverSettings(eps_abs=0.0, eps_rel=1e-300), solve_time_budget=60.0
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
        t0 = time.monotonic()
        core.close(timeout=20.0)
        thread.join(timeout=30)
        assert not thread.is_alive() and time.monotonic() - t0 < 20
        assert process.pid is None and process.restarts == 1
    finally:
        process.close()


# ----------------------------------------------------------------------------- README.md (node interface)
def _doc_commands(prefix: str) -> list[list[str]]:
    import shlex

    text = (REPO / "README.md").read_text(encoding="utf-8").replace("\\\n", " ")
    return [
        shlex.split(line.strip()) for line in text.splitlines() if line.strip().startswith(prefix)
    ]


def test_documented_topic_pub_examples_are_valid_feedback():
    import yaml

    from feedback_irl_ros.io.messages import MessageError, parse_message

    mdp = gridworld(8)
    commands = _doc_commands("ros2 topic pub")
    assert len(commands) == 5
    outcomes = []
    for argv in commands:
        type_index = argv.index("std_msgs/msg/String")
        topic, values = argv[type_index - 1], argv[type_index + 1]
        assert argv[:3] == ["ros2", "topic", "pub"] and "--once" in argv
        assert argv[argv.index("--wait-matching-subscriptions") + 1] == "1"
        fields = yaml.safe_load(values)  # what `ros2 topic pub` does with the values argument
        assert set(fields) == {"data"} and isinstance(fields["data"], str)
        kind = topic.rsplit("/", 1)[1]
        try:
            parse_message(kind, fields["data"], mdp)
            outcomes.append((kind, "ok"))
        except MessageError as exc:
            outcomes.append((kind, f"{exc.field}: {exc.reason}"))
    assert outcomes[:4] == [(k, "ok") for k in KINDS]
    assert outcomes[4] == (
        "preference",
        "preferred.states[0]: state index 64 out of range [0, 64)",
    )


def test_documented_topic_echo_commands_print_whole_messages():
    commands = _doc_commands("ros2 topic echo")
    assert len(commands) >= 4
    for argv in commands:
        # without it, ros2 topic echo cuts strings and arrays after 128 characters / elements
        assert "--full-length" in argv or "-f" in argv, argv


def test_documented_service_call_output_is_what_ros2_service_call_prints():
    from std_srvs.srv import Trigger

    text = (REPO / "README.md").read_text(encoding="utf-8")
    # ros2service's call verb prints the request and the response with %r
    assert f"# requester: making request: {Trigger.Request()!r}\n#\n# response:\n" in text
    response = repr(Trigger.Response(success=True, message="MESSAGE"))
    assert "# " + response.split("MESSAGE")[0] + "converged after" in text


def test_documented_parameter_refusal_matches(rcl_context, tmp_path):
    from rclpy.parameter import Parameter

    text = (REPO / "README.md").read_text(encoding="utf-8")
    node = _node(rcl_context, tmp_path)
    try:
        (result,) = node.set_parameters([Parameter("l2", value=-5.0)])
        assert f"Setting parameter failed: {result.reason}" in text  # what ros2 param set prints
    finally:
        node.close()
        node.destroy_node()
