"""DDS isolation and fixtures of the tests that need rclpy or DDS (everything under ``test/ros``).

Environment (set once per test session, before anything imports rclpy; the tests
outside ``test/ros`` never see it, and need none of it):

* ``ROS_DOMAIN_ID``: ``FEEDBACK_IRL_TEST_DOMAIN_ID`` if set, else drawn at random
  in 100..200 per session, so parallel sessions of other engineers on the same
  machine do not see our nodes; plus the worker's number under pytest-xdist
  (``-n 2``: ``gw0`` and ``gw1`` in two adjacent domains);
* ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``: discovery never leaves the host;
* ``ROS_PYTHON_CHECK_FIELDS=1``: rclpy type-checks every assigned message field;
* ``RMW_IMPLEMENTATION=rmw_fastrtps_cpp``.

:class:`NodeProcess` starts ``python -m <module> ...`` in its own session with
a log file, and stops it in order: SIGINT, then SIGTERM, then SIGKILL, each
with a deadline, so teardown never depends on one signal being honoured.
:class:`RosClient` is the test's own rclpy participant (own context, executor
spun in a background thread) with deadline-bounded helpers.  Test modules here
import these helpers with ``from conftest import ...`` (this conftest, being the
innermost one loaded when they are collected).
"""

from __future__ import annotations

import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import pytest

#: The repository root (the node processes run there, with it on PYTHONPATH).
REPO = Path(__file__).resolve().parents[2]

# one domain per pytest-xdist worker (gw0, gw1, ...) beside the session's own
_WORKER = int(os.environ.get("PYTEST_XDIST_WORKER", "gw0").removeprefix("gw") or 0)
_DOMAIN_ID = str(
    int(os.environ.get("FEEDBACK_IRL_TEST_DOMAIN_ID") or random.SystemRandom().randint(100, 200))
    + _WORKER
)
os.environ["ROS_DOMAIN_ID"] = _DOMAIN_ID
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ["ROS_PYTHON_CHECK_FIELDS"] = "1"
os.environ["RMW_IMPLEMENTATION"] = "rmw_fastrtps_cpp"
os.environ.pop("ROS_LOCALHOST_ONLY", None)
os.environ.pop("ROS_STATIC_PEERS", None)


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Mark every test of this folder ``ros``: they need rclpy and DDS (``-m "not ros"`` leaves them out)."""
    here = Path(__file__).parent
    for item in items:
        if here in item.path.parents:
            item.add_marker(pytest.mark.ros)


def ros_env(**extra: str) -> dict[str, str]:
    """Environment for a child process: this session's domain and the repo on ``PYTHONPATH``."""
    env = dict(os.environ)
    paths = [str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(paths))
    env["PYTHONUNBUFFERED"] = "1"
    env["PYTHONFAULTHANDLER"] = (
        "1"  # a crash in a node process leaves every thread's traceback in its log
    )
    env["RCUTILS_COLORIZED_OUTPUT"] = "0"
    env.update(extra)
    return env


def wait_until(
    predicate: Callable[[], Any],
    timeout: float,
    interval: float = 0.05,
    message: str = "condition",
) -> Any:
    """Poll ``predicate`` until it returns a truthy value; fail the test after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {message}")
        time.sleep(interval)


# ----------------------------------------------------------------------------- processes
class NodeProcess:
    """A Python module run as a child process with a log file and an ordered, bounded teardown.

    Parameters
    ----------
    args : sequence of str
        Arguments after ``python`` (e.g. ``["-m", "feedback_irl_ros.nodes.learner_node", "--ros-args", ...]``).
    log_path : Path
        stdout and stderr go here (never a pipe that could fill up and block the child).
    env : dict, optional
        Default :func:`ros_env`.
    """

    def __init__(
        self, args: Sequence[str], log_path: Path, env: dict[str, str] | None = None
    ) -> None:
        self.args = list(args)
        self.log_path = Path(log_path)
        self._log = open(self.log_path, "ab")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            [sys.executable, *self.args],
            env=env or ros_env(),
            cwd=str(REPO),
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def returncode(self) -> int | None:
        return self.proc.poll()

    def output(self) -> str:
        """Everything the process wrote so far."""
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding="utf-8", errors="replace")

    def wait(self, timeout: float) -> int | None:
        """Wait for the process to exit; its return code, or None on timeout."""
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def kill9(self) -> None:
        """``kill -9`` (a crash, for the durability tests)."""
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)

    def stop(self, sigint_timeout: float = 8.0, sigterm_timeout: float = 4.0) -> tuple[int, str]:
        """SIGINT, then SIGTERM, then SIGKILL; ``(returncode, how)``, how in {exited, sigint, sigterm, sigkill}."""
        how = "exited"
        if self.proc.poll() is None:
            for sig, timeout, name in (
                (signal.SIGINT, sigint_timeout, "sigint"),
                (signal.SIGTERM, sigterm_timeout, "sigterm"),
            ):
                try:
                    os.kill(self.proc.pid, sig)
                except ProcessLookupError:
                    break
                if self.wait(timeout) is not None:
                    how = name
                    break
            else:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
                how = "sigkill"
        self._log.close()
        return self.proc.returncode, how


def node_args(node: str, namespace: str, **params: Any) -> list[str]:
    """``-m feedback_irl_ros.nodes.<node> --ros-args -r __ns:=<ns> -p k:=v ...``."""
    args = ["-m", f"feedback_irl_ros.nodes.{node}", "--ros-args", "-r", f"__ns:={namespace}"]
    for key, value in params.items():
        args += ["-p", f"{key}:={_param_text(value)}"]
    return args


def learner_args(namespace: str, **params: Any) -> list[str]:
    """:func:`node_args` of the learner, without a store unless ``store_path`` says otherwise."""
    params.setdefault("store_path", "none")
    return node_args("learner_node", namespace, **params)


def _param_text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


#: A feedback sender run as its own process (another "operator station"):
#: argv = jsonl file of {"topic", "data"}, namespace, node name, discovery timeout.
SENDER_SOURCE = r"""
import json, sys, time
import rclpy
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import String
from feedback_irl_ros.nodes.ros_conversions import FEEDBACK_QOS
path, namespace, name, wait_s = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
items = [json.loads(line) for line in open(path, encoding="utf-8")]
rclpy.init()
node = Node(name, namespace=namespace)
pubs = {t: node.create_publisher(String, t, FEEDBACK_QOS) for t in sorted({i["topic"] for i in items})}
deadline = time.monotonic() + wait_s
while any(p.get_subscription_count() == 0 for p in pubs.values()):
    if time.monotonic() > deadline:
        print("NO SUBSCRIBER", flush=True)
        sys.exit(3)
    time.sleep(0.02)
