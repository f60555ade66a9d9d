"""Play a bag's feedback topics into a running learner, like ``ros2 bag play``.

``python -m feedback_irl_ros replay BAG [--rate R] [--loop] [--topics T ...]``

Messages are published in log-time order with their recorded spacing divided
by ``--rate`` (``--rate 0`` publishes as fast as possible).  Publishers use the
learner's input QoS (reliable, volatile, deep queue) and, by default, wait until
a subscriber is matched so that nothing is sent into the void before discovery.
Only ``.../feedback/<kind>`` and ``.../feedback/forget`` topics are played unless
``--topics`` says otherwise; ``--namespace NS`` plays ``/feedback/x`` on
``NS/feedback/x`` (ROS remapping arguments after ``--ros-args`` work too).

A forget request that selects by received time (``since`` / ``until``) meant the
recording learner's clock, which a bag's log times are (a learner records each
message at its receive time).  The learner that hears the replay receives
everything later, so such a request is rewritten into the ids of the messages
played before it that it selects (:func:`replayed_forget`); if one of them has no
id, its time range is shifted by the replay's offset instead (exact only at
``--rate 1``, warned).

``--key STATION.key`` (repeatable) signs what is played
(:mod:`feedback_irl_ros.io.signing`): each message whose ``source`` is a key's
station is signed with that key (an earlier signature replaced, ``id`` and
``stamp`` kept), and so is a message without ``source`` when exactly one key is
given (it gets that station as its source).  Messages of other sources are
played as recorded, and counted.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..core.feedback import KINDS

__all__ = ["BagSigner", "Played", "feedback_topics", "main", "replayed_forget"]


class BagSigner:
    """Signs recorded feedback messages with the keys of their stations (see the module docstring).

    Parameters
    ----------
    keys : sequence of StationKey

    Attributes
    ----------
    signed, unchanged : int
        Messages signed, and messages played as recorded (no key for their source, or not
        a JSON object).
    """

    def __init__(self, keys: Sequence[Any]) -> None:
        self.keys = {key.station: key for key in keys}
        self.signed = 0
        self.unchanged = 0

    def __call__(self, topic: str, text: str) -> str:
        """The text to play for a message recorded on ``topic``."""
        from ..io.messages import MessageError, decode_json, encode_message

        kind = topic.rstrip("/").split("/")[-1]
        try:
            message = decode_json(text)
        except MessageError:
            message = None
        key = None
        if isinstance(message, dict) and kind in KINDS:
            source = message.get("source")
            if source is None and len(self.keys) == 1:
                key = next(iter(self.keys.values()))
            elif isinstance(source, str):
                key = self.keys.get(source)
        if key is None:
            self.unchanged += 1
            return text
        assert isinstance(message, dict)
        try:
            signed = encode_message(kind, key.sign(kind, message))
        except ValueError:  # SigningError: no canonical encoding; not a message encode can write
            self.unchanged += 1
            return text
        self.signed += 1
        return signed


def feedback_topics(topic_names: Sequence[str]) -> list[str]:
    """The bag topics that carry feedback (``.../feedback/<kind>``) and forget requests."""
    out = []
    for name in topic_names:
        parts = name.rstrip("/").split("/")
        if len(parts) >= 2 and parts[-2] == "feedback" and parts[-1] in (*KINDS, "forget"):
            out.append(name)
    return sorted(out)


class Played:
    """The ids, sources and log times of the feedback messages played so far (for forget requests)."""

    def __init__(self) -> None:
        self.ids: list[str | None] = []
        self.sources: list[str | None] = []
        self.stamps: list[int] = []

    def add(self, text: str, stamp: int) -> None:
        """Note one played feedback message (its JSON need not be valid)."""
        try:
            body = json.loads(text)
        except ValueError:
            body = None
        body = body if isinstance(body, dict) else {}
        item_id, source = body.get("id"), body.get("source")
        self.ids.append(item_id if isinstance(item_id, str) else None)
        self.sources.append(source if isinstance(source, str) else None)
        self.stamps.append(int(stamp))


def replayed_forget(text: str, played: Played, offset_ns: int) -> tuple[str, str | None]:
    """The forget request ``text`` as the replay sends it, and a warning (or None).

    A request with ``since`` / ``until`` becomes the ids of the played messages it selects by
    their log times (its ``source`` and ``ids`` still apply); if one of them has no id, its
    range is shifted by ``offset_ns`` (the replay's clock minus the bag's) instead.  Other
    requests, and ones that do not parse (the learner reports why), go as they are.
    """
    from ..io.forget import encode_forget, parse_forget
    from ..io.messages import MessageError
    from ..io.store import Selection

    try:
        request = parse_forget(text)
    except MessageError:
        return text, None
    sel = request.selection
    if sel.since is None and sel.until is None:
        return text, None
    hit = np.flatnonzero(sel.mask(played.ids, played.sources, np.asarray(played.stamps, np.int64)))
    ids = [played.ids[i] for i in hit.tolist()]
    if hit.size and all(i is not None for i in ids):
        selection = Selection(ids=tuple(dict.fromkeys(i for i in ids if i is not None)))
        return encode_forget(dataclasses.replace(request, selection=selection)), None
    shift = offset_ns / 1e9
    moved = Selection(
        sel.ids,
        sel.source,
        None if sel.since is None else max(sel.since + shift, 0.0),
        None if sel.until is None else max(sel.until + shift, 0.0),
    )
    warning = (
        "a forget request's time range was shifted onto the replay's clock: "
        f"{hit.size - sum(i is not None for i in ids)} of the messages it selects have no id"
        if hit.size
        else None
    )
    return encode_forget(dataclasses.replace(request, selection=moved)), warning


def _parse(argv: Sequence[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        prog="python -m feedback_irl_ros replay",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("bag", type=Path, help="rosbag2 directory or .mcap file")
    ap.add_argument(
        "--rate", type=float, default=1.0, help="playback rate factor; 0 = as fast as possible"
    )
    ap.add_argument("--loop", action="store_true", help="play again and again (until Ctrl-C)")
    ap.add_argument(
        "--topics", nargs="+", default=None, help="topics to play (default: the feedback topics)"
    )
    ap.add_argument(
        "--wait-for-subscribers",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="wait up to this long for a subscriber on every topic before playing (0: don't)",
    )
    ap.add_argument("--qos-depth", type=int, default=10000, help="publisher queue depth")
    ap.add_argument(
        "--namespace", default="", help="prefix for the recorded topic names (e.g. /robot1)"
    )
    ap.add_argument(
        "--key",
        action="append",
        default=[],
        type=Path,
        metavar="STATION.key",
        help="sign the messages of this key's station (repeatable; see above)",
    )
    args = ap.parse_args(list(argv))
    if args.rate < 0:
        ap.error("--rate: must be >= 0")
    return args


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point; ROS arguments after ``--ros-args`` go to rclpy."""
    import rclpy
    from rclpy.qos import DurabilityPolicy
    from rclpy.utilities import remove_ros_args
    from std_msgs.msg import String

    from ..io.bag import BagReader, deserialize_string
    from ..io.signing import SigningError, StationKey, key_file_warning
    from .ros_conversions import reliable_qos

    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parse(remove_ros_args(["replay"] + argv)[1:])
    try:
        signer = BagSigner([StationKey.load(path) for path in args.key]) if args.key else None
    except SigningError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in args.key:
        warning = key_file_warning(path)
        if warning:
            print(f"warning: {warning}", file=sys.stderr)
    reader = BagReader(args.bag)
    topics = args.topics if args.topics else feedback_topics(list(reader.topics))
    missing = [t for t in topics if t not in reader.topics]
    if missing:
        print(
            f"error: {args.bag}: no topic(s) {missing}; it has {sorted(reader.topics)}",
            file=sys.stderr,
        )
        return 2
    wrong = [t for t in topics if reader.topics[t].msgtype != "std_msgs/msg/String"]
    if wrong:
        print(
            f"error: only std_msgs/msg/String topics can be replayed, not {wrong}", file=sys.stderr
        )
        return 2
    if not topics:
        print(f"error: {args.bag}: no feedback topics", file=sys.stderr)
        return 2

    rclpy.init(args=["replay"] + argv)
    node = rclpy.create_node("feedback_replay")
    qos = reliable_qos(args.qos_depth, DurabilityPolicy.VOLATILE)
    prefix = "/" + args.namespace.strip("/") if args.namespace.strip("/") else ""
    publishers = {
        t: node.create_publisher(String, prefix + "/" + t.lstrip("/"), qos) for t in topics
    }
    sent = 0
    try:
        deadline = time.monotonic() + args.wait_for_subscribers
        while args.wait_for_subscribers > 0 and time.monotonic() < deadline:
            if all(p.get_subscription_count() > 0 for p in publishers.values()):
                break
            rclpy.spin_once(node, timeout_sec=0.05)
        else:
            if args.wait_for_subscribers > 0:
                node.get_logger().warning("no subscriber matched on every topic; playing anyway")
        while True:
            t_bag0: int | None = None
            t_wall0 = 0.0
            played = Played()
            for topic, stamp, cdr in reader.messages(topics):
                if args.rate > 0:
                    if t_bag0 is None:
                        t_bag0, t_wall0 = stamp, time.monotonic()
                    wait = (stamp - t_bag0) / 1e9 / args.rate - (time.monotonic() - t_wall0)
                    if wait > 0:
                        time.sleep(wait)
                text = deserialize_string(cdr)
                if topic.rstrip("/").endswith("/feedback/forget"):
                    text, warning = replayed_forget(text, played, time.time_ns() - stamp)
                    if warning:
                        node.get_logger().warning(warning)
                else:
                    if signer is not None:
                        text = signer(topic, text)
                    played.add(text, stamp)
                publishers[topic].publish(String(data=text))
                sent += 1
            if not args.loop:
                break
        # give reliable delivery a moment before the publishers disappear
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        node.get_logger().info(
            f"replayed {sent} messages from {args.bag} on {len(topics)} topic(s)"
        )
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    print(f"replayed {sent} messages")
    if signer is not None:
        print(
            f"signed {signer.signed}, played {signer.unchanged} as recorded (no key for their source)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
