"""The committed bags in bags/ hold what bags/README.md says, and learning from them gives what it says."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from feedback_irl_ros.core import FeedbackSet, SolverSettings, gridworld, solve
from feedback_irl_ros.core.metrics import misprediction_error
from feedback_irl_ros.io.bag import BagReader, deserialize_string
from feedback_irl_ros.offline import learn, load_feedback

BAGS = Path(__file__).resolve().parents[2] / "bags"
MDP = gridworld(8)

# bag -> (counts per kind, misprediction error from bags/README.md)
EXPECTED = {
    "demonstrations": ({"demonstration": 20}, 0.314),
    "preferences": ({"demonstration": 2, "preference": 400}, 0.281),
    "star_ratings": ({"demonstration": 2, "star_rating": 150}, 0.270),
    "oracle": ({"demonstration": 2, "oracle": 15}, 0.545),
    "mixed": ({"demonstration": 3, "preference": 187, "star_rating": 83, "oracle": 30}, 0.190),
}


def _true_theta(bag: Path) -> np.ndarray:
    meta = BagReader(bag).metadata
    info = meta.get("rosbag2_bagfile_information", meta)
    return np.array(json.loads(info["custom_data"]["true_theta"]))


def _counts(items) -> dict[str, int]:
    out: dict[str, int] = {}
    for m in items:
        out[m.kind] = out.get(m.kind, 0) + 1
    return out


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_clean_bag_learns_as_documented(name: str) -> None:
    bag = BAGS / name
    loaded = load_feedback(bag, MDP)
    counts, error = EXPECTED[name]
    assert _counts(loaded.items) == counts
    assert loaded.rejected == [] and loaded.duplicates == 0
    result = learn(MDP, loaded.items, SolverSettings(model="constraints"))
    assert result.success, result.message
    theta = _true_theta(bag)
    assert misprediction_error(MDP, result.theta, theta) == pytest.approx(error, abs=0.02)
    demos = [m for m in loaded.items if m.kind == "demonstration"][:2]
    if name != "demonstrations":
        assert misprediction_error(MDP, result.theta, theta) < misprediction_error(
            MDP, learn(MDP, demos, SolverSettings(model="constraints")).theta, theta
        )


def test_malformed_bag_rejects_with_documented_fields_and_caps_conflicts() -> None:
    bag = BAGS / "malformed_contradictory"
    loaded = load_feedback(bag, MDP)
    fields = [reason.split(":")[0] for _, reason in loaded.rejected]
    assert fields == [
        "(root)",
        "rejected",
        "preferred.states[1]",
        "stars",
        "stars",
        "(root)",
        "segment.feature_counts",
        "trajectory.states",
        "colour",
    ]
    assert loaded.duplicates == 1
    assert _counts(loaded.items) == {"demonstration": 2, "preference": 200, "star_rating": 50}
    theta = _true_theta(bag)
    hard = learn(MDP, loaded.items, SolverSettings(model="constraints"))
    capped = learn(MDP, loaded.items, SolverSettings(model="constraints", multiplier_cap=1.0))
    assert hard.success and capped.success
    assert len(hard.conflicts) == 0 and len(capped.conflicts) > 20
    assert (
        misprediction_error(MDP, capped.theta, theta)
        < misprediction_error(MDP, hard.theta, theta) - 0.05
    )


def _make_bags_module():
    spec = importlib.util.spec_from_file_location(
        "make_bags", BAGS.parent / "scripts" / "make_bags.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bags_are_what_the_labeller_makes_today() -> None:
    """scripts/make_bags.py with the hidden-reward labeller of feedback_irl_ros.sim rebuilds every
    committed message byte for byte (same random streams, same feedback)."""
    make_bags = _make_bags_module()
    true_theta = np.random.default_rng(make_bags.SEED).uniform(0, 100, MDP.n_features)
    sessions = make_bags.sessions(MDP, true_theta)
    assert set(sessions) == set(EXPECTED) | {"malformed_contradictory"}
    for name, messages in sessions.items():
        recorded = [
            (topic.removeprefix("/feedback/"), deserialize_string(data))
            for topic, _, data in BagReader(BAGS / name).messages()
        ]
        assert recorded == messages, name


#: A converged solve's weights are within this of the optimum, relative to max(1, max |theta|).
PROMISE = 1e-3


@pytest.mark.parametrize("name", sorted(EXPECTED) + ["malformed_contradictory"])
@pytest.mark.parametrize("eps", [1e-4, 1e-5])  # the node's tolerance and learn's default
def test_a_tight_re_solve_moves_the_default_model_within_its_promise(
    name: str, eps: float
) -> None:
    """'Converged' means at the optimum: continuing a converged solve to 1e-8 moves its weights by at
    most the promise (the gradient test alone stopped 22% away on ``demonstrations`` at 1e-4)."""
    loaded = load_feedback(BAGS / name, MDP)
    result = learn(MDP, loaded.items, SolverSettings(model="likelihood", eps_abs=eps, eps_rel=eps))
    assert result.success, result.message
    fb = FeedbackSet(MDP.n_features)
    fb.extend(m.item for m in loaded.items)
    tight = solve(
        MDP, fb, SolverSettings(model="likelihood", eps_abs=1e-8, eps_rel=1e-8), state=result.state
    )
    assert tight.success, tight.message
    scale = max(1.0, float(np.abs(tight.theta).max()))
    assert float(np.abs(result.theta - tight.theta).max()) <= PROMISE * scale
