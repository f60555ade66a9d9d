"""Committed bags replayed into a live learner over DDS give what offline learning from the bag gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import NodeProcess

from feedback_irl_ros.core import SolverSettings, gridworld
from feedback_irl_ros.offline import learn, load_feedback

BAGS = Path(__file__).resolve().parents[2] / "bags"
MDP = gridworld(8)
EPS = 1e-6
PARAMS = dict(
    mdp="gridworld:8",
    solve_period=0.2,
    solve_time_budget=2.0,
    eps_abs=EPS,
    eps_rel=EPS,
    multiplier_cap=0.0,
    rho=SolverSettings().rho,
    model="constraints",
)


def _replay(tmp_path: Path, bag: Path, namespace: str, tag: str, *extra: str) -> str:
    proc = NodeProcess(
        ["-m", "feedback_irl_ros", "replay", str(bag), "--rate", "0", "--namespace", namespace]
        + list(extra),
        tmp_path / f"replay_{tag}.log",
    )
    code = proc.wait(90)
    output = proc.output()
    assert code == 0, output[-3000:]
    return output


def _final(learner, n_items: int) -> tuple[dict, np.ndarray]:
    """Status and weights once a converged solve over all ``n_items`` has been published."""
    status = learner.wait_status(
        lambda st: (
            st["accepted"] == n_items
            and (st.get("last_solve") or {}).get("status") == "CONVERGED"
            and (st.get("last_solve") or {}).get("feedback_items") == n_items
            and st["published"].get("feedback_items") == n_items
        ),
        timeout=120,
        what=f"a converged solve of {n_items}",
    )
    count = status["published"]["count"]
    learner.weights.wait_for(lambda msgs: len(msgs) >= count, 30, "the published weights")
    return status, np.asarray(learner.weights.latest().data)


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,model,twice",
    [
        # replaying a bag a second time is the same check whatever the bag and model: made once
        ("mixed", "constraints", True),
        ("star_ratings", "constraints", False),
        # the node's executor takes each topic's burst in turn, so a replay over DDS is a warm chain fed
        # kind by kind: the mixed bag's ends at its offline optimum whatever the order (the cold restarts
        # beside the chain; test_likelihood has an order where the chain alone does not)
        ("mixed", "likelihood", False),
        ("star_ratings", "likelihood", False),
        ("preferences", "likelihood", False),
    ],
)
def test_replayed_bag_matches_offline_learning(
    name: str, model: str, twice: bool, start_learner, tmp_path: Path
) -> None:
    bag = BAGS / name
    loaded = load_feedback(bag, MDP)
    offline = learn(MDP, loaded.items, SolverSettings(eps_abs=EPS, eps_rel=EPS, model=model))
    assert offline.success
    learner = start_learner(**{**PARAMS, "model": model})
    _replay(tmp_path, bag, learner.ns, "1")
    status, theta = _final(learner, len(loaded.items))
    assert status["rejected"] == 0
    scale = max(1.0, float(np.abs(offline.theta).max()))
    np.testing.assert_allclose(theta, offline.theta, atol=2e-3 * scale)
    if not twice:
        return
    # replaying the same bag again: every message has an id already seen -> nothing changes
    _replay(tmp_path, bag, learner.ns, "2")
    again = learner.wait_status(
        lambda st: st["duplicates"] >= len(loaded.items),
        timeout=60,
        what="the duplicates of the second replay",
    )
    assert again["accepted"] == len(loaded.items) and again["counts"] == status["counts"]
    np.testing.assert_array_equal(np.asarray(learner.weights.latest().data), theta)


def test_malformed_bag_is_rejected_live_with_the_offline_reasons(
    start_learner, tmp_path: Path
) -> None:
    bag = BAGS / "malformed_contradictory"
    loaded = load_feedback(bag, MDP)
    offline_reasons = sorted(reason for _, reason in loaded.rejected)
    learner = start_learner(**PARAMS)
    _replay(tmp_path, bag, learner.ns, "1")
    status = learner.wait_status(
        lambda st: st["accepted"] == len(loaded.items) and st["rejected"] == len(offline_reasons),
        timeout=60,
        what="all rejections",
    )
    assert status["duplicates"] == loaded.duplicates
    learner.rejected.wait_for(
        lambda msgs: len(msgs) >= len(offline_reasons), 30, "feedback/rejected messages"
    )
    live = sorted(f"{r['field']}: {r['reason']}" for r in learner.rejections())
    assert live == offline_reasons


@pytest.mark.slow
def test_replay_with_a_key_signs_for_a_learner_that_requires_signatures(
    start_learner, tmp_path: Path
) -> None:
    from feedback_irl_ros.io.signing import keygen

    bag = BAGS / "star_ratings"  # every message from source station-a, with an id
    n = len(load_feedback(bag, MDP).items)
    key, keyring = keygen("station-a", tmp_path / "keys")
    learner = start_learner(**PARAMS, keyring=str(keyring), require_signed=True)
    # as recorded (unsigned): a keyring source must sign, so nothing is accepted or stored
    _replay(tmp_path, bag, learner.ns, "unsigned")
    learner.wait_status(lambda st: st["rejected"] == n, 60, "every unsigned message rejected")
    # signed by replay --key: every message verifies
    output = _replay(tmp_path, bag, learner.ns, "signed", "--key", str(key))
    assert f"signed {n}, played 0 as recorded" in output
    status, _ = _final(learner, n)
    assert status["signing"]["verified"] == n and status["rejected"] == n
    # and a second signed replay is n duplicates (ids and stamps are kept)
    _replay(tmp_path, bag, learner.ns, "again", "--key", str(key))
    again = learner.wait_status(lambda st: st["duplicates"] == n, 60, "the duplicates")
    assert again["accepted"] == n and again["signing"]["verified"] == 2 * n
