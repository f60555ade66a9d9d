"""The learner node: operator feedback in, reward weights and policy out (rclpy).

:class:`LearnerNode` moves messages between DDS and a
:class:`~feedback_irl_ros.learner.core.LearnerCore`: four raw ``std_msgs/String``
subscriptions and ``feedback/forget`` (outcomes on ``feedback/forget/result``),
the latched ``reward_weights`` / ``policy`` / ``learner_status`` publishers,
``feedback/rejected``, ``/diagnostics``, the latched ``query_suggestions`` and the
``query_candidates`` subscription (active queries, scored in bounded ticks of a
*queries* group of their own), the ``~/solve_now`` service, the parameters (declared from the one table,
:data:`~feedback_irl_ros.learner.parameters.LEARNER_PARAMETERS`), the optional
rosbag2 recording, and an orderly shutdown.  :func:`main` is the ``learner``
executable.

Threads (``MultiThreadedExecutor``): the subscriptions share one
mutually-exclusive *ingest* group (messages of a burst are drained from inside
the callback and become one store transaction), the solver timer and
``~/solve_now`` share the *solver* group (one slice at a time, never blocking
ingestion), and status, diagnostics and the bag flush run in a *housekeeping*
group.  By default the slice itself runs in a worker process
(:class:`~feedback_irl_ros.learner.backends.ProcessSolver`, lower CPU priority,
a replica of the feedback set kept in step incrementally), so ingestion never
competes with the solver for the GIL; ``solver_process:=false`` solves in the
solver thread instead (:class:`~feedback_irl_ros.learner.backends.InlineSolver`).

Parameters: every double is declared with its type (no dynamic typing), and
an integer or a decimal string given for it is stored as a double, so ``ros2
param describe`` keeps saying ``double`` (:mod:`.parameters`).  The values given
at start (``-p``, ``--params-file``) are checked against the table before they
are declared, and a name there that the node does not have is reported with the
names it has.

Publication rule (:func:`~feedback_irl_ros.learner.reports.publishable`):
weights and policy are published after every solver slice that converged, or
that was cut by the time budget after at least one iteration, and only when
every value is finite.  A slice that fails keeps the last published outputs and
is reported in ``learner_status`` and ``/diagnostics``; it is retried when new
feedback arrives, a solver parameter changes or ``~/solve_now`` is called.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.executors import MultiThreadedExecutor
from rclpy.node import Node
from rclpy.serialization import serialize_message
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger

from ..io.bag import BagWriter, TopicInfo
from ..io.forget import FORGET_RESULT_TOPIC, FORGET_TOPIC, parse_forget
from ..io.messages import TOPIC_FOR_KIND, MessageError
from ..io.queries import encode_suggestions
from ..learner.config import LearnerConfig
from ..learner.core import MAX_BATCH, LearnerCore
from ..learner.parameters import (
    CONFIG_PARAMETERS,
    LEARNER_PARAMETERS,
    ParameterSpec,
    check_parameter_changes,
    config_from_parameters,
)
from ..learner.reports import Rejection, SliceOutcome
from ..learner.startup import StartupError, build_learner, is_off, resolve_store_path
from ..learner.status import node_status
from .parameters import coerce_doubles, parameter_overrides, unknown_parameters_warning
from .rclpy_private import executor_thread_pool
from .ros_conversions import (
    DIAGNOSTICS_QOS,
    EVENT_QOS,
    FEEDBACK_QOS,
    FEEDBACK_QUEUE_DEPTH,
    LATCHED_QOS,
    array_to_multiarray,
    diagnostic_array,
    diagnostic_status,
    string_from_cdr,
    take_pending,
)
from .run import StopSignals, reported_under, run_node

__all__ = ["NODE_NAME", "LearnerNode", "main", "parameter_descriptor"]

#: Default node name.
NODE_NAME = "feedback_irl"
#: Seconds between ticks of the query timer (each scores for at most ``query_budget`` seconds).
QUERY_TICK = 0.1


def parameter_descriptor(spec: ParameterSpec) -> ParameterDescriptor:
    """The ``ParameterDescriptor`` of a table entry (description, read-only, range, constraints).

    The type is the declared one (static typing: the type is taken from the
    default); integers and decimal strings reach a ``double`` as doubles
    (:mod:`.parameters`).  A double's range takes its special value in
    (``l2 = -1``), which the on-set callback then tells apart from the range.
    """
    descriptor = ParameterDescriptor(
        description=spec.description,
        additional_constraints=spec.constraint_text,
        read_only=spec.read_only,
    )
    if spec.type == "double":
        bounds = spec.descriptor_bounds
        if bounds is not None:
            descriptor.floating_point_range = [
                FloatingPointRange(from_value=float(bounds[0]), to_value=float(bounds[1]))
            ]
        return descriptor
    bounds = spec.bounds
    if spec.type == "integer" and bounds is not None:
        descriptor.integer_range = [
            IntegerRange(from_value=int(bounds[0]), to_value=int(bounds[1]), step=1)
        ]
    return descriptor


class LearnerNode(Node):
    """ROS 2 adapter of :class:`LearnerCore` (see the module docstring for the interface).

    Parameters
    ----------
    node_name : str
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``, ``parameter_overrides`` ...).

    Raises
    ------
    StartupError
        Bad MDP, store for another MDP, corrupt or unusable store, bad parameter value.
    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._closed = False
        self._busy_count = 0
        self._busy_cond = threading.Condition()
        self._bag: BagWriter | None = None
        self._early_outputs: tuple[Any, Any] | None = None  # see _publish_checkpoint
        self._record_dir: Path | None = None
        self._last_status_version = -1
        self._warn_next = 0.0
        self._warn_suppressed = 0
        with reported_under(self):
            self._declare_parameters()
            self._build()

    def _declare_parameters(self) -> None:
        """Declare the table: the start values coerced and checked first, unknown names reported.

        Raises
        ------
        StartupError
            A start value the table refuses: ``invalid parameter <name>: <reason>``.
        """
        self.add_pre_set_parameters_callback(
            coerce_doubles({spec.name for spec in LEARNER_PARAMETERS if spec.type == "double"})
        )
        self.add_on_set_parameters_callback(self._validate_parameters)
        given = parameter_overrides(self)
        values = {
            spec.name: spec.coerce(given.get(spec.name, spec.default))
            for spec in LEARNER_PARAMETERS
        }
        problem = check_parameter_changes(values, {})
        if problem is not None:
            raise StartupError(f"invalid parameter {problem}")
        for spec in LEARNER_PARAMETERS:
            self.declare_parameter(
                spec.name, values[spec.name], parameter_descriptor(spec), ignore_override=True
            )
        warning = unknown_parameters_warning(self, [spec.name for spec in LEARNER_PARAMETERS])
        if warning is not None:
            self.get_logger().warn(warning)

    def _build(self) -> None:
        """Everything after the parameters: publishers, the core (store, solver), subscriptions, timers."""
        self._topics = {
            name: self.resolve_topic_name(name)
            for name in [
                *TOPIC_FOR_KIND.values(),
                FORGET_TOPIC,
                FORGET_RESULT_TOPIC,
                "reward_weights",
                "policy",
                "learner_status",
                "feedback/rejected",
                "/diagnostics",
                "query_suggestions",
                "query_candidates",
            ]
        }
        # the outputs first: a restart publishes its checkpointed weights before the store is
        # replayed (7-14 s at 1,000,000 items)
        self._pub = {
            "reward_weights": self.create_publisher(
                Float64MultiArray, "reward_weights", LATCHED_QOS
            ),
            "policy": self.create_publisher(Float64MultiArray, "policy", LATCHED_QOS),
            "learner_status": self.create_publisher(String, "learner_status", LATCHED_QOS),
            "feedback/rejected": self.create_publisher(String, "feedback/rejected", EVENT_QOS),
            FORGET_RESULT_TOPIC: self.create_publisher(String, FORGET_RESULT_TOPIC, EVENT_QOS),
            "/diagnostics": self.create_publisher(
                DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS
            ),
            "query_suggestions": self.create_publisher(String, "query_suggestions", LATCHED_QOS),
        }
        self._core = self._build_core()
        try:
            self._groups = {
                "ingest": MutuallyExclusiveCallbackGroup(),
                "solver": MutuallyExclusiveCallbackGroup(),
                "housekeeping": MutuallyExclusiveCallbackGroup(),
                "queries": MutuallyExclusiveCallbackGroup(),
            }
            self._start_recording()
            if self._early_outputs is not None and self._bag is not None:
                # published before the bag was open: recorded now, so that the bag has them too
                for key, msg in zip(("reward_weights", "policy"), self._early_outputs):
                    self._record(self._topics[key], time.time_ns(), serialize_message(msg))
            self._subs: dict[str, Any] = {}
            for kind, topic in TOPIC_FOR_KIND.items():
                self._subs[kind] = self.create_subscription(
                    String,
                    topic,
                    # rclpy's annotation misses the message info a 2-argument callback gets
                    self._feedback_callback(kind),  # type: ignore[arg-type]
                    FEEDBACK_QOS,
                    callback_group=self._groups["ingest"],
                    raw=True,
                )
            self._subs["query_candidates"] = self.create_subscription(
                String,
                "query_candidates",
                self._on_query_candidates,
                FEEDBACK_QOS,
                callback_group=self._groups["ingest"],
            )
            self._query_timer = self.create_timer(
                QUERY_TICK, self._on_query_tick, callback_group=self._groups["queries"]
            )
            # in the ingest group: a forget is ordered with the feedback bursts around it
            self._subs["forget"] = self.create_subscription(
                String,
                FORGET_TOPIC,
                self._on_forget,  # type: ignore[arg-type]
                FEEDBACK_QOS,
                callback_group=self._groups["ingest"],
                raw=True,
            )
            self._solve_timer = self.create_timer(
                self._param("solve_period"),
                self._on_solve_tick,
                callback_group=self._groups["solver"],
            )
            self._solve_srv = self.create_service(
                Trigger,
                "~/solve_now",
                self._on_solve_now,
                callback_group=self._groups["solver"],
            )
            self._status_timer = self.create_timer(
                0.25, self._on_status_tick, callback_group=self._groups["housekeeping"]
            )
            self._diag_timer = self.create_timer(
                1.0, self._on_diagnostics_tick, callback_group=self._groups["housekeeping"]
            )
            self.add_post_set_parameters_callback(self._apply_parameters)
            outputs = self._core.checkpoint_outputs()
            if outputs is not None:
                self._publish_outputs(*outputs)
            self._publish_status(force=True)
            self.get_logger().info(
                f"learning on {self._core.mdp_spec} (S={self._core.mdp.n_states}, A={self._core.mdp.n_actions}, "
                f"K={self._core.mdp.n_features}, T={self._core.mdp.horizon}); "
                f"store: {self._core.store.path if self._core.store else 'none'}; "
                f"recording: {self._record_dir or 'off'}"
            )
        except BaseException:
            self.close(timeout=2.0)  # the solver worker, the bag and the store
            raise

    # ---------------------------------------------------------------- construction
    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _config(self) -> LearnerConfig:
        return config_from_parameters({k: self._param(k) for k in CONFIG_PARAMETERS})

    def _build_core(self) -> LearnerCore:
        node = self.get_fully_qualified_name()
        store = resolve_store_path(self._param("store_path"), node)
        if store.note is not None:
            (self.get_logger().warn if store.warn else self.get_logger().info)(store.note)
        core, report = build_learner(
            {spec.name: self._param(spec.name) for spec in LEARNER_PARAMETERS},
            on_checkpoint=self._publish_checkpoint,
            store=store,
            owner=node,
        )
        if report is not None and core.store is not None:
            self.get_logger().info(
                f"reloaded {report.items} stored items {report.counts} from {core.store.path} in "
                f"{report.seconds:.2f} s; checkpoint: {report.checkpoint}"
                + (
                    f"; {report.skipped} stored items no longer parse and were skipped"
                    if report.skipped
                    else ""
                )
            )
        return core

    def _start_recording(self) -> None:
        value = str(self._param("record_path")).strip()
        if is_off(value):
            return
        base = Path(value).expanduser()
        directory, n = base, 0
        while directory.exists():
            n += 1
            directory = base.with_name(f"{base.name}_{n}")
        if directory != base:
            self.get_logger().warn(f"{base} exists; recording into {directory} instead")
        try:
            bag = BagWriter(
                directory,
                flush_interval_s=None,
                custom_data={"recorded_by": self.get_fully_qualified_name()},
            )
        except (OSError, ValueError, RuntimeError) as exc:
            raise StartupError(f"cannot record into {directory}: {exc}") from None
        latched = {"reward_weights", "policy", "learner_status"}
        for key, name in self._topics.items():
            if key in TOPIC_FOR_KIND.values() or key == FORGET_TOPIC:
                info = TopicInfo(
                    name, "std_msgs/msg/String", "reliable_volatile", FEEDBACK_QUEUE_DEPTH
                )
            elif key in ("reward_weights", "policy"):
                info = TopicInfo(name, "std_msgs/msg/Float64MultiArray", "latched")
            elif key == "/diagnostics":
                info = TopicInfo(name, "diagnostic_msgs/msg/DiagnosticArray", "reliable_volatile")
            else:
                info = TopicInfo(
                    name,
                    "std_msgs/msg/String",
                    "latched" if key in latched else "reliable_volatile",
                    None if key in latched else 1000,
                )
            bag.add_topic(info)
        self._bag, self._record_dir = bag, directory

    # ---------------------------------------------------------------- parameters
    def _validate_parameters(self, params: list) -> Any:
        """On-set callback: type, range and cross-field checks from the table; refuse with a reason."""
        current = {
            name: self.get_parameter(name).value
            for name in CONFIG_PARAMETERS
            if self.has_parameter(name)
        }
        problem = check_parameter_changes({p.name: p.value for p in params}, current)
        if problem is not None:
            return SetParametersResult(successful=False, reason=problem)
        return SetParametersResult(successful=True)

    def _apply_parameters(self, params: list) -> None:
        """Post-set callback: hand the new values to the core and the timer."""
        names = {p.name for p in params}
        try:
            if names & set(CONFIG_PARAMETERS):
                self._core.configure(self._config())
            if "solve_period" in names:
                self._solve_timer.timer_period_ns = int(float(self._param("solve_period")) * 1e9)
            self.get_logger().info(
                "parameters changed: " + ", ".join(f"{p.name}={p.value!r}" for p in params)
            )
        except Exception as exc:
            self.get_logger().error(f"applying parameters failed: {exc}")

    # ---------------------------------------------------------------- callbacks
    @contextlib.contextmanager
    def _busy(self) -> Iterator[bool]:
        with self._busy_cond:
            if self._closed:
                yield False
                return
            self._busy_count += 1
        try:
            yield True
        finally:
            with self._busy_cond:
                self._busy_count -= 1
                self._busy_cond.notify_all()

    def _feedback_callback(self, kind: str) -> Callable[[bytes, Any], None]:
        def on_feedback(raw: bytes, info: Any) -> None:
            with self._busy() as ok:
                if not ok:
                    return
                try:
                    batch = [(raw, info)] + take_pending(self._subs[kind], MAX_BATCH - 1)
                    self._ingest(kind, batch)
                except InvalidHandle:
                    pass
                except Exception as exc:
                    self.get_logger().error(
                        f"ingesting {kind} feedback failed: {type(exc).__name__}: {exc}"
                    )

        return on_feedback

    def _ingest(self, kind: str, batch: list) -> None:
        topic = self._topics[TOPIC_FOR_KIND[kind]]
        messages: list[tuple[str, int]] = []
        rejections: list[Rejection] = []
        for raw, info in batch:
            received = _received_ns(info)
            self._record(topic, received, raw)
            try:
                messages.append((string_from_cdr(raw), received))
            except ValueError as exc:
                rejections.append(
                    self._core.reject(kind, repr(bytes(raw)[:200]), "(root)", str(exc))
                )
        report = self._core.ingest(kind, messages)
        for rejection in rejections + report.rejections:
            self._publish("feedback/rejected", String(data=json.dumps(rejection.as_dict(topic))))
            self._warn_rejection(topic, rejection)

    def _on_forget(self, raw: bytes, info: Any) -> None:
        """A forget request: recorded, applied (store first), answered on ``feedback/forget/result``;
        the next slice is started at once instead of at the next solver tick."""
        with self._busy() as ok:
            if not ok:
                return
            topic = self._topics[FORGET_TOPIC]
            self._record(topic, _received_ns(info), raw)
            try:
                text = string_from_cdr(raw)
                request = parse_forget(text)
            except (ValueError, MessageError) as exc:
                field = getattr(exc, "field", "(root)")
                reason = getattr(exc, "reason", str(exc))
                self.get_logger().warn(f"refused a request on {topic}: {field}: {reason}")
                self._publish(
                    FORGET_RESULT_TOPIC,
                    String(data=json.dumps({"forgotten": 0, "error": f"{field}: {reason}"})),
                )
                return
            try:
                report = self._core.forget(request)
            except Exception as exc:
                self.get_logger().error(f"forgetting failed: {type(exc).__name__}: {exc}")
                return
            self._publish(FORGET_RESULT_TOPIC, String(data=json.dumps(report.as_json())))
            if report.error is not None:
                self.get_logger().error(f"forget request failed: {report.error}")
            else:
                self.get_logger().info(
                    f"forgot {report.total} items {report.counts}"
                    + (" (a repeated request: nothing new)" if report.repeated else "")
                    + (f": {request.reason}" if request.reason else "")
                )
            self._publish_status(force=True)
            if report.total:
                self._solve_soon()

    def _solve_soon(self) -> None:
        """One slice now, in the solver group (a one-shot timer), not at the next tick."""
        timer: Any = None

        def once() -> None:
            timer.cancel()
            self.destroy_timer(timer)
            self._on_solve_tick()

        timer = self.create_timer(0.0, once, callback_group=self._groups["solver"])

    def _warn_rejection(self, topic: str, rejection: Rejection) -> None:
        now = time.monotonic()
        if now < self._warn_next:
            self._warn_suppressed += 1
            return
        more = (
            f" (+{self._warn_suppressed} more rejected since the last warning)"
            if self._warn_suppressed
            else ""
        )
        self._warn_suppressed = 0
        self._warn_next = now + 1.0
        ident = f" id={rejection.item_id!r}" if rejection.item_id else ""
        self.get_logger().warn(
            f"rejected a message on {topic}{ident}: {rejection.field}: {rejection.reason}{more}"
        )

    def _on_solve_tick(self) -> None:
        with self._busy() as ok:
            if ok:
                self._solve(force=False)

    def _on_solve_now(self, request: Any, response: Any) -> Any:
        with self._busy() as ok:
            if not ok:
                response.success, response.message = False, "shutting down"
                return response
            outcome = self._solve(force=True)
            if outcome is None:
                response.success = False
                response.message = (
                    "no feedback yet: nothing to solve"
                    if self._core.n_items == 0
                    else "not solved: the learner is shutting down"
                )
            else:
                response.success = outcome.error is None
                response.message = outcome.summary
        return response

    def _solve(self, force: bool) -> SliceOutcome | None:
        try:
            outcome = self._core.solve_step(force=force)
        except Exception as exc:
            self.get_logger().error(f"solver tick failed: {type(exc).__name__}: {exc}")
            return None
        if outcome is None:
            return None
        if outcome.publish and outcome.theta is not None and outcome.policy is not None:
            self._publish_outputs(outcome.theta, outcome.policy)
        if outcome.error is not None:
            self.get_logger().error(outcome.summary, throttle_duration_sec=5.0)
        elif outcome.converged:
            self.get_logger().info(outcome.summary, throttle_duration_sec=2.0)
        else:
            self.get_logger().debug(outcome.summary)
        self._publish_status(force=True)
        return outcome

    def _on_query_candidates(self, msg: String) -> None:
        with self._busy() as ok:
            if not ok:
                return
            try:
                n = self._core.offer_candidates(msg.data)
                self.get_logger().info(f"{n} query candidates offered", throttle_duration_sec=5.0)
            except MessageError as exc:
                topic = self._topics["query_candidates"]
                rejection = Rejection.of("query_candidates", msg.data, exc.field, exc.reason)
                self._publish(
                    "feedback/rejected", String(data=json.dumps(rejection.as_dict(topic)))
                )
                self._warn_rejection(topic, rejection)

    def _on_query_tick(self) -> None:
        """Advance the suggestion round by at most ``query_budget`` seconds; publish a finished one."""
        with self._busy() as ok:
            if not ok or not self._core.queries.pending:
                return
            try:
                batch = self._core.queries.step(self._core.config.query_budget)
                if batch is not None:
                    self._publish("query_suggestions", String(data=encode_suggestions(batch)))
                    self._publish_status(force=True)
            except Exception as exc:
                self.get_logger().error(
                    f"query suggestions failed: {type(exc).__name__}: {exc}",
                    throttle_duration_sec=10.0,
                )

    def _on_status_tick(self) -> None:
        with self._busy() as ok:
            if ok:
                self._publish_status(force=False)

    def _on_diagnostics_tick(self) -> None:
        with self._busy() as ok:
            if not ok:
                return
            try:
                level, message, values = self._core.health()
                if self._bag is not None:
                    values["recorded_messages"] = self._bag.message_count
                status = diagnostic_status(
                    level,
                    f"{self.get_name()}: feedback learner",
                    message,
                    self.get_fully_qualified_name(),
                    values,
                )
                self._publish("/diagnostics", diagnostic_array([status], time.time_ns()))
                if self._bag is not None:
                    self._bag.flush()
            except Exception as exc:
                self.get_logger().error(
                    f"diagnostics/bag flush failed: {exc}", throttle_duration_sec=10.0
                )

    # ---------------------------------------------------------------- publishing
    def _record(self, topic: str, stamp_ns: int, cdr: bytes) -> None:
        bag = self._bag
        if bag is None:
            return
        try:
            bag.write(topic, stamp_ns, cdr)
        except Exception as exc:
            self.get_logger().error(f"recording stopped: {exc}")
            self._bag = None

    def _publish(self, key: str, msg: Any) -> None:
        try:
            self._pub[key].publish(msg)
        except Exception as exc:
            if self.context.ok():
                self.get_logger().error(
                    f"publishing on {self._topics[key]} failed: {exc}",
                    throttle_duration_sec=5.0,
                )
            return
        if self._bag is not None:
            self._record(self._topics[key], time.time_ns(), serialize_message(msg))

    def _publish_checkpoint(self, theta: np.ndarray, policy: np.ndarray) -> None:
        """The checkpointed outputs, published while the store is still being replayed."""
        self._early_outputs = self._publish_outputs(theta, policy)

    def _publish_outputs(self, theta: np.ndarray, policy: np.ndarray) -> tuple[Any, Any] | None:
        """Publish the weights and the policy; the two messages, or None when refused (non-finite)."""
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(policy))):
            self.get_logger().error("refusing to publish non-finite weights or policy")
            return None
        messages = (
            array_to_multiarray(theta, ("feature",)),
            array_to_multiarray(policy, ("t", "s", "a")),
        )
        self._publish("reward_weights", messages[0])
        self._publish("policy", messages[1])
        return messages

    def _publish_status(self, force: bool) -> None:
        version = self._core.version
        if not force and version == self._last_status_version:
            return
        self._last_status_version = version
        recording = (
            None
            if self._record_dir is None
            else {
                "path": str(self._record_dir),
                "messages": self._bag.message_count if self._bag else None,
            }
        )
        status = node_status(self.get_fully_qualified_name(), self._core.status(), recording)
        self._publish("learner_status", String(data=json.dumps(status, allow_nan=False)))

    # ---------------------------------------------------------------- lifecycle
    @property
    def core(self) -> LearnerCore:
        """The wrapped :class:`LearnerCore`."""
        return self._core

    def close(self, timeout: float = 5.0) -> bool:
        """Stop solving, wait for running callbacks, close the bag and the store (idempotent).

        Call once the executor no longer dispatches callbacks (spinning stopped) and before
        ``destroy_node()``; callbacks that still start afterwards return at once.

        Returns
        -------
        bool
            False when callbacks were still running after ``timeout`` seconds.
        """
        self._core.request_stop()
        deadline = time.monotonic() + timeout
        with self._busy_cond:
            self._closed = True
            while self._busy_count and time.monotonic() < deadline:
                self._busy_cond.wait(timeout=max(0.0, deadline - time.monotonic()))
            idle = self._busy_count == 0
        if self._bag is not None:
            try:
                self._bag.close()
            except Exception as exc:
                self.get_logger().error(f"closing the bag failed: {exc}")
            self._bag = None
        self._core.close(timeout=max(1.0, deadline - time.monotonic()))
        return idle


