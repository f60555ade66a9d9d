"""Active query suggestions (``core/queries``): scores, certainty, Monte Carlo, diversity, the budget."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import expit
from scipy.stats import norm

from feedback_irl_ros.core import FeedbackSet, SparseCounts, gridworld
from feedback_irl_ros.core.maxent import policy_for_reward
from feedback_irl_ros.core.queries import (
    QuerySegment,
    SuggestionJob,
    SuggestionSettings,
    count_matrix,
    entropy_bits,
    sample_segments,
    score_pairs,
    score_ratings,
    select_diverse,
    suggest_queries,
)
from feedback_irl_ros.core.solvers import LikelihoodSolver, SolverSettings
from feedback_irl_ros.core.solvers.likelihood.posterior import LaplacePosterior, SourceNoise
from feedback_irl_ros.sim.feedback_items import SyntheticOperator


def _posterior(cov: np.ndarray, theta: np.ndarray, eps: float = 0.05) -> LaplacePosterior:
    """A posterior with a given covariance over ``theta`` alone (a held rationality)."""
    post = LaplacePosterior(
        theta=np.asarray(theta, float),
        eta=np.zeros(0),
        levels=np.zeros(0),
        noise={"preference": {"": SourceNoise(1.0, eps, -1, 10)}, "star_rating": {}},
        n_items=10,
    )
    post._cov = np.asarray(cov, float)
    return post


def _pair_gain_by_quadrature(mean: float, sd: float, eps: float) -> float:
    def h(p: float) -> float:
        return float(entropy_bits(np.array([p, 1.0 - p])))

    def p_of(z: float) -> float:
        return eps / 2 + (1 - eps) * float(expit(z))

    p_bar = quad(lambda z: p_of(z) * norm.pdf(z, mean, sd), -np.inf, np.inf, limit=400)[0]
    expected = quad(lambda z: h(p_of(z)) * norm.pdf(z, mean, sd), -np.inf, np.inf, limit=400)[0]
    return h(p_bar) - expected


@pytest.mark.parametrize(("mean", "sd"), [(0.0, 0.3), (1.5, 2.0), (-4.0, 12.0), (30.0, 40.0)])
def test_the_pair_gain_matches_adaptive_quadrature(mean: float, sd: float):
    counts = np.array([[1.0, 0.0], [0.0, 0.0]])  # z = theta_0
    post = _posterior(np.diag([sd**2, 1.0]), [mean, 0.0], eps=0.1)
    got = score_pairs(post, counts, np.array([0]), np.array([1]))
    assert got.information_gain[0] == pytest.approx(
        _pair_gain_by_quadrature(mean, sd, 0.1), abs=1e-6
    )


def test_a_query_whose_answer_is_certain_gains_nothing():
    counts = np.array([[3.0, 0.0], [0.0, 0.0], [0.0, 3.0]])
    # the posterior knows theta_0 exactly and theta_1 loosely
    post = _posterior(np.diag([1e-12, 4.0]), [0.2, 0.0])
    got = score_pairs(post, counts, np.array([0, 2]), np.array([1, 1]))
    assert got.information_gain[0] < 1e-6  # the answer's probability is known: nothing to learn
    assert got.information_gain[1] > 0.1
    # far from the decision, an uncertain reward still gives a foregone answer
    far = _posterior(np.diag([1.0, 1.0]), [200.0, 0.0])
    assert score_pairs(far, counts, np.array([0]), np.array([1])).information_gain[0] < 1e-6
    # volume removal cannot tell: a coin-toss pair scores at its maximum
    equal = _posterior(np.diag([1e-12, 1e-12]), [0.0, 0.0])
    coin = score_pairs(equal, counts, np.array([0]), np.array([1]))
    assert coin.volume_removal[0] == pytest.approx(0.5, abs=1e-9)
    assert coin.information_gain[0] < 1e-6


@pytest.fixture(scope="module")
def tiny():
    """A 3x3 grid, a demonstration, 6 preferences and 8 ratings on 3 levels: a wide posterior."""
    rng = np.random.default_rng(101)
    mdp = gridworld(3, horizon=6)
    theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(1, policy_for_reward(mdp, theta)))
    fb.extend(op.preferences(6, length=4))
    fb.extend(op.star_ratings(8, max_stars=3, length=4)[0])
    result = LikelihoodSolver(mdp, SolverSettings(model="likelihood", posterior=True)).solve(fb)
    assert result.success and result.posterior is not None
    segments = sample_segments(mdp, result.posterior.theta, 12, rng, length=4)
    return mdp, result.posterior, count_matrix(segments, mdp.n_features)


def _draws(post: LaplacePosterior, n: int, seed: int) -> np.ndarray:
    values, vectors = np.linalg.eigh(post.covariance())
    root = vectors * np.sqrt(np.maximum(values, 0.0))
    return np.random.default_rng(seed).standard_normal((n, values.size)) @ root.T


def test_scores_match_monte_carlo_over_posterior_samples(tiny):
    _, post, counts = tiny
    k = post.n_features
    d = _draws(post, 80_000, 7)
    a, b = np.triu_indices(counts.shape[0], 1)
    # preferences: the predictor z = beta (r_a - r_b), linear in the posterior's variables
    noise = post.noise["preference"][""]
    diff = counts[a] - counts[b]
    z0 = noise.beta * (diff @ post.theta)
    z = z0 + noise.beta * (d[:, :k] @ diff.T) + z0 * d[:, [noise.index]]
    p = noise.eps / 2 + (1 - noise.eps) * expit(z)
    p_bar = p.mean(axis=0)
    gain = entropy_bits(np.stack([p_bar, 1 - p_bar], -1)) - entropy_bits(
        np.stack([p, 1 - p], -1)
    ).mean(axis=0)
    got = score_pairs(post, counts, a, b)
    np.testing.assert_allclose(got.probabilities[:, 0], p_bar, atol=5e-3)
    np.testing.assert_allclose(got.information_gain, gain, atol=5e-3)
    assert gain.max() > 0.2  # a wide posterior: the comparison is not between zeros
    # ratings: the predictors beta (eta_j - r) at each cut point
    noise = post.noise["star_rating"][""]
    n_eta = post.n_eta
    r0 = counts @ post.theta
    a0 = noise.beta * (post.eta[None, None, :] - r0[None, :, None])
    moved = d[:, None, k : k + n_eta] - (d[:, :k] @ counts.T)[:, :, None]
    cuts = a0 + noise.beta * moved + a0 * d[:, noise.index][:, None, None]
    cuts.sort(axis=2)
    edges = np.zeros(cuts.shape[:2] + (1,))
    cdf = np.concatenate([edges, expit(cuts), edges + 1.0], axis=2)
    p = noise.eps / (n_eta + 1) + (1 - noise.eps) * np.diff(cdf, axis=2)
    p_bar = p.mean(axis=0)
    gain = entropy_bits(p_bar) - entropy_bits(p).mean(axis=0)
    got = score_ratings(post, counts, np.arange(counts.shape[0]))
    np.testing.assert_allclose(got.probabilities, p_bar, atol=1e-2)
    np.testing.assert_allclose(got.information_gain, gain, atol=1e-2)
    np.testing.assert_allclose(got.volume_removal, 1 - (p_bar**2).sum(axis=1), atol=1e-2)


def test_the_scores_use_the_asking_stations_noise(tiny):
    _, post, counts = tiny
    careful = SourceNoise(beta=post.noise["preference"][""].beta, eps=0.01, index=-1, n_items=50)
    sloppy = SourceNoise(beta=careful.beta, eps=0.45, index=-1, n_items=50)
    post.noise["preference"].update({"careful": careful, "sloppy": sloppy})
    try:
        a, b = np.triu_indices(counts.shape[0], 1)
        high = score_pairs(post, counts, a, b, "careful").information_gain
        low = score_pairs(post, counts, a, b, "sloppy").information_gain
    finally:
        del post.noise["preference"]["careful"], post.noise["preference"]["sloppy"]
    asked = high > 1e-6  # (pairs of equal counts ask nothing of either)
    assert asked.sum() > 10
    assert np.all(low[asked] < high[asked])  # an answer that is often random teaches less


def test_a_batch_holds_no_near_duplicates():
    # segments 0 and 1 have the same counts: pairs (0, 2) and (1, 2) ask the same question
    gram = np.array(
        [[4.0, 4.0, 0.0, 0.0], [4.0, 4.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1]]
    )
    first, second = np.array([0, 1, 3, 2]), np.array([2, 2, 2, -1])
    scores = np.array([1.0, 0.99, 0.5, 0.4])
    picked, discounted = select_diverse(scores, first, second, gram, 3)
    assert picked[0] == 0
    assert 1 not in picked.tolist()  # the copy of the best pair is discounted to nothing
    assert discounted[0] == 1.0 and np.all(np.diff(discounted) <= 0)


def test_suggestions_are_diverse_and_informative():
    rng = np.random.default_rng(102)
    mdp = gridworld(5)
    theta = rng.uniform(0, 100, mdp.n_features)
    op = SyntheticOperator(mdp, theta, rng)
    fb = FeedbackSet(mdp.n_features)
    fb.extend(op.demonstrations(2, policy_for_reward(mdp, theta)))
    fb.extend(op.preferences(40))
    post = LikelihoodSolver(mdp, SolverSettings(model="likelihood", posterior=True)).solve(fb)
    assert post.posterior is not None
    settings = SuggestionSettings(k=8, kinds=("preference",), pool=60, scorer="information_gain")
    out = suggest_queries(mdp, post.posterior, settings, np.random.default_rng(0))
    assert len(out.queries) == 8 and out.feedback_items == len(fb)
    ids = {q.query_id for q in out.queries}
    assert len(ids) == 8
    pairs = {frozenset(s.segment_id for s in q.segments) for q in out.queries}
    assert len(pairs) == 8
    # the batch's first query is the best by its score; later ones are discounted
    scores = [q.score for q in out.queries]
    assert scores[0] == pytest.approx(max(q.information_gain for q in out.queries))
    assert all(q.information_gain > 1e-3 for q in out.queries)
    # the reward differences of the batch are not all along one direction
    counts = count_matrix([s for q in out.queries for s in q.segments], mdp.n_features)
    directions = counts[0::2] - counts[1::2]
    assert np.linalg.matrix_rank(directions, tol=1e-6) >= 6


def test_a_job_under_a_zero_budget_takes_one_step_per_call_and_ends_alike(tiny):
    mdp, post, _ = tiny
    settings = SuggestionSettings(k=5, pool=20)
    whole = SuggestionJob(mdp, post, settings, np.random.default_rng(3))
    whole.run(None)
    sliced = SuggestionJob(mdp, post, settings, np.random.default_rng(3))
    calls = 0
    while not sliced.run(0.0):
        calls += 1
        assert sliced.steps == calls
    assert calls >= 3
    assert whole.result is not None and sliced.result is not None
    assert [q.as_dict()["segments"] for q in whole.result.queries] == [
        q.as_dict()["segments"] for q in sliced.result.queries
    ]


def test_station_segments_are_scored_with_the_stations_noise(tiny):
    mdp, post, counts = tiny
    offered = [
        QuerySegment(
            f"st{i}",
            SparseCounts.from_dense(counts[i]),
            {"feature_counts": counts[i].tolist()},
            "station",
            "desk",
        )
        for i in range(6)
    ]
    out = suggest_queries(
        mdp,
        post,
        SuggestionSettings(k=4, pool=0, kinds=("preference",)),
        np.random.default_rng(0),
        station_segments=offered,
    )
    assert out.queries and all(q.source == "desk" for q in out.queries)
    assert all(s.segment_id.startswith("st") for q in out.queries for s in q.segments)


def test_segments_grouped_by_start_share_their_first_state_across_policies():
    mdp = gridworld(6)
    theta = np.random.default_rng(5).uniform(0, 100, mdp.n_features)
    pool = sample_segments(mdp, theta, 48, np.random.default_rng(1), length=5, per_start=8)
    assert len(pool) == 48 and all(len(s.payload["states"]) == 5 for s in pool)
    starts: dict[int, set[str]] = {}
    for seg in pool:
        starts.setdefault(seg.payload["states"][0], set()).add(seg.origin)
    # 6 groups of 8 (fewer start states only if two groups drew the same one)
    assert len(starts) <= 6
    sizes = np.bincount([s.payload["states"][0] for s in pool])
    assert np.all(sizes[sizes > 0] % 8 == 0)
    assert any(len(origins) >= 2 for origins in starts.values())  # pairs across policies
    # ungrouped: one segment per start draw (36 states, 48 draws: some repeat, most do not)
    loose = sample_segments(mdp, theta, 48, np.random.default_rng(1), length=5)
    assert len({s.payload["states"][0] for s in loose}) > 20


def test_trajectories_start_where_told_and_bad_starts_are_named():
    from feedback_irl_ros.core.sampling import sample_trajectories, uniform_policy

    mdp = gridworld(4)
    starts = np.array([3, 3, 15, 0])
    trajs = sample_trajectories(mdp, uniform_policy(mdp), 4, np.random.default_rng(0), 6, starts)
    assert [int(t.states[0]) for t in trajs] == starts.tolist()
    with pytest.raises(ValueError, match="starts"):
        sample_trajectories(mdp, uniform_policy(mdp), 2, np.random.default_rng(0), 6, starts)
    with pytest.raises(ValueError, match="starts"):
        sample_trajectories(
            mdp, uniform_policy(mdp), 1, np.random.default_rng(0), 6, np.array([16])
        )
