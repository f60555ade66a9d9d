"""The simulated operator station as a ROS 2 node: ``ros2 run feedback_irl_ros operator_sim``.

Publishes, at configurable rates, the four feedback kinds made by
:class:`feedback_irl_ros.sim.operator.FeedbackGenerator` from a hidden true reward
(drawn from the ``seed`` parameter) as JSON ``std_msgs/String`` messages on the
learner's topics.  It subscribes to the learner's latched ``policy`` and reports
the misprediction error of that policy against the true one
(:class:`feedback_irl_ros.sim.evaluation.PolicyEvaluator`) in the log and as JSON
on ``operator_sim/evaluation``.

Start and stop (signals owned by the process, ordered teardown, exit status) are
those of every node of the package: :func:`feedback_irl_ros.nodes.run.run_node`.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray, String

from ..core.feedback import KINDS
from ..io.messages import TOPIC_FOR_KIND
from ..io.signing import SigningError, StationKey, key_file_warning
from ..learner.parameters import as_double
from ..learner.startup import StartupError, mdp_from_spec
from ..sim.evaluation import PolicyEvaluator
from ..sim.operator import FeedbackGenerator, true_reward
from .parameters import coerce_doubles, parameter_overrides, unknown_parameters_warning
from .ros_conversions import (
    EVENT_QOS,
    FEEDBACK_QOS,
    LATCHED_QOS,
    MultiArrayLayoutError,
    multiarray_to_array,
)
from .run import StopSignals, reported_under, run_node

__all__ = ["EVALUATION_TOPIC", "NODE_NAME", "OperatorSimNode", "main"]

#: Default node name.
NODE_NAME = "operator_sim"
#: Relative name of the evaluation topic.
EVALUATION_TOPIC = "operator_sim/evaluation"
_TICK = 0.05


@dataclass
class _Rates:
    """Messages per second of each kind."""

    demonstration: float = 0.5
    preference: float = 5.0
    star_rating: float = 2.0
    oracle: float = 1.0

    def get(self, kind: str) -> float:
        return float(getattr(self, kind))


def _rate(description: str) -> ParameterDescriptor:
    return ParameterDescriptor(
        description=description,
        additional_constraints="messages per second >= 0",
        floating_point_range=[FloatingPointRange(from_value=0.0, to_value=10000.0)],
    )


#: Parameter name -> (default, descriptor, type name).
PARAMETERS: dict[str, tuple[Any, ParameterDescriptor, str]] = {
    "mdp": (
        "gridworld:8",
        ParameterDescriptor(
            description="World model, as the learner's 'mdp' parameter", read_only=True
        ),
        "string",
    ),
    "seed": (
        0,
        ParameterDescriptor(
            description="Seed of the hidden true reward and of the sampling", read_only=True
        ),
        "integer",
    ),
    "demonstration_rate": (0.5, _rate("Demonstrations per second"), "double"),
    "preference_rate": (5.0, _rate("Preferences per second"), "double"),
    "star_rating_rate": (2.0, _rate("Star ratings per second"), "double"),
    "oracle_rate": (1.0, _rate("Oracle values per second"), "double"),
    "contradiction_fraction": (
        0.0,
        ParameterDescriptor(
            description="Fraction of deliberately wrong answers",
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)],
        ),
        "double",
    ),
    "segment_length": (
        0,
        ParameterDescriptor(
            description="Length of rated/compared/valued segments; 0 = the MDP horizon",
            read_only=True,
            integer_range=[IntegerRange(from_value=0, to_value=100000, step=1)],
        ),
        "integer",
    ),
    "max_stars": (
        10,
        ParameterDescriptor(
            description="Highest star rating (must not exceed the learner's)",
            read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=1000, step=1)],
        ),
        "integer",
    ),
    "source": (
        "",
        ParameterDescriptor(
            description="Station name written into each message; '' = node name",
            read_only=True,
        ),
        "string",
    ),
    "signing_key": (
        "",
        ParameterDescriptor(
            description="Ed25519 private key file (STATION.key from 'python -m feedback_irl_ros "
            "keygen') to sign every message with; '' = unsigned. Its station is the source.",
            read_only=True,
        ),
        "string",
    ),
    "max_messages": (
        0,
        ParameterDescriptor(
            description="Stop publishing after this many messages in total; 0 = never",
            integer_range=[IntegerRange(from_value=0, to_value=2**31 - 1, step=1)],
        ),
        "integer",
    ),
    "answer_suggestions": (
        False,
        ParameterDescriptor(
            description="Answer the learner's query_suggestions (each query once, with "
            "contradiction_fraction wrong answers) instead of inventing preferences and ratings; "
            "preference_rate and star_rating_rate then bound the answers per second"
        ),
        "bool",
    ),
    "wait_for_learner": (
        True,
        ParameterDescriptor(
            description="Publish only once every feedback topic has a subscriber (no message lost at start)"
        ),
        "bool",
    ),
}
_RATE_KEYS = {f"{k}_rate": k for k in KINDS}


class OperatorSimNode(Node):
    """ROS 2 node around :class:`FeedbackGenerator` and :class:`PolicyEvaluator`."""

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        with reported_under(self):
            self._declare_parameters()
            self._build()

    def _declare_parameters(self) -> None:
        """Declare :data:`PARAMETERS`, doubles as doubles (:mod:`.parameters`); a bad start value is a StartupError."""
        doubles = {name for name, (_, _, kind) in PARAMETERS.items() if kind == "double"}
        self.add_pre_set_parameters_callback(coerce_doubles(doubles))
        self.add_on_set_parameters_callback(self._validate)
        given = parameter_overrides(self)
        values = {name: given.get(name, default) for name, (default, _, _) in PARAMETERS.items()}
        values = {k: as_double(v) if k in doubles else v for k, v in values.items()}
        checked = self._validate([Parameter(k, value=v) for k, v in values.items()])
        if not checked.successful:
            raise StartupError(f"invalid parameter {checked.reason}")
        for name, (_, descriptor, _) in PARAMETERS.items():
            try:
                self.declare_parameter(name, values[name], descriptor, ignore_override=True)
            except Exception as exc:  # a type or range rclpy refuses: its message names both
                raise StartupError(f"invalid parameter {name}: {exc.args[0]}") from None
        warning = unknown_parameters_warning(self, list(PARAMETERS))
        if warning is not None:
            self.get_logger().warn(warning)

    def _build(self) -> None:
        """The generator, the evaluator, the publishers, the policy subscription and the timer."""
        p = self._param
        self.mdp = mdp_from_spec(str(p("mdp")))
        seed = int(p("seed"))
        self.theta = true_reward(self.mdp, seed)
        key = self._signing_key(str(p("signing_key")).strip())
        source = str(p("source")) or (key.station if key is not None else self.get_name())
        if key is not None and key.station != source:
            raise StartupError(
                f"invalid parameter source: {source!r}, but signing_key is station "
                f"{key.station!r}'s key (leave source empty to use the key's station)"
            )
        self.generator = FeedbackGenerator(
            self.mdp,
            self.theta,
            np.random.default_rng([seed, 1]),
            source=source,
            max_stars=int(p("max_stars")),
            segment_length=int(p("segment_length")) or None,
            contradiction_fraction=float(p("contradiction_fraction")),
            key=key,
        )
        self.evaluator = PolicyEvaluator(self.mdp, self.theta)
        self._rates = _Rates(**{kind: float(p(key)) for key, kind in _RATE_KEYS.items()})
        self._tokens = {k: 0.0 for k in KINDS}
        self._total = 0
        self._policies = 0
        self._last_error: float | None = None
        self._ready_logged = False
        self._group = MutuallyExclusiveCallbackGroup()
        self._pubs = {
            k: self.create_publisher(String, t, FEEDBACK_QOS) for k, t in TOPIC_FOR_KIND.items()
        }
        self._eval_pub = self.create_publisher(String, EVALUATION_TOPIC, EVENT_QOS)
        self.create_subscription(
            Float64MultiArray,
            "policy",
            self._on_policy,
            LATCHED_QOS,
            callback_group=self._group,
        )
        self._queries: list[dict] = []  # the latest suggestions not answered yet
        self._answered_ids: set[str] = set()
        self.answered = 0
        self.create_subscription(
            String,
            "query_suggestions",
            self._on_suggestions,
            LATCHED_QOS,
            callback_group=self._group,
        )
        self._last_tick = time.monotonic()
        self.create_timer(_TICK, self._on_tick, callback_group=self._group)
        self.add_post_set_parameters_callback(self._apply)
        self.get_logger().info(
            f"operator '{source}' on {p('mdp')} (seed {seed}): rates/s "
            + ", ".join(f"{k}={self._rates.get(k):g}" for k in KINDS)
            + f", contradiction_fraction={float(p('contradiction_fraction')):g}"
            + (f"; signing with {p('signing_key')}" if key is not None else "; unsigned")
        )

    def _signing_key(self, path: str) -> StationKey | None:
        """The ``signing_key`` parameter's key, or None; a bad file is a :class:`StartupError`."""
        if not path:
            return None
        try:
            key = StationKey.load(path)
        except SigningError as exc:
            raise StartupError(f"invalid parameter signing_key: {exc}") from None
        warning = key_file_warning(path)
        if warning is not None:
            self.get_logger().warn(warning)
        return key

    def _param(self, name: str) -> Any:
        return self.get_parameter(name).value

    def _validate(self, params: list) -> Any:
        for prm in params:
            spec = PARAMETERS.get(prm.name)
            if spec is None or spec[2] != "double":
                continue
            value = prm.value
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
            ):
                return SetParametersResult(
                    successful=False, reason=f"{prm.name}: must be a number, got {value!r}"
                )
            rng = spec[1].floating_point_range[0]
            if not rng.from_value <= value <= rng.to_value:
                return SetParametersResult(
                    successful=False,
                    reason=(
                        f"{prm.name}: must be in [{rng.from_value:g}, {rng.to_value:g}], got {value!r}"
                    ),
                )
        return SetParametersResult(successful=True)

    def _apply(self, params: list) -> None:
        for prm in params:
            if prm.name in _RATE_KEYS:
                setattr(self._rates, _RATE_KEYS[prm.name], float(prm.value))
            elif prm.name == "contradiction_fraction":
                self.generator.contradiction_fraction = float(prm.value)

    # -- publishing
    def _ready(self) -> bool:
        if not self._param("wait_for_learner"):
            return True
        ready = all(pub.get_subscription_count() > 0 for pub in self._pubs.values())
        if ready and not self._ready_logged:
            self._ready_logged = True
            self.get_logger().info("learner found: publishing feedback")
        return ready

    def _on_tick(self) -> None:
        now = time.monotonic()
        dt, self._last_tick = now - self._last_tick, now
        if not self._ready():
            return
        limit = int(self._param("max_messages"))
        try:
            for kind in KINDS:
                self._tokens[kind] = min(self._tokens[kind] + self._rates.get(kind) * dt, 1000.0)
                n = int(self._tokens[kind])
                if limit:
                    n = min(n, limit - self._total)
                if n <= 0:
                    continue
                if self._param("answer_suggestions") and kind in ("preference", "star_rating"):
                    n = self._answer_queries(kind, n)
                    self._tokens[kind] -= n
                    self._total += n
                    continue
                self._tokens[kind] -= n
                for text in self.generator.make(kind, n):
                    self._pubs[kind].publish(String(data=text))
                self._total += n
        except Exception as exc:
            self.get_logger().error(
                f"generating feedback failed: {type(exc).__name__}: {exc}",
                throttle_duration_sec=5.0,
            )

    def _on_suggestions(self, msg: String) -> None:
        try:
            doc = json.loads(msg.data)
            queries = [q for q in doc["queries"] if q["id"] not in self._answered_ids]
        except (ValueError, KeyError, TypeError) as exc:
            self.get_logger().warn(
                f"cannot read query_suggestions: {exc}", throttle_duration_sec=10.0
            )
            return
        self._queries = queries

    def _answer_queries(self, kind: str, n: int) -> int:
        """Answer up to ``n`` pending queries of ``kind``, best first; returns how many."""
        done = 0
        for query in [q for q in self._queries if q.get("kind") == kind][:n]:
            self._queries.remove(query)
            self._answered_ids.add(query["id"])
            try:
                answer_kind, text = self.generator.answer(query)
            except (ValueError, KeyError) as exc:
                self.get_logger().warn(f"cannot answer a query: {exc}", throttle_duration_sec=10.0)
                continue
            self._pubs[answer_kind].publish(String(data=text))
            self.answered += 1
            done += 1
        return done

    def _on_policy(self, msg: Any) -> None:
        try:
            policy, labels = multiarray_to_array(msg)
            result = self.evaluator.error(policy)
        except (MultiArrayLayoutError, ValueError) as exc:
            self.get_logger().warn(
                f"cannot evaluate the received policy: {exc}", throttle_duration_sec=10.0
            )
            return
        self._policies += 1
        self._last_error = result["error"]
        report = {
            "stamp": time.time(),
            **result,
            "policies_received": self._policies,
            "sent": dict(self.generator.sent),
            "sent_total": sum(self.generator.sent.values()),
            "contradictory": self.generator.contradictory,
            "answered_queries": self.answered,
        }
        self._eval_pub.publish(String(data=json.dumps(report)))
        self.get_logger().info(
            f"misprediction error {result['error']:.4f} after "
            f"{report['sent_total']} messages sent",
            throttle_duration_sec=5.0,
        )


def _teardown(node: OperatorSimNode | None, executor: SingleThreadedExecutor | None) -> None:
    if executor is not None:
        executor.shutdown(timeout_sec=2.0)
    if node is not None:
        node.destroy_node()


def main(argv: list[str] | None = None, stop: StopSignals | None = None) -> int:
    """Run the operator simulator until SIGINT/SIGTERM; returns the exit status (2: cannot start)."""
    usage = (
        "usage: operator_sim [-h] [--ros-args -p seed:=0 -p preference_rate:=5.0 ...]\n\n"
        "Simulated operator station publishing feedback from a hidden true reward; see docs/ros_interface.md."
    )
    return run_node(
        "operator_sim",
        list(sys.argv[1:] if argv is None else argv),
        usage,
        SingleThreadedExecutor,
        OperatorSimNode,
        _teardown,
        stop,
    )


if __name__ == "__main__":
    sys.exit(main())
