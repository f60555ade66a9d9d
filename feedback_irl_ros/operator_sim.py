"""A simulated operator station: feedback from a hidden true reward, and an evaluation of the learner.

The station holds a true reward ``theta*`` on the same MDP as the learner
(drawn from the ``seed`` parameter: uniform in ``[0, 100]`` per feature, as in
the paper) and publishes, at configurable rates, the four feedback kinds as
JSON ``std_msgs/String`` messages on the learner's topics:

demonstration
    A full-horizon trajectory of the true max-ent policy (states and actions).
preference
    Two uniform-policy segments, the one with the higher true return preferred.
star_rating
    A uniform-policy segment rated ``1..max_stars`` by its true return, with
    rating boundaries fixed at start-up from the return quantiles of 2,000
    sampled segments (so ratings are about equally frequent).
oracle
    A uniform-policy segment with its true return.

A fraction ``contradiction_fraction`` of the answers is deliberately wrong
(preference reversed, a random other star rating, a random return, a
uniform-policy "demonstration").  Every message has a unique ``id``
(``<source>-<run token>-<kind>-<n>``), the ``source`` and a ``stamp``.

It subscribes to the learner's latched ``policy`` and reports the
misprediction error of that policy against the true one (see
:mod:`feedback_irl_ros.core.metrics`) in the log and as JSON on
``operator_sim/evaluation``.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .core.feedback import KINDS, segment_feature_counts
from .core.gridworld import random_state_reward
from .core.maxent import policy_for_reward
from .core.mdp import MDP
from .core.metrics import misprediction_probability
from .core.sampling import Trajectory, sample_trajectories, uniform_policy
from .io.messages import TOPIC_FOR_KIND, encode_message
from .learner.startup import mdp_from_spec
from .nodes.run import StartupError, run_node

__all__ = ["NODE_NAME", "FeedbackGenerator", "PolicyEvaluator", "main", "true_reward"]

#: Default node name.
NODE_NAME = "operator_sim"
#: Relative name of the evaluation topic.
EVALUATION_TOPIC = "operator_sim/evaluation"
_TICK = 0.05


def true_reward(mdp: MDP, seed: int) -> np.ndarray:
    """The hidden reward of a simulated operator with this ``seed``: ``U[0, 100]`` per feature."""
    return random_state_reward(mdp.n_features, np.random.default_rng([int(seed), 0x5EED]))


# ----------------------------------------------------------------------------- feedback (no ROS)
class FeedbackGenerator:
    """Makes feedback messages (JSON text) from a hidden true reward.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
        The true reward weights.
    rng : numpy Generator
    source : str
        Written into every message, and the first part of every id.
    max_stars : int
    segment_length : int, optional
        Length of the rated / compared / valued segments (default: the horizon).
    contradiction_fraction : float
        Probability that an answer is wrong on purpose.
    """

    def __init__(
        self,
        mdp: MDP,
        theta: np.ndarray,
        rng: np.random.Generator,
        *,
        source: str = "operator_sim",
        max_stars: int = 10,
        segment_length: int | None = None,
        contradiction_fraction: float = 0.0,
    ) -> None:
        self.mdp = mdp
        self.theta = np.asarray(theta, dtype=np.float64)
        self.rng = rng
        self.source = source
        self.max_stars = int(max_stars)
        self.segment_length = int(segment_length or mdp.horizon)
        self.contradiction_fraction = float(contradiction_fraction)
        self.run_token = os.urandom(4).hex()
        self.sent = {k: 0 for k in KINDS}
        self.contradictory = 0
        self._uniform = uniform_policy(mdp)
        self._expert = policy_for_reward(mdp, self.theta)
        sample = self._segments(2000)
        returns = np.array([self._return(t) for t in sample])
        self._return_range = (float(returns.min()), float(returns.max()))
        self._edges = np.quantile(returns, np.linspace(0.0, 1.0, self.max_stars + 1)[1:-1])

    # -- helpers
    def _segments(
        self, n: int, policy: np.ndarray | None = None, length: int | None = None
    ) -> list:
        return sample_trajectories(
            self.mdp,
            self._uniform if policy is None else policy,
            n,
            self.rng,
            length or self.segment_length,
        )

    def _return(self, traj: Trajectory) -> float:
        return segment_feature_counts(self.mdp, traj.states, traj.actions).dot(self.theta)

    def _contradict(self) -> bool:
        wrong = self.contradiction_fraction > 0 and self.rng.random() < self.contradiction_fraction
        self.contradictory += int(wrong)
        return wrong

    def _meta(self, kind: str) -> dict[str, Any]:
        self.sent[kind] += 1
        return {
            "id": f"{self.source}-{self.run_token}-{kind}-{self.sent[kind]}",
            "source": self.source,
            "stamp": time.time(),
        }

    @staticmethod
    def _segment(traj: Trajectory) -> dict[str, list[int]]:
        return {"states": traj.states.tolist(), "actions": traj.actions.tolist()}

    # -- the four kinds
    def demonstrations(self, n: int) -> list[str]:
        """``n`` full-horizon expert trajectories (a contradictory one comes from the uniform policy)."""
        out = []
        for _ in range(n):
            policy = self._uniform if self._contradict() else self._expert
            traj = self._segments(1, policy, self.mdp.horizon)[0]
            body = {"trajectory": self._segment(traj), **self._meta("demonstration")}
            out.append(encode_message("demonstration", body))
        return out

    def preferences(self, n: int) -> list[str]:
        """``n`` pairs ordered by true return (reversed when contradictory)."""
        out = []
        trajs = self._segments(2 * n)
        for i in range(n):
            a, b = trajs[2 * i], trajs[2 * i + 1]
            if self._return(a) < self._return(b):
                a, b = b, a
            if self._contradict():
                a, b = b, a
            out.append(
                encode_message(
                    "preference",
                    {
                        "preferred": self._segment(a),
                        "rejected": self._segment(b),
                        **self._meta("preference"),
                    },
                )
            )
        return out

    def star_ratings(self, n: int) -> list[str]:
        """``n`` segments rated by true return (a random other rating when contradictory)."""
        out = []
        for traj in self._segments(n):
            stars = int(1 + np.searchsorted(self._edges, self._return(traj), side="right"))
            if self._contradict() and self.max_stars > 1:
                others = [k for k in range(1, self.max_stars + 1) if k != stars]
                stars = int(self.rng.choice(others))
            out.append(
                encode_message(
                    "star_rating",
                    {"segment": self._segment(traj), "stars": stars, **self._meta("star_rating")},
                )
            )
        return out

    def oracle(self, n: int) -> list[str]:
        """``n`` segments with their true return (a random return when contradictory)."""
        out = []
        for traj in self._segments(n):
            value = self._return(traj)
            if self._contradict():
                value = float(self.rng.uniform(*self._return_range))
            out.append(
                encode_message(
                    "oracle",
                    {"segment": self._segment(traj), "reward": value, **self._meta("oracle")},
                )
            )
        return out

    def make(self, kind: str, n: int) -> list[str]:
        """``n`` messages of ``kind``."""
        return {
            "demonstration": self.demonstrations,
            "preference": self.preferences,
            "star_rating": self.star_ratings,
            "oracle": self.oracle,
        }[kind](n)


class PolicyEvaluator:
    """Misprediction error of received policies against the true reward's policy.

    Parameters
    ----------
    mdp : MDP
    theta : (K,) ndarray
        The true reward weights.
    """

    def __init__(self, mdp: MDP, theta: np.ndarray) -> None:
        self.mdp = mdp
        self.true_policy = policy_for_reward(mdp, theta)
        self.baseline = misprediction_probability(mdp, self.true_policy, self.true_policy)
        self.shape = (mdp.horizon, mdp.n_states, mdp.n_actions)

    def error(self, policy: np.ndarray) -> dict[str, float]:
        """``{"error", "misprediction", "true_misprediction"}`` for a ``(T, S, A)`` policy.

        Raises
        ------
        ValueError
            Wrong shape or non-finite values.
        """
        policy = np.asarray(policy, dtype=np.float64)
        if policy.shape != self.shape:
            raise ValueError(f"policy of shape {policy.shape}, expected (T, S, A) = {self.shape}")
        if not np.all(np.isfinite(policy)):
            raise ValueError("policy has non-finite entries")
        m = misprediction_probability(self.mdp, policy, self.true_policy)
        return {
            "error": m - self.baseline,
            "misprediction": m,
            "true_misprediction": self.baseline,
        }


@dataclass
class _Rates:
    """Messages per second of each kind."""

    demonstration: float = 0.5
    preference: float = 5.0
    star_rating: float = 2.0
    oracle: float = 1.0

    def get(self, kind: str) -> float:
        return float(getattr(self, kind))


# ----------------------------------------------------------------------------- the node
def _make_node_class() -> type:
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        SetParametersResult,
    )
    from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
    from rclpy.node import Node
    from std_msgs.msg import Float64MultiArray, String

    from .nodes.ros_conversions import (
        EVENT_QOS,
        FEEDBACK_QOS,
        LATCHED_QOS,
        MultiArrayLayoutError,
        multiarray_to_array,
    )

    def rate(description: str) -> ParameterDescriptor:
        return ParameterDescriptor(
            description=description,
            additional_constraints="messages per second >= 0",
            floating_point_range=[FloatingPointRange(from_value=0.0, to_value=10000.0)],
            dynamic_typing=True,
        )

    specs: dict[str, tuple[Any, ParameterDescriptor, str]] = {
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
        "demonstration_rate": (0.5, rate("Demonstrations per second"), "double"),
        "preference_rate": (5.0, rate("Preferences per second"), "double"),
        "star_rating_rate": (2.0, rate("Star ratings per second"), "double"),
        "oracle_rate": (1.0, rate("Oracle values per second"), "double"),
        "contradiction_fraction": (
            0.0,
            ParameterDescriptor(
                description="Fraction of deliberately wrong answers",
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1.0)],
                dynamic_typing=True,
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
        "max_messages": (
            0,
            ParameterDescriptor(
                description="Stop publishing after this many messages in total; 0 = never",
                integer_range=[IntegerRange(from_value=0, to_value=2**31 - 1, step=1)],
            ),
            "integer",
        ),
        "wait_for_learner": (
            True,
            ParameterDescriptor(
                description="Publish only once every feedback topic has a subscriber (no message lost at start)"
            ),
            "bool",
        ),
    }
    rate_keys = {f"{k}_rate": k for k in KINDS}

    class OperatorSimNode(Node):
        """ROS 2 node around :class:`FeedbackGenerator` and :class:`PolicyEvaluator`."""

        def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
            super().__init__(node_name, **kwargs)
            self.add_on_set_parameters_callback(self._validate)
            try:
                for name, (default, descriptor, _) in specs.items():
                    self.declare_parameter(name, default, descriptor)
            except Exception as exc:
                raise StartupError(f"invalid parameter: {exc}") from None
            p = self._param
            self.mdp = mdp_from_spec(str(p("mdp")))
            seed = int(p("seed"))
            self.theta = true_reward(self.mdp, seed)
            source = str(p("source")) or self.get_name()
            self.generator = FeedbackGenerator(
                self.mdp,
                self.theta,
                np.random.default_rng([seed, 1]),
                source=source,
                max_stars=int(p("max_stars")),
                segment_length=int(p("segment_length")) or None,
                contradiction_fraction=float(p("contradiction_fraction")),
            )
            self.evaluator = PolicyEvaluator(self.mdp, self.theta)
            self._rates = _Rates(**{kind: float(p(key)) for key, kind in rate_keys.items()})
            self._tokens = {k: 0.0 for k in KINDS}
            self._total = 0
            self._policies = 0
            self._last_error: float | None = None
            self._ready_logged = False
            self._group = MutuallyExclusiveCallbackGroup()
            self._pubs = {
                k: self.create_publisher(String, t, FEEDBACK_QOS)
                for k, t in TOPIC_FOR_KIND.items()
            }
            self._eval_pub = self.create_publisher(String, EVALUATION_TOPIC, EVENT_QOS)
            self.create_subscription(
                Float64MultiArray,
                "policy",
                self._on_policy,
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
            )

        def _param(self, name: str) -> Any:
            return self.get_parameter(name).value

        def _validate(self, params: list) -> Any:
            for prm in params:
                spec = specs.get(prm.name)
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
                if prm.name in rate_keys:
                    setattr(self._rates, rate_keys[prm.name], float(prm.value))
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
                    self._tokens[kind] = min(
                        self._tokens[kind] + self._rates.get(kind) * dt, 1000.0
                    )
                    n = int(self._tokens[kind])
                    if limit:
                        n = min(n, limit - self._total)
                    if n <= 0:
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
            }
            self._eval_pub.publish(String(data=json.dumps(report)))
            self.get_logger().info(
                f"misprediction error {result['error']:.4f} after "
                f"{report['sent_total']} messages sent",
                throttle_duration_sec=5.0,
            )

    return OperatorSimNode


_NODE_CLASS: type | None = None


def node_class() -> type:
    """The ``OperatorSimNode`` class (defined on first use, so the generator imports without rclpy)."""
    global _NODE_CLASS
    if _NODE_CLASS is None:
        _NODE_CLASS = _make_node_class()
    return _NODE_CLASS


def main(argv: list[str] | None = None) -> int:
    """Run the operator simulator until SIGINT/SIGTERM; returns the exit status (2: cannot start)."""
    from rclpy.executors import SingleThreadedExecutor

    def teardown(node: Any, executor: Any) -> None:
        if executor is not None:
            executor.shutdown(timeout_sec=2.0)
        if node is not None:
            node.destroy_node()

    usage = (
        "usage: operator_sim [-h] [--ros-args -p seed:=0 -p preference_rate:=5.0 ...]\n\n"
        "Simulated operator station publishing feedback from a hidden true reward; see README.md."
    )
    return run_node(
        "operator_sim",
        list(sys.argv[1:] if argv is None else argv),
        usage,
        SingleThreadedExecutor,
        lambda: node_class()(),
        teardown,
    )


if __name__ == "__main__":
    sys.exit(main())
