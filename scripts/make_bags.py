"""Regenerate the committed bags in ``bags/`` (deterministic: fixed seeds).

Each bag is what ``ros2 bag record`` of an operator station's feedback topics
would hold: rosbag2 MCAP, ``std_msgs/msg/String`` JSON on ``/feedback/<kind>``,
written with the project's own :class:`feedback_irl_ros.io.bag.BagWriter`.
All bags are for the node's default MDP, ``gridworld:8`` (T = 20), with the true
reward drawn from ``numpy.random.default_rng(SEED).uniform(0, 100, 64)``; the
true reward is also stored in each bag's ``custom_data``.

Usage: ``python scripts/make_bags.py [--out bags]``
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from feedback_irl_ros.core.gridworld import gridworld
from feedback_irl_ros.io.bag import BagWriter, TopicInfo, serialize_string
from feedback_irl_ros.io.messages import encode_message
from feedback_irl_ros.sim.synthetic_messages import SyntheticStation

SEED = 7
KIND_ORDER = ("demonstration", "preference", "star_rating", "oracle")


def _malformed() -> list[tuple[str, str, str, str]]:
    """(kind, raw text, expected field, expected reason substring) of broken messages."""
    seg = {"states": [0, 1], "actions": [3, 3]}
    return [
        ("preference", "{not json", "(root)", "JSON"),
        ("preference", json.dumps({"preferred": seg}), "rejected", "required"),
        (
            "preference",
            json.dumps({"preferred": {"states": [0, 64], "actions": [0, 0]}, "rejected": seg}),
            "preferred.states",
            "out of range",
        ),
        ("star_rating", json.dumps({"segment": seg, "stars": 11}), "stars", "max_stars"),
        ("star_rating", json.dumps({"segment": seg, "stars": 0}), "stars", ""),
        ("oracle", '{"segment": {"states": [0], "actions": []}, "reward": NaN}', "(root)", "NaN"),
        (
            "oracle",
            json.dumps({"segment": {"feature_counts": [1.0, 2.0]}, "reward": 1.0}),
            "segment.feature_counts",
            "64",
        ),
        ("demonstration", json.dumps({"trajectory": seg}), "trajectory.states", "20"),
        ("demonstration", json.dumps({"trajectory": seg, "colour": "red"}), "colour", ""),
    ]


def sessions(mdp, true_theta) -> dict[str, list[tuple[str, str]]]:
    """Bag name -> list of (kind, raw JSON text) in publication order."""

    def station(prefix: str, seed: int) -> SyntheticStation:
        return SyntheticStation(
            mdp, true_theta, np.random.default_rng(seed), id_prefix=prefix, source="station-a"
        )

    def text(msg: tuple[str, dict]) -> tuple[str, str]:
        return msg[0], encode_message(msg[0], msg[1])

    out: dict[str, list[tuple[str, str]]] = {}
    s = station("demo/", 1)
    out["demonstrations"] = [text(s.demonstration()) for _ in range(20)]
    s = station("pref/", 2)
    out["preferences"] = [text(s.demonstration()) for _ in range(2)] + [
        text(s.preference()) for _ in range(400)
    ]
    s = station("star/", 3)
    out["star_ratings"] = [text(s.demonstration()) for _ in range(2)] + [
        text(s.star_rating()) for _ in range(150)
    ]
    s = station("oracle/", 4)
    out["oracle"] = [text(s.demonstration()) for _ in range(2)] + [
        text(s.oracle()) for _ in range(15)
    ]
    s = station("mixed/", 5)
    rng = np.random.default_rng(50)
    mixed = [text(s.demonstration()) for _ in range(3)]
    for _ in range(300):
        r = rng.random()
        mixed.append(
            text(s.preference() if r < 0.6 else s.star_rating() if r < 0.9 else s.oracle())
        )
    out["mixed"] = mixed
    s = station("noisy/", 6)
    rng = np.random.default_rng(60)
    noisy = [text(s.demonstration()) for _ in range(2)]
    for i in range(200):
        noisy.append(text(s.preference(flip=rng.random() < 0.2)))
        if i % 4 == 0:
            noisy.append(text(s.star_rating(offset=int(rng.choice([-2, -1, 0, 0, 0, 1, 2])))))
    noisy += [(kind, raw) for kind, raw, _, _ in _malformed()]
    noisy.append(noisy[5])  # a repeated id: must be ignored, not double-counted
    out["malformed_contradictory"] = noisy
    return out


def write_bag(directory: Path, messages: list[tuple[str, str]], custom: dict) -> None:
    """Write one bag; 10 ms between messages, starting at a fixed time."""
    if directory.exists():
        shutil.rmtree(directory)
    writer = BagWriter(directory, custom_data={k: json.dumps(v) for k, v in custom.items()})
    kinds = [k for k in KIND_ORDER if any(kind == k for kind, _ in messages)]
    for kind in kinds:
        writer.add_topic(
            TopicInfo(f"/feedback/{kind}", "std_msgs/msg/String", "reliable_volatile")
        )
    t0 = 1_765_000_000_000_000_000
    for i, (kind, raw) in enumerate(messages):
        writer.write(f"/feedback/{kind}", t0 + i * 10_000_000, serialize_string(raw))
    writer.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "bags")
    args = ap.parse_args(argv)
    mdp = gridworld(8)
    true_theta = np.random.default_rng(SEED).uniform(0, 100, mdp.n_features)
    args.out.mkdir(parents=True, exist_ok=True)
    for name, messages in sessions(mdp, true_theta).items():
        write_bag(
            args.out / name,
            messages,
            {
                "mdp": "gridworld:8",
                "true_reward_seed": SEED,
                "true_theta": [round(float(x), 6) for x in true_theta],
            },
        )
        print(f"{name}: {len(messages)} messages")
    return 0


if __name__ == "__main__":
    sys.exit(main())