time.sleep(0.2)
print("READY", flush=True)
t0 = time.perf_counter()
for item in items:
    pubs[item["topic"]].publish(String(data=item["data"]))
print("SENT %d in %.3f s" % (len(items), time.perf_counter() - t0), flush=True)
ok = all(p.wait_for_all_acked(Duration(seconds=60)) for p in pubs.values())
print("ACKED" if ok else "NOT ACKED", flush=True)
node.destroy_node()
rclpy.try_shutdown()
sys.exit(0 if ok else 4)
"""


def start_sender(
    tmp_path: Path,
    name: str,
    namespace: str,
    items: Iterable[tuple[str, str]],
    wait_s: float = 20.0,
) -> NodeProcess:
    """Start a sender process publishing ``(relative topic, JSON text)`` pairs in order."""
    path = tmp_path / f"{name}.jsonl"
    with open(path, "w", encoding="utf-8") as fh:
        for topic, data in items:
            fh.write(json.dumps({"topic": topic, "data": data}) + "\n")
    return NodeProcess(
        ["-c", SENDER_SOURCE, str(path), namespace, name, str(wait_s)], tmp_path / f"{name}.log"
    )


# ----------------------------------------------------------------------------- in-process client
class Collector:
    """Messages received on one subscription, with a condition to wait on."""

    def __init__(self) -> None:
        self.messages: list[Any] = []
        self._cond = threading.Condition()

    def __call__(self, msg: Any) -> None:
        with self._cond:
            self.messages.append(msg)
            self._cond.notify_all()

    def wait_for(
        self, predicate: Callable[[list], Any], timeout: float, what: str = "messages"
    ) -> Any:
        """Wait until ``predicate(messages)`` is truthy (returns it); fail after ``timeout``."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                value = predicate(self.messages)
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    last = self.messages[-1] if self.messages else None
                    pytest.fail(
                        f"timed out after {timeout:.0f} s waiting for {what}; "
                        f"{len(self.messages)} received, last: {str(last)[:600]}"
                    )
                self._cond.wait(timeout=min(left, 0.2))

    def latest(self) -> Any:
        with self._cond:
            return self.messages[-1] if self.messages else None


