"""Committed bags replayed into a live learner over DDS give what offline learning from the bag gives."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import NodeProcess

from feedback_irl_ros.core import SolverSettings, gridworld
from feedback_irl_ros.learner.parameters import PARAMETERS
from feedback_irl_ros.offline import learn, load_feedback

BAGS = Path(__file__).resolve().parents[2] / "bags"
MDP = gridworld(8)
#: Every committed bag (``bags/README.md``).
BAG_NAMES = sorted(p.name for p in BAGS.iterdir() if p.is_dir())
#: The node at its defaults but for the MDP and a short period (so its tolerance is the node's 1e-4).
NODE = dict(mdp="gridworld:8", solve_period=0.2, solve_time_budget=2.0)
#: The malformed bag's test needs the constraints model's hard constraints, as before.
PARAMS = dict(
    **NODE,
    eps_abs=1e-6,
    eps_rel=1e-6,
    multiplier_cap=0.0,
    rho=SolverSettings().rho,
    model="constraints",
)
#: What "the same" means: within 1e-3 of the offline optimum, relative to max(1, max |theta|).
AGREEMENT = 1e-3
#: The node's default multiplier cap (the library's default is hard constraints).
NODE_CAP = float(PARAMETERS["multiplier_cap"].default)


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


def _at_an_optimum_as_low_as(offline, items, theta: np.ndarray, scale: float) -> np.ndarray:
    """``theta`` if it is where ``offline`` is; else check that it is a lower optimum of the same
    posterior, and return ``offline.theta`` (what the caller then compares with).

    A warm solve from the node's weights (and the offline cut points and noise) must stay where it
    starts, within the agreement, and end no higher than ``offline``."""
    import dataclasses

    from feedback_irl_ros.core import FeedbackSet, solve

    if np.abs(theta - offline.theta).max() <= AGREEMENT * scale:
        return theta
    fb = FeedbackSet(MDP.n_features)
    fb.extend([m.item for m in items])
    start = dataclasses.replace(offline.state, theta=theta.copy(), point=None, memory=None)
    polished = solve(MDP, fb, SolverSettings(), state=start)
    assert polished.success
    np.testing.assert_allclose(polished.theta, theta, rtol=0, atol=AGREEMENT * scale)
    assert polished.objective < offline.objective - 1e-6 * abs(offline.objective)
    return offline.theta


@pytest.mark.slow
@pytest.mark.parametrize("model", ["likelihood", "constraints"])
@pytest.mark.parametrize("name", BAG_NAMES)
def test_replayed_bag_matches_offline_learning(
    name: str, model: str, start_learner, tmp_path: Path
) -> None:
    """The node at its defaults ends where offline ``learn`` at its own (1e-5) does.

    The likelihood model at the node's 1e-4: its stopping rule bounds the step to the optimum.  The
    constraints model at 1e-5, as ``learn`` (its residual test does not bound that distance).

    The node's executor takes each topic's burst in turn, so a replay over DDS is a warm chain fed
    kind by kind, where ``learn`` solves the whole bag at once: "converged" must mean "at the
    optimum" for the two to meet.  The constraints model runs with the node's multiplier cap.
    """
    twice = (name, model) == (
        "mixed",
        "constraints",
    )  # a second replay is one check whatever the bag
    bag = BAGS / name
    loaded = load_feedback(bag, MDP)
    cap = dict(multiplier_cap=NODE_CAP) if model == "constraints" else {}
    offline = learn(MDP, loaded.items, SolverSettings(model=model, **cap))
    assert offline.success
    # ADMM's residual test does not bound the distance to the optimum: at the node's 1e-4 a live chain
    # of the mixed bag ended 1.4e-3 of max |theta| from learn's (1 of 2 runs), so it runs at learn's 1e-5
    tight = dict(eps_abs=1e-5, eps_rel=1e-5) if model == "constraints" else {}
    learner = start_learner(**NODE, model=model, **tight)
    _replay(tmp_path, bag, learner.ns, "1")
    status, theta = learner.converged_weights(len(loaded.items))
    assert status["rejected"] == len(loaded.rejected)
    scale = max(1.0, float(np.abs(offline.theta).max()))
    if model == "likelihood":
        # the lapse mixture has local optima: the node's chain, checked by a cold restart, ends at
        # least as low as learn's cold solve, and may end lower (docs/decisions/010)
        theta = _at_an_optimum_as_low_as(offline, loaded.items, theta, scale)
    np.testing.assert_allclose(theta, offline.theta, rtol=0, atol=AGREEMENT * scale)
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
    learner = start_learner(**NODE, keyring=str(keyring), require_signed=True)
    # as recorded (unsigned): a keyring source must sign, so nothing is accepted or stored
    _replay(tmp_path, bag, learner.ns, "unsigned")
    learner.wait_status(lambda st: st["rejected"] == n, 60, "every unsigned message rejected")
    # signed by replay --key: every message verifies
    output = _replay(tmp_path, bag, learner.ns, "signed", "--key", str(key))
    assert f"signed {n}, played 0 as recorded" in output
    status, _ = learner.converged_weights(n)
    assert status["signing"]["verified"] == n and status["rejected"] == n
    # and a second signed replay is n duplicates (ids and stamps are kept)
    _replay(tmp_path, bag, learner.ns, "again", "--key", str(key))
    again = learner.wait_status(lambda st: st["duplicates"] == n, 60, "the duplicates")
    assert again["accepted"] == n and again["signing"]["verified"] == 2 * n