def _received_ns(info: Any) -> int:
    """Receive time from rmw message info (ns since the epoch), else now."""
    if isinstance(info, Mapping):
        stamp = info.get("received_timestamp") or info.get("source_timestamp")
        if isinstance(stamp, int) and stamp > 0:
            return stamp
    return time.time_ns()


_USAGE = """usage: learner [-h] [--ros-args ...]

Feedback IRL learner node '{name}'.  Configure it with ROS parameters, e.g.

  learner --ros-args -p mdp:=gridworld:8 -p store_path:=/tmp/feedback.sqlite3 -p record_path:=/tmp/bag

Exit status: 0 after a clean shutdown (SIGINT/SIGTERM, also one that arrives while it starts), 2 when it
cannot start (bad parameter, MDP, or a store that another learner holds, that is corrupt or that was
written for another MDP), 1 on an unexpected error.
"""


def main(argv: list[str] | None = None, stop: StopSignals | None = None) -> int:
    """Run the learner node until SIGINT/SIGTERM.

    Parameters
    ----------
    argv : list of str, optional
        Arguments after the program name (``--ros-args ...`` included); default ``sys.argv[1:]``.
    stop : StopSignals, optional
        The signals, when the caller owned them before importing this module (:mod:`.executables`).

    Returns
    -------
    int
        Exit status (see ``--help``).
    """
    return run_node(
        "learner",
        list(sys.argv[1:] if argv is None else argv),
        _USAGE.format(name=NODE_NAME),
        lambda: MultiThreadedExecutor(num_threads=4),
        LearnerNode,
        _shutdown,
        stop,
    )


def _shutdown(node: Any, executor: Any) -> None:
    """Ordered teardown, once the main thread has stopped spinning (see :mod:`.run`).

    1. ``node.close()``: the solver is asked to stop, every callback becomes a no-op
       (ingestion stops), the running ones are awaited, the solver worker is joined
       and the bag and the store are closed;
    2. the executor's thread pool runs what was dispatched before spinning stopped
       (each such callback returns at once) and its threads end: rclpy's
       ``MultiThreadedExecutor.shutdown`` waits only for callbacks that have started,
       and one starting after it would trigger a destroyed guard condition;
    3. ``executor.shutdown()``: nothing is in flight any more, so its guard
       conditions are destroyed while nothing uses them;
    4. ``destroy_node()``; ``run_node`` then shuts the context down.
    """
    if node is not None and not node.close(timeout=10.0):
        print("learner: callbacks still running at shutdown", file=sys.stderr)
    pool = executor_thread_pool(executor)
    if pool is not None:
        pool.shutdown(wait=True)
    if executor is not None:
        executor.shutdown(timeout_sec=5.0)
    if node is not None:
        node.destroy_node()


if __name__ == "__main__":
    sys.exit(main())