class RosClient:
    """The test process's own ROS participant (own context; executor spun in a background thread)."""

    def __init__(self) -> None:
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.signals import SignalHandlerOptions

        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(f"test_client_{os.getpid()}", context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._spin, name="ros-client", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:
                time.sleep(0.01)

    def subscribe(self, msg_type: type, topic: str, qos: Any) -> Collector:
        collector = Collector()
        with self._lock:
            self.node.create_subscription(msg_type, topic, collector, qos)
        return collector

    def publisher(self, msg_type: type, topic: str, qos: Any) -> Any:
        with self._lock:
            return self.node.create_publisher(msg_type, topic, qos)

    def wait_for_subscribers(self, publisher: Any, timeout: float = 20.0) -> None:
        wait_until(
            lambda: publisher.get_subscription_count() > 0,
            timeout,
            message=f"a subscriber on {publisher.topic_name}",
        )

    def call(self, srv_type: type, name: str, request: Any, timeout: float = 30.0) -> Any:
        """Call a service and wait for the response (bounded)."""
        with self._lock:
            client = self.node.create_client(srv_type, name)
        try:
            wait_until(client.service_is_ready, timeout, message=f"service {name}")
            future = client.call_async(request)
            done = threading.Event()
            future.add_done_callback(lambda _f: done.set())
            if not done.wait(timeout):
                pytest.fail(f"service {name} did not answer within {timeout:.0f} s")
            return future.result()
        finally:
            with self._lock:
                self.node.destroy_client(client)

    def set_parameters(self, node_name: str, params: list, timeout: float = 20.0) -> list:
        """Set parameters of a remote node through its ``set_parameters`` service; the SetParametersResults."""
        from rcl_interfaces.srv import SetParameters

        request = SetParameters.Request()
        request.parameters = [p.to_parameter_msg() for p in params]
        return list(
            self.call(SetParameters, f"{node_name}/set_parameters", request, timeout).results
        )

    def get_parameters(self, node_name: str, names: list[str], timeout: float = 20.0) -> list:
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        request = GetParameters.Request()
        request.names = names
        values = self.call(GetParameters, f"{node_name}/get_parameters", request, timeout).values
        return [parameter_value_to_python(v) for v in values]

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture(scope="session")
def ros_client() -> Iterable[RosClient]:
    client = RosClient()
    yield client
    client.close()


class Learner:
    """A learner node process under test plus the client-side view of its outputs."""

    def __init__(self, client: RosClient, namespace: str, proc: NodeProcess) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from std_msgs.msg import Float64MultiArray, String

        from feedback_irl_ros.nodes.ros_conversions import DIAGNOSTICS_QOS, EVENT_QOS, LATCHED_QOS

        self.client = client
        self.ns = namespace
        self.name = f"{namespace}/feedback_irl"
        self.proc = proc
        self.status = client.subscribe(String, f"{namespace}/learner_status", LATCHED_QOS)
        self.weights = client.subscribe(
            Float64MultiArray, f"{namespace}/reward_weights", LATCHED_QOS
        )
        self.policy = client.subscribe(Float64MultiArray, f"{namespace}/policy", LATCHED_QOS)
        self.rejected = client.subscribe(String, f"{namespace}/feedback/rejected", EVENT_QOS)
        self.diagnostics = client.subscribe(DiagnosticArray, "/diagnostics", DIAGNOSTICS_QOS)

    def wait_status(
        self, predicate: Callable[[dict], Any], timeout: float = 30.0, what: str = "status"
    ) -> dict:
        """The first (latest-first) status report satisfying ``predicate``."""

        def check(msgs: list) -> Any:
            for msg in reversed(msgs[-5:]):
                st = json.loads(msg.data)
                if predicate(st):
                    return st
            return None

        try:
            return self.status.wait_for(check, timeout, what)
        except BaseException:
            sys.stderr.write(self.proc.output()[-4000:])
            raise

    def latest_status(self) -> dict:
        msg = self.status.latest()
        return json.loads(msg.data) if msg is not None else {}

    def converged_weights(self, n_items: int, timeout: float = 120.0) -> tuple[dict, Any]:
        """The status, and the weights, once a converged solve over all ``n_items`` is published."""
        import numpy as np

        status = self.wait_status(
            lambda st: (
                st["accepted"] == n_items
                and (st.get("last_solve") or {}).get("status") == "CONVERGED"
                and (st.get("last_solve") or {}).get("feedback_items") == n_items
                and st["published"].get("feedback_items") == n_items
            ),
            timeout,
            f"a converged solve of {n_items}",
        )
        count = status["published"]["count"]
        try:
            self.weights.wait_for(lambda msgs: len(msgs) >= count, 5, "every published weights")
        except pytest.fail.Exception:
            # the topic is latched with depth 1: a subscription that matched after some publications
            # receives only the latest of them, which the status says is the converged solve's
            self.weights.wait_for(lambda msgs: len(msgs) >= 1, 30, "the published weights")
        return status, np.asarray(self.weights.latest().data)

    def rejections(self) -> list[dict]:
        return [json.loads(m.data) for m in list(self.rejected.messages)]


@pytest.fixture
def start_learner(
    ros_client: RosClient, tmp_path: Path, request: pytest.FixtureRequest
) -> Iterable[Callable]:
    """Factory: ``start_learner(ns_suffix="", wait=True, **params) -> Learner``; stopped at teardown."""
    started: list[Learner] = []
    name = "".join(c if c.isalnum() else "_" for c in request.node.name)[:40]
    while "__" in name:  # "__" is not allowed in ROS names
        name = name.replace("__", "_")
    base = f"/t_{name.strip('_')}_{os.getpid() % 1000}"

    def start(suffix: str = "", wait: bool = True, **params: Any) -> Learner:
        ns = base + suffix
        proc = NodeProcess(
            learner_args(ns, **params), tmp_path / f"learner{suffix}_{len(started)}.log"
        )
        learner = Learner(ros_client, ns, proc)
        started.append(learner)
        if wait:
            learner.wait_status(lambda st: True, timeout=40.0, what="the learner's first status")
        return learner

    yield start
    for learner in started:
        learner.proc.stop()


@pytest.fixture
def rcl_context():
    """A private rclpy context (no signal handlers), for nodes built in the test's own process."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions

    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    yield ctx
    ctx.try_shutdown()
